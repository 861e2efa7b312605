"""``python -m train``: errors before compile, a short run with its outputs, resume, refusals,
NaN stop and SIGTERM checkpointing (on the probe env)."""

import json
import os
import signal
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rsdrl.loop
import rsdrl.trainer
from rsdrl import agent_load, checkpoint, sac
from rsdrl import val_best as val_best_lib
from rsdrl.checkpoint import RunError
from rsdrl.config import Config, parse_overrides
import envs
from tests.cli_args import PROBE, SMALL
from train import cli

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
  "argv,message",
  [
    (["--algo", "ppo"], "invalid choice: 'ppo'"),
    (["--obs", "lidar"], "invalid choice: 'lidar'"),
    (["--set", "batch_sz=3"], "unknown config key 'batch_sz'; valid keys: algo"),
    (["--set", "batch_size=abc"], "bad value 'abc' for config key 'batch_size': expected int"),
    (["--set", "batch_size=0"], "'batch_size' must be a positive integer"),
    (["--num-envs", "-4"], "'num_envs' must be a positive integer"),
    (["--set", "learn_alpha=maybe"], "expected bool"),
    (["--set", "tau=2"], "'tau' must be in (0, 1]"),
    (["--set", "env.no_such_key=1"], "unknown config key 'no_such_key'"),
    (["--env", "tests.probe_env:Nope"], "unknown env 'Nope'"),
    (["--resume"], "--resume needs --run"),
    (["--steps", "2.5"], "--steps: bad value '2.5' for config key 'total_steps': expected int"),
    (["--set", "hidden_sizes=1.5"], "'hidden_sizes' must be whole numbers, got (1.5,)"),
    (["--seed", str(2**32)], "'seed' must be below 2**32 = 4294967296"),
    # NaN and inf fail the range checks of every float key.
    (["--set", "learning_rate=inf"], "'learning_rate' must be a finite number"),
    (["--set", "critic_learning_rate=-1"], "'critic_learning_rate' must be a positive number"),
    (["--set", "init_alpha=inf"], "'init_alpha' must be a finite number"),
    (["--set", "exploration_noise=nan"], "'exploration_noise' must be a finite number"),
    (["--set", "target_entropy=nan"], "'target_entropy' must be a finite number"),
    # The loop sizes agree, and the suggested fix is pasteable.
    (["--set", "learning_starts=0", "--set", "replay_capacity=16"], "--set replay_capacity=24"),
    (
      ["--set", "learning_starts=5000"],
      "--set replay_capacity=5008 or more, or --set learning_starts=1992",
    ),
  ],
)
def test_bad_arguments_fail_before_compile(argv, message, capsys, no_compile):
  with pytest.raises(SystemExit) as exit_info:
    cli.main(PROBE + SMALL + argv)  # the later option wins
  assert exit_info.value.code == 2
  assert message in capsys.readouterr().err


@pytest.mark.parametrize(
  "key", ["lane_width=nan", "crash_reward=nan", "timestep=nan", "goal_reward=inf"]
)
def test_env_nan_and_inf_are_refused(key, capsys, no_compile):
  with pytest.raises(SystemExit):
    cli.main(["--obs", "sensor", "--set", f"env.{key}"])
  assert "must be a finite number" in capsys.readouterr().err


def test_protocol_keys_per_obs_and_explicit_values_win():
  """--protocol paper: the same learning keys for every obs, bf16 convs only where there is an
  image, 32x32 RGB; an explicit --set still wins."""
  parser = cli.build_parser()

  def config(*argv):
    return cli.make_config(parser.parse_args(["--protocol", "paper", *argv]), parser)[0]

  fusion, sensor = config(), config("--obs", "sensor")
  assert fusion.obs == "fusion" and fusion.compute_dtype == "bfloat16"
  assert sensor.obs == "sensor" and sensor.compute_dtype == "float32"
  env = dict(fusion.env_overrides)
  assert (env["image_height"], env["image_width"], env["camera_depth"]) == (32, 32, False)
  for key in ("learning_rate", "init_alpha", "num_envs", "updates_per_step", "batch_size"):
    assert getattr(fusion, key) == getattr(sensor, key), key
  assert config("--set", "obs=sensor").compute_dtype == "float32"  # --set obs picks the keys too
  explicit = config(
    "--obs", "image", "--set", "compute_dtype=float32", "--set", "env.image_height=64"
  )
  assert explicit.compute_dtype == "float32" and dict(explicit.env_overrides)["image_height"] == 64


