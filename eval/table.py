"""The paper's comparison under one protocol: six configurations x seeds -> Table I and the figure.

    python -m eval.table --list                      # the parts and which are done
    python -m eval.table --time-limit 540            # run pending parts that fit, then report
    python -m eval.table --part sac-fusion.s0        # one part, then report
    python -m eval.table --report                    # only rewrite the report from done parts
    python -m eval.table --small --out /tmp/t1       # the tiny CPU variant (tests, SMALL=1)

The six configurations are SAC and DDPG, each with fusion, image and sensor input, trained under
one named protocol (`PAPER_PROTOCOL`) so that rows differ only in algo and obs. Extra rows
(`EXTRA_ROWS`) vary one thing against a protocol row: the "world" and "lookahead" sensor
variants, and the RGB-D camera.

Parts: a part trains one row's group of seeds (vmapped, `num_seeds`) through the library's
training loop, then scores each seed's final checkpoint (decided in advance: never picked by the
held-out score) on the 25 held-out routes (`eval.evaluate`). Its result is
`OUT/parts/<part>.json`; a part whose JSON exists is done and never run again, so the table
builds up over several short GPU commands. A part stopped by `--time-limit` before its budget is
still scored, and marked incomplete in its JSON and in the table (`--redo-incomplete` reruns it).

The report, rewritten after every part from whatever is done:
  OUT/table1.md     Table I: the paper's values beside ours, mean +- std over seeds
  OUT/table1.json   the rows as numbers, with every part's device and commit
  OUT/rewards.png   smoothed return per episode against episodes (0..budget), seed bands
  OUT/paths.png     per row, the best and the worst held-out route: driven path over the ideal
  OUT/speed_error.png  each seed's held-out RMSE against its held-out steps per route
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import envs  # first: its quiet mjx import (envs/brax_compat.py)
from eval import provenance
from rsdrl import presets

RESULTS = provenance.RESULTS / "table1"

# The protocol every Table I row uses. `config`: rsdrl Config keys (the same for all rows);
# `env`: env config keys (training; evaluation adds the held-out layouts and default weather).
PAPER_PROTOCOL = {
  "name": "paper",
  "env_name": "CarTrack",
  # Budget: finished episodes per seed, counted over all of that seed's envs (the paper's 5000).
  "episodes": 5000,
  # Used only while the loop has no `total_episodes` stop: total_steps = episodes x this
  # (learned agents drive 350-550 steps per episode in docs/results/*/metrics.jsonl).
  "steps_per_episode": 400,
  "seeds": (0, 1, 2),
  # Seeds trained side by side (vmapped) in one part, per obs; sized to fit one 10-min command.
  # Rows with an image: one seed per part. Three vmapped seeds were tried on an H100 (commit
  # 9392fff, docs/results/table1_gpu_partial/): 5,780 env steps/s over the 3 seeds, i.e. 33 ms
  # per loop step of 192 envs and 2 updates, so about 15 ms per vmapped 3-seed conv update
  # against 2.6 ms for one seed (bench_gpu_sac_32px_protocol.json): a 3-seed part needs about
  # 18 minutes. One seed at 256 envs x 8 updates (commit d649482): 305 s of training and 51 s
  # of scoring for SAC fusion on an H100 (docs/results/table1/parts/sac-fusion.s0.json).
  "seeds_per_part": {"sensor": 3, "image": 1, "fusion": 1},
  # A part starts only with at least this many seconds of `--time-limit` left: a one-seed image
  # part takes about 6 minutes on an H100 (above), and one started with less time only ends
  # incomplete (and a part cannot resume). The tiny protocol keeps the default of 60.
  "min_part_s": 420,
  # The protocol's training and env keys live in rsdrl/presets.py (`--protocol paper`).
  "config": {
    **presets.PROTOCOLS["paper"]["config"],
    # A diagnostic curve only, never a checkpoint choice (the final agent is scored): the
    # deterministic policy on 32 new episodes of the 25 held-out layouts every 20 epochs (about
    # 8 points over a 5000-episode seed), so that a late rise of the held-out error shows in
    # metrics.jsonl as eval/lateral_rmse. Its own key stream: training is the same without it.
    "eval_every": 20,
    "eval_envs": 32,
    # An extra reading, not the protocol's score (parts run at 9381fd4 or before lack it): every
    # 20 epochs and at the end of a run that reaches its budget (not at a time-limit stop) the
    # deterministic policy drives 32 fixed episodes drawn from the 25 validation layouts
    # (disjoint from training and held-out), and each seed keeps the agent of its lowest
    # validation RMSE among the validations where every episode reached its goal.
    # The part also scores that agent on the held-out routes (`val_best` in the part's JSON).
    "val_every": 20,
    "val_envs": 32,
    "checkpoint_every": 0,
    "progress": False,
  },
  # The protocol's env keys (32x32 RGB, the route sensor, ...) and per-obs keys live there too.
  "env": dict(presets.PROTOCOLS["paper"]["env"]),
  "obs_config": presets.PROTOCOLS["paper"]["obs_config"],
  "eval": {"routes": 25, "max_steps": None},
}

# The tiny CPU variant (tests, `make table SMALL=1`): probe-size budget, 16x16 images.
SMALL_PROTOCOL = {
  **PAPER_PROTOCOL,
  "name": "small",
  "min_part_s": 60,
  "episodes": 2,
  "steps_per_episode": 25,
  "seeds": (0, 1),
  "seeds_per_part": {"sensor": 2, "image": 2, "fusion": 2},
  "config": {
    **PAPER_PROTOCOL["config"],
    "num_envs": 2,
    "total_steps": 100,
    "updates_per_step": 1,
    "batch_size": 16,
    "steps_per_epoch": 25,
    "learning_starts": 20,
    "replay_capacity": 400,
    "hidden_sizes": (16, 16),
    "block_channels": (4,),
    "block_strides": (2,),
    "image_features": 8,
    # The validations of the paper protocol, small: every epoch, 2 episodes per seed. Its
    # held-out curve (the same code on the held-out env) is off: one MJX compile less.
    "eval_every": 0,
    "eval_steps": 50,
    "val_every": 1,
    "val_envs": 2,
  },
  "env": {**PAPER_PROTOCOL["env"], "image_height": 16, "image_width": 16, "episode_length": 50},
  "eval": {"routes": 4, "max_steps": 40},
}

PROTOCOLS = {"paper": PAPER_PROTOCOL, "small": SMALL_PROTOCOL}

ALGOS = ("sac", "ddpg")
OBS = ("fusion", "image", "sensor")
# The paper's Table I: mean, min, max, std [m].
PAPER_TABLE = {
  "sac-fusion": (0.039, 0.006, 0.079, 0.011),
  "sac-image": (0.591, 0.189, 1.073, 0.141),
  "sac-sensor": (0.526, 0.175, 0.919, 0.12),
  "ddpg-fusion": (0.119, 0.08, 0.158, 0.012),
  "ddpg-image": (0.752, 0.24, 1.379, 0.173),
  "ddpg-sensor": (0.678, 0.318, 1.055, 0.135),
}


@dataclasses.dataclass(frozen=True)
class Row:
  """One line of the table: an algo, an obs and env keys on top of the protocol's."""

  algo: str
  obs: str
  env: tuple = ()  # extra env (key, value) pairs
  note: str = ""
  config: tuple = ()  # extra training-config (key, value) pairs (diagnostic rows)

  @property
  def name(self) -> str:
    extra = "".join(f"-{v}" if k == "sensor" else f"-{k}{v}" for k, v in self.env)
    extra += "".join(f"-{k}{v}" for k, v in self.config)
    return f"{self.algo}-{self.obs}{extra}".replace("camera_depthTrue", "rgbd")

  @property
  def label(self) -> str:
    kind = {"fusion": "Fusion-based", "image": "Image-based", "sensor": "Sensor-based"}[self.obs]
    return f"{self.algo.upper()} {kind}" + (f" ({self.note})" if self.note else "")


