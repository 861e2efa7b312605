"""Table I under one protocol: the sensor variants, the per-step statistics, the table driver."""

import json
import signal
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from eval import evaluate
from eval.bench import scoring as bench_scoring
from eval.table import parts as table_parts
from eval.table import plots, protocol, report, scoring, speed_trade
from eval.table import __main__ as table_cli
from eval.table.__main__ import main as table_main


# ---- statistics -------------------------------------------------------------------------------
def _two_routes():
  """Route 0 drives 10 steps at a constant +0.5 m offset and reaches the goal; route 1 drives
  4 steps at -0.2 m and leaves the lane (2.5 m) on its 5th. Masked steps hold garbage."""
  lateral = np.full((2, 15), 9.0)
  alive = np.zeros((2, 15))
  lateral[0, :10], alive[0, :10] = 0.5, 1
  lateral[1, :4], lateral[1, 4], alive[1, :5] = -0.2, -2.5, 1
  return lateral, alive


def test_lateral_statistics_against_hand_values():
  lateral, alive = _two_routes()
  acc = evaluate.lateral_statistics(lateral, alive)
  rmse1 = np.sqrt((4 * 0.2**2 + 2.5**2) / 5)
  np.testing.assert_allclose(acc["rmse"], [0.5, rmse1])
  np.testing.assert_allclose(acc["steps"], [10, 5])
  np.testing.assert_allclose(acc["abs_min"], [0.5, 0.2])
  np.testing.assert_allclose(acc["abs_max"], [0.5, 2.5])

  per_route = {
    **acc,
    "goal_reached": np.array([1.0, 0.0]),
    "collision": np.zeros(2),
    "lane_departure": np.array([0.0, 1.0]),
    "timed_out": np.zeros(2),
    "route_completion": np.array([1.0, 0.3]),
    "episode_return": np.array([50.0, -200.0]),
  }
  s = evaluate.summarize(per_route)
  # Pooled over the 15 driven steps: ten of 0.5, four of 0.2, one of 2.5.
  mean = (10 * 0.5 + 4 * 0.2 + 2.5) / 15
  mean_sq = (10 * 0.25 + 4 * 0.04 + 6.25) / 15
  assert s["step_abs_min"] == pytest.approx(0.2)
  assert s["step_abs_max"] == pytest.approx(2.5)
  assert s["step_abs_mean"] == pytest.approx(mean)
  assert s["step_abs_std"] == pytest.approx(np.sqrt(mean_sq - mean**2))
  assert s["step_rmse"] == pytest.approx(np.sqrt(mean_sq))
  # Across routes: the failed route is kept.
  assert s["rmse_mean"] == pytest.approx((0.5 + rmse1) / 2)
  assert s["rmse_min"] == pytest.approx(0.5)
  assert s["rmse_max"] == pytest.approx(rmse1)
  assert s["rmse_std"] == pytest.approx((rmse1 - 0.5) / 2)
  assert (s["routes"], s["goals"], s["failed"], s["failed_routes"]) == (2, 1, 1, [1])
  assert s["steps"] == 15
  assert scoring.best_and_worst(per_route) == (0, 1)


def test_constant_offset_single_route():
  """A straight route driven at a constant 0.3 m: RMSE, min, max are 0.3 and the std is 0."""
  acc = evaluate.lateral_statistics(np.full((1, 20), -0.3), np.ones((1, 20)))
  s = evaluate.pool_statistics(acc)
  for k in ("rmse_mean", "rmse_min", "rmse_max", "step_abs_min", "step_abs_max", "step_rmse"):
    assert s[k] == pytest.approx(0.3)
  assert s["step_abs_std"] == pytest.approx(0.0, abs=1e-7)
  assert s["rmse_std"] == pytest.approx(0.0)


def test_discounted_returns_against_hand_values():
  reward = np.array([[1.0, 2.0, 3.0, 9.0], [4.0, 5.0, 9.0, 9.0]])
  alive = np.array([[1, 1, 1, 0], [1, 1, 0, 0]])  # masked steps hold garbage
  got = scoring.discounted_returns(reward, alive, (0.5, 1.0))
  np.testing.assert_allclose(got[0.5], [1 + 0.5 * 2 + 0.25 * 3, 4 + 0.5 * 5])
  np.testing.assert_allclose(got[1.0], [6.0, 9.0])


