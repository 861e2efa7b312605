"""A part's shared evaluation call as the training loop gets its program, case by case: compiled
on an idle device (``idle``, as ``eval.bench.evaluations``), compiled ahead in a thread while the
main thread runs training chunks (``ahead``, as ``rsdrl.loop``), compiled on an idle device but
called right after training chunks (``after_chunks``), and loaded from jax's persistent
compilation cache (``cached``, as ``eval.table``'s parts); ``--cases graphs_all graphs_off
ahead_autotune0``: under other XLA flags (``FLAGS``: CUDA graphs over every command or none,
autotuning off); ``loop``: in the part's own training loop, evaluating every 2 epochs. Each
case runs in a fresh process with an empty persistent cache, so none reuses another's compile.

    python -m eval.bench.evaluations_loop --agents docs/results/table1/agents/sac-fusion.s0.msgpack \\
      --out docs/results/bench_gpu_evaluations_loop.json
    python -m eval.bench.evaluations_loop --small --part sac-fusion.s0-1 --out /tmp/l.json  # CPU
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import jax
import numpy as np

import envs  # noqa: F401 - first: its quiet mjx import (envs/brax_compat.py)
from eval import provenance
from eval.bench.common import machine_info
from eval.bench.evaluations import check_args, part_envs, part_trainer, with_kept_agents
from eval.curves import read_metrics
from eval.table.protocol import PROTOCOLS, make_config, part_named
from rsdrl import ahead as ahead_lib
from rsdrl import loop
from rsdrl.compile_events import compile_seconds

# The ways the loop gets its program, then cases under other XLA flags (added to the
# environment's XLA_FLAGS), each with the way it gets its program: ``idle`` with every command
# type in CUDA graphs, the rollout's while loops and conds included (a rollout step is many
# small kernels, docs/perf_notes.md), and with graphs off; ``ahead`` with XLA's autotuning off
# (whether timing kernels on a card busy training picks slow ones).
PROVENANCE = ("idle", "ahead", "after_chunks", "cached")
FLAGS = {
  "graphs_all": (
    "idle",
    (
      "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,"
      "WHILE,CONDITIONAL,DYNAMIC_SLICE_FUSION --xla_gpu_graph_min_graph_size=1"
    ),
  ),
  "graphs_off": ("idle", "--xla_gpu_enable_command_buffer="),
  "ahead_autotune0": ("ahead", "--xla_gpu_autotune_level=0"),
}
CASES = (*PROVENANCE, *FLAGS, "loop")


def _calls(call, repeats: int) -> dict:
  """The first call's seconds and the compile stages it ran, then the median of ``repeats``
  more, each to its results on the host, and the last call's episode lengths."""
  with compile_seconds() as stages:
    t = time.perf_counter()
    out = jax.device_get(call())
    first = time.perf_counter() - t
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    out = jax.device_get(call())
    times.append(time.perf_counter() - t)
  lengths = {k: np.asarray(v).tolist() for o in out for k, v in o.items() if "episode_len" in k}
  return {
    "first_call_s": first,
    "first_call_compile_s": stages,
    "call_s": float(np.median(times)),
    "calls": times,
    **lengths,
  }


def _train_while(trainer, state, busy):
  """Runs training chunks until ``busy()`` is false (at least one); (state, chunks run)."""
  n = 0
  while n == 0 or busy():
    state, sums = trainer.chunk(state)
    jax.device_get(sums)
    n += 1
  return state, n


def measure(case: str, args) -> dict:
  """One case's row, in this process (fresh: nothing compiled yet, an empty persistent cache)."""
  protocol = PROTOCOLS["small" if args.small else "paper"]
  config, trainer, state = part_trainer(protocol, args.part, args.agents)
  if trainer.evaluations is None:
    raise ValueError(f"{args.part}: its evaluations and validations are two programs, not one")
  key, row = jax.random.PRNGKey(1), {"case": case}
  case = FLAGS[case][0] if case in FLAGS else case  # how it gets its program
  if case in ("idle", "after_chunks"):
    t = time.perf_counter()
    trainer.evaluations.lower(state, key).compile()  # jit keeps it for the calls
    row["compile_s"] = time.perf_counter() - t
  if case == "after_chunks":
    state, row["chunks"] = _train_while(trainer, state, lambda: False)
  if case == "ahead":
    state, _ = _train_while(trainer, state, lambda: False)  # as the loop: after the first chunk
    compiling = ahead_lib.CompileAhead(ahead_lib.trainer_jobs(trainer, state, config), print)
    compiling.start_once()
    t = time.perf_counter()
    state, row["chunks"] = _train_while(trainer, state, lambda: not compiling.seconds)
    compiling.wait()
    row["compile_s"], row["compiled_ahead_s"] = time.perf_counter() - t, compiling.seconds
  if case in ("ahead", "after_chunks") and args.agents:
    state = with_kept_agents(state, args.agents)  # the chunks' updates moved the agents
  if case == "cached":
    t = time.perf_counter()
    jax.device_get(trainer.evaluations(state, key))  # compiles, and writes the cache
    row["compile_s"] = time.perf_counter() - t
    jax.clear_caches()  # so the next call loads its program from the persistent cache
  row.update(_calls(lambda: trainer.evaluations(state, key), args.repeats))
  return row


