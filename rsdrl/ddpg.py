"""DDPG (Lillicrap et al. 2016), the paper's baseline, with the same encoders and loop as SAC.

* Critic: ``L = 0.5 * mean_w (Q(s, a) - y)^2`` with ``y = r + gamma * d * Q_target(s', mu_target(s'))``;
  ``d = 0`` for terminated rows; truncated rows are masked out (weight 0) for the reason given
  in ``rsdrl.sac`` (their final observation is not in the buffer).
* Actor: deterministic ``mu(s) = tanh(MLP(features))``, loss ``-mean Q(s, mu(s))``.
* Exploration: ``clip(mu(s) + N(0, exploration_noise^2), -1, 1)``.
* Targets for actor and critic by Polyak averaging with ``tau``.

Update order: critic, then actor against the updated critic; with ``reuse_critic_features``
both from one joint gradient against the pre-update critic, whose encoder features of ``s``
the actor's ``Q(s, mu(s))`` reuses under stop_gradient (see ``rsdrl.sac``). The plumbing is
``rsdrl.agent_lib``'s, shared with SAC.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from rsdrl import agent_lib
from rsdrl import networks as nets_lib
from rsdrl.agent_lib import polyak
from rsdrl.replay import Batch


@struct.dataclass
class DDPGState:
  actor_params: Any
  critic_params: Any
  target_actor_params: Any
  target_critic_params: Any
  actor_opt_state: Any
  critic_opt_state: Any
  step: jax.Array  # () int32
  networks: nets_lib.Networks = struct.field(pytree_node=False)
  actor_tx: Any = struct.field(pytree_node=False)
  critic_tx: Any = struct.field(pytree_node=False)
  config: Any = struct.field(pytree_node=False)
  action_size: int = struct.field(pytree_node=False)


def init(key: jax.Array, obs_example, action_size: int, config) -> DDPGState:
  networks, actor_params, critic_params, actor_tx, critic_tx = agent_lib.init_actor_critic(
    key, obs_example, action_size, config, actor_out_size=action_size, num_critics=1
  )
  return DDPGState(
    actor_params=actor_params,
    critic_params=critic_params,
    target_actor_params=agent_lib.copy_tree(actor_params),
    target_critic_params=agent_lib.copy_tree(critic_params),
    actor_opt_state=actor_tx.init(actor_params),
    critic_opt_state=critic_tx.init(critic_params),
    step=jnp.zeros((), jnp.int32),
    networks=networks,
    actor_tx=actor_tx,
    critic_tx=critic_tx,
    config=config,
    action_size=action_size,
  )


def _mu(state, actor_params, critic_params, obs):
  return jnp.tanh(state.networks.actor_apply(actor_params, critic_params, obs))


def act(state: DDPGState, obs, key: jax.Array, deterministic: bool = False) -> jax.Array:
  mu = _mu(state, state.actor_params, state.critic_params, obs)
  if deterministic:
    return mu
  noise = state.config.exploration_noise * jax.random.normal(key, mu.shape)
  return jnp.clip(mu + noise, -1.0, 1.0)


def _target(state: DDPGState, batch: Batch):
  next_action = _mu(state, state.target_actor_params, state.target_critic_params, batch.next_obs)
  next_q = state.networks.critic_apply(state.target_critic_params, batch.next_obs, next_action)
  return jax.lax.stop_gradient(
    batch.reward + state.config.discount * batch.discount * next_q[..., 0]
  )


def _bellman_loss(q, target, batch: Batch):
  loss = 0.5 * agent_lib.weighted_mean(jnp.square(q - target), batch.weight)
  return loss, {"train/q_mean": q.mean(), "train/target_q": target.mean()}


def critic_loss(critic_params, state: DDPGState, batch: Batch):
  q = state.networks.critic_apply(critic_params, batch.obs, batch.action)[..., 0]
  return _bellman_loss(q, _target(state, batch), batch)


def actor_loss(actor_params, critic_params, state: DDPGState, batch: Batch):
  action = _mu(state, actor_params, critic_params, batch.obs)
  return -state.networks.critic_apply(critic_params, batch.obs, action)[..., 0].mean()


def joint_loss(params, state: DDPGState, batch: Batch):
  """Critic loss + actor loss against the pre-update critic, its features of ``s`` reused."""
  actor_params, critic_params = params
  nets = state.networks
  feats = nets.critic_features(critic_params, batch.obs)
  q = nets.critic_heads(critic_params, feats, batch.action)[..., 0]
  c_loss, c_aux = _bellman_loss(q, _target(state, batch), batch)
  frozen_params, frozen_feats = jax.lax.stop_gradient((critic_params, feats))
  action = _mu(state, actor_params, frozen_params, batch.obs)
  a_loss = -nets.critic_heads(frozen_params, frozen_feats, action)[..., 0].mean()
  return c_loss + a_loss, (c_loss, a_loss, c_aux)


def update(state: DDPGState, batch: Batch, key: jax.Array):
  cfg = state.config
  opts = agent_lib.learner_options(cfg)
  batch = agent_lib.prepare_batch(cfg, batch, jax.random.split(key), state.action_size)
  if opts.reuse_critic_features:
    (a_grads, c_grads), (c_loss, a_loss, c_aux) = jax.grad(joint_loss, has_aux=True)(
      (state.actor_params, state.critic_params), state, batch
    )
    critic_params, critic_opt_state = agent_lib.apply_gradients(
      state.critic_tx, c_grads, state.critic_opt_state, state.critic_params
    )
  else:
    (c_loss, c_aux), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
      state.critic_params, state, batch
    )
    critic_params, critic_opt_state = agent_lib.apply_gradients(
      state.critic_tx, c_grads, state.critic_opt_state, state.critic_params
    )
    a_loss, a_grads = jax.value_and_grad(actor_loss)(
      state.actor_params, critic_params, state, batch
    )
  actor_params, actor_opt_state = agent_lib.apply_gradients(
    state.actor_tx, a_grads, state.actor_opt_state, state.actor_params
  )
  new_state = state.replace(
    actor_params=actor_params,
    critic_params=critic_params,
    target_actor_params=polyak(state.target_actor_params, actor_params, cfg.tau),
    target_critic_params=polyak(state.target_critic_params, critic_params, cfg.tau),
    actor_opt_state=actor_opt_state,
    critic_opt_state=critic_opt_state,
    step=state.step + 1,
  )
  return new_state, {"loss/critic": c_loss, "loss/actor": a_loss, **c_aux}