def test_pasted_suggestions_parse():
  """The fixes that errors suggest are accepted by the parser as printed."""
  cartrack = envs.config_types("CarTrack")
  agent, _ = parse_overrides(["replay_capacity=1045429", "total_steps=1_000_000"], cartrack)
  assert agent == {"replay_capacity": 1045429, "total_steps": 1_000_000}
  # Integer options read numbers as --set does; an unknown env key's list omits obs (refused).
  args = cli.build_parser().parse_args(["--steps", "2e6", "--num-envs", "1_024", "--seed", "3"])
  assert (args.steps, args.num_envs, args.seed) == (2_000_000, 1024, 3)
  with pytest.raises(ValueError, match="valid keys: ") as info:
    parse_overrides(["env.lane_widht=4"], cartrack)
  valid = str(info.value).split("valid keys: ")[1].split(", ")
  assert "lane_width" in valid and "obs" not in valid


def test_help_lists_every_config_key(capsys):
  with pytest.raises(SystemExit):
    cli.main(["--help"])
  out = capsys.readouterr().out
  for key in (
    "batch_size",
    "replay_capacity",
    "shared_encoder",
    "checkpoint_buffer",
    "env.KEY",
    "--resume",
  ):
    assert key in out


def read_jsonl(run):
  return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def without_perf(records):
  return [{k: v for k, v in r.items() if not k.startswith("perf/")} for r in records]