# ---- sensor variants ----------------------------------------------------------------------------
def _bend_ahead(track, arc, start=17.0, stop=45.0, shift=8.0):
  """The track with its centreline moved sideways by `shift` metres between `start` and `stop`
  metres ahead of arc length `arc` (and unchanged elsewhere, so the car's own stretch and its
  projection stay the same)."""
  ahead = jnp.mod(track.arc - arc, track.length)
  ramp = jnp.clip((ahead - start) / 5.0, 0.0, 1.0) * jnp.clip((stop - ahead) / 5.0, 0.0, 1.0)
  normal = jnp.stack([-track.tangents[:, 1], track.tangents[:, 0]], -1)
  return track._replace(points=track.points + shift * ramp[:, None] * normal)


def test_a_route_set_on_random_layouts_drives_its_own_program():
  """A route env without a layout bank (a random-layouts row's training map) has no route data
  to pass: it is scored by its own program, never on the layouts of the first env's."""
  from types import SimpleNamespace

  from eval.agents import _own_programs

  def env(layouts):
    e = SimpleNamespace(num_layouts=layouts)
    e.unwrapped = e
    return e

  held_out, banked, random_a, random_b = env(25), env(64), env(0), env(0)
  sets = {"held_out": held_out, "train_map": random_a, "other": banked, "more": random_b}
  assert list(_own_programs(sets, held_out)) == ["train_map", "more"]
  assert _own_programs({"held_out": held_out, "train_map": banked}, held_out) == {}
  assert _own_programs({"train_map": random_a}, random_a) == {}  # the program's own env


def test_route_sensor_holds_no_look_ahead_but_the_image_does():
  # Random layouts: the camera reads the road from info["track"] (no precomputed road map).
  # 32 rows: at 16 the highest ground row is only ~9 m ahead, inside the projection's reach.
  cfg = {"obs": "fusion", "image_height": 32, "image_width": 32, "layouts": "random"}
  route = envs.load("CarTrack", config_overrides={**cfg, "sensor": "route"})
  state = jax.jit(route.reset)(jax.random.PRNGKey(3))
  track = state.info["track"]
  moved = state.replace(info={**state.info, "track": _bend_ahead(track, state.info["arc"])})
  # The bend starts beyond the stretch the projection searches.
  spacing = float(track.length) / track.points.shape[0]
  assert 17.0 > 10 * spacing

  sensors = {}
  for variant in envs.driving_config.SENSOR_VARIANTS:
    env = envs.load("CarTrack", config_overrides={**cfg, "sensor": variant})
    f = jax.jit(env.sensor)
    sensors[variant] = (np.asarray(f(state)), np.asarray(f(moved)))
  a, b = sensors["route"]
  np.testing.assert_array_equal(a, b)
  assert np.all(a[8:] == 0) and np.any(a[:8] != 0)
  np.testing.assert_array_equal(*sensors["world"])
  # The look-ahead variant does see the bend: the test moves road that matters.
  assert not np.allclose(*sensors["lookahead"])

  observe = jax.jit(route.observe)
  img_a, img_b = observe(state).obs["image"], observe(moved).obs["image"]
  assert img_a.shape == (32, 32, 4)
  assert np.any(np.asarray(img_a) != np.asarray(img_b))


def test_rgb_only_camera_and_variant_errors():
  env = envs.load(
    "CarTrack",
    config_overrides={"obs": "image", "image_height": 8, "image_width": 8, "camera_depth": False},
  )
  assert env.observation_size == (8, 8, 3)
  with pytest.raises(ValueError, match="sensor="):
    envs.load("CarTrack", config_overrides={"sensor": "gps"})


