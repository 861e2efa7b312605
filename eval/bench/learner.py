"""The learner's sections: ``updates`` (``replay.sample`` + ``agent.update`` jitted once, timed on
a filled fake buffer, with XLA's cost analysis and the floor it gives), ``memory`` (a replay
buffer on the device against ``replay.estimate_bytes``) and ``loop`` (``make_train`` on
CarTrack, env and gradient steps/s after the compile epoch)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

import envs  # first: its quiet mjx import (envs/brax_compat.py)
from eval.bench.common import PEAKS, TINY_NETWORKS, VARIANTS, fmt, tree_bytes
from eval.bench.profile import profile_calls
from rsdrl import agent_lib, agents, replay
from rsdrl import trainer as train_lib
from rsdrl.config import Config


def obs_spec(obs: str, size: int):
  image = jax.ShapeDtypeStruct((size, size, 4), jnp.uint8)
  sensor = jax.ShapeDtypeStruct((envs.SENSOR_SIZE,), jnp.float32)
  return {"fusion": {"image": image, "sensor": sensor}, "image": image, "sensor": sensor}[obs]


def fake_buffer(key, spec, capacity: int, num_envs: int, action_size: int) -> replay.ReplayState:
  """A full buffer of random transitions (random images: never time on zeros)."""
  cap = replay.capacity_per_env(capacity, num_envs)
  leaves, treedef = jax.tree.flatten(spec)
  keys = jax.random.split(key, len(leaves) + 4)

  def fill(k, s):
    shape = (cap, num_envs) + s.shape
    if s.dtype == jnp.uint8:
      return jax.random.randint(k, shape, 0, 256, jnp.int32).astype(jnp.uint8)
    return jax.random.normal(k, shape, s.dtype)

  obs = jax.tree.unflatten(treedef, [fill(k, s) for k, s in zip(keys, leaves)])
  k_a, k_r, k_t, k_u = keys[-4:]
  data = replay.Row(
    obs=obs,
    action=jax.random.uniform(k_a, (cap, num_envs, action_size), minval=-1, maxval=1),
    reward=jax.random.normal(k_r, (cap, num_envs)),
    terminated=(jax.random.uniform(k_t, (cap, num_envs)) < 0.01).astype(jnp.float32),
    truncated=(jax.random.uniform(k_u, (cap, num_envs)) < 0.01).astype(jnp.float32),
  )
  return replay.ReplayState(
    data=data, insert_pos=jnp.zeros((), jnp.int32), count=jnp.asarray(cap, jnp.int32)
  )


def base_config(args, algo: str, obs: str, batch: int) -> Config:
  net = TINY_NETWORKS if args.tiny else {}
  return Config(algo=algo, obs=obs, batch_size=batch, **net)


def floors(flops, nbytes) -> dict:
  peak = PEAKS.get(jax.devices()[0].device_kind)
  if peak is None or flops is None:
    return {"flops_floor_ms": None, "bytes_floor_ms": None, "floor_ms": None}
  f = flops / peak["bf16_flops"] * 1e3
  b = nbytes / peak["hbm_bytes"] * 1e3 if nbytes is not None else None
  return {"flops_floor_ms": f, "bytes_floor_ms": b, "floor_ms": max(f, b or 0.0)}


def cost(compiled) -> dict:
  try:
    ca = compiled.cost_analysis()
  except Exception:  # noqa: BLE001 - backends without a cost model raise various errors
    ca = None
  if isinstance(ca, (list, tuple)):
    ca = ca[0] if ca else None
  ca = ca or {}
  flops, nbytes = ca.get("flops"), ca.get("bytes accessed")
  return {
    "flops": None if flops is None else float(flops),
    "bytes_accessed": None if nbytes is None else float(nbytes),
  }


def _time_updates(args, compiled, state, buffer, keys) -> tuple[list[float], object, object]:
  """Per-update seconds of each of ``--repeats`` timings after a warm-up; (times, state, loss)."""
  state, loss = compiled(state, buffer, keys[0])  # warm up
  jax.block_until_ready(loss)
  times = []
  for _ in range(args.repeats):
    t0 = time.perf_counter()
    for k in keys:
      state, loss = compiled(state, buffer, k)
    jax.block_until_ready((state, loss))
    times.append((time.perf_counter() - t0) / args.updates)
  return times, state, loss


def _profile_updates(args, compiled, state, buffer, key):
  """``--profile`` more updates under ``jax.profiler`` (``eval.bench.profile``)."""
  carry = {"state": state}

  def one():
    carry["state"], loss_ = compiled(carry["state"], buffer, key)
    return loss_

  return profile_calls(one, args.profile, unit="update")


def bench_update(args, algo: str, obs: str, batch: int, variant: str, buffer, spec) -> dict:
  config = agent_lib.with_options(base_config(args, algo, obs, batch), **VARIANTS[variant])
  agent = agents.get(algo)
  example = jax.tree.map(lambda s: jnp.zeros((1,) + s.shape, s.dtype), spec)
  state = agent.init(jax.random.PRNGKey(0), example, 2, config)
  net_bytes = tree_bytes((state.actor_params, state.critic_params))
  opt_bytes = tree_bytes((state.actor_opt_state, state.critic_opt_state))

  def step(agent_state, buf, key):
    k_sample, k_update = jax.random.split(key)
    batch_ = replay.sample(buf, k_sample, batch)
    agent_state, metrics = agent.update(agent_state, batch_, k_update)
    return agent_state, metrics["loss/critic"]

  t0 = time.perf_counter()
  compiled = jax.jit(step, donate_argnums=0).lower(state, buffer, jax.random.PRNGKey(1)).compile()
  compile_s = time.perf_counter() - t0
  keys = jax.random.split(jax.random.PRNGKey(2), args.updates)
  times, state, loss = _time_updates(args, compiled, state, buffer, keys)
  per_update = float(np.median(times))
  prof = _profile_updates(args, compiled, state, buffer, keys[0]) if args.profile else None
  c = cost(compiled)
  fl = floors(c["flops"], c["bytes_accessed"])
  return {
    "algo": algo,
    "obs": obs,
    "batch": batch,
    "variant": variant,
    "options": agent_lib.learner_options(config)._asdict(),
    "ms_per_update": per_update * 1e3,
    "ms_per_update_all": [t * 1e3 for t in times],
    "grad_steps_per_s": 1.0 / per_update,
    "compile_s": compile_s,
    "final_critic_loss": float(loss),
    "finite": bool(np.isfinite(float(loss))),
    "network_bytes": net_bytes,
    "optimizer_bytes": opt_bytes,
    **c,
    **fl,
    "floor_fraction": (fl["floor_ms"] / (per_update * 1e3)) if fl["floor_ms"] else None,
    "profile": prof,
  }


def bench_memory(args, obs: str) -> dict:
  spec = obs_spec(obs, args.image_size)
  estimate = replay.estimate_bytes(spec, args.memory_capacity, 2, num_envs=args.memory_envs)
  dev = jax.devices()[0]

  def in_use():
    try:
      stats = dev.memory_stats()
    except Exception:  # noqa: BLE001
      stats = None
    return stats.get("bytes_in_use") if stats else None

  before = in_use()
  example = jax.tree.map(
    lambda s: jnp.zeros((args.memory_envs,) + s.shape, s.dtype),
    spec,
  )
  buf = jax.jit(replay.init, static_argnums=(1, 2, 3))(
    example, 2, args.memory_capacity, args.memory_envs
  )
  jax.block_until_ready(buf)
  after = in_use()
  arrays = tree_bytes(buf)
  del buf
  return {
    "obs": obs,
    "image": args.image_size if obs != "sensor" else None,
    "capacity": args.memory_capacity,
    "num_envs": args.memory_envs,
    "estimate_bytes": estimate,
    "array_bytes": arrays,
    "device_bytes_in_use_delta": None if before is None else after - before,
  }


def loop_config(args, algo: str, obs: str, variant: str) -> Config:
  """The loop section's config: one jitted chunk per epoch, every call after the first updates."""
  kw = dict(
    algo=algo,
    obs=obs,
    num_envs=args.loop_envs,
    steps_per_epoch=args.loop_steps_per_epoch,
    chunk_steps=args.loop_steps_per_epoch,
    updates_per_step=args.loop_updates_per_step,
    batch_size=args.loop_batch,
    learning_starts=2 * args.loop_envs,
    replay_capacity=args.loop_envs * args.loop_rows,
    total_steps=args.loop_envs * args.loop_steps_per_epoch * (args.loop_epochs + 1),
    eval_every=0,
    progress=False,
    **(TINY_NETWORKS if args.tiny else {}),
  )
  return agent_lib.with_options(Config(**kw), **VARIANTS[variant])


