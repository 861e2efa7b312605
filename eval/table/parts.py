"""The parts runner: trains one part's seeds through the library's loop, scores each seed's
final checkpoint (and validation-best agent) on the held-out routes, and writes
``OUT/parts/<part>.json``; ``run_table`` runs the pending parts while time is left."""

from __future__ import annotations

import os
import shutil
import signal
import time
from pathlib import Path

import jax

import envs  # first: its quiet mjx import (envs/brax_compat.py)
from eval import evaluate, provenance
from eval.curves import read_metrics
from eval.table.protocol import (
  Part,
  check_not_stale,
  load_parts,
  make_config,
  overlapping,
  part_named,
  parts,
)
from eval.table.report import report
from eval.table.scoring import compile_scoring, evaluate_run
from rsdrl import agent_file
from rsdrl.ahead import by_default
from rsdrl.compile_events import compile_seconds
from rsdrl.loop import run
from rsdrl.val_best import read_val_best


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


def curve_rows(metrics_path: Path, num_seeds: int) -> list[dict]:
  """Per-seed (episodes, return) per logged epoch, from the loop's metrics.jsonl.

  Uses per-seed lists `seeds/train/episodes` and `seeds/train/episode_return` where the loop
  logs them; otherwise the seed mean (episodes are then the total over seeds / num_seeds)."""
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


def training_limit(
  left: float, score_reserve: float | None = None, compile_ahead: bool = False
) -> float:
  """A part's training seconds out of the `left` seconds of the time limit: what remains after
  the scoring's reserve. By default 15% of `left` plus 30 s, room for a scoring that compiles
  after the training (on a CPU); 5% plus 30 s where the scoring compiles beside the training
  (``compile_ahead``, the default off a CPU)."""
  if score_reserve is not None:
    return left - score_reserve
  return left - ((0.05 if compile_ahead else 0.15) * left + 30)


def _train(
  config, part: Part, run_dir: Path, time_limit: float | None, log, compile_ahead: bool, jobs
) -> tuple[dict, float]:
  """The part's training run from scratch: (the loop's result with "envs_s", the seconds of
  building its envs; its training seconds). Raises Interrupted when a user's signal (not the
  time limit) stopped it."""
  env_keys = {**dict(config.env_overrides), "obs": config.obs}
  t_envs = time.perf_counter()
  env = envs.make(config.env, env_keys)
  eval_env = envs.make(config.env, env_keys, held_out=True)
  val_env = envs.make(config.env, env_keys, validation=True) if config.val_every else None
  envs_s = time.perf_counter() - t_envs
  if run_dir.exists():
    shutil.rmtree(run_dir)  # an unfinished attempt: parts restart from scratch
  log(f"part {part.name}: {config.algo}/{config.obs}, seeds {part.seeds}, {run_dir}")
  start = time.perf_counter()
  # A part is never resumed (an unfinished attempt restarts), so the loop's stop line gets no
  # "--resume" hint; the lines below say what happens to the part.
  with _TimeLimit(time_limit) as limit:
    result = run(
      config,
      env,
      run_dir,
      log=log,
      eval_env=eval_env,
      val_env=val_env,
      resume_hint="",
      compile_ahead=compile_ahead,
      ahead_jobs=jobs,
    )
  train_s = time.perf_counter() - start
  stopped = result["perf"].get("stopped_by")
  if stopped is not None and not limit.fired:
    log(
      f"part {part.name}: stopped by {stopped} after "
      f"{result['episodes'] / config.num_seeds:.0f} episodes/seed; "
      "not recorded, and no further part starts (a part trains again from the beginning "
      "the next time it runs)"
    )
    raise Interrupted(stopped)
  return {**result, "envs_s": envs_s}, train_s


def _agent_sets(config) -> tuple[str, ...]:
  return ("final", "val_best") if config.val_every else ("final",)


def _score(source: Path, config, protocol: dict, route_envs: dict | None = None) -> dict:
  """The part's readings: ``eval`` (per-seed held-out results of the final checkpoint, the
  protocol's score), ``val_best`` (its validation-best agents on the same routes) and
  ``train_map`` (both agent sets on 25 routes of the training layouts). ``source``: the run
  folder or the part's kept-agents file.

  The validation-best and training-map readings are extra readings, decided before the parts
  ran: the final checkpoint on the held-out routes stays the scored one."""
  which = _agent_sets(config)
  readings = evaluate_run(source, config, protocol, which, route_envs=route_envs)
  held_out, train_map = readings["held_out"], readings["train_map"]
  out = {"eval": held_out["final"], "train_map": {w: _summaries(train_map[w]) for w in which}}
  if config.val_every:
    meta = read_val_best(source)[0] if Path(source).is_dir() else _val_best_meta(source)
    out["val_best"] = {**meta, "eval": held_out["val_best"]}
  return out