MAIN_ROWS = tuple(Row(a, o) for a in ALGOS for o in OBS)
EXTRA_ROWS = (
  Row("sac", "sensor", (("sensor", "world"),), "world-frame sensor"),
  Row("ddpg", "sensor", (("sensor", "world"),), "world-frame sensor"),
  Row("sac", "sensor", (("sensor", "lookahead"),), "look-ahead sensor"),
  Row("sac", "fusion", (("camera_depth", True),), "RGB-D camera"),
  # Diagnostic rows: a new procedural layout every training episode instead of the 64 training
  # layouts (the held-out scoring is the same), to tell whether a row's held-out error comes
  # from fitting the training layouts.
  Row("sac", "fusion", (("layouts", "random"),), "a new training layout every episode"),
  Row("sac", "sensor", (("layouts", "random"),), "a new training layout every episode"),
  # Diagnostic row: the discount's horizon against the reward's pay for speed
  # (eval/speed_trade.py): does a longer horizon train a slower, more accurate agent?
  Row("sac", "sensor", note="discount 0.999", config=(("discount", 0.999),)),
)


@dataclasses.dataclass(frozen=True)
class Part:
  row: Row
  seeds: tuple

  @property
  def name(self) -> str:
    s = self.seeds
    return f"{self.row.name}.s{s[0]}" + (f"-{s[-1]}" if len(s) > 1 else "")


def parts(protocol: dict, extra: bool = True) -> list[Part]:
  """Every part of the protocol, main rows first."""
  out = []
  for row in MAIN_ROWS + (EXTRA_ROWS if extra else ()):
    k = protocol["seeds_per_part"][row.obs]
    seeds = tuple(protocol["seeds"])
    out += [Part(row, seeds[i : i + k]) for i in range(0, len(seeds), k)]
  return out


def _train_api():
  """(run, Config, resolve) from the library."""
  from rsdrl.config import Config
  from rsdrl.loop import run

  return run, Config, presets.resolve


def _load_agent(run_dir: Path, env, seed_index: int, which: str = "final"):
  """(agent module, one seed's agent state, config) of a run's final checkpoint, or of its
  validation-best agents (``which="val_best"``)."""
  from rsdrl.checkpoint import load_agent

  return load_agent(run_dir, env, seed_index, which)


def make_config(protocol: dict, part: Part):
  """The part's resolved training config, and whether the budget is in episodes."""
  _, Config, resolve = _train_api()
  fields = {f.name for f in dataclasses.fields(Config)}
  env = {**protocol["env"], **dict(part.row.env)}
  keys = {
    **protocol["config"],
    **protocol.get("obs_config", {}).get(part.row.obs, {}),
    **dict(part.row.config),
  }
  by_episodes = "total_episodes" in fields
  if by_episodes:
    keys["total_episodes"] = protocol["episodes"]
    # A cap far above the expected length, so the episode budget is what stops the run.
    keys["total_steps"] = 10 * protocol["episodes"] * protocol["steps_per_episode"]
  keys.setdefault("total_steps", protocol["episodes"] * protocol["steps_per_episode"])
  config = Config(
    algo=part.row.algo,
    obs=part.row.obs,
    env=protocol["env_name"],
    seed=part.seeds[0],
    num_seeds=len(part.seeds),
    env_overrides=tuple(sorted(env.items())),
    **{k: v for k, v in keys.items() if k in fields},
  )
  return resolve(config), by_episodes


