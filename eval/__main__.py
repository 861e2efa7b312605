"""Evaluate trained runs (and the reference lane keeper) on the held-out routes.

    python -m eval --run runs/CarTrack-sac-sensor-seed0-...   # writes RUN/eval.json
    python -m eval --run A --run B --reference --table docs/results/table1.md
    python -m eval --agents docs/results/table1/agents/<part>.msgpack   # kept agents, no run folder

Routes, metrics and the table are described in eval/evaluate.py.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import jax

import envs
from eval import evaluate
from eval.agents import rollout_route_sets, seed_slice
from eval.provenance import output_problem, write_atomic
from rsdrl import agent_file, agent_load, checkpoint
from rsdrl.run_folder import write_error_message


def _parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  parser.add_argument("--run", action="append", default=[], help="run folder (repeatable)")
  parser.add_argument(
    "--agents",
    action="append",
    default=[],
    metavar="FILE",
    help="a kept-agents file (e.g. docs/results/table1/agents/<part>.msgpack; repeatable): "
    "every seed's agent is scored",
  )
  parser.add_argument(
    "--reference", action="store_true", help="also evaluate the pure-pursuit lane keeper"
  )
  parser.add_argument(
    "--routes", type=int, default=evaluate.NUM_ROUTES, help="number of held-out routes"
  )
  parser.add_argument(
    "--max-steps",
    type=int,
    default=None,
    help="control steps per route at most (default: the env's episode length)",
  )
  parser.add_argument(
    "--split",
    choices=("held-out", "train"),
    default="held-out",
    help="routes on the held-out layouts (the score) or on training layouts (for tuning: "
    "never tune on the held-out split); train writes RUN/eval_train.json",
  )
  parser.add_argument(
    "--agent",
    choices=("final", "val_best"),
    default="final",
    help="the run's newest checkpoint, or its validation-best agent (runs trained with "
    "val_every; writes RUN/eval_val_best.json)",
  )
  parser.add_argument("--table", help="write a Markdown table of all rows here")
  parser.add_argument("--json", help="write all rows as JSON here")
  parser.add_argument(
    "--out",
    metavar="DIR",
    help="write each run's eval JSON to DIR/<run folder name>/ instead of into the run folder "
    "(e.g. for a read-only, archived run)",
  )
  return parser


def _check_args(parser, args) -> None:
  """Refuses bad arguments and unwritable outputs before anything is compiled."""
  if not args.run and not args.agents and not args.reference:
    parser.error("nothing to evaluate: give --run RUN, --agents FILE and/or --reference")
  if args.routes <= 0:
    parser.error(f"--routes must be positive, got {args.routes}")
  if args.max_steps is not None and args.max_steps <= 0:
    parser.error(f"--max-steps must be positive, got {args.max_steps}")
  for flag, path in (("--table", args.table), ("--json", args.json)):
    if path and (problem := output_problem(path)):
      parser.error(f"{flag} {path}: {problem}")
  if args.out and (problem := output_problem(Path(args.out) / "eval.json")):
    parser.error(f"--out {args.out}: {problem}")
  if args.out:
    named = {}
    for run in args.run:  # each run's JSON goes to --out/<its folder name>/
      if (other := named.setdefault(Path(run).resolve().name, run)) != run:
        parser.error(
          f"--run {other} and --run {run} share the folder name {Path(run).resolve().name!r}, "
          f"so their results would overwrite each other under --out {args.out}; evaluate "
          "them in separate commands or without --out"
        )
  for run in args.run:
    if not checkpoint.steps(Path(run)):
      parser.error(
        f"--run {run}: no checkpoint under {Path(run) / 'checkpoints'} (expected a run folder "
        "written by `make train`)"
      )
    if not args.out and not os.access(run, os.W_OK | os.X_OK):
      parser.error(
        f"--run {run}: cannot write its eval JSON there (permission denied); pass --out DIR to "
        "write it elsewhere"
      )


def _route_env(config, split: str):
  env = evaluate.held_out_env(config)
  evaluate.check_routes(env)
  # The run's own layouts, in the fixed evaluation weather.
  return evaluate.train_map_env(config) if split == "train" else env


def _rows(parser, args) -> list[tuple]:
  """(name, env, policy(obs, *params), params, run folder or None, checkpoint step) of the
  runs and the reference; rows that share an env and a policy share one compiled rollout."""
  rows = []
  if args.reference:
    env = envs.make("CarTrack", {"obs": "sensor"}, held_out=True, wrap=False)
    name = "reference lane keeper (pure pursuit)"
    rows.append((name, env, evaluate.reference_policy, (), None, 0))
  for run in args.run:
    try:
      # One step, read once: a run still training saves newer ones while this one is scored.
      step = agent_load.agent_step(Path(run), args.agent)
      policy, config = evaluate.policy_from_run(run, which=args.agent, step=step)
      env = _route_env(config, args.split)
    except (checkpoint.RunError, FileNotFoundError, ValueError) as e:
      parser.error(f"--run {run}: {e}")
    name = f"{config.algo.upper()} {config.obs} ({Path(run).name})"
    rows.append((name, env, policy, (), run, step))
  return rows


def _agent_files(parser, args) -> list[tuple]:
  """(path, config, env) of each kept-agents file, its seeds' agents checked before any
  compile."""
  files = []
  for path in args.agents:
    try:
      config = agent_file.config_of(path)
      env = _route_env(config, args.split)
      for i in range(config.num_seeds):
        agent_file.load(path, env, i, args.agent)
    except (FileNotFoundError, ValueError) as e:
      parser.error(f"--agents {path}: {e}")
    files.append((path, config, env))
  return files


def _score_agent_files(files, args) -> list[tuple[str, dict]]:
  """Every seed of each kept-agents file in one compiled rollout, the one Table I scores
  them with (`eval.agents.rollout_route_sets`): (name, summary) per seed."""
  results = []
  for path, config, env in files:
    start = time.perf_counter()
    per_seed = rollout_route_sets(
      path, config, {"routes": env}, args.routes, args.max_steps, (args.agent,)
    )["routes"][args.agent]
    seconds = time.perf_counter() - start
    for i in range(config.num_seeds):
      summary = {**evaluate.summarize(seed_slice(per_seed, i)), "seconds": seconds}
      name = f"{config.algo.upper()} {config.obs} ({Path(path).stem}, seed {config.seed + i})"
      results.append((name, summary))
  return results


def _score(rollout, params: tuple) -> tuple[dict, dict]:
  start = time.perf_counter()
  per_route = jax.device_get(rollout(*params))
  summary = evaluate.summarize(per_route)
  summary["seconds"] = time.perf_counter() - start
  return summary, per_route


def _print(name: str, summary: dict) -> None:
  print(
    f"{name}: RMSE {summary['rmse_mean']:.3f} m (min {summary['rmse_min']:.3f}, max "
    f"{summary['rmse_max']:.3f}, std {summary['rmse_std']:.3f}), route completion "
    f"{100 * summary['route_completion']:.1f}%, goal {100 * summary['goal_rate']:.0f}%"
  )


def main(argv=None):
  parser = _parser()
  args = parser.parse_args(argv)
  _check_args(parser, args)
  results = []
  rollouts = {}
  rows, files = _rows(parser, args), _agent_files(parser, args)
  for name, env, policy, params, run, step in rows:
    key = (id(env), id(policy))
    if key not in rollouts:
      rollouts[key] = evaluate.make_rollout(env, policy, args.routes, args.max_steps)
    summary, per_route = _score(rollouts[key], params)
    results.append((name, summary))
    _print(name, summary)
    if run is not None:
      folder = Path(args.out) / Path(run).resolve().name if args.out else Path(run)
      name = "eval" if args.split == "held-out" else "eval_train"
      name += "_val_best" if args.agent == "val_best" else ""
      payload = {
        "summary": summary,
        "per_route": {k: v.tolist() for k, v in per_route.items()},
        "routes": args.routes,
        "split": args.split,
        "agent": args.agent,
        # The env step of the checkpoint scored: a later resume makes this file stale.
        "checkpoint_step": step,
        "device": str(jax.devices()[0]),
      }
      _write(parser, evaluate.write_json, folder / f"{name}.json", payload)
  for name, summary in _score_agent_files(files, args):
    results.append((name, summary))
    _print(name, summary)
  if args.table:
    _write(parser, write_atomic, args.table, evaluate.markdown_table(results))
    print(f"wrote {args.table}")
  if args.json:
    rows = [{"name": n, **s} for n, s in results]
    _write(
      parser, evaluate.write_json, Path(args.json), {"rows": rows, "device": str(jax.devices()[0])}
    )


def _write(parser, write, path, payload) -> None:
  """``write(path, payload)``, its folder created; a failure (a full disk) is a one-line error."""
  try:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write(path, payload)
  except OSError as e:
    parser.exit(1, f"{parser.prog}: error: {write_error_message(str(path), Path(path), e)}\n")


if __name__ == "__main__":
  main()
