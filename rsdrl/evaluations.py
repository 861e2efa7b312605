"""A run's periodic evaluations: the deterministic policy on new held-out episodes (``eval/*``)
and on the fixed validation episodes (``val/*``), for every seed. Where the two envs are one env
on two layout banks, both run in one rollout, the env vmapped over the banks as data
(``CarTrack.banks_data``): a latency-bound step costs about the same for twice the envs."""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from rsdrl import rollout as rollout_lib
from rsdrl.cpu import batched


def _episodes(agent, config, sizes, e_chunk, m: int, by_batch) -> Callable:
  """``(env, agent_state, key) -> Rollout``: one seed's policy on ``m`` new episodes of
  ``env``, each up to ``eval_steps`` steps."""

  def run(env, agent_state, key):
    k_reset, k_act = jax.random.split(key)
    env_state = batched(env.reset, e_chunk)(jax.random.split(k_reset, m))
    if m % sizes.num_devices == 0:  # the episodes split over the devices like the training envs
      env_state = jax.lax.with_sharding_constraint(env_state, by_batch)

    def policy(obs):
      return agent.act(agent_state, obs, k_act, deterministic=True)

    return rollout_lib.rollout(batched(env.step, e_chunk), policy, env_state, config.eval_steps)

  return run


def _seed_keys(key, num_seeds: int, same_episodes: bool):
  if same_episodes:
    return jnp.broadcast_to(key, (num_seeds,) + key.shape)
  return jax.random.split(key, num_seeds)


def make_evaluate(agent, config, sizes, e_env, e_chunk, m, prefix, same_episodes, by_batch):
  """``(state, key) -> metrics``: the deterministic policy on ``m`` episodes of ``e_env`` per
  seed; stats of each env's first episode that ends within ``eval_steps`` steps (sums of
  per-step metrics), as ``<prefix>/<stat>``. ``same_episodes``: every seed drives the episodes
  of the one key."""
  run = _episodes(agent, config, sizes, e_chunk, m, by_batch)

  def one_seed(agent_state, key):
    return rollout_lib.first_episode_means(run(e_env, agent_state, key), prefix)

  def evaluate(state, key):
    keys = _seed_keys(key, sizes.num_seeds, same_episodes)
    return jax.vmap(one_seed)(state.seeds.agent, keys)

  return evaluate


def share_one_rollout(config, eval_env, val_env) -> bool:
  """Whether the evaluations and validations can run as one rollout: they fall due together,
  with as many episodes each, and the two envs are one env (same wrappers, class and config) on
  two layout banks of one size."""
  if val_env is None or not config.eval_every or config.val_every != config.eval_every:
    return False
  if config.eval_envs != config.val_envs or not _same_chain(eval_env, val_env):
    return False
  inner, other = eval_env.unwrapped, val_env.unwrapped
  if not hasattr(inner, "banks_data") or not getattr(inner, "num_layouts", 0):
    return False  # not a CarTrack, or one on random layouts
  if inner.num_layouts != getattr(other, "num_layouts", 0):
    return False
  return dataclasses.replace(other.config, layouts=inner.config.layouts) == inner.config


def _same_chain(a, b) -> bool:
  try:
    return _chain(a) == _chain(b)
  except (TypeError, ValueError):  # settings that do not compare (arrays): not the same
    return False


def _chain(env) -> list:
  """The classes and settings of ``env``'s wrappers (brax's ``Wrapper.env``), then the class of
  the env inside."""
  chain = []
  while env.unwrapped is not env and hasattr(env, "env"):
    chain.append((type(env), {k: v for k, v in vars(env).items() if k != "env"}))
    env = env.env
  return [*chain, type(env)]


def _on_routes(env, data):
  """``env`` in its wrappers, the env inside on the route data ``data`` (``on_routes``)."""
  if env.unwrapped is env:
    return env.on_routes(data)
  outer = copy.copy(env)
  outer.env = _on_routes(env.env, data)
  return outer


def make_evaluations(agent, config, sizes, eval_env, val_env, e_chunk, by_batch, val_key):
  """``(state, key) -> (eval metrics, val metrics)``: ``make_evaluate``'s held-out evaluation
  (new episodes of ``key``, one key per seed) and validation (the episodes of ``val_key`` for
  every seed) in one rollout, the env vmapped over the two banks (``share_one_rollout``)."""
  run = _episodes(agent, config, sizes, e_chunk, config.eval_envs, by_batch)
  banks = eval_env.unwrapped.banks_data(val_env.unwrapped)

  def one_seed(agent_state, eval_key, val_key):
    def one_bank(data, key):
      return run(_on_routes(eval_env, data), agent_state, key)

    both = jax.vmap(one_bank)(banks, jnp.stack([eval_key, val_key]))
    half = lambda i: jax.tree.map(lambda x: x[i], both)  # noqa: E731
    return (
      rollout_lib.first_episode_means(half(0), "eval"),
      rollout_lib.first_episode_means(half(1), "val"),
    )

  def evaluations(state, key):
    n = sizes.num_seeds
    eval_keys, val_keys = _seed_keys(key, n, False), _seed_keys(val_key, n, True)
    return jax.vmap(one_seed)(state.seeds.agent, eval_keys, val_keys)

  return evaluations


def run_due(trainer, state, key, due_eval: bool, due_val: bool, timed: Callable):
  """The due evaluation and validation of ``state`` on the host: (eval metrics or None, val
  metrics or None), in one program where the trainer has ``evaluations``; no call where
  neither is due. ``timed(name)`` times each call (``Throughput.timed``)."""
  if not (due_eval or due_val):
    return None, None
  if trainer.evaluations is not None:
    with timed("evaluate_and_validate"):
      evaluated, validated = jax.device_get(trainer.evaluations(state, key))
    return (evaluated if due_eval else None), (validated if due_val else None)
  evaluated = validated = None
  if due_eval:
    with timed("evaluate"):
      evaluated = jax.device_get(trainer.evaluate(state, key))
  if due_val:
    with timed("validate"):
      validated = jax.device_get(trainer.validate(state))
  return evaluated, validated


def programs(trainer, due_eval: bool, due_val: bool) -> list[str]:
  """The names of the trainer's programs that ``run_due`` calls (``rsdrl.ahead`` jobs)."""
  if trainer.evaluations is not None:
    return ["evaluations"] if due_eval or due_val else []
  return [n for n, due in (("evaluate", due_eval), ("validate", due_val)) if due]


__all__ = ["make_evaluate", "make_evaluations", "programs", "run_due", "share_one_rollout"]