class Interrupted(Exception):
  """A user's SIGINT / SIGTERM stopped a part's training: no part is recorded or started."""

  def __init__(self, signame: str):
    super().__init__(signame)
    self.signum = int(signal.Signals[signame])


class _TimeLimit:
  """After `seconds`, sends this process SIGTERM: the training loop then saves and stops.
  `fired` tells that stop from a user's signal."""

  def __init__(self, seconds: float | None):
    self.seconds = seconds
    self.fired = False

  def _fire(self, *_):
    self.fired = True
    os.kill(os.getpid(), signal.SIGTERM)

  def __enter__(self):
    if self.seconds:
      self._old = signal.signal(signal.SIGALRM, self._fire)
      signal.setitimer(signal.ITIMER_REAL, max(self.seconds, 1.0))
    return self

  def __exit__(self, *exc):
    if self.seconds:
      signal.setitimer(signal.ITIMER_REAL, 0)
      signal.signal(signal.SIGALRM, self._old)


def _curve_rows(metrics_path: Path, num_seeds: int) -> list[dict]:
  """Per-seed (episodes, return) per logged epoch, from the loop's metrics.jsonl.

  Uses per-seed lists `seeds/train/episodes` and `seeds/train/episode_return` where the loop
  logs them; otherwise the seed mean (episodes are then the total over seeds / num_seeds)."""
  from eval.curves import read_metrics

  out = []
  for r in read_metrics(metrics_path):
    if "seeds/train/episodes" in r and "seeds/train/episode_return" in r:
      episodes, ret = r["seeds/train/episodes"], r["seeds/train/episode_return"]
    elif "train/episode_return" in r:
      episodes = [r["train/episodes"] / num_seeds]
      ret = [r["train/episode_return"]]
    else:
      continue
    out.append({"env_steps": r["env_steps"], "episodes": episodes, "episode_return": ret})
  return out


def _route_trace(per_route: dict, i: int, stride: int = 1) -> dict:
  alive = np.asarray(per_route["alive"][i]) > 0
  path = np.asarray(per_route["position"][i])[alive][::stride]
  return {
    "route": int(i),
    "rmse": float(per_route["rmse"][i]),
    "goal_reached": bool(per_route["goal_reached"][i] > 0.5),
    "path": np.round(path, 3).tolist(),
    "ideal": np.round(np.asarray(per_route["route_xy"][i]), 3).tolist(),
  }


def best_and_worst(per_route: dict) -> tuple[int, int]:
  """Best: lowest RMSE among completed routes (any if none); worst: a failed route if any
  (highest RMSE among them), else the highest RMSE."""
  rmse = np.asarray(per_route["rmse"], np.float64)
  goal = np.asarray(per_route["goal_reached"]) > 0.5
  ok = np.flatnonzero(goal) if goal.any() else np.arange(rmse.size)
  bad = np.flatnonzero(~goal) if (~goal).any() else np.arange(rmse.size)
  return int(ok[np.argmin(rmse[ok])]), int(bad[np.argmax(rmse[bad])])


def rollout_seeds(
  run_dir: Path, config, env, routes: int, max_steps, which: tuple[str, ...] = ("final",)
) -> dict[str, dict]:
  """Every seed's agent of a run driving ``routes`` routes of ``env`` with the per-step traces,
  for each agent set in ``which`` ("final": the newest checkpoint, "val_best": the
  validation-best agents): ``{which: host arrays with a leading seed axis}``. One trace and one
  compile serve every set (the agents differ only in their parameters)."""
  import jax

  from eval import evaluate

  which = (which,) if isinstance(which, str) else tuple(which)
  if not which:
    raise ValueError('rollout_seeds needs at least one agent set ("final", "val_best")')
  loaded = {w: [_load_agent(run_dir, env, i, w) for i in range(config.num_seeds)] for w in which}
  agent, first, _ = loaded[which[0]][0]
  # Each load builds its own template, whose static fields need not compare equal: stack the
  # leaves into the first seed's structure, the same for every set (so one trace serves all).
  treedef = jax.tree.structure(first)
  states = {
    w: jax.tree.unflatten(
      treedef, [jax.numpy.stack(x) for x in zip(*(jax.tree.leaves(s) for _, s, _ in seeds))]
    )
    for w, seeds in loaded.items()
  }
  key = jax.random.PRNGKey(0)
  policy = lambda obs, state: agent.act(state, obs, key, deterministic=True)  # noqa: E731
  rollout = jax.jit(jax.vmap(evaluate.make_rollout(env, policy, routes, max_steps, trace=True)))
  return {w: jax.device_get(rollout(s)) for w, s in states.items()}


def evaluate_run(
  run_dir: Path, config, protocol: dict, which: tuple[str, ...] = ("final",)
) -> dict[str, list[dict]]:
  """Scores every seed of a run's final checkpoint and / or its validation-best agents (the
  sets in ``which``) on the held-out routes (one compile): ``{which: per-seed results}``."""
  from eval import evaluate

  env = evaluate.held_out_env(config)
  per_set = rollout_seeds(
    run_dir, config, env, protocol["eval"]["routes"], protocol["eval"]["max_steps"], which
  )
  return {w: _seed_results(per_seed, config) for w, per_seed in per_set.items()}