def test_short_run_outputs_resume_and_refusals(tmp_path, capsys, caplog):
  run = tmp_path / "run"
  val = ["--set", "val_every=2", "--set", "val_envs=4"]
  assert cli.main(PROBE + SMALL + val + ["--steps", "640", "--run", str(run)]) == 0
  records = read_jsonl(run)
  assert [r["env_steps"] for r in records] == [160, 320, 480, 640]
  assert ["val/lateral_rmse" in r for r in records] == [False, True, False, True]
  assert checkpoint.steps(run, "val_best") == [640]  # beside the newest checkpoint
  last = records[-1]
  for key in (
    "loss/critic",
    "loss/actor",
    "loss/alpha",
    "train/alpha",
    "train/entropy",
    "train/episode_return",
    "train/episodes",
    "perf/env_sps",
    "perf/grad_sps",
    "perf/evaluations_s",
    "eval/episode_return",
  ):
    assert key in last and np.isfinite(last[key]), key
  # The seconds of each epoch's evaluations, only where some fell due.
  assert ["perf/evaluations_s" in r for r in records] == [False, True, False, True]
  # The compile seconds inside them: the validation's first call (epoch 2), the evaluation's
  # first (epoch 4, with the second validation).
  compiled = [r.get("perf/evaluations_compile_s") for r in records]
  assert compiled[0] is None and compiled[2] is None
  for i in (1, 3):
    assert 0 < compiled[i] <= records[i]["perf/evaluations_s"], (i, compiled)
  assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
  assert checkpoint.steps(run) == [640, 320]
  perf = json.loads((run / "perf.json").read_text())
  assert perf["backend"] == "cpu" and perf["env_sps"] > 0 and perf["grad_sps"] > 0
  assert perf["chunk_traces"] == 1
  # The first chunk's trace (never cached across processes) lies inside that chunk's seconds.
  assert 0 < perf["first_chunk_compile_s"]["jaxpr_trace_duration"] <= perf["first_chunk_s"]
  assert perf["setup_s"]["trainer"] > 0 and perf["setup_s"]["init"] > 0
  # The loop's time between chunks, by what it did (the first evaluation compiles here), apart
  # from the chunks' time in the loop's wall time.
  between = perf["between_chunks_s"]
  assert set(between) == {"records", "evaluate", "validate", "val_best", "checkpoint"}
  assert min(v for k, v in between.items() if k != "val_best") > 0  # (a host update: < 1 ms)
  assert perf["first_chunk_s"] + sum(between.values()) < perf["wall_s"]

  # Resume (config from the checkpoint, new budget) continues at the saved step.
  before, _ = val_best_lib.read_val_best(run)
  assert before["env_steps"] == 640 and before["val_envs"] == 4
  assert cli.main(["--run", str(run), "--resume", "--steps", "960"]) == 0
  out = capsys.readouterr().out
  assert "resumed" in out and "validation-best" not in out  # its val_best/ resumed with it
  assert [r["env_steps"] for r in read_jsonl(run)] == [160, 320, 480, 640, 800, 960]
  assert checkpoint.steps(run, "val_best") == [960]
  after, _ = val_best_lib.read_val_best(run)
  for i, (was, now) in enumerate(zip(before["chosen_at_env_steps"], after["chosen_at_env_steps"])):
    # The choice made before the stop carries over: kept, or beaten by a later validation.
    assert was is None or now == was or now > 640, (i, was, now)
    if was is not None:
      assert after["val_lateral_rmse"][i] <= before["val_lateral_rmse"][i]
  perf = json.loads((run / "perf.json").read_text())
  assert perf["chunk_traces"] == 1  # restored state: no retrace
  # Resuming a finished run changes nothing, perf.json included.
  before = {name: (run / name).read_text() for name in ("perf.json", "config.json")}
  assert cli.main(["--run", str(run), "--resume"]) == 0
  assert "already finished at env step 960" in capsys.readouterr().out
  # A lower budget on a finished run: nothing to do, and its config.json keeps the real one.
  assert cli.main(["--run", str(run), "--resume", "--steps", "320"]) == 0
  assert "already finished at env step 960" in capsys.readouterr().out
  assert {name: (run / name).read_text() for name in before} == before
  with pytest.raises(SystemExit):  # a resumed run keeps its checkpoint's config
    cli.main(["--run", str(run), "--resume", "--protocol", "paper"])
  assert "--protocol paper with --resume" in capsys.readouterr().err

  # An episode budget below what the seeds already trained through is refused, and the folder
  # (config.json included) is left as it was.
  before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
  assert cli.main(["--run", str(run), "--resume", "--set", "total_episodes=1"]) == 1
  assert "total_episodes=1 is below the" in capsys.readouterr().err
  assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before

  # The validation-best agent loads like the final one (what `python -m eval --agent val_best`
  # and the Table I parts score), from the validation at its recorded step or the final one.
  probe_env = envs.make("tests.probe_env:Probe", {"obs": "sensor"}, wrap=False)
  caplog.clear()
  _, best, _ = agent_load.load_agent(run, probe_env, 0, which="val_best")
  _, final, _ = agent_load.load_agent(run, probe_env, 0)
  assert not [r.getMessage() for r in caplog.records if r.levelno >= 30]  # no orbax warnings
  meta, _ = val_best_lib.read_val_best(run)
  same = all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(best), jax.tree.leaves(final)))
  assert same == (meta["chosen_at_env_steps"][0] in (None, 960))
  with pytest.raises(ValueError, match=r"which='best' is not valid; expected one of \('final'"):
    agent_load.load_agent(run, probe_env, 0, which="best")

  # Another algo on this checkpoint is refused, naming the difference.
  assert cli.main(["--run", str(run), "--resume", "--algo", "ddpg"]) == 1
  assert "algo: checkpoint 'sac' vs now 'ddpg'" in capsys.readouterr().err
  # A new run into the existing folder is refused and leaves it untouched.
  before = sorted(p.relative_to(run) for p in run.rglob("*"))
  assert cli.main(PROBE + SMALL + ["--steps", "640", "--run", str(run)]) == 1
  assert "exists and is not empty; pass --resume" in capsys.readouterr().err
  assert sorted(p.relative_to(run) for p in run.rglob("*")) == before
  assert len(read_jsonl(run)) == 6

  # Resumed with val_every=0, the run's newest checkpoint has no validation-best agents beside
  # it: the older ones are refused as another stretch's, and a run with none says so.
  assert cli.main(["--run", str(run), "--resume", "--steps", "1120", "--set", "val_every=0"]) == 0
  capsys.readouterr()
  assert checkpoint.steps(run) == [1120, 960] and checkpoint.steps(run, "val_best") == [960]
  with pytest.raises(RunError, match="are of env step 960, the newest checkpoint of 1120"):
    agent_load.load_agent(run, probe_env, 0, which="val_best")
  shutil.rmtree(run / "val_best")
  from eval.__main__ import main as eval_main

  with pytest.raises(SystemExit) as exit_info:
    eval_main(["--run", str(run), "--agent", "val_best"])
  err = capsys.readouterr().err
  assert exit_info.value.code == 2 and "has no validation-best agents" in err
  assert "Traceback" not in err


