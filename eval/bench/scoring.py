"""The cost of scoring a Table I part: seconds to load, compile and run the rollouts of every
seed's final and validation-best agents (a kept-agents file) on the held-out and training-map
routes, as a part scores them, per way of running them: one program run per route set and agent
set, or per route set with the agent sets side by side; each to the routes' end or for all
``max_steps`` steps. With more than one case, each runs in a fresh Python process, so that
none pays for (or is spared) the process's one-time costs, as a part's scoring is its process's
first. Each case also records where that one-time cost goes: jax's tracing, lowering and XLA
compile seconds (its monitoring events) and the same scoring run again in the process.

    python -m eval.bench.scoring --agents docs/results/table1/agents/ddpg-image.s1.msgpack \
        --out docs/results/bench_cpu_scoring.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from eval import provenance
from eval.agents import rollout_route_sets
from eval.bench.common import machine_info
from eval.table.scoring import route_envs_of
from rsdrl import agent_file
from rsdrl.compile_events import compile_seconds

CASES = {  # name: (one_batch, until_done)
  "per_agent_set_full": (False, False),
  "per_agent_set_until_done": (False, True),
  "agent_sets_batched_full": (True, False),
  "agent_sets_batched_until_done": (True, True),
}


def time_case(agents: Path, routes: int, max_steps, one_batch: bool, until_done: bool) -> dict:
  """Wall seconds of one scoring (load, compile and run), the compile stages' share of them,
  the same scoring again in this process, and what it computed."""
  config = agent_file.config_of(agents)
  route_envs = route_envs_of(config)
  which = ("final", "val_best")
  score = lambda: rollout_route_sets(
    agents, config, route_envs, routes, max_steps, which, one_batch, until_done
  )
  with compile_seconds() as compile_s:
    t0 = time.perf_counter()
    out = score()
    seconds = time.perf_counter() - t0
  t0 = time.perf_counter()
  score()
  again = time.perf_counter() - t0
  held_out = out["held_out"]["final"]
  return {
    "seconds": seconds,
    "compile_seconds": {k: round(v, 3) for k, v in compile_s.items()},
    "seconds_again": again,
    "route_sets": len(route_envs),
    "agent_sets": len(which),
    "seeds": config.num_seeds,
    "longest_route_steps": int(max(np.max(v["steps"]) for s in out.values() for v in s.values())),
    "held_out_final_rmse_mean": float(np.mean(held_out["rmse"])),
  }


def time_case_fresh(args, name: str) -> dict:
  """`time_case` of one case in a new Python process (this command, ``--cases name``)."""
  with tempfile.TemporaryDirectory() as tmp:
    out = Path(tmp) / "case.json"
    argv = ["--agents", str(args.agents), "--routes", str(args.routes), "--cases", name]
    argv += [] if args.max_steps is None else ["--max-steps", str(args.max_steps)]
    cmd = [sys.executable, "-m", "eval.bench.scoring", *argv, "--out", str(out)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())["cases"][name]


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m eval.bench.scoring", description=__doc__)
  p.add_argument("--agents", type=Path, required=True, help="a kept-agents file (.msgpack)")
  p.add_argument("--routes", type=int, default=25)
  p.add_argument("--max-steps", type=int, default=None, help="default: the env's episode length")
  p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
  p.add_argument("--out", type=Path, required=True)
  args = p.parse_args(argv)
  if problem := provenance.output_problem(args.out):
    p.error(f"--out {args.out}: {problem}")
  if not args.agents.is_file():
    p.error(f"--agents {args.agents}: no such file (kept agents: docs/results/table1/agents/)")
  payload = {
    "machine": machine_info(),
    "agents": str(args.agents),
    "routes": args.routes,
    "max_steps": args.max_steps,
    "fresh_process_per_case": len(args.cases) > 1,
    "cases": {},
  }
  for name in args.cases:
    if payload["fresh_process_per_case"]:
      row = time_case_fresh(args, name)
    else:
      row = time_case(args.agents, args.routes, args.max_steps, *CASES[name])
    payload["cases"][name] = row
    xla = row["compile_seconds"].get("backend_compile_duration", 0.0)
    print(
      f"{name:30s} {row['seconds']:7.1f} s (XLA compile {xla:.1f} s, again "
      f"{row['seconds_again']:.1f} s)  longest route {row['longest_route_steps']} steps"
    )
    provenance.write_atomic(args.out, json.dumps(payload, indent=1) + "\n")
  print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
