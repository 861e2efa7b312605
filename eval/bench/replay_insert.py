"""The seeds' replay insert, two ways, in one process: a Table I part's trainer writing each
iteration's rows as one ``dynamic_update_slice`` of the stacked buffers (``stacked``, what the
trainer does) and as ``jax.vmap(replay.insert)`` over the seeds, which jax lowers to a scatter
(``vmap_insert``, the trainer's insert before). Two trainers of the same part and key, their
steady chunks timed in alternation; both must write the same buffers.

    python -m eval.bench.replay_insert --out docs/results/bench_gpu_replay_insert.json
    python -m eval.bench.replay_insert --part sac-sensor.s0-2 --out cpu.json   # a CPU reading
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import numpy as np

import envs  # first: its quiet mjx import (envs/brax_compat.py)
from eval import provenance
from eval.bench.common import machine_info
from eval.table.protocol import PROTOCOLS, make_config, part_named
from rsdrl import replay
from rsdrl.trainer import make_train

WAYS = ("vmap_insert", "stacked")


def _trainer(config, env, key, way: str):
  """A trainer whose chunk traces with the insert ``way`` (its first chunks run here, past
  learning_starts, so the insert in force while it traces is the one it keeps); its state."""
  stacked = replay.insert_stacked
  replay.insert_stacked = jax.vmap(replay.insert) if way == "vmap_insert" else stacked
  try:
    trainer = make_train(config, env)
    state = trainer.init(key)
    learned = 0
    while learned < trainer.sizes.chunk_steps:
      state, sums = trainer.chunk(state)
      learned = int(jax.device_get(sums)["learned"])
    scatters = trainer.chunk.lower(state).as_text().count("stablehlo.scatter")
  finally:
    replay.insert_stacked = stacked
  return trainer, state, scatters


def measure(part_name: str, rounds: int) -> dict:
  protocol = PROTOCOLS["paper"]
  config = make_config(protocol, part_named(protocol, part_name))
  env = envs.make(config.env, {**dict(config.env_overrides), "obs": config.obs})
  key = jax.random.PRNGKey(config.seed)
  trainers, states, scatters = {}, {}, {}
  for way in WAYS:
    trainers[way], states[way], scatters[way] = _trainer(config, env, key, way)
  times = {way: [] for way in WAYS}
  for r in range(rounds):
    for way in WAYS if r % 2 == 0 else WAYS[::-1]:
      start = time.perf_counter()
      states[way], sums = trainers[way].chunk(states[way])
      jax.device_get(sums)
      times[way].append(time.perf_counter() - start)
  buffers = [jax.device_get(states[way].seeds.buffer.data) for way in WAYS]
  if not all(np.array_equal(a, b) for a, b in zip(*map(jax.tree.leaves, buffers))):
    raise AssertionError("the two inserts wrote different buffers")
  updates = trainers["stacked"].sizes.chunk_steps * config.updates_per_step
  return {
    "part": part_name,
    "num_seeds": config.num_seeds,
    "replay_bytes": trainers["stacked"].sizes.replay_bytes,
    "updates_per_chunk": updates,
    "rounds": rounds,
    "ways": {
      way: {
        "scatters_in_lowered_chunk": scatters[way],
        "chunk_s_median": float(np.median(times[way])),
        "chunk_s_min": float(min(times[way])),
        "ms_per_update_incl_env": 1e3 * float(np.median(times[way])) / updates,
        "chunk_s": times[way],
      }
      for way in WAYS
    },
  }


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m eval.bench.replay_insert", description=__doc__)
  p.add_argument("--part", default="sac-fusion-layoutsrandom.s0-2", help="a Table I part")
  p.add_argument("--rounds", type=int, default=20, help="steady chunks timed per way")
  p.add_argument("--out", required=True, help="the JSON to write")
  args = p.parse_args(argv)
  if problem := provenance.output_problem(args.out):
    p.error(f"--out {args.out}: {problem}")
  part = part_named(PROTOCOLS["paper"], args.part)
  if part is None or len(part.seeds) < 2:
    p.error(
      f"--part {args.part!r}: expected a paper-protocol part of 2 or more seeds, e.g. "
      "sac-fusion.s0-2 (python -m eval.table --list names the rows)"
    )
  if args.rounds < 1:
    p.error(f"--rounds must be at least 1, got {args.rounds}")
  result = {"machine": machine_info(), "args": vars(args), **measure(args.part, args.rounds)}
  provenance.write_atomic(args.out, json.dumps(result, indent=1) + "\n")
  print(
    json.dumps(
      {w: {k: v for k, v in r.items() if k != "chunk_s"} for w, r in result["ways"].items()}
    )
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
