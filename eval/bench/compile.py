"""The seconds before a Table I part's steady loop, per set of XLA flags: building its training
env, the trainer and its init, the first chunk's trace, lowering and XLA compile, then the
steady chunks after learning starts (what a flag that compiles faster may cost in the loop).
Each flag set runs in a process of its own (XLA reads ``XLA_FLAGS`` once, at start), with the
persistent compilation cache off.

    python -m eval.bench.compile --out docs/results/bench_gpu_compile.json
    python -m eval.bench.compile --small --cases default --out /tmp/c.json   # the CPU check
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

# name: the XLA flags added to the environment's XLA_FLAGS.
CASES = {
  "default": "",
  # The default flags, the first chunk compiled in a thread while the init compiles and runs
  # (what ``rsdrl.loop.run`` does off a CPU).
  "beside_init": "",
  # Level 1: every candidate kernel of a GEMM / conv still timed, without the buffers'
  # initialisation and the correctness check (the default is 4); level 0: no autotuning.
  "autotune_1": "--xla_gpu_autotune_level=1",
  "autotune_0": "--xla_gpu_autotune_level=0",
  # GEMMs through cuBLAS only: no Triton GEMM fusions to generate and time.
  "no_triton_gemm": "--xla_gpu_enable_triton_gemm=false",
}
_MARK = "compile-bench: "  # the child's result line on stdout


def measure(part_name: str, chunks: int, small: bool, beside_init: bool) -> dict:
  """One process's reading: the setup's and the first chunk's seconds, then ``chunks`` steady
  chunks (every iteration with its updates). ``beside_init``: the first chunk compiles in a
  thread during the init, and the first chunk waits for it."""
  import jax
  import numpy as np

  import envs
  from eval.bench.common import machine_info
  from eval.table.protocol import PROTOCOLS, make_config, part_named
  from rsdrl import ahead
  from rsdrl.compile_events import compile_seconds
  from rsdrl.logs import cache_size
  from rsdrl.trainer import make_train

  jax.config.update("jax_enable_compilation_cache", False)
  protocol = PROTOCOLS["small" if small else "paper"]
  config = make_config(protocol, part_named(protocol, part_name))
  t0 = time.perf_counter()
  env = envs.make(config.env, {**dict(config.env_overrides), "obs": config.obs})
  t1 = time.perf_counter()
  trainer = make_train(config, env)
  t2 = time.perf_counter()
  key = jax.random.PRNGKey(config.seed)
  chunk_ahead = ahead.chunk_beside_init(trainer, key) if beside_init else None
  state = jax.block_until_ready(trainer.init(key))
  t3 = time.perf_counter()
  waited = None if chunk_ahead is None else chunk_ahead.wait_timed("chunk")
  with compile_seconds() as stages:
    state, sums = trainer.chunk(state)
    jax.device_get(sums)
  t4 = time.perf_counter()
  steps, steady, limit = trainer.sizes.chunk_steps, [], 1000
  while len(steady) < chunks and limit:
    t = time.perf_counter()
    state, sums = trainer.chunk(state)
    learned = int(jax.device_get(sums)["learned"])
    if learned == steps:  # a chunk of random steps only, or across learning_starts, is left out
      steady.append(time.perf_counter() - t)
    limit -= 1
  if len(steady) < chunks:
    raise RuntimeError(f"{len(steady)} of {chunks} chunks with every iteration's updates ran")
  updates = steps * trainer.sizes.updates_per_step
  return {
    "machine": machine_info(),
    "part": part_name,
    "num_seeds": trainer.sizes.num_seeds,
    "env_s": t1 - t0,
    "trainer_s": t2 - t1,
    "init_s": t3 - t2,
    "first_chunk_s": t4 - t3,
    "first_chunk_compile_s": {k: round(v, 3) for k, v in stages.items()},
    # beside_init: the thread's seconds, and the first chunk's wait for it (in first_chunk_s)
    "chunk_compiled_ahead": waited,
    "steady_chunks": len(steady),
    "steady_chunk_s": float(np.median(steady)),
    # Each iteration of a chunk: one env step of every env, then its updates.
    "ms_per_update_incl_env": 1e3 * float(np.median(steady)) / updates,
    "chunk_executables": cache_size(trainer.chunk),
  }


def _tail(text) -> list[str]:
  """The last lines of a process's output (bytes or str; None: none)."""
  if isinstance(text, bytes):
    text = text.decode(errors="replace")
  return (text or "").strip().splitlines()[-3:]


