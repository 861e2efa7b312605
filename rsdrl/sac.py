"""Soft Actor-Critic (Haarnoja et al. 2018b) as in the paper's Alg. 1, as pure functions.

* Critic: twin soft Q-functions trained on the soft Bellman residual, Eq. (JQ) with the target
  of Eq. (hat Q) / Alg. 1: ``y = r + gamma * d * (min_i Q_target_i(s', a') - alpha log pi(a'|s'))``
  with ``a' ~ pi(.|s')`` freshly sampled. ``d = 0`` for terminated transitions (no bootstrap).
* Truncated transitions (time limit) are masked out of the critic loss (weight 0). The replay
  stores each observation once and the env auto-resets, so the true final observation of a
  truncated episode is never stored: row t+1 holds the next episode's first obs. Bootstrapping
  from it would be wrong and treating the row as terminal would bias Q downwards near the time
  limit; dropping those rows (1 in ``episode_length``) is unbiased.
* Actor: reparameterised objective Eq. (J_pi) / Alg. 1, ``E[alpha log pi(a~|s) - min_i Q_i(s, a~)]``
  with a tanh-squashed Gaussian (brax ``NormalTanhDistribution``). Truncated rows keep their
  (valid) ``s`` and are used here.
* Temperature: ``J(alpha) = E[-log alpha * (log pi(a~|s) + H_target)]`` with ``H_target = -|A|``
  (Haarnoja et al. 2018b Eq. 18); entropy below target -> alpha grows. Or fixed alpha.
* Targets: Polyak averaging ``phi_target <- (1 - tau) phi_target + tau phi`` (Alg. 1, rho = 1 - tau).

Update order per gradient step: critics, then actor (against the updated critics), then alpha.
With ``reuse_critic_features`` (``rsdrl.agent_lib.LearnerOptions``) the actor is instead taken
against the critics before this step's update, as brax's SAC does, in one joint gradient
computation: then ``Q_i(s, a~)`` reads the encoder features of ``s`` that the critic loss
computed, under stop_gradient (``J_pi`` needs gradients w.r.t. ``a~`` only), which is exact for
that order. Shared plumbing (optimisers, Polyak, batch checks) is in ``rsdrl.agent_lib``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rsdrl import agent_lib
from rsdrl import networks as nets_lib
from rsdrl.agent_lib import polyak
from rsdrl.replay import Batch


@struct.dataclass
class SACState:
  actor_params: Any
  critic_params: Any
  target_critic_params: Any
  actor_opt_state: Any
  critic_opt_state: Any
  log_alpha: jax.Array  # ()
  alpha_opt_state: Any
  step: jax.Array  # () int32, gradient steps taken
  # Static parts (not leaves): the network functions, optimisers and config.
  networks: nets_lib.Networks = struct.field(pytree_node=False)
  actor_tx: Any = struct.field(pytree_node=False)
  critic_tx: Any = struct.field(pytree_node=False)
  alpha_tx: Any = struct.field(pytree_node=False)
  config: Any = struct.field(pytree_node=False)
  action_size: int = struct.field(pytree_node=False)


def init(key: jax.Array, obs_example, action_size: int, config) -> SACState:
  """``obs_example``: a batch of observations (leading axis), e.g. the vectorised reset obs."""
  networks, actor_params, critic_params, actor_tx, critic_tx = agent_lib.init_actor_critic(
    key, obs_example, action_size, config, actor_out_size=2 * action_size, num_critics=2
  )
  alpha_tx = optax.adam(config.alpha_lr)
  log_alpha = jnp.asarray(jnp.log(config.init_alpha), jnp.float32)
  return SACState(
    actor_params=actor_params,
    critic_params=critic_params,
    target_critic_params=agent_lib.copy_tree(critic_params),
    actor_opt_state=actor_tx.init(actor_params),
    critic_opt_state=critic_tx.init(critic_params),
    log_alpha=log_alpha,
    alpha_opt_state=alpha_tx.init(log_alpha),
    step=jnp.zeros((), jnp.int32),
    networks=networks,
    actor_tx=actor_tx,
    critic_tx=critic_tx,
    alpha_tx=alpha_tx,
    config=config,
    action_size=action_size,
  )


def target_entropy(state: SACState) -> float:
  te = state.config.target_entropy
  return -float(state.action_size) if te is None else float(te)


def act(state: SACState, obs, key: jax.Array, deterministic: bool = False) -> jax.Array:
  """Actions in [-1, 1] for a batch of observations; ``deterministic`` takes tanh(mean)."""
  dist = nets_lib.tanh_gaussian(state.action_size)
  params = state.networks.actor_apply(state.actor_params, state.critic_params, obs)
  if deterministic:
    return dist.mode(params)
  return dist.sample(params, key)


def _sample_from(state: SACState, dist_params, key):
  """(a~ = tanh(u), log pi(a~|s)) with u ~ N(loc, scale), reparameterised."""
  dist = nets_lib.tanh_gaussian(state.action_size)
  raw = dist.sample_no_postprocessing(dist_params, key)
  return dist.postprocess(raw), dist.log_prob(dist_params, raw)


def _sample_with_log_prob(state, actor_params, critic_params, obs, key):
  return _sample_from(state, state.networks.actor_apply(actor_params, critic_params, obs), key)


def _target(state: SACState, batch: Batch, next_action, next_log_prob):
  """Eq. (hat Q): r + gamma d (min_i Q_target_i(s', a') - alpha log pi(a'|s')), no gradient."""
  alpha = jnp.exp(state.log_alpha)
  next_q = state.networks.critic_apply(state.target_critic_params, batch.next_obs, next_action)
  target = batch.reward + state.config.discount * batch.discount * (
    next_q.min(-1) - alpha * next_log_prob
  )
  return jax.lax.stop_gradient(target)


def _bellman_loss(q, target, batch: Batch):
  """0.5 * sum_i mean_w (Q_i - y)^2 and its metrics; q: (B, n)."""
  loss = 0.5 * agent_lib.weighted_mean(jnp.square(q - target[:, None]).sum(-1), batch.weight)
  return loss, {"train/q_mean": q.mean(), "train/target_q": target.mean()}


def critic_loss(critic_params, state: SACState, batch: Batch, key: jax.Array):
  """Eq. (JQ): 0.5 * sum_i mean_w (Q_i(s, a) - y)^2, weights ``batch.weight`` (0 = truncated)."""
  next_action, next_log_prob = _sample_with_log_prob(
    state, state.actor_params, state.critic_params, batch.next_obs, key
  )
  target = _target(state, batch, next_action, next_log_prob)
  q = state.networks.critic_apply(critic_params, batch.obs, batch.action)  # (B, 2)
  return _bellman_loss(q, target, batch)


def actor_loss(actor_params, critic_params, state: SACState, batch: Batch, key: jax.Array):
  """Eq. (J_pi): mean(alpha log pi(a~|s) - min_i Q_i(s, a~)), a~ reparameterised."""
  alpha = jnp.exp(state.log_alpha)
  action, log_prob = _sample_with_log_prob(state, actor_params, critic_params, batch.obs, key)
  q = state.networks.critic_apply(critic_params, batch.obs, action).min(-1)
  return (alpha * log_prob - q).mean(), log_prob


def alpha_loss(log_alpha, log_prob, target_ent):
  """Haarnoja et al. 2018b Eq. 18: mean(-log alpha * (log pi + H_target))."""
  return (-log_alpha * jax.lax.stop_gradient(log_prob + target_ent)).mean()


def _actor_outputs(state: SACState, actor_params, critic_params, batch: Batch, concat: bool):
  """Actor distribution params on (obs, next_obs): two passes, or one on the concatenation
  (same params; the next_obs half is only read under stop_gradient by the callers)."""
  apply = state.networks.actor_apply
  if not concat:
    return (
      apply(actor_params, critic_params, batch.obs),
      apply(actor_params, critic_params, batch.next_obs),
    )
  both = apply(actor_params, critic_params, agent_lib.concat_obs(batch.obs, batch.next_obs))
  b = batch.reward.shape[0]
  return both[:b], both[b:]


def joint_loss(params, state: SACState, batch: Batch, k_critic, k_actor, concat: bool = False):
  """J_Q(critic) + J_pi(actor) against the critics before this step's update, in one pass.

  The two terms share no gradient path (the target and the actor's Q are read under
  stop_gradient), so the gradient w.r.t. each set of params is that of its own loss. The actor's
  ``Q_i(s, a~)`` reuses the critic encoders' features of ``s`` from the critic term."""
  actor_params, critic_params = params
  nets = state.networks
  alpha = jnp.exp(state.log_alpha)
  # With a shared encoder the actor reads the (pre-update) critic encoder, as in update().
  out_obs, out_next = _actor_outputs(
    state, actor_params, jax.lax.stop_gradient(critic_params), batch, concat
  )
  next_action, next_log_prob = _sample_from(state, jax.lax.stop_gradient(out_next), k_critic)
  target = _target(state, batch, next_action, next_log_prob)
  feats = nets.critic_features(critic_params, batch.obs)  # (n_enc, B, F)
  q = nets.critic_heads(critic_params, feats, batch.action)
  c_loss, c_aux = _bellman_loss(q, target, batch)
  action, log_prob = _sample_from(state, out_obs, k_actor)
  frozen = jax.lax.stop_gradient((critic_params, feats))
  q_pi = nets.critic_heads(frozen[0], frozen[1], action).min(-1)
  a_loss = (alpha * log_prob - q_pi).mean()
  return c_loss + a_loss, (c_loss, a_loss, log_prob, c_aux)