# ---- the table driver ---------------------------------------------------------------------------
def test_parts_and_names():
  names = [p.name for p in protocol.parts(protocol.PAPER_PROTOCOL)]
  assert len(names) == len(set(names))
  # Every row trains its three seeds side by side in one part.
  assert "sac-sensor.s0-2" in names and "sac-fusion.s0-2" in names and "ddpg-image.s0-2" in names
  assert "sac-sensor-world.s0-2" in names and "sac-fusion-rgbd.s0-2" in names
  assert "sac-fusion-discount0.999.s0-2" in names and "sac-sensor-num_obstacles3.s0-2" in names
  assert not [n for n in names if not n.endswith(".s0-2")]
  rows = {p.row.name for p in protocol.parts(protocol.PAPER_PROTOCOL, extra=False)}
  assert rows == set(protocol.PAPER_TABLE)
  # Rows differ in algo and obs; rows with an image also compute their convs in bf16.
  by_name = {p.name: p for p in protocol.parts(protocol.PAPER_PROTOCOL)}
  fusion = protocol.make_config(protocol.PAPER_PROTOCOL, by_name["ddpg-fusion.s0-2"])
  sensor = protocol.make_config(protocol.PAPER_PROTOCOL, by_name["sac-sensor.s0-2"])
  assert sensor.total_episodes == fusion.total_episodes == 5000
  assert (fusion.algo, fusion.obs, fusion.seed, fusion.num_seeds) == ("ddpg", "fusion", 0, 3)
  assert fusion.compute_dtype == "bfloat16" and sensor.compute_dtype == "float32"
  env = dict(fusion.env_overrides)
  assert (env["image_height"], env["image_width"], env["camera_depth"]) == (32, 32, False)
  same = ("learning_rate", "replay_capacity", "num_envs", "updates_per_step", "batch_size")
  assert [getattr(fusion, k) for k in same] == [getattr(sensor, k) for k in same]
  # The extra rows change their one key on top of the protocol's.
  obstacles = protocol.make_config(
    protocol.PAPER_PROTOCOL, by_name["sac-fusion-num_obstacles3.s0-2"]
  )
  assert dict(obstacles.env_overrides)["num_obstacles"] == 3 and obstacles.discount == 0.99
  assert dict(obstacles.env_overrides)["image_height"] == 32
  longer = protocol.make_config(protocol.PAPER_PROTOCOL, by_name["sac-fusion-discount0.999.s0-2"])
  assert longer.discount == 0.999 and "num_obstacles" not in dict(longer.env_overrides)


def test_parts_of_several_pixel_seeds_and_the_seeds_counted_once(tmp_path, capsys):
  paper = protocol.PAPER_PROTOCOL
  single = protocol.with_seeds_per_part(paper, 1)
  names = {p.name for p in protocol.parts(single)}
  assert {"sac-fusion.s0", "ddpg-image.s2", "sac-sensor.s0-2"} <= names  # sensor rows stay 3
  assert "sac-fusion.s0-2" not in names
  # Three vmapped seeds train as three one-seed parts do: only the seeds differ.
  three = protocol.make_config(paper, protocol.part_named(paper, "sac-fusion.s0-2")).to_dict()
  one = protocol.make_config(single, protocol.part_named(paper, "sac-fusion.s0")).to_dict()
  assert {k for k in one if one[k] != three[k]} == {"num_seeds"}
  assert three["conv_impl"] == "rows"
  assert protocol.part_named(paper, "sac-fusion-discount0.999.s1-2").seeds == (1, 2)
  for bad in ("sac-fusion.s0-5", "sac-fusion.s2-1", "sac-fusion.s0-0", "sac-fusionx.s0", "x"):
    assert protocol.part_named(paper, bad) is None
  with pytest.raises(ValueError, match="1 to 3"):
    protocol.with_seeds_per_part(paper, 0)

  def payload(name):
    config = protocol.make_config(paper, protocol.part_named(paper, name))
    return {"part": name, "config": json.loads(json.dumps(config.to_dict()))}

  # A part of three seeds joins one-seed parts of other rows under the paper protocol...
  done = {n: payload(n) for n in ("sac-fusion.s0-2", "sac-image.s0", "sac-image.s1")}
  protocol.check_not_stale(paper, tmp_path, done)
  # --list names the command for the seeds a row's done one-seed parts lack.
  (tmp_path / "parts").mkdir()
  for name, part in done.items():
    row = {"row": protocol.part_named(paper, name).row.name, "complete": True}
    (tmp_path / "parts" / f"{name}.json").write_text(json.dumps({**part, **row}))
  assert table_main(["--list", "--no-extra", "--out", str(tmp_path)]) == 0
  listed = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()}
  assert listed["sac-image.s0-2"].endswith(
    "seeds done in sac-image.s0, sac-image.s1; left: --seeds-per-part 1 --part sac-image.s2"
  )
  assert listed["sac-fusion.s0-2"].split()[1:] == ["done"]
  # ...but never one of its own row that shares a seed.
  done["sac-fusion.s1"] = payload("sac-fusion.s1")
  with pytest.raises(ValueError, match=r"share seeds.*sac-fusion\.s0-2 and sac-fusion\.s1"):
    protocol.check_not_stale(paper, tmp_path, done)