def _summaries(seeds: list[dict]) -> list[dict]:
  """The per-seed summaries and per-route values of a reading (no traces)."""
  return [{k: s[k] for k in ("seed_index", "summary", "per_route")} for s in seeds]


def _val_best_meta(agents_path: Path) -> dict:
  return agent_file.read_extra(agents_path)["val_best_meta"]


def keep_agents(run_dir: Path, config, out: Path, part: Part) -> Path:
  """Writes the part's scored agents (each seed's final and validation-best) to
  OUT/agents/<part>.msgpack, with the validation-best choice."""
  extra = {"val_best_meta": read_val_best(run_dir)[0]} if config.val_every else {}
  path = out / "agents" / f"{part.name}.msgpack"
  return agent_file.export(run_dir, path, evaluate.held_out_env(config), extra=extra)


def _log_scores(log, part: Part, payload: dict) -> None:
  def rmse(seeds):
    return ", ".join(f"{s['summary']['rmse_mean']:.3f}" for s in seeds)

  val_best = payload.get("val_best")
  log(
    f"part {part.name}: {payload['trained']['episodes_per_seed']:.0f} episodes/seed in "
    f"{payload['trained']['train_s']:.0f} s, RMSE "
    + rmse(payload["eval"])
    + ("" if val_best is None else "; validation-best " + rmse(val_best["eval"]))
    + ("" if payload["complete"] else " (incomplete: --redo-incomplete trains it again)")
  )


def run_part(
  protocol: dict,
  part: Part,
  out: Path,
  runs_dir: Path,
  time_limit: float | None = None,
  log=print,
  compile_ahead: bool | None = None,
) -> dict:
  """Trains and scores one part; writes OUT/parts/<part>.json and returns its payload.
  ``compile_ahead``: compile the scoring (after the training's evaluations) in a thread while the
  part trains (``rsdrl.ahead``; by default off a CPU, whose cores the training already uses)."""
  config = make_config(protocol, part)
  run_dir = runs_dir / protocol["name"] / part.name
  compile_ahead = by_default() if compile_ahead is None else compile_ahead
  jobs = {"scoring": lambda: compile_scoring(config, protocol, _agent_sets(config))}
  result, train_s = _train(config, part, run_dir, time_limit, log, compile_ahead, jobs)
  ahead = result.get("ahead")
  if ahead is not None and not ahead.started:  # stopped before its first chunk had run
    ahead = None
  episodes_per_seed = result["episodes"] / config.num_seeds
  stopped = result["perf"].get("stopped_by")
  complete = stopped is None and episodes_per_seed >= protocol["episodes"] - 1e-9
  start = time.perf_counter()
  compiled = None if ahead is None else ahead.wait("scoring")
  route_envs = None if ahead is None else ahead.results.get("scoring")
  waited = time.perf_counter() - start
  agents = keep_agents(run_dir, config, out, part)
  export_s = time.perf_counter() - start - waited
  lowered: list = []
  with compile_seconds(lowered) as compile_s:
    readings = _score(agents, config, protocol, route_envs)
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
      "stop": "total_episodes",
      # A seed past the budget keeps its agent while the slowest seed finishes.
      "agent_kept_at_budget": True,
    },
    "trained": {
      "env_steps_per_seed": result["env_steps"],
      "episodes_per_seed": episodes_per_seed,
      "train_s": train_s,
      "envs_s": result["envs_s"],  # building the envs, before train_s
      "eval_s": time.perf_counter() - start,
      # Inside eval_s: writing the kept agents' file (the rest is waiting for the scoring's
      # compile, its rollouts and their summaries).
      "eval_export_s": export_s,
      # The compile stages' seconds inside eval_s, and the scoring's compile beside the
      # training (its seconds, and how long the scoring waited for it at the end).
      "eval_compile_s": {k: round(v, 3) for k, v in compile_s.items()},
      "eval_lowered": sorted(set(lowered)),  # the programs the scoring lowered (eager ops too)
      "scoring_compiled_ahead": None
      if ahead is None
      else {
        "seconds": compiled["scoring"],
        "waited_s": round(waited, 3),
        "ok": route_envs is not None,
      },
      "perf": result["perf"],
    },
    "config": config.to_dict(),
    "device": jax.devices()[0].device_kind,
    "backend": jax.default_backend(),
    "commit": provenance.commit(),
    "curve": curve_rows(run_dir / "metrics.jsonl", config.num_seeds),
    "agents": str(agents.relative_to(out)),
    **readings,
  }
  (out / "parts").mkdir(parents=True, exist_ok=True)
  evaluate.write_json(out / "parts" / f"{part.name}.json", payload)
  _log_scores(log, part, payload)
  return payload