def small_config(**kw):
  defaults = dict(
    algo="sac",
    obs="sensor",
    env="tests.probe_env:Probe",
    total_steps=8 * 20 * 6,
    num_envs=8,
    steps_per_epoch=20,
    chunk_steps=5,
    updates_per_step=1,
    learning_starts=64,
    batch_size=32,
    replay_capacity=2000,
    hidden_sizes=(16,),
    eval_every=0,
    progress=False,
    checkpoint_every=1,
  )
  return Config(**{**defaults, **kw})


def test_nan_loss_stops_without_saving_the_bad_state(tmp_path, monkeypatch, probe):
  original = sac.update

  def nan_after(state, batch, key):
    state, metrics = original(state, batch, key)
    bad = state.step > 40  # epochs end after 12, 32, 52 gradient steps: the 3rd epoch goes bad
    return state, {**metrics, "loss/critic": jnp.where(bad, jnp.nan, metrics["loss/critic"])}

  monkeypatch.setattr(sac, "update", nan_after)
  message = r"non-finite loss/critic at env step 480; .* the checkpoint at env step 320 is the last"
  with pytest.raises(RunError, match=message):
    rsdrl.loop.run(small_config(), probe("sensor"), tmp_path / "run", log=lambda *_: None)
  assert checkpoint.steps(tmp_path / "run") == [320, 160]


def test_non_finite_state_without_checkpoint_says_so(tmp_path, monkeypatch, probe):
  original = sac.update

  def inf_alpha(state, batch, key):
    state, metrics = original(state, batch, key)
    return state.replace(log_alpha=state.log_alpha + jnp.inf), metrics

  monkeypatch.setattr(sac, "update", inf_alpha)
  with pytest.raises(
    RunError,
    match="non-finite .* at env step 160; stopped without saving this state: no checkpoint was written",
  ):
    rsdrl.loop.run(small_config(checkpoint_every=0), probe("sensor"), tmp_path / "run", log=print)


class Interrupt:
  """Wraps make_train so that chunk call number ``at`` sends SIGTERM (mid-epoch), like a user."""

  def __init__(self, monkeypatch, at):
    self.calls, self.at = 0, at
    real = rsdrl.loop.make_train

    def make(*a, **k):
      trainer = real(*a, **k)

      def chunk(state):
        self.calls += 1
        if self.calls == self.at:
          os.kill(os.getpid(), signal.SIGTERM)
        return trainer.chunk(state)

      return trainer._replace(chunk=chunk)

    monkeypatch.setattr(rsdrl.loop, "make_train", make)


def test_sigterm_mid_epoch_saves_and_resume_is_exact(tmp_path, probe, monkeypatch):
  """A stop takes effect within a chunk (not an epoch); resuming gives the same metrics.jsonl
  as a run that was never stopped, because env state, buffer and partial sums are saved. The
  run never stopped compiles ahead (its first chunk beside the init, its evaluations in
  threads): the same values."""
  config = small_config(checkpoint_every=100, checkpoint_buffer=True)
  whole = rsdrl.loop.run(
    config, probe("sensor"), tmp_path / "whole", log=lambda *_: None, compile_ahead=True
  )["perf"]
  assert whole["chunk_compiled_ahead"]["seconds"]["chunk"] > 0
  assert whole["first_chunk_compile_s"] == {} and whole["chunk_traces"] == 1
  handler_before = signal.getsignal(signal.SIGTERM)
  Interrupt(monkeypatch, at=10)  # epoch 3 of 6, its 2nd of 4 chunks
  result = rsdrl.loop.run(config, probe("sensor"), tmp_path / "run", log=lambda *_: None)
  assert result["perf"]["stopped_by"] == "SIGTERM"
  assert result["env_steps"] == 8 * 5 * 10 and checkpoint.steps(tmp_path / "run") == [400]
  assert signal.getsignal(signal.SIGTERM) == handler_before
  assert signal.set_wakeup_fd(-1) == -1  # the watchdog's wakeup fd is gone with the run
  assert [r["env_steps"] for r in read_jsonl(tmp_path / "run")] == [160, 320]
  monkeypatch.undo()
  resumed = rsdrl.loop.run(
    config, probe("sensor"), tmp_path / "run", resume=True, log=print, compile_ahead=True
  )
  assert resumed["env_steps"] == config.total_steps
  assert resumed["perf"]["chunk_compiled_ahead"] is None  # a resumed run compiles it when due
  assert without_perf(read_jsonl(tmp_path / "run")) == without_perf(read_jsonl(tmp_path / "whole"))