@pytest.mark.slow
def test_small_table_end_to_end(tmp_path):
  """One real part of the tiny protocol (SAC sensor, 2 vmapped seeds), then the full report."""
  out, runs = tmp_path / "table1", tmp_path / "runs"
  logs = []
  rows = table_parts.run_table(
    protocol.SMALL_PROTOCOL, out, runs, only=["sac-sensor"], log=logs.append, compile_ahead=True
  )
  for name in (
    "table1.md",
    "table1.json",
    "rewards.png",
    "paths.png",
    "speed_error.png",
    "parts/sac-sensor.s0-1.json",
  ):
    assert (out / name).is_file(), name
  part = json.loads((out / "parts/sac-sensor.s0-1.json").read_text())
  assert part["seeds"] == [0, 1] and len(part["eval"]) == 2
  assert part["config"]["env_overrides"]["sensor"] == "route"
  assert part["curve"], "no reward curve rows"
  # The scoring's program was compiled in a thread while the seeds trained: the scoring ran
  # that executable, lowering only eager ops (its rollout, ``jit(run)``, lowered without).
  trained = part["trained"]
  assert trained["scoring_compiled_ahead"]["ok"] and trained["scoring_compiled_ahead"]["seconds"]
  assert "jit(run)" not in trained["eval_lowered"], trained["eval_lowered"]
  assert 0 < trained["eval_export_s"] < trained["eval_s"]
  # So was the training's one program of its evaluations and validations (once the first
  # chunk had run), which its first evaluation waited for and then ran without a compile.
  ahead = trained["perf"]["compiled_ahead"]
  assert set(ahead["seconds"]) == {"evaluations"} and ahead["seconds"]["evaluations"] > 0
  assert ahead["waited_s"] >= 0
  # The events are the process's: the scoring's compile in its own thread may overlap the call,
  # so what counts is that the call lowered no program of the evaluations itself.
  assert "jit(evaluations)" not in ahead["first_call_lowered"], ahead
  # The first chunk was compiled from the state's shapes beside the init: the chunk ran the
  # thread's program (one trace, one executable) and compiled nothing itself.
  perf = trained["perf"]
  assert perf["chunk_compiled_ahead"]["seconds"]["chunk"] > 0
  assert perf["chunk_traces"] == 1 and perf["chunk_executables"] == 1
  assert perf["first_chunk_compile_s"] == {}
  # The held-out curve and the validations during training, every epoch: the mean over the
  # seeds, and each seed's own value.
  logged = [json.loads(line) for line in (runs / "small/sac-sensor.s0-1/metrics.jsonl").open()]
  evals = [r for r in logged if "val/lateral_rmse" in r]
  assert evals and [r["epoch"] for r in evals] == [r["epoch"] for r in logged]  # every epoch
  for r in evals:
    for split in ("eval", "val"):
      assert r[f"seeds/{split}/episodes"] == [2.0, 2.0]  # 2 envs per seed, ends in 50 steps
      per_seed = r[f"seeds/{split}/lateral_rmse"]
      assert np.all(np.isfinite(per_seed)) and per_seed[0] != per_seed[1]
    assert r["seeds/eval/lateral_rmse"] != r["seeds/val/lateral_rmse"]  # other layouts'
  assert part["trained"]["perf"]["between_chunks_s"]["evaluate_and_validate"] > 0
  # The validation-best reading: with no validation at which every episode reached its goal
  # (this budget), each seed's validation-best agent is its final one, and so is its score.
  vb = part["val_best"]
  goals = [r["seeds/val/goal_reached"] for r in evals]
  assert not np.any(np.asarray(goals) >= 1.0), "a seed drove to every goal: a real choice"
  assert vb["chosen_at_env_steps"] == [None, None] and vb["env_steps"] == logged[-1]["env_steps"]
  for final, best in zip(part["eval"], vb["eval"]):
    assert best["summary"] == final["summary"]
  for seed in part["eval"]:
    s = seed["summary"]
    assert s["routes"] == 4 and s["goals"] + s["failed"] == 4
    assert s["rmse_mean"] == pytest.approx(np.mean(seed["per_route"]["rmse"]))
    assert seed["best"]["path"] and seed["worst"]["ideal"]
    assert seed["discounted_return"]["discount"] == part["config"]["discount"]
    assert np.isfinite(seed["discounted_return"]["mean"])
    # state.metrics are per-step increments (brax's convention): their sums over a route's
    # steps are the route's values, the same as the rollout's own accumulators.
    r = seed["per_route"]
    np.testing.assert_allclose(r["sum/episode_length"], r["steps"])
    np.testing.assert_allclose(r["sum/episode_return"], r["episode_return"], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(r["sum/lateral_rmse"], r["rmse"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(r["sum/route_completion"], r["route_completion"], atol=1e-5)
  md = (out / "table1.md").read_text()
  # The table's numbers are the parts' numbers: mean and sample std over the seeds.
  per_seed = [seed["summary"]["rmse_mean"] for seed in part["eval"]]
  mean, std = np.mean(per_seed), np.std(per_seed, ddof=1)
  line = next(x for x in md.splitlines() if x.startswith("| SAC Sensor-based |"))
  assert f"| 0.526 / 0.175 / 0.919 / 0.120 | {mean:.3f} ± {std:.3f} |" in line
  assert "| DDPG Image-based | 0.752 / 0.240 / 1.379 / 0.173 | not run |" in md
  # The kept agents score to the same numbers without the run folder, and the training-map
  # reading is there for both agent sets.
  agents = out / part["agents"]
  assert agents.is_file() and agents.stat().st_size < 2**20
  assert [len(part["train_map"][w]) for w in ("final", "val_best")] == [2, 2]
  before = json.loads(json.dumps(part))
  run_dir, hidden = runs / "small/sac-sensor.s0-1", runs / "hidden"
  run_dir.rename(hidden)  # the run folder is gone while the kept agents are scored
  table_parts.rescore(protocol.SMALL_PROTOCOL, out, log=logs.append)
  hidden.rename(run_dir)
  again = json.loads((out / "parts/sac-sensor.s0-1.json").read_text())
  assert [s["summary"] for s in again["eval"]] == [s["summary"] for s in before["eval"]]
  assert again["train_map"] == before["train_map"] and again["scored"]["device"]
  # `python -m eval --agents` scores the same kept agents, one row per seed, with the table's
  # program (no compile of its own): the table's numbers.
  from eval.__main__ import main as eval_main

  e = protocol.SMALL_PROTOCOL["eval"]
  argv = ["--agents", str(agents), "--routes", str(e["routes"]), "--max-steps", str(e["max_steps"])]
  eval_main([*argv, "--json", str(tmp_path / "kept.json")])
  kept = json.loads((tmp_path / "kept.json").read_text())["rows"]
  assert [r["routes"] for r in kept] == [4, 4]
  assert [r["rmse_mean"] for r in kept] == [s["summary"]["rmse_mean"] for s in part["eval"]]
  # The scoring bench times the same scoring (the part's compiled program) and records what
  # it scored.
  bench_out = tmp_path / "bench_scoring.json"
  assert (
    bench_scoring.main(argv + ["--cases", "per_agent_set_until_done", "--out", str(bench_out)]) == 0
  )
  timed = json.loads(bench_out.read_text())
  timing = timed["cases"]["per_agent_set_until_done"]
  assert timed["machine"]["backend"] == "cpu" and timing["seconds"] > 0
  # The rollout was compiled by the part's scoring: what the bench's own compile events saw is
  # at most the eager ops of building the route sets (a rollout's compile takes seconds here).
  assert timing["compile_seconds"].get("backend_compile_duration", 0.0) < 1.0
  assert timing["seconds_again"] > 0
  assert (timing["route_sets"], timing["agent_sets"], timing["seeds"]) == (2, 2, 2)
  held_out = np.mean([s["summary"]["rmse_mean"] for s in part["eval"]])  # over seeds and routes
  assert timing["held_out_final_rmse_mean"] == pytest.approx(held_out, rel=1e-5)
  verdicts = json.loads((out / "table1.json").read_text())["orderings"]
  assert {o["verdict"] for o in verdicts} == {"not resolved"}  # one row with seeds
  assert "| SAC Sensor-based | 2 |" in md.split("Validation-best agents")[1]
  row = next(r for r in rows if r["row"] == "sac-sensor")
  assert row["seeds"] == 2 and row["routes"] == 8
  per_route = [seed["summary"]["steps"] / 4 for seed in part["eval"]]
  assert row["steps_per_route"]["per_seed"] == pytest.approx(per_route)
  assert row["steps_per_route"]["mean"] == pytest.approx(np.mean(per_route))
  points = plots.speed_error_points(rows, protocol.load_parts(out))["SAC Sensor-based"]
  expected = [(n, seed["summary"]["rmse_mean"]) for n, seed in zip(per_route, part["eval"])]
  np.testing.assert_allclose([p[:2] for p in points], expected)
  assert not any("warning:" in line for line in logs)  # the protocol's splits: nothing to warn of
  kept = part["budget"]["stop"] == "total_episodes"
  assert part["budget"]["agent_kept_at_budget"] == kept and row["agent_kept_at_budget"] == [kept]
  # A done part is not run again.
  logs.clear()
  table_parts.run_table(protocol.SMALL_PROTOCOL, out, runs, only=["sac-sensor"], log=logs.append)
  assert not any(line.startswith("part ") for line in logs)
  assert "skipped sac-sensor.s0-1: already done" in logs
  # A part done under other settings (a protocol changed since) is refused, named with the
  # key, before anything runs or is written; the part's file is left as it was.
  path = out / "parts/sac-sensor.s0-1.json"
  part["config"]["updates_per_step"] = 99
  path.write_text(json.dumps(part))
  before = path.read_bytes()
  assert protocol.stale_keys(protocol.SMALL_PROTOCOL, part) == {"updates_per_step": (99, 1)}
  with pytest.raises(
    ValueError, match=r"sac-sensor\.s0-1\.json: updates_per_step 99 \(protocol now 1\)"
  ):
    table_parts.run_table(protocol.SMALL_PROTOCOL, out, runs, only=["ddpg-sensor"], log=logs.append)
  assert path.read_bytes() == before and not (out / "parts/ddpg-sensor.s0-1.json").exists()
  # The speed-trade diagnostic on the same run: each seed's two agents on the validation routes
  # (the scoring's shapes: its compiled rollout drives them); at discount 1 the discounted
  # return is the rollout's own undiscounted one.
  trade = speed_trade.compare(
    runs / "small/sac-sensor.s0-1", e["routes"], log=logs.append, max_steps=e["max_steps"]
  )
  assert trade["split"] == "val" and [s["seed"] for s in trade["seeds"]] == [0, 1]
  assert trade["run_discount"] in trade["discounts"] and 1.0 in trade["discounts"]
  for s in trade["seeds"]:
    for which in ("final", "val_best"):
      a = s[which]
      assert a["discounted_return"]["1.0"] == pytest.approx(a["return"], rel=1e-5, abs=1e-3)
      assert 0 < a["steps_per_route"] <= e["max_steps"] and np.isfinite(a["lateral_rmse"])


def test_time_limit_sends_sigterm():
  import signal
  import time

  got = []
  old = signal.signal(signal.SIGTERM, lambda signum, frame: got.append(signum))
  try:
    with table_parts._TimeLimit(1.0):
      deadline = time.monotonic() + 5
      while not got and time.monotonic() < deadline:
        time.sleep(0.05)
  finally:
    signal.signal(signal.SIGTERM, old)
  assert got == [signal.SIGTERM]


def test_curves_cli_plots_panels_and_refuses_bad_input(tmp_path, capsys):
  from eval import curves

  run = tmp_path / "run-a"
  run.mkdir()
  rows = [
    {"env_steps": 100 * i, "train/alpha": 1.0 / (i + 1), "loss/critic": float(i)} for i in range(3)
  ]
  rows[1]["eval/lateral_rmse"] = 0.1  # evaluations are logged every few epochs only
  rows[1]["seeds/eval/lateral_rmse"] = [0.05, 0.15]
  rows[2]["seeds/eval/lateral_rmse"] = [0.2, None]  # a seed with no value: no band there
  rows[0]["seeds/loss/critic"] = [0.0, 1.0, 0.5]
  steps, lo, hi = curves._seed_band(rows, "eval/lateral_rmse")
  assert steps.tolist() == [100, 200] and lo[0] == 0.05 and hi[0] == 0.15
  assert np.isnan(lo[1]) and np.isnan(hi[1])  # one seed with a value: a gap in the band
  assert curves._seed_band(rows, "loss/critic")[2].tolist() == [1.0]
  assert curves._seed_band(rows, "train/alpha") is None
  (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
  out = tmp_path / "diag.png"
  assert curves.main(["--diagnostics", "--run", str(run), "--out", str(out)]) == 0
  assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  # Against another metric: only the rows that log both are drawn (here the one evaluation).
  speed = tmp_path / "speed.png"
  argv = ["--run", str(run), "--keys", "eval/lateral_rmse", "--x", "loss/critic"]
  assert curves.main(argv + ["--out", str(speed)]) == 0 and speed.is_file()
  for argv, message in [
    (["--run", str(run), "--x", "eval/episode_length"], "--x eval/episode_length: no series"),
    (["--run", str(run), "--x", "nope"], "numeric metrics: env_steps"),
    (["--metrics", str(tmp_path / "nope.jsonl")], "no metrics file"),
    (["--label", "a", "--label", "b", "--metrics", str(run / "metrics.jsonl")], "2 --label"),
    ([], "give at least one"),
    (["--run", str(run), "--keys", "nope"], "--keys nope: no series logs it; numeric metrics: env"),
    (["--metrics", str(tmp_path / "bad.jsonl")], "not a metrics.jsonl (one JSON object per line)"),
  ]:
    (tmp_path / "bad.jsonl").write_text("x\n")
    with pytest.raises(SystemExit):
      curves.main(argv + ["--out", str(out)])
    assert message in capsys.readouterr().err
  for bad_out, message in [(tmp_path, "expected a .png, .pdf or .svg"), (run, "expected a .png")]:
    with pytest.raises(SystemExit):
      curves.main(["--run", str(run), "--out", str(bad_out)])
    assert message in capsys.readouterr().err


def test_output_paths_are_checked_before_the_work(tmp_path, capsys):
  """A bad output path is refused before anything is evaluated or rewritten."""
  from eval.__main__ import main as eval_main
  from eval.provenance import output_problem

  afile = tmp_path / "afile"
  afile.write_text("keep")
  assert output_problem(tmp_path / "new" / "deeper" / "x.json") is None
  assert "is a directory" in output_problem(tmp_path)
  assert f"{afile} is a file, not a folder" in output_problem(afile / "x.json")
  for flag in ("--table", "--json"):
    with pytest.raises(SystemExit) as exit_info:
      eval_main(["--reference", flag, str(tmp_path)])
    assert exit_info.value.code == 2 and f"{flag} {tmp_path}: " in capsys.readouterr().err
  # Table I: a report from no parts would blank a committed table; a broken part file is named.
  out = tmp_path / "table1"
  (out / "parts").mkdir(parents=True)
  assert table_main(["--small", "--report", "--out", str(out)]) == 2
  assert "no parts done under" in capsys.readouterr().err and not (out / "table1.md").exists()
  for broken in ("{broken", '[{"part": 1}]'):
    (out / "parts" / "x.json").write_text(broken)
    for argv in (["--report"], ["--list"]):
      assert table_main(["--small", *argv, "--out", str(out)]) == 2
      assert f"{out / 'parts' / 'x.json'}: not a part JSON" in capsys.readouterr().err
  (out / "parts" / "x.json").unlink()
  assert table_main(["--small", "--no-extra", "--part", "sac-sensor-world", "--out", str(out)]) == 2
  assert "extra rows are off: drop --no-extra" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    table_main(["--small", "--protocol=paper", "--report"])
  assert "give --small or --protocol, not both" in capsys.readouterr().err
  assert afile.read_text() == "keep"


def test_no_compile_ahead_reaches_the_parts(tmp_path, monkeypatch):
  seen = []
  monkeypatch.setattr(table_cli, "run_table", lambda *a, **kw: seen.append(kw["compile_ahead"]))
  for flag, ahead in (([], None), (["--no-compile-ahead"], False)):
    argv = ["--small", *flag, "--no-compile-cache", "--out", str(tmp_path / "t")]
    assert table_main([*argv, "--runs", str(tmp_path / "r")]) == 0
  assert seen == [None, False]  # None: rsdrl.ahead's default (on off a CPU)


def test_score_reserve_sets_the_parts_training_seconds(tmp_path, monkeypatch, capsys):
  """A part trains for the time left less the scoring's reserve: by default 15% of it plus 30 s,
  5% plus 30 s where the scoring compiles beside the training, or --score-reserve's seconds; a
  reserve without a time limit, or not below it, is refused."""
  limits = []
  monkeypatch.setattr(table_parts, "run_part", lambda *a, **kw: limits.append(a[4]))
  monkeypatch.setattr(table_parts, "report", lambda *a, **kw: [])
  argv = ["--part", "sac-fusion.s0-2", "--no-compile-cache", "--out", str(tmp_path / "t")]
  for extra in (["--time-limit", "600"], ["--time-limit", "600", "--score-reserve", "40"]):
    assert table_main([*argv, "--runs", str(tmp_path / "r"), *extra]) == 0
  assert limits == [pytest.approx(480, abs=1), pytest.approx(560, abs=1)]  # 600 - (90 + 30)
  table_parts.run_table(
    protocol.PAPER_PROTOCOL,
    tmp_path / "t",
    tmp_path / "r",
    ["sac-fusion.s0-2"],
    600,
    log=lambda m: None,
    compile_ahead=True,
  )
  assert limits[2] == pytest.approx(540, abs=1)  # 600 - (30 + 30)
  for bad, why in (([], "give --time-limit as well"), (["--time-limit", "30"], "[0, 30)")):
    with pytest.raises(SystemExit):
      table_main([*argv, "--score-reserve", "30", *bad])
    assert why in capsys.readouterr().err
  assert len(limits) == 3  # refused before any part ran
  # A one-seed part's name needs --seeds-per-part 1, and the refusal says so.
  assert table_main(["--part", "sac-fusion.s1", "--out", str(tmp_path / "t")]) == 2
  assert "sac-fusion.s1: parts of another --seeds-per-part" in capsys.readouterr().err
  # A reserve that leaves the next part no training time stops the table before that part.
  monkeypatch.setattr(table_parts, "run_part", lambda *a, **kw: limits.append(time.sleep(0.2)))
  argv = [*argv, "--part", "sac-image.s0-2", "--runs", str(tmp_path / "r")]
  assert table_main([*argv, "--time-limit", "1000", "--score-reserve", "999.9"]) == 0
  assert len(limits) == 4 and "stopping before part sac-image.s0-2" in capsys.readouterr().out


def test_a_part_refused_for_memory_names_one_seed_per_part(tmp_path, monkeypatch, capsys):
  def refuse(*a, **kw):
    raise MemoryError("replay buffer of 1,000,000 transitions x 3 seed(s) needs 9 GiB")

  monkeypatch.setattr(table_cli, "run_table", refuse)
  argv = ["--part", "sac-fusion.s0-2", "--no-compile-cache", "--out", str(tmp_path / "t")]
  assert table_main([*argv, "--runs", str(tmp_path / "r")]) == 1
  assert "x 3 seed(s) needs 9 GiB; or train one seed per part: --seeds-per-part 1" in (
    capsys.readouterr().err
  )
  assert table_main([*argv, "--runs", str(tmp_path / "r"), "--seeds-per-part", "1"]) == 1
  assert "--seeds-per-part" not in capsys.readouterr().err  # one seed a part already


def test_returns_at_equal_env_steps():
  """Hand-computed: two one-seed parts of a row; milestone 300 averages the 2 epochs up to it."""
  curve = lambda rets: [  # noqa: E731
    {"env_steps": 100 * (i + 1), "episodes": [i], "episode_return": [r]} for i, r in enumerate(rets)
  ]
  done = {
    "a.s0": {"row": "a", "curve": curve([1.0, None, 3.0, 5.0])},
    "a.s1": {"row": "a", "curve": curve([2.0, 4.0, 6.0])},
    "b.s0": {"row": "b", "curve": curve([7.0])},
  }
  rows = [{"row": "a", "label": "A"}, {"row": "b", "label": "B"}, {"row": "c", "label": "C"}]
  got = report.returns_at_steps(rows, done, milestones=(100, 300, 400), window=2)
  # 100: seeds 1 and 2; 300: mean(None, 3) = 3 and mean(4, 6) = 5; 400: seed 1 stopped at 300.
  assert got["A"] == [(1.5, 0.5), (4.0, 1.0), None]
  assert got["B"] == [(7.0, 0.0), None, None] and "C" not in got
  text = report.returns_markdown(got, milestones=(100, 300, 400))
  assert "| A | 2 ± 0 | 4 ± 1 |  |" in text


def test_no_part_starts_without_time_for_it(tmp_path):
  """A part that cannot finish in the time left is not started (it would only end incomplete)."""
  logs = []
  table_parts.run_table(
    protocol.PAPER_PROTOCOL,
    tmp_path / "t",
    tmp_path / "runs",
    only=["sac-fusion.s0-2"],
    time_limit=300,
    log=logs.append,
  )
  assert any("stopping before part sac-fusion.s0-2" in m for m in logs)
  assert not (tmp_path / "runs").exists() and not (tmp_path / "t" / "parts").exists()


def test_a_users_signal_stops_the_table(tmp_path, monkeypatch, capsys):
  """A SIGINT / SIGTERM that stopped a part's training (not the table's own time limit) records
  no part, starts no further part, and exits 128 + the signal; the run's loop is replaced by one
  that reports such a stop."""
  calls = []

  def stopped_run(config, env, run_dir, **kw):
    calls.append((run_dir.name, kw["resume_hint"]))
    return {"episodes": 0, "env_steps": 0, "perf": {"stopped_by": "SIGINT"}, "metrics": {}}

  monkeypatch.setattr(table_parts, "run", stopped_run)
  out, runs = tmp_path / "t", tmp_path / "runs"
  argv = ["--small", "--part", "sac-sensor", "--part", "ddpg-sensor"]
  assert table_main([*argv, "--out", str(out), "--runs", str(runs)]) == 128 + signal.SIGINT
  assert calls == [("sac-sensor.s0-1", "")]  # the loop's stop line: no --resume hint
  assert not (out / "parts").exists()
  captured = capsys.readouterr()
  assert "part sac-sensor.s0-1: stopped by SIGINT after 0 episodes/seed; not recorded" in (
    captured.out
  )
  assert "stopped by SIGINT: the table's report was not rewritten" in captured.err
