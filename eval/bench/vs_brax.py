"""This project's SAC beside brax's own SAC, in one process on the same device: CarTrack with
``obs="sensor"``, the same envs, batch, gradient steps per vectorised env step, replay size,
random prefill and env-step budget (``--sbs-*``). Per trainer: wall clock (compile included),
training time, env steps/s, gradient steps, and the held-out result of its deterministic policy
through ``eval.evaluate``; ``differences`` in the JSON lists what is not the same."""

from __future__ import annotations

import functools
import os
import time

import jax
import jax.numpy as jnp

import envs  # first: its quiet mjx import (envs/brax_compat.py)
from eval import evaluate
from eval.bench import common
from rsdrl import presets
from rsdrl.config import Config


def side_by_side_settings(args) -> dict:
  """The shared settings of both trainers, made exact: a budget of whole vectorised steps and
  whole epochs on both sides, so that both take the same env steps and gradient steps.

  Ours: whole epochs of `steps_per_epoch`, in chunks of `MAX_CHUNK_STEPS` (the preset's; a
  smaller chunk means more host round trips). brax: `brax_epochs` epochs of equal length after
  its prefill of ceil(learning_starts / num_envs) steps; the prefill is rounded up to whole
  steps of every env (and by one more step where the epochs would not divide evenly), the
  same on both sides."""

  n, chunk, epochs = args.sbs_num_envs, presets.MAX_CHUNK_STEPS, args.sbs_brax_epochs
  per_epoch = max(chunk, args.sbs_steps_per_epoch - args.sbs_steps_per_epoch % chunk)
  iters = max(args.sbs_steps // n // per_epoch, 1) * per_epoch
  if args.sbs_steps < n * per_epoch:  # tiny budgets: whole chunks
    per_epoch = iters = max(args.sbs_steps // n // chunk, 1) * chunk
  prefill_iters = -(-args.sbs_learning_starts // n)
  while (iters - prefill_iters) % epochs:
    prefill_iters += 1
  learning_starts = prefill_iters * n if args.sbs_learning_starts else 0
  return {
    "env": "CarTrack",
    "obs": "sensor",
    "num_envs": n,
    "batch_size": args.sbs_batch,
    "updates_per_step": args.sbs_updates_per_step,
    "replay_capacity": args.sbs_replay,
    "learning_starts": learning_starts,
    "env_steps": iters * n,
    "steps_per_epoch": per_epoch,
    "chunk_steps": chunk,
    "brax_epochs": epochs,
    "hidden_sizes": tuple(args.sbs_hidden),
    "episode_length": args.sbs_episode_length,
    "eval_routes": args.sbs_routes,
    "seed": 0,
  }


def run_brax(settings, config) -> tuple[dict, object, object]:
  """brax's own SAC on the same env and settings: (record, make_policy, params)."""
  # brax's trainers only here: a heavy import that the other sections never need.
  from brax.training.agents.sac import networks as sac_networks
  from brax.training.agents.sac import train as brax_sac

  env = envs.load(config.env, config_overrides={**dict(config.env_overrides), "obs": "sensor"})
  epochs = settings["brax_epochs"]
  reports = []
  kwargs = dict(
    num_timesteps=settings["env_steps"],
    episode_length=env.config.episode_length,
    num_envs=settings["num_envs"],
    batch_size=settings["batch_size"],
    grad_updates_per_step=settings["updates_per_step"],
    max_replay_size=settings["replay_capacity"],
    min_replay_size=settings["learning_starts"],
    num_evals=1 if epochs == 1 else epochs + 1,  # > 1 adds an evaluation before training
    num_eval_envs=16,
    learning_rate=config.learning_rate,
    discounting=config.discount,
    tau=config.tau,
    deterministic_eval=True,
    seed=settings["seed"],
  )
  t0 = time.perf_counter()
  make_policy, params, _ = brax_sac.train(
    env,
    network_factory=functools.partial(
      sac_networks.make_sac_networks, hidden_layer_sizes=settings["hidden_sizes"]
    ),
    progress_fn=lambda step, metrics: reports.append((step, metrics)),
    **kwargs,
  )
  wall = time.perf_counter() - t0
  trained = [(step, m) for step, m in reports if "training/walltime" in m]
  step, last = trained[-1]
  train_s = float(last["training/walltime"])
  prefill_iters = -(-settings["learning_starts"] // settings["num_envs"])
  grad_steps = (step // settings["num_envs"] - prefill_iters) * settings["updates_per_step"]
  out = {
    "trainer": "brax.training.agents.sac.train.train",
    "wall_s": wall,
    "train_s": train_s,
    "env_steps": int(step),
    "grad_steps": int(grad_steps),
    "random_env_steps": prefill_iters * settings["num_envs"],
    # The last epoch's own rate: steady state when there are >= 2 epochs (the first compiles).
    "env_steps_per_s": float(last["training/sps"]),
    "env_steps_per_s_incl_compile": step / train_s,
    "grad_steps_per_s": float(last["training/sps"])
    / settings["num_envs"]
    * settings["updates_per_step"],
    "steady_state": len(trained) >= 2,
    "brax_eval": {k: float(v) for k, v in last.items() if k.startswith("eval/")},
    "kwargs": {k: v for k, v in kwargs.items()},
  }
  return out, make_policy, params


def bench_side_by_side(args) -> dict:
  """This project's SAC and brax's SAC on the same env, budget and sizes (module docstring)."""
  settings = side_by_side_settings(args)
  env_overrides = {"obs": "sensor"}
  if settings["episode_length"]:
    env_overrides["episode_length"] = settings["episode_length"]
  config = Config(
    algo="sac",
    obs="sensor",
    env="CarTrack",
    num_envs=settings["num_envs"],
    batch_size=settings["batch_size"],
    updates_per_step=settings["updates_per_step"],
    replay_capacity=settings["replay_capacity"],
    learning_starts=settings["learning_starts"],
    total_steps=settings["env_steps"],
    steps_per_epoch=settings["steps_per_epoch"],
    chunk_steps=settings["chunk_steps"],
    hidden_sizes=settings["hidden_sizes"],
    eval_every=0,
    checkpoint_every=0,
    progress=False,
    seed=settings["seed"],
    env_overrides=tuple(sorted((k, v) for k, v in env_overrides.items() if k != "obs")),
  )

  # The 1-minute load average around each run: another job on the machine slows whichever
  # trainer runs beside it (--sbs-brax-first swaps the order to check).
  def timed(fn, *a):
    before = os.getloadavg()[0]
    out = fn(*a)
    out[0]["load_avg_1min"] = [before, os.getloadavg()[0]]
    return out

  if args.sbs_brax_first:
    brax_out, make_policy, params = timed(run_brax, settings, config)
    ours, ours_policy = timed(common.run_ours, config)
  else:
    ours, ours_policy = timed(common.run_ours, config)
    brax_out, make_policy, params = timed(run_brax, settings, config)
  brax_policy = make_policy(params, deterministic=True)

  # One compiled held-out rollout scores both policies (a traced switch picks one), so both
  # see exactly the same routes, program and step limit.
  def policy(obs, which):
    return jax.lax.cond(
      which == 0, ours_policy, lambda o: brax_policy(o, jax.random.PRNGKey(0))[0], obs
    )

  held_out = evaluate.held_out_env(config)
  rollout = evaluate.make_rollout(held_out, policy, num_routes=settings["eval_routes"])
  t0 = time.perf_counter()
  ours["held_out"] = evaluate.summarize(jax.device_get(rollout(jnp.int32(0))))
  eval_first_s = time.perf_counter() - t0
  brax_out["held_out"] = evaluate.summarize(jax.device_get(rollout(jnp.int32(1))))
  steady = ours["steady_state"] and brax_out["steady_state"]
  return {
    "settings": {**settings, "brax_first": args.sbs_brax_first},
    "ours": ours,
    "brax": brax_out,
    # ours / brax, steady state (None unless both ran >= 2 epochs), and compile included.
    "env_sps_ratio": ours["env_steps_per_s"] / brax_out["env_steps_per_s"] if steady else None,
    "env_sps_ratio_incl_compile": ours["env_steps_per_s_incl_compile"]
    / brax_out["env_steps_per_s_incl_compile"],
    "wall_ratio": brax_out["wall_s"] / ours["wall_s"],
    "eval_compile_and_run_s": eval_first_s,
    "differences": [
      "networks: ours has the sensor branch (a dense layer of sensor_features) before the "
      "heads; brax's are plain MLPs of the same hidden sizes",
      "random prefill: ours takes uniform random actions for learning_starts transitions "
      "(at least 2 steps of every env); brax's prefill acts with its initial policy",
      "auto-reset: ours (envs.AutoReset) starts a fresh route per episode; brax's "
      "AutoResetWrapper restarts the same first state of each env",
      "temperature: brax tunes alpha with Adam 3e-4 towards -action_size / 2; ours with "
      "alpha_learning_rate towards target_entropy (-action_size)",
      "brax's wall clock includes its evaluations (num_evals), ours runs none (eval_every=0); "
      "brax's train_s is its own training/walltime (prefill and epochs, compile included)",
    ],
  }


def print_side_by_side(sbs: dict, card: str) -> None:
  for name in ("ours", "brax"):
    r, h = sbs[name], sbs[name]["held_out"]
    print(
      f"side by side {name:4s}: wall {r['wall_s']:7.1f} s, train {r['train_s']:7.1f} s, "
      f"{common.fmt(r['env_steps_per_s'], '10.0f')} env steps/s steady "
      f"({r['env_steps_per_s_incl_compile']:.0f} incl. compile), {r['env_steps']} env steps, "
      f"{r['grad_steps']} grad steps; held out: "
      f"completion {100 * h['route_completion']:.1f}%, goal {100 * h['goal_rate']:.0f}%, "
      f"RMSE {h['rmse_mean']:.3f} m [{card}]",
      flush=True,
    )
  print(
    f"ours / brax env steps/s: {common.fmt(sbs['env_sps_ratio'], '.2f')}x steady, "
    f"{sbs['env_sps_ratio_incl_compile']:.2f}x compile included"
  )