# The main thread stuck in C, as in XLA's compile: it blocks the signals, so that they reach
# another thread and no Python handler runs while it sleeps.
STUCK = """
import signal, time
from rsdrl.stop import StopFlag
with StopFlag():
  signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
  print("ready", flush=True)
  time.sleep(60)
"""


def test_a_second_signal_stops_at_once_while_the_main_thread_is_in_c():
  """The first SIGTERM only asks for a stop after the chunk; the second ends the process at
  once (the watchdog), even though the main thread runs no Python code meanwhile."""
  proc = subprocess.Popen(
    [sys.executable, "-c", STUCK], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE
  )
  try:
    while proc.stdout.readline() not in (b"ready\n", b""):  # after mjx's import lines
      pass
    proc.send_signal(signal.SIGTERM)
    with pytest.raises(subprocess.TimeoutExpired):
      proc.wait(timeout=1)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 128 + signal.SIGTERM
  finally:
    proc.kill()
  err = proc.stderr.read().decode()
  assert "SIGTERM: stopping after the current chunk" in err
  assert "SIGTERM again: stopped at once, nothing saved" in err


def test_folder_without_checkpoint_and_unwritable_folder(tmp_path, capsys, monkeypatch):
  run = tmp_path / "run"
  run.mkdir()
  # Killed before its first save: the folder has the config.json the run started with.
  parser = cli.build_parser()
  started = cli.make_config(parser.parse_args(PROBE + SMALL + ["--seed", "5"]), parser)[0]
  (run / "config.json").write_text(json.dumps(started.to_dict()))
  assert cli.main(PROBE + SMALL + ["--steps", "160", "--run", str(run)]) == 1
  assert "a folder without a checkpoint yet starts again" in capsys.readouterr().err
  # Resumed with none of its options (as `make train RUN=... RESUME=1` does): it starts again
  # under that config, not the defaults.
  assert cli.main(["--steps", "160", "--run", str(run), "--resume"]) == 0
  assert "no checkpoint yet: starting from the beginning" in capsys.readouterr().out
  assert [r["env_steps"] for r in read_jsonl(run)] == [160]
  kept = json.loads((run / "config.json").read_text())
  assert type(started).from_dict(kept) == started.replace(total_steps=160)
  # A run stopped by a signal says so and exits 128 + the signal, not 0 with "done:".
  Interrupt(monkeypatch, at=1)
  stopped = tmp_path / "stopped"
  assert cli.main(PROBE + SMALL + ["--steps", "160", "--run", str(stopped)]) == 143
  out = capsys.readouterr().out
  assert f"SIGTERM: saved a checkpoint at env step 80 in {stopped}; resume with --resume" in out
  assert "stopped by SIGTERM: 80 env steps" in out and "done:" not in out
  monkeypatch.undo()
  blocker = tmp_path / "a_file"
  blocker.write_text("")
  assert cli.main(PROBE + SMALL + ["--steps", "160", "--run", str(blocker / "run")]) == 1
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and f"cannot write to run folder {blocker / 'run'}" in err