def _child(case: str, args) -> dict:
  """``measure`` in a new process under the case's flags; its result, or why there is none."""
  flags = " ".join(f for f in (os.environ.get("XLA_FLAGS", ""), CASES[case]) if f)
  cmd = [sys.executable, "-m", "eval.bench.compile", "--child", "--part", args.part]
  cmd += ["--chunks", str(args.chunks)] + (["--small"] if args.small else [])
  cmd += ["--beside-init"] if case == "beside_init" else []
  start = time.perf_counter()
  try:
    done = subprocess.run(
      cmd,
      check=False,
      env={**os.environ, "XLA_FLAGS": flags},
      capture_output=True,
      text=True,
      timeout=args.case_timeout,
    )
  except subprocess.TimeoutExpired as e:
    error = f"timeout after {args.case_timeout} s: {_tail(e.stderr)}"
    return {"case": case, "xla_flags": flags, "error": error}
  lines = [x for x in done.stdout.splitlines() if x.startswith(_MARK)]
  if done.returncode != 0 or not lines:
    error = f"exit {done.returncode}: {_tail(done.stderr or done.stdout)}"
    return {"case": case, "xla_flags": flags, "error": error}
  result = json.loads(lines[-1][len(_MARK) :])
  return {"case": case, "xla_flags": flags, "process_s": time.perf_counter() - start, **result}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m eval.bench.compile", description=__doc__)
  p.add_argument(
    "--part", default="sac-fusion.s0", help="a Table I part, e.g. sac-fusion.s0-2 for 3 seeds"
  )
  p.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
  p.add_argument("--chunks", type=int, default=20, help="steady chunks timed per case")
  p.add_argument("--case-timeout", type=float, default=300.0, help="seconds per case")
  p.add_argument("--small", action="store_true", help="the small protocol's part (CPU check)")
  p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
  p.add_argument("--beside-init", action="store_true", help=argparse.SUPPRESS)
  p.add_argument("--out", help="the JSON to write (not with --child)")
  args = p.parse_args(argv)
  if args.child:
    result = measure(args.part, args.chunks, args.small, args.beside_init)
    print(_MARK + json.dumps(result), flush=True)
    return 0
  from eval import provenance
  from eval.table.protocol import PROTOCOLS, part_named

  if args.out is None:
    p.error("--out is required")
  if problem := provenance.output_problem(args.out):
    p.error(f"--out {args.out}: {problem}")
  protocol = PROTOCOLS["small" if args.small else "paper"]
  if part_named(protocol, args.part) is None:  # checked before any process starts
    p.error(
      f"--part {args.part!r} names no part of the {protocol['name']} protocol "
      "(python -m eval.table --list names them; a seed range such as .s0-2 is one part)"
    )
  if args.chunks < 1:
    p.error(f"--chunks must be at least 1, got {args.chunks}")
  rows = []
  for case in args.cases:
    rows.append(_child(case, args))
    print(json.dumps({k: v for k, v in rows[-1].items() if k != "machine"}), flush=True)
    machine = next((r["machine"] for r in rows if "machine" in r), None)
    payload = {"machine": machine, "args": vars(args), "rows": rows}
    provenance.write_atomic(args.out, json.dumps(payload, indent=1) + "\n")
  return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
  sys.exit(main())