def in_loop(args) -> dict:
  """The ``loop`` case: the part's own training loop (``rsdrl.loop.run``, its programs compiled
  ahead as a part's are) with its evaluations every 2 epochs, stopped after
  ``--loop-seconds``: each call's seconds and the compile seconds inside it
  (``perf/evaluations_s``, ``perf/evaluations_compile_s``), from a freshly initialised agent."""
  protocol = PROTOCOLS["small" if args.small else "paper"]
  config = make_config(protocol, part_named(protocol, args.part))
  config = config.replace(eval_every=2, val_every=2, checkpoint_every=0, progress=False)
  env, eval_env, val_env = part_envs(config)
  run_dir = Path(tempfile.mkdtemp(prefix="rsdrl-loop-")) / "run"
  timer = threading.Timer(args.loop_seconds, os.kill, (os.getpid(), signal.SIGTERM))
  timer.start()  # the loop saves and stops after the chunk it is in
  try:
    result = loop.run(config, env, run_dir, log=_to_stderr, eval_env=eval_env, val_env=val_env)
  finally:
    timer.cancel()
  records = [r for r in read_metrics(run_dir / "metrics.jsonl") if "perf/evaluations_s" in r]
  calls = [r["perf/evaluations_s"] for r in records]
  return {
    "case": "loop",
    "loop_seconds": args.loop_seconds,
    "epochs": [r["epoch"] for r in records],
    "first_call_s": calls[0] if calls else None,
    "call_s": float(np.median(calls[1:])) if len(calls) > 1 else None,
    "calls": calls,
    "calls_compile_s": [r["perf/evaluations_compile_s"] for r in records],
    "eval/episode_length": [r.get("eval/episode_length") for r in records],
    "compiled_ahead": result["perf"].get("compiled_ahead"),
  }


def _to_stderr(message: str) -> None:
  print(message, file=sys.stderr, flush=True)  # stdout's last line is the row


def _in_subprocess(case: str, argv: list[str]) -> dict:
  """``case``'s row from a fresh process (its own compiles and persistent cache)."""
  cmd = [sys.executable, "-m", "eval.bench.evaluations_loop", *argv, "--case", case]
  extra = FLAGS[case][1] if case in FLAGS else ""
  flags = " ".join(f for f in (os.environ.get("XLA_FLAGS", ""), extra) if f)
  env = {**os.environ, "XLA_FLAGS": flags}
  done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=env)
  lines = done.stdout.strip().splitlines()
  if done.returncode != 0 or not lines:
    return {"case": case, "xla_flags": flags, "error": f"exit {done.returncode}"}
  return {**json.loads(lines[-1]), "xla_flags": flags}


def _parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog="python -m eval.bench.evaluations_loop", description=__doc__)
  p.add_argument("--part", default="sac-fusion-layoutsrandom.s0-2", help="a Table I part")
  p.add_argument("--cases", nargs="+", choices=CASES, default=list(PROVENANCE))
  p.add_argument("--repeats", type=int, default=2, help="timed calls after the first")
  p.add_argument("--agents", help="a kept-agents file whose final agents drive (default: init)")
  p.add_argument("--loop-seconds", type=float, default=120.0, help="the loop case's run")
  p.add_argument("--small", action="store_true", help="the small protocol (CPU check)")
  p.add_argument("--out", help="the JSON to write (required but with --case)")
  p.add_argument("--case", choices=CASES, help=argparse.SUPPRESS)  # one case, row to stdout
  return p


def main(argv=None) -> int:
  p = _parser()
  argv = sys.argv[1:] if argv is None else list(argv)
  args = p.parse_args(argv)
  protocol = check_args(p, args, out_required=args.case is None)
  if part_named(protocol, args.part) is None:
    p.error(f"--part: {args.part} names no part of the {protocol['name']} protocol")
  if args.case is not None:
    # As a Table I part: every compile goes through jax's persistent cache (a fresh one).
    jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="rsdrl-jax-cache-"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    row = in_loop(args) if args.case == "loop" else measure(args.case, args)
    print(json.dumps(row), flush=True)
    return 0
  sub = [a for a in argv if a not in ("--cases", *CASES)]  # each case in its own process
  rows = []
  for case in args.cases:
    rows.append(_in_subprocess(case, sub))
    print(json.dumps(rows[-1]), flush=True)
    payload = {"machine": machine_info(), "args": vars(args), "rows": rows}
    provenance.write_atomic(args.out, json.dumps(payload, indent=1) + "\n")
  return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
  sys.exit(main())
