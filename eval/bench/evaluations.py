"""What a Table I part's periodic evaluations cost: the held-out evaluation and the validation
of the part's trainer, as one rollout (``rsdrl.evaluations``, where the protocol shares it) and
as two, each compiled first and then timed per call, on the trainer's initial state (an
untrained policy: its episodes tend to run to ``eval_steps``, the longest a call takes; with
``--agents FILE`` a kept-agents file's final agents instead, so that the episodes are a trained
driver's), and with ``--profile N`` a trace of N more calls (``eval.bench.profile``: the kernels per env step
with ``--eval-steps`` steps a rollout).

    python -m eval.bench.evaluations --out docs/results/bench_gpu_evaluations.json
    python -m eval.bench.evaluations --eval-steps 50 --profile 1 --out evaluations_profile.json
    python -m eval.bench.evaluations --agents docs/results/table1/agents/sac-fusion.s0.msgpack \
      --repeats 1 --out evaluations_trained.json
    python -m eval.bench.evaluations --small --parts sac-fusion.s0 --out /tmp/e.json  # CPU check
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

import envs  # first: its quiet mjx import (envs/brax_compat.py)
from eval import provenance
from eval.bench.common import machine_info
from eval.bench.profile import keep_command_buffers, profile_calls
from eval.table.protocol import PROTOCOLS, make_config, part_named
from rsdrl import agent_file
from rsdrl.trainer import make_train

PARTS = ("sac-fusion-layoutsrandom.s0", "sac-fusion-layoutsrandom.s0-2")
PROGRAMS = ("evaluate", "validate", "evaluate_and_validate")


def _timed(fn, args, repeats: int, profile: int, steps: int) -> dict:
  """Compile seconds, then the median seconds per call of ``fn(*args)`` (to its results on the
  host), the held-out or validation episode length of the last call, and a trace of
  ``profile`` more calls (per env step of ``steps`` a rollout)."""
  t0 = time.perf_counter()
  compiled = fn.lower(*args).compile()
  compile_s = time.perf_counter() - t0
  times, out = [], None
  for _ in range(repeats):
    t = time.perf_counter()
    out = jax.device_get(compiled(*args))
    times.append(time.perf_counter() - t)
  lengths = {
    k: np.asarray(v).tolist()
    for part in (out if isinstance(out, tuple) else (out,))
    for k, v in part.items()
    if k.endswith(("/episode_length", "/episodes"))
  }
  out = {"compile_s": compile_s, "call_s": float(np.median(times)), "calls": times, **lengths}
  if profile:
    out["profile"] = profile_calls(
      lambda: compiled(*args), profile, units_per_call=steps, unit="env step of every env"
    )
  return out


def _pick(path, x, ref, num_seeds: int):
  x = np.asarray(x)[np.arange(num_seeds) % np.shape(x)[0]]
  if x.shape != ref.shape:
    raise ValueError(f"{path}: a kept array of shape {x.shape} where the part has {ref.shape}")
  # On the reference's devices and sharding, committed as a trainer's state is: a program
  # compiled for the state then serves the state with these agents.
  return jax.device_put(jnp.asarray(x, ref.dtype), ref.sharding)


def with_kept_agents(state, path):
  """``state`` with every seed's actor, critics, temperature and step those of the kept-agents
  file ``path``'s final agents (seed i gets the file's seed i modulo its seeds)."""
  kept = agent_file.read(path)["sets"]["final"]
  agents = serialization.to_state_dict(state.seeds.agent)
  num_seeds = jax.tree.leaves(agents)[0].shape[0]
  for k, v in kept.items():
    if k not in agents:
      raise ValueError(f"{path}: its agents have {k!r}, the part's have not: another algorithm")
    agents[k] = jax.tree.map(lambda x, ref: _pick(path, x, ref, num_seeds), v, agents[k])
  agent = serialization.from_state_dict(state.seeds.agent, agents)
  return state.replace(seeds=state.seeds.replace(agent=agent))


def part_envs(config):
  """A part's training, held-out and validation envs, as its run builds them."""
  keys = {**dict(config.env_overrides), "obs": config.obs}
  return tuple(
    envs.make(config.env, keys, **kw) for kw in ({}, {"held_out": True}, {"validation": True})
  )


