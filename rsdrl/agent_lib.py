"""Plumbing shared by the agents (``rsdrl.sac``, ``rsdrl.ddpg``): optimisers, target copies,
Polyak averaging (Alg. 1, rho = 1 - tau), the gradient -> optimiser -> apply step, the batch
contract and augmentation, and the learner's speed options read from the config.

Each algorithm module keeps only its losses and ``init`` / ``act`` / ``update``.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax

from rsdrl import augment
from rsdrl import networks as nets_lib
from rsdrl.config import COMPUTE_DTYPES, CONV_IMPLS
from rsdrl.replay import Batch


class LearnerOptions(NamedTuple):
  """Speed options of the learner; the defaults are the original code path.

  compute_dtype: dtype of the convs' and dense layers' arithmetic (params, optimiser state,
    LayerNorm, the Q / policy output layer and the losses stay float32).
  fused_critics: the critics as one ensemble over stacked params (one vmapped conv stack).
  reuse_critic_features: the actor loss is taken against the pre-update critics and reads the
    critic loss's encoder features of ``obs`` under stop_gradient (one joint gradient step);
    exact for that update order (brax's), a change of order against the default.
  concat_actor_obs: the actor runs once on concat(obs, next_obs) (same params, one batch).
  flat_optimizer: each network's Adam (and gradient clip) runs on one flat vector of all its
    params (`optax.flatten`) instead of one update per leaf: fewer, larger kernels; the same
    arithmetic per element (the clip's global norm summed in another order).
  conv_impl: "lax" (``lax.conv_general_dilated``) or "patches" (``rsdrl.conv.conv_patches``:
    strided slices and one dot_general, the same function to float rounding); under ``vmap``
    over seeds or critics "patches" is a batched GEMM where "lax" is a grouped convolution.
  """

  compute_dtype: str = "float32"
  fused_critics: bool = False
  reuse_critic_features: bool = False
  concat_actor_obs: bool = False
  flat_optimizer: bool = False
  conv_impl: str = "lax"


def learner_options(config) -> LearnerOptions:
  """Reads the options from ``config``; keys it lacks take the defaults above."""
  opts = LearnerOptions(
    **{k: getattr(config, k, d) for k, d in LearnerOptions._field_defaults.items()}
  )
  if opts.compute_dtype not in COMPUTE_DTYPES:
    raise ValueError(
      f"config key 'compute_dtype' must be one of {', '.join(COMPUTE_DTYPES)}, got "
      f"{opts.compute_dtype!r}"
    )
  if opts.conv_impl not in CONV_IMPLS:
    raise ValueError(
      f"config key 'conv_impl' must be one of {', '.join(CONV_IMPLS)}, got {opts.conv_impl!r}"
    )
  return opts


def make_optimizer(
  lr: float, max_grad_norm: float, flat: bool = False
) -> optax.GradientTransformation:
  tx = optax.adam(lr)
  if max_grad_norm > 0:
    tx = optax.chain(optax.clip_by_global_norm(max_grad_norm), tx)
  return optax.flatten(tx) if flat else tx


def init_actor_critic(key, obs_example, action_size: int, config, *, actor_out_size, num_critics):
  """(networks, actor params, critic params, actor optimiser, critic optimiser) of an agent,
  with the learner options of ``config``; the same for SAC and DDPG."""
  opts = learner_options(config)
  networks = nets_lib.make_networks(
    config.obs,
    action_size,
    config,
    actor_out_size=actor_out_size,
    num_critics=num_critics,
    dtype=opts.compute_dtype,
    fused_critics=opts.fused_critics,
    conv_impl=opts.conv_impl,
  )
  k_actor, k_critic = jax.random.split(key)
  critic_params = networks.critic_init(k_critic, obs_example)
  actor_params = networks.actor_init(k_actor, obs_example)
  actor_tx = make_optimizer(config.learning_rate, config.max_grad_norm, opts.flat_optimizer)
  critic_tx = make_optimizer(config.critic_lr, config.max_grad_norm, opts.flat_optimizer)
  return networks, actor_params, critic_params, actor_tx, critic_tx


def copy_tree(tree):
  """A distinct copy: a target that aliases its online params would be donated twice."""
  return jax.tree.map(lambda x: jnp.array(x, copy=True), tree)


def polyak(target, online, tau: float):
  """``target <- (1 - tau) target + tau online``."""
  return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def apply_gradients(tx: optax.GradientTransformation, grads, opt_state, params):
  """One optimiser step; returns (new params, new optimiser state)."""
  updates, opt_state = tx.update(grads, opt_state, params)
  return optax.apply_updates(params, updates), opt_state


def prepare_batch(config, batch: Batch, keys, action_size: int) -> Batch:
  """Checks the batch contract and applies the DrQ shift to obs and next_obs (if ``augment``),
  with ``keys = (k_obs, k_next)``."""
  chex.assert_shape(batch.action, (batch.reward.shape[0], action_size))
  chex.assert_rank([batch.reward, batch.discount, batch.weight], 1)
  if not config.augment:
    return batch
  k_obs, k_next = keys
  return batch._replace(
    obs=augment.augment_obs(k_obs, batch.obs, config.obs),
    next_obs=augment.augment_obs(k_next, batch.next_obs, config.obs),
  )


def concat_obs(a, b):
  """Two observation batches as one (leading axis), leaf by leaf."""
  return jax.tree.map(lambda x, y: jnp.concatenate([x, y], axis=0), a, b)


def weighted_mean(values: jax.Array, weight: jax.Array) -> jax.Array:
  """``sum(values * weight) / max(sum(weight), 1)``: the critic losses' mask of truncated rows."""
  return (values * weight).sum() / jnp.maximum(weight.sum(), 1.0)


def with_options(config, **options):
  """``config.replace(**options)`` for learner options (keys of ``LearnerOptions``) only."""
  unknown = set(options) - set(LearnerOptions._fields)
  if unknown:
    raise ValueError(f"unknown learner options {sorted(unknown)}; valid: {LearnerOptions._fields}")
  return config.replace(**options)