def test_val_every_refusals_before_compiling_and_split_warnings(tmp_path, monkeypatch):
  from collections import namedtuple
  from types import SimpleNamespace as ns

  from rsdrl.loop import run
  from rsdrl.preflight import split_warnings

  config = small_config(val_every=1, val_envs=4)
  env = envs.make("tests.probe_env:Probe", {"obs": "sensor"})
  with pytest.raises(RunError, match="val_every=1 needs a validation env"):
    run(config, env, tmp_path / "a")
  # An env whose metrics lack what the rule reads (a custom env module).
  state = namedtuple("State", ["metrics"])  # a pytree, as brax's State
  bare = ns(reset=lambda key: state(metrics={"episode_return": jnp.zeros(())}))
  with pytest.raises(RunError, match="lacks episode_length, goal_reached, lateral_rmse"):
    run(config, env, tmp_path / "b", val_env=bare)
  assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
  # Validations choose per process; across hosts they are refused (one process faking two).
  with monkeypatch.context() as m:
    m.setattr(jax, "process_count", lambda: 2)
    with pytest.raises(RunError, match="val_every runs in one process only"):
      run(config, env, tmp_path / "c", val_env=env)
  assert not (tmp_path / "c").exists()

  # Warnings, not refusals: training on the layouts that score or choose, validations cut
  # shorter than an episode, a custom env module without a validation variant.
  def car(layouts="train", episode_length=1000):
    return ns(unwrapped=ns(config=ns(layouts=layouts, episode_length=episode_length)))

  full = config.replace(eval_steps=1000)
  assert split_warnings(full, car(), car("val")) == [] and split_warnings(full, env, None) == []
  assert "score the held-out routes" in split_warnings(full, car("eval"), car("val"))[0]
  assert "choose val_best" in split_warnings(full, car("val"), car("val"))[0]
  (short,) = split_warnings(config.replace(eval_steps=500), car(), car("val"))
  assert "eval_steps=500 is below the validation env's episode_length=1000" in short
  assert split_warnings(config.replace(eval_steps=500, val_every=0), car("val"), car()) == []
  with pytest.warns(UserWarning, match="has no validation_overrides"):
    envs.make("tests.probe_env:Probe", {"obs": "sensor"}, validation=True)


def test_run_folder_refusals_leave_files_as_they_were(tmp_path, capsys, no_compile):
  """A file as --run, --resume into a folder that is no run, --protocol on a resumed run: one
  line each, before the envs are built, and nothing in the way is changed."""
  afile, other = tmp_path / "afile", tmp_path / "notes"
  afile.write_text("keep")
  other.mkdir()
  (other / "draft.txt").write_text("keep")
  for argv, message in [
    (["--run", str(afile)], f"run folder {afile} is a file, not a folder"),
    (["--run", str(afile), "--resume"], "is a file, not a folder"),
    (["--run", str(other), "--resume"], f"--resume: {other} is not a run folder"),
  ]:
    assert cli.main(PROBE + SMALL + argv) == 1, argv
    assert message in capsys.readouterr().err, argv
  assert afile.read_text() == "keep" and (other / "draft.txt").read_text() == "keep"
  assert sorted(p.name for p in other.iterdir()) == ["draft.txt"]


def test_oversized_batch_is_refused_and_leaves_no_run_folder(tmp_path, capsys):
  run = tmp_path / "run"
  big = ["--set", "batch_size=10000000000", "--set", "replay_capacity=10000000000"]
  assert cli.main(PROBE + SMALL + ["--run", str(run)] + big) == 1
  err = capsys.readouterr().err
  assert (
    "batch_size=10000000000: the sampled transitions" in err and "lower --set batch_size" in err
  )
  assert not run.exists()


def test_oversized_env_batch_is_refused_before_init(capsys):
  code = cli.main(["--obs", "sensor", "--num-envs", "2000000", "--set", "progress=false"])
  err = capsys.readouterr().err
  assert code == 1 and "env states needs" in err and "lower --num-envs" in err


def test_cli_subprocess_help():
  out = subprocess.run(
    [sys.executable, "-m", "train", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120
  )
  assert out.returncode == 0 and "--set KEY=VALUE" in out.stdout


def test_eval_on_a_run_without_checkpoints_is_a_one_line_error(tmp_path, capsys):
  from eval.__main__ import main as eval_main

  (tmp_path / "run" / "checkpoints").mkdir(parents=True)
  with pytest.raises(SystemExit) as exit_info:
    eval_main(["--run", str(tmp_path / "run")])
  assert exit_info.value.code == 2
  err = capsys.readouterr().err
  assert f"no checkpoint under {tmp_path / 'run' / 'checkpoints'}" in err
  assert "Traceback" not in err