def bench_loop(args, algo: str, obs: str, variant: str) -> dict:
  config = loop_config(args, algo, obs, variant)
  size = args.image_size
  env = envs.wrap_for_training(
    envs.load("CarTrack", config_overrides={"obs": obs, "image_height": size, "image_width": size})
  )
  trainer = train_lib.make_train(config, env)
  state = trainer.init(jax.random.PRNGKey(0))
  t0 = time.perf_counter()
  state, m = trainer.chunk(state)
  jax.block_until_ready((state, m))
  first = time.perf_counter() - t0
  t0 = time.perf_counter()
  for _ in range(args.loop_epochs):
    state, m = trainer.chunk(state)
  jax.block_until_ready((state, m))
  dt = time.perf_counter() - t0
  # learning_starts = 2 * num_envs: every iteration after the first call makes its updates.
  env_steps = args.loop_epochs * args.loop_envs * args.loop_steps_per_epoch
  grad = args.loop_epochs * args.loop_steps_per_epoch * args.loop_updates_per_step
  return {
    "algo": algo,
    "obs": obs,
    "variant": variant,
    "options": agent_lib.learner_options(config)._asdict(),
    "num_envs": args.loop_envs,
    "steps_per_epoch": args.loop_steps_per_epoch,
    "updates_per_step": args.loop_updates_per_step,
    "batch": args.loop_batch,
    "epochs_timed": args.loop_epochs,
    "first_epoch_s": first,
    "seconds": dt,
    "env_steps_per_s": env_steps / dt,
    "grad_steps_per_s": grad / dt,
    "traces": trainer.traces.get("chunk"),
  }