def _seed_results(per_seed: dict, config) -> list[dict]:
  """Per-seed summaries, discounted returns and best / worst route traces of a rollout."""
  from eval import evaluate, speed_trade

  results = []
  for i in range(config.num_seeds):
    per_route = seed_slice(per_seed, i)
    best, worst = best_and_worst(per_route)
    scalars = {k: v.tolist() for k, v in per_route.items() if v.ndim == 1}
    # The objective the agent was trained for, beside the undiscounted return the summary has
    # (eval/speed_trade.py): the mean over the routes of sum_t gamma^t r_t.
    discounted = speed_trade.discounted_returns(
      per_route["reward"], per_route["alive"], (config.discount,)
    )[config.discount]
    results.append(
      {
        "seed_index": i,
        "summary": evaluate.summarize(per_route),
        "discounted_return": {"discount": config.discount, "mean": float(discounted.mean())},
        "per_route": scalars,
        "best": _route_trace(per_route, best),
        "worst": _route_trace(per_route, worst),
      }
    )
  return results


def seed_slice(per_seed: dict, i: int) -> dict:
  """Seed ``i``'s arrays of a ``rollout_seeds`` result."""
  return {k: np.asarray(v[i]) for k, v in per_seed.items()}


def run_part(
  protocol: dict, part: Part, out: Path, runs_dir: Path, time_limit: float | None = None, log=print
) -> dict:
  """Trains and scores one part; writes OUT/parts/<part>.json and returns its payload."""
  import jax

  from eval import evaluate

  run, _, _ = _train_api()
  config, by_episodes = make_config(protocol, part)

  env_keys = {**dict(config.env_overrides), "obs": config.obs}
  env = envs.make(config.env, env_keys)
  eval_env = envs.make(config.env, env_keys, held_out=True)
  val_env = envs.make(config.env, env_keys, validation=True) if config.val_every else None
  run_dir = runs_dir / protocol["name"] / part.name
  if run_dir.exists():
    shutil.rmtree(run_dir)  # an unfinished attempt: parts restart from scratch
  log(f"part {part.name}: {config.algo}/{config.obs}, seeds {part.seeds}, {run_dir}")
  start = time.perf_counter()
  # A part is never resumed (an unfinished attempt restarts), so the loop's stop line gets no
  # "--resume" hint; the lines below say what happens to the part.
  with _TimeLimit(time_limit) as limit:
    result = run(config, env, run_dir, log=log, eval_env=eval_env, val_env=val_env, resume_hint="")
  train_s = time.perf_counter() - start
  episodes_per_seed = result["episodes"] / config.num_seeds
  stopped = result["perf"].get("stopped_by")
  if stopped is not None and not limit.fired:
    log(
      f"part {part.name}: stopped by {stopped} after {episodes_per_seed:.0f} episodes/seed; "
      "not recorded, and no further part starts (a part trains again from the beginning "
      "the next time it runs)"
    )
    raise Interrupted(stopped)
  complete = stopped is None and (
    not by_episodes or episodes_per_seed >= protocol["episodes"] - 1e-9
  )
  start = time.perf_counter()
  # An extra reading, decided before these parts ran: the final checkpoint stays the scored
  # one (`eval`); each seed's validation-best agent is scored on the same held-out routes.
  scored = evaluate_run(
    run_dir, config, protocol, ("final", "val_best") if config.val_every else ("final",)
  )
  seeds, val_best = scored["final"], None
  if config.val_every:
    from rsdrl.checkpoint import read_val_best

    meta, _ = read_val_best(run_dir)
    val_best = {**meta, "eval": scored["val_best"]}
  payload = {
    "part": part.name,
    "row": part.row.name,
    "label": part.row.label,
    "protocol": protocol["name"],
    "seeds": list(part.seeds),
    "complete": bool(complete),
    "stopped_by": stopped,
    "budget": {
      "episodes_per_seed": protocol["episodes"],
      "stop": "total_episodes" if by_episodes else "total_steps",
      # Since b3642bb: a seed past the budget keeps its agent while the slowest seed finishes.
      "agent_kept_at_budget": by_episodes,
    },
    "trained": {
      "env_steps_per_seed": result["env_steps"],
      "episodes_per_seed": episodes_per_seed,
      "train_s": train_s,
      "eval_s": time.perf_counter() - start,
      "perf": result["perf"],
    },
    "config": config.to_dict(),
    "device": jax.devices()[0].device_kind,
    "backend": jax.default_backend(),
    "commit": provenance.commit(),
    "curve": _curve_rows(run_dir / "metrics.jsonl", config.num_seeds),
    "eval": seeds,
  }
  if val_best is not None:
    payload["val_best"] = val_best
  (out / "parts").mkdir(parents=True, exist_ok=True)
  evaluate.write_json(out / "parts" / f"{part.name}.json", payload)
  log(
    f"part {part.name}: {episodes_per_seed:.0f} episodes/seed in {train_s:.0f} s, RMSE "
    + ", ".join(f"{s['summary']['rmse_mean']:.3f}" for s in seeds)
    + (
      ""
      if val_best is None
      else "; validation-best "
      + ", ".join(f"{s['summary']['rmse_mean']:.3f}" for s in val_best["eval"])
    )
    + ("" if complete else " (incomplete: --redo-incomplete trains it again)")
  )
  return payload


# ---- the report ---------------------------------------------------------------------------------