def part_trainer(protocol: dict, part_name: str, agents=None, eval_steps=None):
  """(config, trainer, initial state) of a Table I part as its run builds them, the state's
  agents those of the kept-agents file ``agents`` where given."""
  part = part_named(protocol, part_name)
  if part is None:
    raise ValueError(f"{part_name!r} names no part of the {protocol['name']} protocol")
  config = make_config(protocol, part)
  if eval_steps is not None:
    config = config.replace(eval_steps=eval_steps)
  env, eval_env, val_env = part_envs(config)
  trainer = make_train(config, env, eval_env=eval_env, val_env=val_env)
  state = trainer.init(jax.random.PRNGKey(config.seed))
  if agents:
    state = with_kept_agents(state, agents)
  return config, trainer, jax.block_until_ready(state)


def check_args(p: argparse.ArgumentParser, args, out_required: bool = True) -> dict:
  """The argument checks both evaluation benches share, before anything compiles; returns
  the protocol."""
  if out_required and args.out is None:
    p.error("--out is required")
  if args.out and (problem := provenance.output_problem(args.out)):
    p.error(f"--out {args.out}: {problem}")
  if args.repeats < 1:
    p.error(f"--repeats must be at least 1, got {args.repeats}")
  if args.agents:
    try:
      agent_file.read(args.agents)
    except (FileNotFoundError, ValueError) as e:
      p.error(f"--agents: {e}")
  return PROTOCOLS["small" if args.small else "paper"]


def measure(protocol: dict, part_name: str, args) -> dict:
  config, trainer, state = part_trainer(protocol, part_name, args.agents, args.eval_steps)

  def timed(fn, *fn_args):
    return _timed(fn, fn_args, args.repeats, args.profile, config.eval_steps)

  key = jax.random.PRNGKey(1)
  row = {
    "part": part_name,
    "num_seeds": trainer.sizes.num_seeds,
    "eval_envs": config.eval_envs,
    "val_envs": config.val_envs,
    "eval_steps": config.eval_steps,
    "agents": args.agents,
    "shared": trainer.evaluations is not None,
  }
  if "evaluate" in args.programs:
    row["evaluate"] = timed(trainer.evaluate, state, key)
  if trainer.validate is not None and "validate" in args.programs:  # validates (``val_every``)
    row["validate"] = timed(trainer.validate, state)
  if trainer.evaluations is not None and "evaluate_and_validate" in args.programs:
    row["evaluate_and_validate"] = timed(trainer.evaluations, state, key)
  return row


def main(argv=None) -> int:
  keep_command_buffers(sys.argv[1:] if argv is None else argv)  # before jax's backend is up
  p = argparse.ArgumentParser(prog="python -m eval.bench.evaluations", description=__doc__)
  p.add_argument("--parts", nargs="+", default=list(PARTS), help="Table I parts, e.g. x.s0-2")
  p.add_argument(
    "--programs", nargs="+", choices=PROGRAMS, default=list(PROGRAMS), help="which to time"
  )
  p.add_argument("--repeats", type=int, default=2, help="timed calls per program")
  p.add_argument("--eval-steps", type=int, help="steps a rollout at most (default: the part's)")
  p.add_argument("--profile", type=int, default=0, help="trace this many more calls of each")
  p.add_argument("--agents", help="a kept-agents file whose final agents drive (default: init)")
  p.add_argument("--small", action="store_true", help="the small protocol (CPU check)")
  p.add_argument("--out", help="the JSON to write (required)")
  args = p.parse_args(argv)
  protocol = check_args(p, args)
  if args.eval_steps is not None and args.eval_steps < 1:
    p.error(f"--eval-steps must be at least 1, got {args.eval_steps}")
  if args.profile < 0:
    p.error(f"--profile must be 0 (none) or a number of calls to trace, got {args.profile}")
  if bad := [n for n in args.parts if part_named(protocol, n) is None]:
    p.error(f"--parts: {', '.join(bad)} name no part of the {protocol['name']} protocol")
  rows = []
  for name in args.parts:
    rows.append(measure(protocol, name, args))
    print(json.dumps(rows[-1]), flush=True)
    payload = {"machine": machine_info(), "args": vars(args), "rows": rows}
    provenance.write_atomic(args.out, json.dumps(payload, indent=1) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