def run_updates(args, out: dict, save, card: str) -> None:
  """The ``updates`` section: every (batch, variant) case per obs and algo into out["updates"]."""
  for obs in args.obs:
    spec = obs_spec(obs, args.image_size)
    buffer = fake_buffer(jax.random.PRNGKey(0), spec, args.buffer_capacity, 64, 2)
    for algo in args.algos:
      cases = [(b, v) for b in args.batch for v in args.variants]
      cases += [
        (b, v) for b in args.sweep_batch for v in args.sweep_variants if (b, v) not in cases
      ]
      for b, v in cases:
        r = bench_update(args, algo, obs, b, v, buffer, spec)
        out["updates"].append(r)
        print(
          f"update {algo:4s} {obs:6s} B={b:5d} {v:12s} {r['ms_per_update']:8.2f} ms "
          f"{r['grad_steps_per_s']:8.1f} steps/s  GFLOP {fmt(r['flops'] and r['flops'] / 1e9, '.1f')}"
          f"  floor {fmt(r['floor_ms'], '.3f')} ms  [{card}]",
          flush=True,
        )
        save()
    del buffer


def run_memory(args, out: dict, save) -> None:
  for obs in args.obs:
    out["memory"].append(bench_memory(args, obs))
    save()


def run_loop(args, out: dict, save, card: str) -> None:
  for obs in args.loop_obs:
    for algo in args.algos if args.tiny else ["sac"]:
      for v in args.loop_variants or (["baseline"] if args.tiny else []):
        r = bench_loop(args, algo, obs, v)
        out["loop"].append(r)
        print(
          f"loop   {algo:4s} {obs:6s} {v:12s} {r['env_steps_per_s']:10.0f} env steps/s "
          f"{r['grad_steps_per_s']:8.1f} grad steps/s (first epoch {r['first_epoch_s']:.1f} s) [{card}]",
          flush=True,
        )
        save()


def print_summary(out: dict, card: str) -> None:
  """The updates against their baseline, and the memory rows."""
  print(
    f"\n{'algo':5s} {'obs':7s} {'batch':>6s} {'variant':12s} {'ms/update':>10s} {'steps/s':>9s} "
    f"{'x base':>7s} {'floor ms':>9s}  card: {card}"
  )
  base = {
    (r["algo"], r["obs"], r["batch"]): r["ms_per_update"]
    for r in out["updates"]
    if r["variant"] == "baseline"
  }
  for r in out["updates"]:
    b = base.get((r["algo"], r["obs"], r["batch"]))
    print(
      f"{r['algo']:5s} {r['obs']:7s} {r['batch']:6d} {r['variant']:12s} {r['ms_per_update']:10.2f} "
      f"{r['grad_steps_per_s']:9.1f} {fmt(b and b / r['ms_per_update'], '7.2f'):>7s} "
      f"{fmt(r['floor_ms'], '9.3f'):>9s}"
    )
  for m in out["memory"]:
    print(
      f"memory {m['obs']:7s} {m['capacity']:,} transitions: estimate {m['estimate_bytes'] / 2**30:.2f} GiB, "
      f"arrays {m['array_bytes'] / 2**30:.2f} GiB, device delta "
      f"{fmt(m['device_bytes_in_use_delta'] and m['device_bytes_in_use_delta'] / 2**30, '.2f')} GiB"
    )