def load_parts(out: Path) -> dict[str, dict]:
  folder = out / "parts"
  if not folder.is_dir():
    return {}
  done = {}
  for p in sorted(folder.glob("*.json")):
    try:
      payload = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as e:
      raise ValueError(f"{p}: not a part JSON ({e}); move it out of {folder}") from None
    keys = set(payload) if isinstance(payload, dict) else set()
    missing = sorted({"part", "row", "config", "complete"} - keys)
    if missing:
      raise ValueError(
        f"{p}: not a part JSON (lacks {', '.join(missing)}); move it out of {folder}"
      )
    done[p.stem] = payload
  return done


# Config keys that say how a part was run or logged, not what it trained.
RUNTIME_KEYS = frozenset(
  {"progress", "log_every", "checkpoint_every", "checkpoint_buffer", "eval_every", "devices"}
  | {"eval_envs", "eval_steps", "val_every", "val_envs"}
)


def stale_keys(protocol: dict, payload: dict) -> dict[str, tuple]:
  """{key: (stored, now)} for each training setting where a done part differs from what the
  protocol would run today (a protocol change since the part ran). Keys only one side has are
  not compared (a field added to Config since)."""
  by_name = {p.name: p for p in parts(protocol)}
  if payload["part"] not in by_name:
    return {"part": (payload["part"], None)}
  config, _ = make_config(protocol, by_name[payload["part"]])
  now = json.loads(json.dumps(config.to_dict()))
  then = payload["config"]
  return {
    k: (then[k], now[k])
    for k in sorted(now.keys() & then.keys())
    if k not in RUNTIME_KEYS and then[k] != now[k]
  }


def check_not_stale(protocol: dict, out: Path, done: dict[str, dict]) -> None:
  """Refuses a table that would mix protocols: raises, naming each part run under other
  settings, before anything is trained or written."""
  stale = {name: stale_keys(protocol, p) for name, p in done.items()}
  stale = {name: keys for name, keys in stale.items() if keys}
  if stale:
    lines = [
      f"  {out / 'parts' / name}.json: "
      + ", ".join(f"{k} {a!r} (protocol now {b!r})" for k, (a, b) in keys.items())
      for name, keys in stale.items()
    ]
    raise ValueError(
      f"{len(stale)} done part(s) ran under other settings than the {protocol['name']!r} "
      "protocol has now, and the table would mix them:\n"
      + "\n".join(lines)
      + f"\nMove them out of {out}/parts (e.g. to a folder of their own, as "
      "docs/results/table1_u8/), or pass --out to build the table elsewhere."
    )


STAT_KEYS = (
  "rmse_mean",
  "step_abs_min",
  "step_abs_max",
  "step_abs_std",
  "rmse_min",
  "rmse_max",
  "rmse_std",
  "route_completion",
)


def _over_seeds(values) -> dict:
  v = np.asarray(values, np.float64)
  return {"mean": float(v.mean()), "std": float(v.std()), "per_seed": v.tolist()}


def aggregate(protocol: dict, done: dict[str, dict]) -> list[dict]:
  """One entry per row: mean and std over seeds of each statistic, failures summed."""
  rows = []
  for row in MAIN_ROWS + EXTRA_ROWS:
    payloads = [p for p in done.values() if p["row"] == row.name]
    seeds = [s for p in payloads for s in p["eval"]]
    entry = {
      "row": row.name,
      "label": row.label,
      "main": row in MAIN_ROWS,
      "paper": PAPER_TABLE.get(row.name),
      "seeds": len(seeds),
    }
    if seeds:
      for k in STAT_KEYS:
        entry[k] = _over_seeds([s["summary"][k] for s in seeds])
      entry["routes"] = int(sum(s["summary"]["routes"] for s in seeds))
      # Held-out control steps per route: the same routes for every row, so fewer is faster.
      entry["steps_per_route"] = _over_seeds(
        [s["summary"]["steps"] / s["summary"]["routes"] for s in seeds]
      )
      entry["failed"] = int(sum(s["summary"]["failed"] for s in seeds))
      entry["episodes_per_seed"] = [p["trained"]["episodes_per_seed"] for p in payloads]
      entry["agent_kept_at_budget"] = [
        bool(p["budget"].get("agent_kept_at_budget")) for p in payloads
      ]
      entry["complete"] = all(p["complete"] for p in payloads)
      with_vb = [p for p in payloads if "val_best" in p]
      if with_vb:  # the extra reading, over the seeds of the parts that have it
        final = [s for p in with_vb for s in p["eval"]]
        vb = [s for p in with_vb for s in p["val_best"]["eval"]]
        entry["val_best"] = {
          "seeds": len(vb),
          "rmse_mean": _over_seeds([s["summary"]["rmse_mean"] for s in vb]),
          "final_rmse_mean": _over_seeds([s["summary"]["rmse_mean"] for s in final]),
          "failed": int(sum(s["summary"]["failed"] for s in vb)),
          "routes": int(sum(s["summary"]["routes"] for s in vb)),
          "steps_per_route": _over_seeds(
            [s["summary"]["steps"] / s["summary"]["routes"] for s in vb]
          ),
          "chosen_at_env_steps": [e for p in with_vb for e in p["val_best"]["chosen_at_env_steps"]],
        }
      entry["devices"] = sorted({p["device"] for p in payloads})
      entry["commits"] = sorted({p["commit"] for p in payloads})
    rows.append(entry)
  return rows


def _pm(stat: dict | None, scale: float = 1.0, digits: int = 3) -> str:
  if stat is None:
    return "-"
  return f"{scale * stat['mean']:.{digits}f} ± {scale * stat['std']:.{digits}f}"


