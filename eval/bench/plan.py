"""The GPU measurements of the learner and the env, as parts of a few minutes each.

    python -m eval.bench.plan --list                    # the parts, their JSON and status
    python -m eval.bench.plan --time-limit 540          # run pending parts that fit, in order
    python -m eval.bench.plan --part time_to_agent      # one part
    python -m eval.bench.plan --out DIR                 # write the JSONs under DIR instead

Each part is one `eval.bench` / `eval.bench.env` command writing one JSON under
`docs/results/` (or `--out`). A part whose JSON exists (under `--out` or `docs/results/`) is
done and skipped, so the set builds up over several runs; a part runs only if its estimated
time fits what is left of `--time-limit`, and is killed at that estimate x 1.5 so that the
parts after it still run. A part's `<name>.partial.json` becomes its JSON only when it exits
0: a failed or killed part stays pending. Exit status 1 when a part failed.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from eval.provenance import RESULTS

# name: (JSON file, module, arguments, estimated seconds on one H100 / H200, compile included)
PARTS = {
  # Where the update's time goes (eval/bench/profile.py): a jax.profiler trace of 10 SAC fusion
  # updates (64x64 RGB-D, batch 512) in float32, with the `fast` learner and with `fast_flat`.
  # eval.bench keeps XLA's command buffers on while it traces (profile.keep_command_buffers).
  "profile": (
    "bench_gpu_profile.json",
    "eval.bench",
    ["--sections", "updates", "--algos", "sac", "--obs", "fusion", "--batch", "512"]
    + ["--variants", "baseline", "fast", "fast_flat", "--sweep-batch", "--profile", "10"],
    100,
  ),
  # The same for one scan of 50 env steps at 16,384 envs: physics alone, the fusion step, and
  # the fusion step with three obstacles (where the closed-form box casts' cost shows).
  "env_profile": (
    "bench_env_gpu_profile.json",
    "eval.bench.env",
    ["--batch", "16384", "--steps", "50", "--cases", "physics", "fusion", "fusion_obstacles"]
    + ["--profile", "1"],
    110,
  ),
  "time_to_agent": (
    "bench_gpu_time_to_agent.json",
    "eval.bench",
    ["--sections", "time_to_agent"],
    150,
  ),
  "env_obstacles": (
    "bench_env_gpu_obstacles.json",
    "eval.bench.env",
    ["--batch", "16384", "--steps", "50"]
    + ["--cases", "physics", "fusion", "fusion_obstacles", "fusion_obstacles_mjx_ray"],
    90,
  ),
  # CarTrackObstacles' own physics beside its fusion step: the camera's share of the obstacle
  # step, apart from the three boxes' contacts (x_physics_obstacles in the JSON).
  "env_obstacles_physics": (
    "bench_env_gpu_obstacles_physics.json",
    "eval.bench.env",
    ["--batch", "16384", "--steps", "50"]
    + ["--cases", "physics", "physics_obstacles", "fusion", "fusion_obstacles"],
    100,
  ),
  "updates": (
    "bench_gpu_sac.json",
    "eval.bench",
    ["--algos", "sac", "--obs", "fusion", "--batch", "512"]
    + ["--variants", "baseline", "bf16", "reuse", "fast", "fast_concat"]
    + ["--sweep-variants", "baseline", "fast", "--sweep-batch", "256", "1024", "2048"]
    + ["--loop-variants", "baseline", "fast", "--loop-epochs", "2"],
    420,
  ),
  "updates_32px": (
    "bench_gpu_sac_32px.json",
    "eval.bench",
    ["--sections", "updates", "--algos", "sac", "ddpg", "--obs", "fusion", "image"]
    + ["--image-size", "32", "--batch", "256", "--variants", "baseline", "bf16", "fast"]
    + ["--sweep-batch"],
    300,
  ),
  "brax_sac": (
    "bench_gpu_brax_sac.json",
    "eval.bench",
    ["--sections", "brax_sac"],
    420,
  ),
  # One seed against 3 vmapped seeds of the Table I update, per conv_impl (lax: grouped convs);
  # four compiled updates per row (twin critics; `--fused` doubles the rows).
  "seeds_32px": (
    "bench_gpu_seeds_32px.json",
    "eval.bench.seeds",
    ["--algos", "sac", "ddpg", "--conv-impls", "lax", "patches"],
    420,
  ),
  # Where the seeds' time goes under patches convs: the four timings above with a trace of 10
  # updates each (the kernels by kind and the largest ones), one seed against 3 and against
  # one seed at 3x the batch.
  "seeds_profile": (
    "bench_gpu_seeds_32px_profile.json",
    "eval.bench.seeds",
    ["--algos", "sac", "--conv-impls", "patches", "--updates", "100", "--repeats", "3"]
    + ["--profile", "10"],
    150,
  ),
  # The rows convs (slices along the width only) against patches: one seed and 3 vmapped seeds
  # of the Table I SAC update, and one seed at 3x the batch.
  "seeds_rows": (
    "bench_gpu_seeds_32px_rows.json",
    "eval.bench.seeds",
    ["--algos", "sac", "--conv-impls", "patches", "rows", "--updates", "100", "--repeats", "3"],
    200,
  ),
  # Where the 3-seed update's time goes under the rows convs (the image rows' setting): the
  # four timings of seeds_profile, with a trace of 10 updates each.
  "seeds_profile_rows": (
    "bench_gpu_seeds_32px_rows_profile.json",
    "eval.bench.seeds",
    ["--algos", "sac", "--conv-impls", "rows", "--updates", "100", "--repeats", "3"]
    + ["--profile", "10"],
    150,
  ),
  # A part's periodic evaluations, one seed and three: the held-out evaluation and the
  # validation as one rollout and as two, 50 env steps a call, timed and traced
  # (eval/bench/evaluations.py).
  "evaluations": (
    "bench_gpu_evaluations.json",
    "eval.bench.evaluations",
    ["--eval-steps", "50", "--repeats", "2", "--profile", "1"],
    300,
  ),
  # The same whole calls (up to 1,000 steps, to the last episode's end) driven by a trained
  # agent, as a part's evaluations are: what one call costs outside the training loop.
  "evaluations_trained": (
    "bench_gpu_evaluations_trained.json",
    "eval.bench.evaluations",
    ["--agents", "docs/results/table1/agents/sac-fusion.s0.msgpack", "--repeats", "1"],
    200,
  ),
  # The same shared call per way the training loop gets its program (eval/bench/
  # evaluations_loop.py): compiled on an idle card, compiled ahead while chunks train,
  # called after chunks, loaded from the persistent cache; each case in a fresh process.
  "evaluations_loop": (
    "bench_gpu_evaluations_loop.json",
    "eval.bench.evaluations_loop",
    ["--agents", "docs/results/table1/agents/sac-fusion.s0.msgpack", "--repeats", "2"],
    480,
  ),
  # The same call in the part's own training loop, evaluating every 2 epochs for 150 s: each
  # call's seconds and the compiles inside it.
  "evaluations_in_loop": (
    "bench_gpu_evaluations_in_loop.json",
    "eval.bench.evaluations_loop",
    ["--cases", "loop", "--loop-seconds", "150"],
    220,
  ),
  # The same call compiled on an idle card with every XLA command type in CUDA graphs (the
  # rollout's while loops too), and with graphs off: what launching its kernels costs; and
  # compiled ahead while chunks train with XLA's autotuning off.
  "evaluations_graphs": (
    "bench_gpu_evaluations_graphs.json",
    "eval.bench.evaluations_loop",
    ["--agents", "docs/results/table1/agents/sac-fusion.s0.msgpack", "--repeats", "2"]
    + ["--cases", "idle", "graphs_all", "graphs_off", "ahead_autotune0"],
    400,
  ),
  # The seconds before a part's steady loop per set of XLA flags (eval/bench/compile.py), and
  # with the first chunk compiled beside the init: the Table I part's setup, its first chunk's
  # trace / lowering / XLA compile, then its steady chunks.
  "compile": (
    "bench_gpu_compile.json",
    "eval.bench.compile",
    ["--part", "sac-fusion.s0", "--chunks", "20"]
    + ["--cases", "default", "beside_init", "autotune_0", "no_triton_gemm"],
    480,
  ),
  # Where a 3-seed part's steady chunk goes (eval/bench/chunk.py): the 3-seed part on new
  # layouts, the same with its replay gathers free to fuse into their consumers, the same 3
  # seeds on the fixed layouts and the first seed alone, in one process, their chunks timed in
  # alternation (ms per vectorised step: the env step, the acting pass, the replay insert and
  # 8 updates), then 2 chunks of each traced.
  "chunk": (
    "bench_gpu_chunk.json",
    "eval.bench.chunk",
    ["--parts", "sac-fusion-layoutsrandom.s0-2", "sac-fusion-layoutsrandom.s0-2:fused_sample"]
    + ["sac-fusion.s0-2", "sac-fusion-layoutsrandom.s0", "--rounds", "10", "--profile", "2"],
    450,
  ),
  # Scoring a part (eval/bench/scoring.py): a SAC image part's kept agents on both readings,
  # one agent set at a time or side by side, to the routes' end or for every step.
  "scoring": (
    "bench_gpu_scoring.json",
    "eval.bench.scoring",
    ["--agents", "docs/results/table1/agents/sac-image.s1.msgpack"],
    240,
  ),
}


def done(name: str, out: Path) -> Path | None:
  file = PARTS[name][0]
  for folder in (out, RESULTS):
    if (folder / file).is_file():
      return folder / file
  return None


def _run(cmd: list[str], limit: float):
  """The part's exit status, or "timeout" once it has run ``limit`` seconds: then its whole
  process group is killed, the processes it started included."""
  proc = subprocess.Popen(cmd, env=os.environ, start_new_session=True)
  try:
    return proc.wait(timeout=limit)
  except subprocess.TimeoutExpired:
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    return "timeout"
  except BaseException:  # a user's Ctrl-C stops the part with the plan
    os.killpg(proc.pid, signal.SIGKILL)
    raise


def main(argv=None) -> int:
  p = argparse.ArgumentParser(
    prog="python -m eval.bench.plan",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  p.add_argument("--part", action="append", choices=sorted(PARTS), help="only these parts")
  p.add_argument("--time-limit", type=float, default=None, help="seconds for this command")
  p.add_argument("--out", default=str(RESULTS), help="folder of the JSONs (default docs/results)")
  p.add_argument("--list", action="store_true", help="list the parts and stop")
  p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
  args = p.parse_args(argv)
  out = Path(args.out)
  todo = args.part or list(PARTS)
  if args.list:
    for name in PARTS:
      path = done(name, out)
      print(f"{name:22s} {PARTS[name][0]:38s} ~{PARTS[name][3]:4d} s  {path or 'pending'}")
    return 0
  start = time.perf_counter()
  failed = []
  for name in todo:
    file, module, extra, estimate = PARTS[name]
    found = done(name, out)
    if found:
      print(f"{name}: done ({found})", flush=True)
      continue
    left = None if args.time_limit is None else args.time_limit - (time.perf_counter() - start)
    if left is not None and left < estimate:
      print(f"{name}: ~{estimate} s does not fit the {left:.0f} s left; skipped", flush=True)
      continue
    # The child writes `<name>.partial.json` (benches save after every case); it becomes the
    # part's JSON only when the child exits 0, so a command killed from outside leaves the part
    # pending.
    partial = out / file.replace(".json", ".partial.json")
    cmd = [sys.executable, "-m", module, *extra, "--out", str(partial)]
    print("$ " + " ".join(cmd), flush=True)
    if args.dry_run:
      continue
    limit = 1.5 * estimate if left is None else min(1.5 * estimate, left)
    out.mkdir(parents=True, exist_ok=True)
    rc = _run(cmd, limit)
    if rc == 0 and partial.is_file():
      partial.rename(out / file)
    else:
      failed.append(name)
    print(f"{name}: exit {rc} after {time.perf_counter() - start:.0f} s in all", flush=True)
  if failed:
    print(f"failed or killed (what they wrote is *.partial.json): {', '.join(failed)}")
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
