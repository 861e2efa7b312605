"""The cost of seeds side by side: ms per SAC / DDPG update at the Table I protocol's size (32x32
RGB fusion, batch 256, bf16), one seed plain and 1 / 3 seeds under ``jax.vmap`` as the trainer
runs them, and one seed at the seeds' summed batch (the same work in one network), per
``conv_impl`` ("lax": a vmapped conv is a grouped convolution; "patches": a batched GEMM). Each
timing comes with XLA's flop and byte counts of its compiled update, and with ``--profile N``
a trace of N more updates (``eval.bench.profile``: the kernels by kind and the largest ones).

    python -m eval.bench.seeds --out docs/results/bench_gpu_seeds_32px.json
    python -m eval.bench.seeds --conv-impls patches --profile 10 --out seeds_profile.json
    python -m eval.bench.seeds --tiny --out /tmp/seeds.json    # the CPU schema check
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from eval import provenance
from eval.bench.common import machine_info
from eval.bench.learner import cost, fake_buffer, floors
from eval.bench.profile import keep_command_buffers, profile_calls
from rsdrl import agents, presets, replay
from rsdrl.config import ALGOS, CONV_IMPLS

CAPACITY, NUM_ENVS, ACTION_SIZE = 8192, 16, 2
# --cases: one seed, one seed vmapped, the seeds vmapped, one seed at the seeds' summed batch.
CASES = ("one_seed", "vmap_one_seed", "vmap_seeds", "one_seed_wide_batch")


def _timed(config, seeds: int | None, size: int, updates: int, repeats: int, profile: int) -> dict:
  """Median ms per update of ``seeds`` vmapped seeds (None: one seed, no vmap), with XLA's
  flop and byte counts of the compiled update and the device's floors for them, and a trace
  of ``profile`` more updates (none at 0)."""
  agent = agents.get(config.algo)
  spec = {
    "image": jax.ShapeDtypeStruct((size, size, 3), jnp.uint8),
    "sensor": jax.ShapeDtypeStruct((16,), jnp.float32),
  }
  example = jax.tree.map(lambda s: jnp.zeros((1,) + s.shape, s.dtype), spec)

  def step(state, buffer, key):
    k_sample, k_update = jax.random.split(key)
    batch = replay.sample(buffer, k_sample, config.batch_size)
    state, metrics = agent.update(state, batch, k_update)
    return state, metrics["loss/critic"]

  def init(key):
    return agent.init(key, example, ACTION_SIZE, config)

  def buffer(key):
    return fake_buffer(key, spec, CAPACITY, NUM_ENVS, ACTION_SIZE)

  keys = jax.random.split(jax.random.PRNGKey(0), seeds or 1)
  if seeds is None:
    fn, state, buf = step, init(keys[0]), buffer(keys[0])
    step_keys = jax.random.split(keys[1 % len(keys)], updates)
  else:
    fn, state, buf = jax.vmap(step), jax.vmap(init)(keys), jax.vmap(buffer)(keys)
    step_keys = jax.vmap(lambda k: jax.random.split(k, seeds))(jax.random.split(keys[0], updates))
  update = jax.jit(fn, donate_argnums=0).lower(state, buf, step_keys[0]).compile()
  counts = cost(update)
  state, loss = update(state, buf, step_keys[0])
  jax.block_until_ready(loss)
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    for k in step_keys:
      state, loss = update(state, buf, k)
    jax.block_until_ready((state, loss))
    times.append((time.perf_counter() - start) / updates * 1e3)
  if not np.all(np.isfinite(np.asarray(loss))):
    raise FloatingPointError(f"non-finite critic loss under {config.conv_impl}, seeds={seeds}")
  ms = float(np.median(times))
  prof = None
  if profile:
    carry = {"state": state}

    def one():
      carry["state"], loss_ = update(carry["state"], buf, step_keys[0])
      return loss_

    prof = profile_calls(one, profile, unit="update")
  tflops = None if counts["flops"] is None else counts["flops"] / ms * 1e-9
  return {
    "ms": ms,
    **counts,
    "tflop_per_s": tflops,
    **floors(counts["flops"], counts["bytes_accessed"]),
    **({"profile": prof} if profile else {}),
  }


def _row(config, args, size: int, updates: int, repeats: int) -> dict:
  """The timings of ``args.cases`` for one config, and the N-seed to one-seed ratio."""
  n = args.seeds
  # One seed at the seeds' summed batch: the same sample count in one network's GEMMs.
  wide = config.replace(batch_size=config.batch_size * n)
  runs = {  # case: (config, vmapped seeds or None, its names in the row and in "counts")
    "one_seed": (config, None, "ms_one_seed", "one_seed"),
    "vmap_one_seed": (config, 1, "ms_vmap_one_seed", "vmap_one_seed"),
    "vmap_seeds": (config, n, f"ms_vmap_{n}_seeds", f"vmap_{n}_seeds"),
    "one_seed_wide_batch": (wide, None, f"ms_one_seed_batch_x{n}", "one_seed_wide_batch"),
  }
  got = {}
  for case in args.cases:
    cfg, seeds, _, _ = runs[case]
    got[case] = _timed(cfg, seeds, size, updates, repeats, args.profile)
  both = "one_seed" in got and "vmap_seeds" in got
  return {
    "algo": config.algo,
    "conv_impl": config.conv_impl,
    "fused_critics": config.fused_critics,
    **{runs[case][2]: t["ms"] for case, t in got.items()},
    "ratio": got["vmap_seeds"]["ms"] / got["one_seed"]["ms"] if both else None,
    "counts": {runs[case][3]: t for case, t in got.items()},
  }


def main(argv=None) -> int:
  keep_command_buffers(sys.argv[1:] if argv is None else argv)  # before jax's backend is up
  p = argparse.ArgumentParser(prog="python -m eval.bench.seeds", description=__doc__)
  p.add_argument("--algos", nargs="+", default=["sac"], choices=ALGOS)
  p.add_argument("--conv-impls", nargs="+", default=list(CONV_IMPLS), choices=CONV_IMPLS)
  p.add_argument("--seeds", type=int, default=3, help="seeds side by side (vmapped)")
  p.add_argument("--fused", action="store_true", help="also with fused_critics")
  p.add_argument("--updates", type=int, default=200)
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
  p.add_argument("--profile", type=int, default=0, help="trace this many more updates per case")
  p.add_argument("--tiny", action="store_true", help="tiny networks and images (CPU check)")
  p.add_argument("--out", required=True, help="the JSON to write")
  args = p.parse_args(argv)
  if problem := provenance.output_problem(args.out):
    p.error(f"--out {args.out}: {problem}")
  if args.seeds < 2:
    p.error(f"--seeds must be at least 2, got {args.seeds}")
  if args.profile < 0:
    p.error(f"--profile must be 0 (none) or a number of updates to trace, got {args.profile}")
  size, updates, repeats = (8, 3, 2) if args.tiny else (32, args.updates, args.repeats)
  rows = []
  for algo in args.algos:
    base = presets.protocol_base("paper", obs="fusion").replace(algo=algo)
    if args.tiny:
      base = base.replace(block_channels=(4,), block_strides=(2,), hidden_sizes=(16, 16))
      base = base.replace(batch_size=32)
    for fused in (False, True) if args.fused else (False,):
      for impl in args.conv_impls:
        config = base.replace(conv_impl=impl, fused_critics=fused)
        row = _row(config, args, size, updates, repeats)
        rows.append(row)
        print(json.dumps(row), flush=True)
        payload = {"machine": machine_info(), "args": vars(args), "image_size": size, "rows": rows}
        provenance.write_atomic(args.out, json.dumps(payload, indent=1) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