def markdown(protocol: dict, rows: list[dict]) -> str:
  head = (
    "| Method | Paper mean / min / max / std [m] | RMSE mean [m] | Min [m] | Max [m] | std [m] "
    "| RMSE across routes: min / max / std [m] | Failed routes | Route completion "
    "| Steps per route | Seeds | Episodes per seed |"
  )
  lines = [
    f"# Table I under the `{protocol['name']}` protocol",
    "",
    "Ours: mean ± std over seeds. RMSE mean: the per-route RMSE of the lateral error, averaged "
    f"over the {protocol['eval']['routes']} held-out routes. Min, Max, std: of the absolute "
    "lateral error per step, pooled over the routes (the paper's columns). Failed routes "
    "(no goal) are counted over all seeds and keep their driven steps in every statistic. "
    "Steps per route: held-out control steps per route, the same routes for every row (fewer "
    "is faster; the reward pays speed, and a faster car has a larger lateral error).",
    "",
    head,
    "|" + "---|" * 12,
  ]

  def line(r):
    paper = " / ".join(f"{v:.3f}" for v in r["paper"]) if r["paper"] else "-"
    if not r["seeds"]:
      return f"| {r['label']} | {paper} | not run |" + " |" * 9
    spread = " / ".join(_pm(r[k]) for k in ("rmse_min", "rmse_max", "rmse_std"))
    mark = "" if r["complete"] else " (incomplete: stopped before the budget)"
    kept = r.get("agent_kept_at_budget") or [False] * len(r["episodes_per_seed"])
    budget = protocol["episodes"]  # a part stopped short of it kept nothing "at the budget"
    episodes = ", ".join(
      f"{e:.0f}" + "*" * (k and e >= budget - 1e-9) for e, k in zip(r["episodes_per_seed"], kept)
    )
    return (
      f"| {r['label']}{mark} | {paper} | {_pm(r['rmse_mean'])} | {_pm(r['step_abs_min'])} | "
      f"{_pm(r['step_abs_max'])} | {_pm(r['step_abs_std'])} | {spread} | "
      f"{r['failed']} / {r['routes']} | {_pm(r['route_completion'], 100, 1)}% | "
      f"{_pm(r.get('steps_per_route'), digits=0)} | {r['seeds']} | "
      f"{episodes} |"
    )

  lines += [line(r) for r in rows if r["main"]]
  extra = [r for r in rows if not r["main"] and r["seeds"]]
  if extra:
    lines += ["", "Extra rows (ours, not in the paper):", "", head, "|" + "---|" * 12]
    lines += [line(r) for r in extra]
  with_vb = [r for r in rows if r.get("val_best")]
  if with_vb:
    lines += [
      "",
      (
        "Validation-best agents (an extra reading, not the protocol's score): each seed's agent "
        "of its lowest lateral RMSE on the fixed episodes of the validation layouts (disjoint "
        "from training and held-out), among the validations where every episode reached its "
        "goal, scored on the same held-out routes; beside it the final checkpoint of the same "
        "seeds. Chosen at: the env step of the chosen agent (final: no validation qualified)."
      ),
      "",
      (
        "| Method | Seeds | Final: RMSE mean [m] | Validation-best: RMSE mean [m] "
        "| Failed routes | Steps per route | Chosen at env steps |"
      ),
      "|" + "---|" * 7,
    ]
    for r in with_vb:
      vb = r["val_best"]
      label = r["label"] + ("" if r["complete"] else " (incomplete: stopped before the budget)")
      chosen = ", ".join("final" if e is None else f"{e:,}" for e in vb["chosen_at_env_steps"])
      lines.append(
        f"| {label} | {vb['seeds']} | {_pm(vb['final_rmse_mean'])} | {_pm(vb['rmse_mean'])} "
        f"| {vb['failed']} / {vb['routes']} | {_pm(vb['steps_per_route'], digits=0)} | {chosen} |"
      )
  devices = sorted({d for r in rows for d in r.get("devices", [])})
  commits = sorted({c for r in rows for c in r.get("commits", [])})
  lines += [
    "",
    f"Budget: {protocol['episodes']} episodes per seed. Devices: {', '.join(devices) or '-'}. "
    f"Commits: {', '.join(commits) or '-'}. Raw numbers: table1.json and parts/*.json.",
    "Episodes per seed are those its envs finished; vmapped seeds run until the slowest has "
    "the budget. *: the seed's agent was kept as it was at the budget (no updates after it); "
    "unmarked: it learned on to the episodes shown.",
  ]
  return "\n".join(lines) + "\n"


# Env steps per seed at which `returns_at_steps` compares rows: the same data for every row,
# whatever its episode lengths (rows stopped early still line up with the others).
RETURN_MILESTONES = (100_000, 200_000, 350_000, 700_000, 1_000_000, 2_000_000)


def returns_at_steps(
  rows: list[dict], done: dict[str, dict], milestones=RETURN_MILESTONES, window: int = 10
) -> dict[str, list]:
  """Per row label: for each milestone, (mean, std) over the row's seeds of the mean training
  return of the episodes ending in the ``window`` logged epochs up to that many env steps per
  seed; None where a part stopped before it."""
  out = {}
  for r in rows:
    curves = [  # (env steps per logged epoch, returns (epochs, seeds)) of each of the row's parts
      (
        np.array([c["env_steps"] for c in p["curve"]]),
        np.array([[np.nan if v is None else v for v in c["episode_return"]] for c in p["curve"]]),
      )
      for p in done.values()
      if p["row"] == r["row"] and p["curve"]
    ]
    if not curves:
      continue
    values = []
    for m in milestones:
      if any(steps[-1] < m for steps, _ in curves):
        values.append(None)
        continue
      per_seed = []
      for steps, ret in curves:
        i = int(np.searchsorted(steps, m))
        per_seed += list(np.nanmean(ret[max(0, i - window + 1) : i + 1].astype(float), axis=0))
      values.append((float(np.mean(per_seed)), float(np.std(per_seed))))
    out[r["label"]] = values
  return out