def rescore(protocol: dict, out: Path, only: list[str] | None = None, log=print) -> list[dict]:
  """Scores every done part that has kept agents (OUT/agents/<part>.msgpack) again, from those
  agents alone: its held-out, validation-best and training-map readings are rewritten in its
  JSON (with the device and commit that scored them), then the report. No training."""
  done = load_parts(out)
  check_not_stale(protocol, out, done)
  for name, payload in done.items():
    if only and name not in only and payload["row"] not in only:
      continue
    agents = out / payload.get("agents", f"agents/{name}.msgpack")
    if not agents.is_file():
      log(f"skipped {name}: no kept agents ({agents})")
      continue
    config = agent_file.config_of(agents)
    start = time.perf_counter()
    payload.update(_score(agents, config, protocol))
    payload["scored"] = {
      "device": jax.devices()[0].device_kind,
      "commit": provenance.commit(),
      "seconds": time.perf_counter() - start,
    }
    evaluate.write_json(out / "parts" / f"{name}.json", payload)
    _log_scores(log, part_named(protocol, name), payload)
  return report(protocol, out, log=log)


def _todo(protocol: dict, only: list[str] | None, extra: bool) -> list[Part]:
  """The parts named in ``only`` (part or row names; all if None); ValueError on an unknown
  name."""
  candidates = parts(protocol, extra)
  if only:
    known = {p.name for p in candidates} | {p.row.name for p in candidates}
    unknown = sorted(set(only) - known)
    if unknown:
      also = "" if extra else " (extra rows are off: drop --no-extra)"
      if split := [n for n in unknown if part_named(protocol, n)]:
        also += f" ({', '.join(split)}: parts of another --seeds-per-part)"
      raise ValueError(f"unknown part(s) {unknown}{also}; valid: {', '.join(sorted(known))}")
  return [p for p in candidates if only is None or p.name in only or p.row.name in only]


def run_table(
  protocol: dict,
  out: Path,
  runs_dir: Path,
  only: list[str] | None = None,
  time_limit: float | None = None,
  redo_incomplete: bool = False,
  extra: bool = True,
  log=print,
  compile_ahead: bool | None = None,
  score_reserve: float | None = None,
) -> list[dict]:
  """Runs the pending parts (those named in `only`, or all) in order while time is left, then
  writes the report. Returns the report's rows. `score_reserve`: the seconds of the time left
  that a part's training leaves for its scoring (default: ``training_limit``'s)."""
  start = time.perf_counter()
  done = load_parts(out)
  check_not_stale(protocol, out, done)
  compile_ahead = by_default() if compile_ahead is None else compile_ahead
  for part in _todo(protocol, only, extra):
    if part.name in done and (done[part.name]["complete"] or not redo_incomplete):
      if only:  # a part the user named: say why nothing ran
        state = (
          "done" if done[part.name]["complete"] else "incomplete (--redo-incomplete reruns it)"
        )
        log(f"skipped {part.name}: already {state}")
      continue
    if others := overlapping(protocol, done, part):
      log(f"skipped {part.name}: its seeds are done in {', '.join(others)}")
      continue
    left = None if time_limit is None else time_limit - (time.perf_counter() - start)
    if left is not None and left < protocol.get("min_part_s", 60):
      log(f"{left:.0f} s left: stopping before part {part.name}")
      break
    limit = None if left is None else training_limit(left, score_reserve, compile_ahead)
    if limit is not None and limit <= 0:
      log(f"{left:.0f} s left, all of it the scoring's reserve: stopping before part {part.name}")
      break
    run_part(protocol, part, out, runs_dir, limit, log=log, compile_ahead=compile_ahead)
  return report(protocol, out, log=log)