def _alpha_step(state: SACState, log_prob):
  al_loss, al_grad = jax.value_and_grad(alpha_loss)(
    state.log_alpha, log_prob, target_entropy(state)
  )
  if state.config.learn_alpha:
    log_alpha, alpha_opt_state = agent_lib.apply_gradients(
      state.alpha_tx, al_grad, state.alpha_opt_state, state.log_alpha
    )
  else:
    alpha_opt_state, log_alpha = state.alpha_opt_state, state.log_alpha
  return al_loss, log_alpha, alpha_opt_state


def update(state: SACState, batch: Batch, key: jax.Array):
  """One gradient step of Alg. 1 on ``batch``; returns (new state, metrics)."""
  cfg = state.config
  opts = agent_lib.learner_options(cfg)
  k_aug1, k_aug2, k_critic, k_actor = jax.random.split(key, 4)
  batch = agent_lib.prepare_batch(cfg, batch, (k_aug1, k_aug2), state.action_size)

  if opts.reuse_critic_features:
    grads, (c_loss, a_loss, log_prob, c_aux) = jax.grad(joint_loss, has_aux=True)(
      (state.actor_params, state.critic_params),
      state,
      batch,
      k_critic,
      k_actor,
      opts.concat_actor_obs,
    )
    a_grads, c_grads = grads
    critic_params, critic_opt_state = agent_lib.apply_gradients(
      state.critic_tx, c_grads, state.critic_opt_state, state.critic_params
    )
  else:
    (c_loss, c_aux), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
      state.critic_params, state, batch, k_critic
    )
    critic_params, critic_opt_state = agent_lib.apply_gradients(
      state.critic_tx, c_grads, state.critic_opt_state, state.critic_params
    )
    (a_loss, log_prob), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
      state.actor_params, critic_params, state, batch, k_actor
    )
  actor_params, actor_opt_state = agent_lib.apply_gradients(
    state.actor_tx, a_grads, state.actor_opt_state, state.actor_params
  )
  al_loss, log_alpha, alpha_opt_state = _alpha_step(state, log_prob)

  new_state = state.replace(
    actor_params=actor_params,
    critic_params=critic_params,
    target_critic_params=polyak(state.target_critic_params, critic_params, cfg.tau),
    actor_opt_state=actor_opt_state,
    critic_opt_state=critic_opt_state,
    log_alpha=log_alpha,
    alpha_opt_state=alpha_opt_state,
    step=state.step + 1,
  )
  metrics = {
    "loss/critic": c_loss,
    "loss/actor": a_loss,
    "loss/alpha": al_loss,
    "train/alpha": jnp.exp(log_alpha),
    "train/entropy": -log_prob.mean(),
    **c_aux,
  }
  return new_state, metrics