def returns_markdown(table: dict[str, list], milestones=RETURN_MILESTONES) -> str:
  head = "| Method | " + " | ".join(f"{m / 1e6:g}M" for m in milestones) + " |"
  lines = [
    "## Training return at equal env steps",
    "",
    "Mean return of the training episodes that ended in the 10 logged epochs up to each number "
    "of env steps per seed, mean ± std over seeds: rows compared on the same data, including "
    "rows stopped before the budget (blank: not reached).",
    "",
    head,
    "|" + "---|" * (len(milestones) + 1),
  ]
  for label, values in table.items():
    cells = ["" if v is None else f"{v[0]:.0f} ± {v[1]:.0f}" for v in values]
    lines.append(f"| {label} | " + " | ".join(cells) + " |")
  return "\n".join(lines) + "\n"


def plot_paths(rows: list[dict], done: dict[str, dict], path: Path) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  shown = [r for r in rows if r["seeds"]]
  fig, axes = plt.subplots(
    max(len(shown), 1), 2, figsize=(8, 3.2 * max(len(shown), 1)), squeeze=False
  )
  for ax_row, r in zip(axes, shown):
    seeds = [s for p in done.values() if p["row"] == r["row"] for s in p["eval"]]
    best = min((s["best"] for s in seeds), key=lambda t: t["rmse"])
    worst = max((s["worst"] for s in seeds), key=lambda t: (not t["goal_reached"], t["rmse"]))
    for ax, trace, kind in ((ax_row[0], best, "best"), (ax_row[1], worst, "worst")):
      ideal, driven = np.asarray(trace["ideal"]), np.asarray(trace["path"]).reshape(-1, 2)
      ax.plot(ideal[:, 0], ideal[:, 1], color="0.6", lw=6, alpha=0.5, label="ideal route")
      ax.plot(driven[:, 0], driven[:, 1], color="C3", lw=1.2, label="driven")
      ax.plot(*ideal[0], "go", ms=4, label="start")
      ax.set_aspect("equal", adjustable="datalim")
      end = "goal" if trace["goal_reached"] else "failed"
      ax.set_title(
        f"{r['label']}\n{kind} route {trace['route']}: RMSE {trace['rmse']:.3f} m, {end}",
        fontsize=8,
      )
      ax.tick_params(labelsize=7)
  if shown:
    axes[0][0].legend(fontsize=7, loc="best")
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


def speed_error_points(rows: list[dict], done: dict[str, dict]) -> dict[str, list[tuple]]:
  """Per row label, one (held-out steps per route, RMSE mean [m], failed routes, route
  completion) per seed."""
  points = {}
  for r in rows:
    for p in done.values():
      if p["row"] != r["row"]:
        continue
      for seed in p["eval"]:
        s = seed["summary"]
        points.setdefault(r["label"], []).append(
          (s["steps"] / s["routes"], s["rmse_mean"], s["failed"], s["route_completion"])
        )
  return points


SPEED_ERROR_MIN_COMPLETION = 0.95  # the zoomed panel: seeds whose steps per route mean speed


def plot_speed_error(points: dict[str, list[tuple]], path: Path) -> None:
  """The held-out RMSE against held-out steps per route, one marker per seed (hollow: some
  route failed): rows scored at different speeds sit at different points of the trade. Left:
  every seed; right: the seeds that drove at least 95% of the routes' length, where fewer steps
  per route means a faster car rather than an earlier crash."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
  markers = "osD^v<>Ph*X"
  for i, (label, pts) in enumerate(points.items()):
    steps, rmse, failed, completion = np.asarray(pts, np.float64).T
    colour, marker = f"C{i % 10}", markers[i % len(markers)]
    for ax, keep in (
      (axes[0], np.ones_like(steps, bool)),
      (axes[1], completion >= SPEED_ERROR_MIN_COMPLETION),
    ):
      ok, bad = keep & (failed == 0), keep & (failed > 0)
      ax.scatter(
        steps[ok],
        rmse[ok],
        color=colour,
        marker=marker,
        s=30,
        label=label if ax is axes[0] else None,
      )
      ax.scatter(steps[bad], rmse[bad], facecolors="none", edgecolors=colour, marker=marker, s=30)
  axes[0].set_title("every seed's scored agent (hollow: at least one route failed)", fontsize=9)
  axes[1].set_title(f"seeds with route completion >= {SPEED_ERROR_MIN_COMPLETION:.0%}", fontsize=9)
  for ax in axes:
    ax.set_xlabel("held-out control steps per route (fewer is faster)", fontsize=8)
    ax.set_ylabel("held-out lateral RMSE, mean over routes [m]", fontsize=8)
    ax.grid(alpha=0.3)
    ax.tick_params(labelsize=7)
  if points:
    axes[0].legend(fontsize=6, loc="best")
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


def report(protocol: dict, out: Path, log=print) -> list[dict]:
  """Rewrites table1.md, table1.json, rewards.png, paths.png and speed_error.png from the done
  parts."""
  from eval import curves, evaluate

  out.mkdir(parents=True, exist_ok=True)
  done = load_parts(out)
  rows = aggregate(protocol, done)
  returns = returns_at_steps(rows, done)
  (out / "table1.md").write_text(markdown(protocol, rows) + "\n" + returns_markdown(returns))
  evaluate.write_json(
    out / "table1.json",
    {
      "protocol": {k: v for k, v in protocol.items()},
      "rows": rows,
      "returns_at_env_steps": {"env_steps": list(RETURN_MILESTONES), "rows": returns},
      "parts": {
        name: {k: p[k] for k in ("row", "seeds", "complete", "device", "commit", "trained")}
        for name, p in done.items()
      },
    },
  )
  series = {}
  for r in rows:
    if r["main"] and r["seeds"]:
      series[r["label"]] = [
        {
          "episodes": [c["episodes"] for c in p["curve"]],
          "returns": [c["episode_return"] for c in p["curve"]],
          "seeds": len(p["seeds"]),
        }
        for p in done.values()
        if p["row"] == r["row"] and p["curve"]
      ]
  curves.plot_episode_curves(series, out / "rewards.png", protocol["episodes"])
  plot_paths(rows, done, out / "paths.png")
  plot_speed_error(speed_error_points(rows, done), out / "speed_error.png")
  log(
    f"wrote {out}/table1.md, table1.json, rewards.png, paths.png, speed_error.png "
    f"({len(done)} parts done)"
  )
  return rows


# ---- driver -------------------------------------------------------------------------------------


def run_table(
  protocol: dict,
  out: Path,
  runs_dir: Path,
  only: list[str] | None = None,
  time_limit: float | None = None,
  redo_incomplete: bool = False,
  extra: bool = True,
  log=print,
) -> list[dict]:
  """Runs the pending parts (those named in `only`, or all) in order while time is left, then
  writes the report. Returns the report's rows."""
  start = time.perf_counter()
  done = load_parts(out)
  check_not_stale(protocol, out, done)
  candidates = parts(protocol, extra)
  todo = [p for p in candidates if only is None or p.name in only or p.row.name in only]
  if only:
    known = {p.name for p in candidates} | {p.row.name for p in candidates}
    unknown = sorted(set(only) - known)
    if unknown:
      also = "" if extra else " (extra rows are off: drop --no-extra)"
      raise ValueError(f"unknown part(s) {unknown}{also}; valid: {', '.join(sorted(known))}")
  for part in todo:
    if part.name in done and (done[part.name]["complete"] or not redo_incomplete):
      if only:  # a part the user named: say why nothing ran
        state = (
          "done" if done[part.name]["complete"] else "incomplete (--redo-incomplete reruns it)"
        )
        log(f"skipped {part.name}: already {state}")
      continue
    left = None if time_limit is None else time_limit - (time.perf_counter() - start)
    if left is not None and left < protocol.get("min_part_s", 60):
      log(f"{left:.0f} s left: stopping before part {part.name}")
      break
    # Keep room for scoring after training.
    run_part(protocol, part, out, runs_dir, None if left is None else 0.85 * left - 30, log=log)
  return report(protocol, out, log=log)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m eval.table",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  parser.add_argument("--protocol", choices=sorted(PROTOCOLS), help="default: paper")
  parser.add_argument("--small", action="store_true", help="the tiny CPU protocol (SMALL=1)")
  parser.add_argument("--out", help="output folder (default: docs/results/table1, or a temp dir)")
  parser.add_argument("--runs", default="runs/table1", help="folder of the training runs")
  parser.add_argument("--part", action="append", help="run only this part or row (repeatable)")
  parser.add_argument("--time-limit", type=float, help="seconds for this command, in total")
  parser.add_argument("--redo-incomplete", action="store_true")
  parser.add_argument("--no-extra", action="store_true", help="only the six main rows")
  parser.add_argument("--list", action="store_true", help="list the parts and their status")
  parser.add_argument("--report", action="store_true", help="only rewrite the report")
  args = parser.parse_args(argv)
  from rsdrl.checkpoint import RunError

  if args.small and args.protocol is not None:
    parser.error("--small is the small protocol: give --small or --protocol, not both")
  if args.time_limit is not None and not args.time_limit > 0:
    parser.error(f"--time-limit must be positive seconds, got {args.time_limit}")
  protocol = PROTOCOLS["small" if args.small else args.protocol or "paper"]
  if args.out:
    out = Path(args.out)
  elif protocol["name"] == "paper":
    out = RESULTS
  else:
    out = Path(tempfile.gettempdir()) / f"rsdrl-table1-{protocol['name']}"
  if out.exists() and not out.is_dir():
    parser.error(f"--out {out} is a file; expected the table's folder")
  if args.list:
    try:
      done = load_parts(out)
    except ValueError as e:
      print(f"error: {e}", file=sys.stderr)
      return 2
    for p in parts(protocol, not args.no_extra):
      state = "pending"
      if p.name in done:
        state = "done" if done[p.name]["complete"] else "incomplete"
        if stale_keys(protocol, done[p.name]):
          state += ", under other settings (stale)"
      print(f"{p.name:<32} {state}")
    return 0
  try:
    if args.report:
      done = load_parts(out)
      if not done:  # nothing to report: leave a committed table as it is
        raise ValueError(f"no parts done under {out / 'parts'}: nothing to report")
      check_not_stale(protocol, out, done)
      report(protocol, out)
      return 0
    run_table(
      protocol,
      out,
      Path(args.runs),
      args.part,
      args.time_limit,
      args.redo_incomplete,
      extra=not args.no_extra,
    )
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  except (RunError, MemoryError) as e:  # a part's run refused (folder, memory)
    print(f"error: {e}", file=sys.stderr)
    return 1
  except Interrupted as e:
    print(f"stopped by {e}: the table's report was not rewritten", file=sys.stderr)
    return 128 + e.signum
  return 0


if __name__ == "__main__":
  sys.exit(main())
