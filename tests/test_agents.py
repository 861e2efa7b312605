"""SAC / DDPG losses against numpy recomputations, Polyak averaging, temperature direction."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsdrl import agent_lib, ddpg, networks, sac
from rsdrl.config import Config
from rsdrl.replay import Batch

B, S = 6, 16
CONFIG = Config(
  algo="sac",
  obs="sensor",
  hidden_sizes=(8,),
  sensor_features=4,
  discount=0.9,
  tau=0.1,
  init_alpha=0.3,
  learning_rate=1e-2,
)


def make_batch(key=jax.random.PRNGKey(0)):
  k = jax.random.split(key, 4)
  return Batch(
    obs=jax.random.normal(k[0], (B, S)),
    action=jax.random.uniform(k[1], (B, 2), minval=-1, maxval=1),
    reward=jax.random.normal(k[2], (B,)),
    discount=jnp.asarray([1, 0, 1, 1, 0, 1], jnp.float32),
    next_obs=jax.random.normal(k[3], (B, S)),
    weight=jnp.asarray([1, 1, 0, 1, 1, 0], jnp.float32),
  )


def np_tanh_gaussian_log_prob(params, raw):
  """log N(raw; loc, softplus(s) + 1e-3) - log(1 - tanh(raw)^2), summed over actions."""
  params, raw = np.asarray(params, np.float64), np.asarray(raw, np.float64)
  loc, s = np.split(params, 2, axis=-1)
  scale = np.log1p(np.exp(s)) + 1e-3
  gauss = -0.5 * ((raw - loc) / scale) ** 2 - np.log(scale) - 0.5 * np.log(2 * np.pi)
  return (gauss - np.log(1 - np.tanh(raw) ** 2)).sum(-1)


@pytest.fixture(scope="module")
def sac_state():
  state = sac.init(jax.random.PRNGKey(1), jnp.zeros((1, S)), 2, CONFIG)
  # Make the target critic differ from the online one so the test tells them apart.
  return state.replace(
    target_critic_params=jax.tree.map(lambda x: x * 0.5, state.target_critic_params)
  )


def test_sac_critic_loss_matches_numpy(sac_state):
  state, batch, key = sac_state, make_batch(), jax.random.PRNGKey(7)
  loss, _ = jax.jit(sac.critic_loss)(state.critic_params, state, batch, key)
  nets = state.networks
  params = nets.actor_apply(state.actor_params, state.critic_params, batch.next_obs)
  raw = networks.tanh_gaussian(2).sample_no_postprocessing(params, key)
  next_a = np.tanh(np.asarray(raw))
  logp = np_tanh_gaussian_log_prob(params, raw)
  next_q = np.asarray(nets.critic_apply(state.target_critic_params, batch.next_obs, next_a)).min(-1)
  y = np.asarray(batch.reward) + 0.9 * np.asarray(batch.discount) * (next_q - 0.3 * logp)
  q = np.asarray(nets.critic_apply(state.critic_params, batch.obs, batch.action))
  w = np.asarray(batch.weight)
  expected = 0.5 * (((q - y[:, None]) ** 2).sum(-1) * w).sum() / w.sum()
  np.testing.assert_allclose(loss, expected, rtol=1e-4)


def test_sac_critic_loss_ignores_truncated_rows_and_terminal_next_obs(sac_state):
  batch, key = make_batch(), jax.random.PRNGKey(7)
  critic_loss = jax.jit(sac.critic_loss)
  loss, _ = critic_loss(sac_state.critic_params, sac_state, batch, key)
  # Garbage in masked rows (weight 0) and in the next obs of terminated rows changes nothing.
  bad = 1e3 * jnp.ones((B, S))
  next_obs = jnp.where(((batch.discount == 0) | (batch.weight == 0))[:, None], bad, batch.next_obs)
  obs = jnp.where((batch.weight == 0)[:, None], bad, batch.obs)
  loss2, _ = critic_loss(
    sac_state.critic_params, sac_state, batch._replace(obs=obs, next_obs=next_obs), key
  )
  np.testing.assert_allclose(loss, loss2, rtol=1e-5)


def test_sac_actor_loss_matches_numpy(sac_state):
  state, batch, key = sac_state, make_batch(), jax.random.PRNGKey(3)
  loss, log_prob = jax.jit(sac.actor_loss)(
    state.actor_params, state.critic_params, state, batch, key
  )
  params = state.networks.actor_apply(state.actor_params, state.critic_params, batch.obs)
  raw = networks.tanh_gaussian(2).sample_no_postprocessing(params, key)
  logp = np_tanh_gaussian_log_prob(params, raw)
  q = np.asarray(state.networks.critic_apply(state.critic_params, batch.obs, np.tanh(raw))).min(-1)
  np.testing.assert_allclose(log_prob, logp, rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(loss, (0.3 * logp - q).mean(), rtol=1e-4)


def test_polyak_update_numerically(sac_state):
  new, _ = jax.jit(sac.update)(sac_state, make_batch(), jax.random.PRNGKey(0))
  expected = jax.tree.map(
    lambda t, o: 0.9 * t + 0.1 * o, sac_state.target_critic_params, new.critic_params
  )
  jax.tree.map(
    lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7),
    new.target_critic_params,
    expected,
  )
  assert int(new.step) == 1
  # The online critic moved and the actor moved.
  assert not np.allclose(
    jax.tree.leaves(new.critic_params)[0], jax.tree.leaves(sac_state.critic_params)[0]
  )
  assert not np.allclose(
    jax.tree.leaves(new.actor_params)[-1], jax.tree.leaves(sac_state.actor_params)[-1]
  )


@pytest.mark.parametrize("target_entropy,direction", [(50.0, 1), (-50.0, -1)])
def test_temperature_moves_toward_target_entropy(target_entropy, direction):
  # Entropy below the target -> alpha increases; above -> decreases.
  state = sac.init(
    jax.random.PRNGKey(1), jnp.zeros((1, S)), 2, CONFIG.replace(target_entropy=target_entropy)
  )
  new, metrics = jax.jit(sac.update)(state, make_batch(), jax.random.PRNGKey(0))
  assert np.sign(float(metrics["train/alpha"]) - 0.3) == direction
  assert np.sign(float(jnp.exp(new.log_alpha)) - 0.3) == direction
  assert set(metrics) >= {"loss/critic", "loss/actor", "loss/alpha", "train/alpha", "train/entropy"}


def test_alpha_loss_value_and_fixed_alpha():
  log_prob = jnp.asarray([-1.0, 0.5])
  np.testing.assert_allclose(
    sac.alpha_loss(jnp.log(0.5), log_prob, -2.0), -np.log(0.5) * np.mean([-3.0, -1.5])
  )
  state = sac.init(jax.random.PRNGKey(1), jnp.zeros((1, S)), 2, CONFIG.replace(learn_alpha=False))
  new, _ = jax.jit(sac.update)(state, make_batch(), jax.random.PRNGKey(0))
  np.testing.assert_allclose(jnp.exp(new.log_alpha), 0.3, rtol=1e-6)


def test_sac_act_bounds_and_determinism(sac_state):
  obs = 10 * jax.random.normal(jax.random.PRNGKey(0), (64, S))
  a = sac.act(sac_state, obs, jax.random.PRNGKey(1), deterministic=False)
  assert a.shape == (64, 2) and np.all(np.abs(a) <= 1)
  d1 = sac.act(sac_state, obs, jax.random.PRNGKey(1), deterministic=True)
  d2 = sac.act(sac_state, obs, jax.random.PRNGKey(2), deterministic=True)
  np.testing.assert_array_equal(d1, d2)
  params = sac_state.networks.actor_apply(sac_state.actor_params, sac_state.critic_params, obs)
  np.testing.assert_allclose(d1, np.tanh(np.asarray(params)[:, :2]), rtol=1e-5)


@pytest.fixture(scope="module")
def ddpg_state():
  state = ddpg.init(jax.random.PRNGKey(1), jnp.zeros((1, S)), 2, CONFIG.replace(algo="ddpg"))
  return state.replace(
    target_critic_params=jax.tree.map(lambda x: x * 0.5, state.target_critic_params),
    target_actor_params=jax.tree.map(lambda x: -x, state.target_actor_params),
  )


def test_ddpg_losses_match_numpy(ddpg_state):
  state, batch = ddpg_state, make_batch()
  nets = state.networks
  loss, _ = jax.jit(ddpg.critic_loss)(state.critic_params, state, batch)
  next_a = np.tanh(np.asarray(nets.actor_apply(state.target_actor_params, None, batch.next_obs)))
  next_q = np.asarray(nets.critic_apply(state.target_critic_params, batch.next_obs, next_a))[:, 0]
  y = np.asarray(batch.reward) + 0.9 * np.asarray(batch.discount) * next_q
  q = np.asarray(nets.critic_apply(state.critic_params, batch.obs, batch.action))[:, 0]
  w = np.asarray(batch.weight)
  np.testing.assert_allclose(loss, 0.5 * (((q - y) ** 2) * w).sum() / w.sum(), rtol=1e-4)
  a = np.tanh(np.asarray(nets.actor_apply(state.actor_params, None, batch.obs)))
  expected_actor = -np.asarray(nets.critic_apply(state.critic_params, batch.obs, a))[:, 0].mean()
  np.testing.assert_allclose(
    jax.jit(ddpg.actor_loss)(state.actor_params, state.critic_params, state, batch),
    expected_actor,
    rtol=1e-5,
  )


def test_ddpg_update_polyak_and_noise(ddpg_state):
  new, metrics = jax.jit(ddpg.update)(ddpg_state, make_batch(), jax.random.PRNGKey(0))
  for old_t, online, got in [
    (ddpg_state.target_critic_params, new.critic_params, new.target_critic_params),
    (ddpg_state.target_actor_params, new.actor_params, new.target_actor_params),
  ]:
    jax.tree.map(
      lambda t, o, g: np.testing.assert_allclose(g, 0.9 * t + 0.1 * o, rtol=1e-6, atol=1e-7),
      old_t,
      online,
      got,
    )
  assert set(metrics) >= {"loss/critic", "loss/actor"}
  obs = jax.random.normal(jax.random.PRNGKey(0), (4096, S))
  mu = ddpg.act(new, obs, jax.random.PRNGKey(1), deterministic=True)
  a = ddpg.act(new, obs, jax.random.PRNGKey(1), deterministic=False)
  assert np.all(np.abs(a) <= 1)
  inside = np.abs(np.asarray(mu)) < 0.5  # away from the clip, the noise is N(0, 0.1^2)
  np.testing.assert_allclose(np.std(np.asarray(a - mu)[inside]), 0.1, rtol=0.1)


# ---------------------------------------------------------------------------------------------
# Learner options (rsdrl.agent_lib.LearnerOptions): each is checked against the original path.


def _assert_trees_close(a, b, rtol=1e-5, atol=1e-6):
  jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=rtol, atol=atol), a, b)


def _stacked_state(state, agent, config, num_critics):
  """``state`` with its critics mapped onto the fused layout (optimiser state re-initialised:
  it is all zeros before the first step in both layouts)."""
  fused = agent.init(jax.random.PRNGKey(1), jnp.zeros((1, S)), 2, config)
  stack = lambda p: networks.stack_critic_params(p, num_critics)  # noqa: E731
  cp = stack(state.critic_params)
  kw = dict(
    actor_params=state.actor_params,
    critic_params=cp,
    target_critic_params=stack(state.target_critic_params),
    critic_opt_state=fused.critic_tx.init(cp),
  )
  if hasattr(state, "target_actor_params"):
    kw["target_actor_params"] = state.target_actor_params
  return fused.replace(**kw)


@pytest.mark.parametrize("algo", ["sac", "ddpg"])
def test_fused_critics_update_matches_per_critic_update(algo, sac_state, ddpg_state):
  agent, state = (sac, sac_state) if algo == "sac" else (ddpg, ddpg_state)
  config = agent_lib.with_options(state.config, fused_critics=True)
  n = 2 if algo == "sac" else 1
  fused = _stacked_state(state, agent, config, n)
  batch, key = make_batch(), jax.random.PRNGKey(4)
  new, m = jax.jit(agent.update)(state, batch, key)
  new_f, m_f = jax.jit(agent.update)(fused, batch, key)
  _assert_trees_close(networks.stack_critic_params(new.critic_params, n), new_f.critic_params)
  _assert_trees_close(new.actor_params, new_f.actor_params)
  _assert_trees_close(m, m_f)


@pytest.mark.parametrize("algo", ["sac", "ddpg"])
def test_flat_optimizer_updates_match_per_leaf_adam(algo):
  """optax.flatten: three updates with a gradient clip that binds give the per-leaf Adam's
  params (moments carried across steps; the clip's global norm summed in another order)."""
  agent = sac if algo == "sac" else ddpg
  base = CONFIG.replace(algo=algo, max_grad_norm=0.1)
  flat_cfg = agent_lib.with_options(base, flat_optimizer=True)
  init = lambda c: agent.init(jax.random.PRNGKey(1), jnp.zeros((1, S)), 2, c)
  states = {
    "leaf": init(base),
    "flat": init(flat_cfg),
    "no_clip": init(base.replace(max_grad_norm=0.0)),
  }
  n_leaf = len(jax.tree.leaves(states["leaf"].critic_opt_state))
  assert len(jax.tree.leaves(states["flat"].critic_opt_state)) < n_leaf  # one vector per moment
  update = jax.jit(agent.update)
  for i in range(3):
    batch, key = make_batch(jax.random.PRNGKey(10 + i)), jax.random.PRNGKey(20 + i)
    states = {k: update(s, batch, key)[0] for k, s in states.items()}
  for k in ("actor_params", "critic_params"):
    _assert_trees_close(getattr(states["leaf"], k), getattr(states["flat"], k))
  # The clip binds here: without it the critic params come out elsewhere.
  diff = jax.tree.map(
    lambda a, b: float(jnp.max(jnp.abs(a - b))),
    states["leaf"].critic_params,
    states["no_clip"].critic_params,
  )
  assert max(jax.tree.leaves(diff)) > 1e-4


def test_default_options_are_the_original_path(sac_state):
  assert agent_lib.learner_options(CONFIG) == agent_lib.LearnerOptions()
  assert agent_lib.learner_options(CONFIG).compute_dtype == "float32"
  assert not sac_state.networks.fused_critics
  with pytest.raises(ValueError, match="compute_dtype"):
    agent_lib.learner_options(agent_lib.with_options(CONFIG, compute_dtype="float16"))


@pytest.mark.parametrize("concat", [False, True])
def test_sac_reuse_critic_features_is_the_joint_step(sac_state, concat):
  """With reuse the critic step is unchanged and the actor step is J_pi's gradient against the
  critics *before* this step's update (the reused features are exactly theirs)."""
  config = agent_lib.with_options(CONFIG, reuse_critic_features=True, concat_actor_obs=concat)
  state = sac_state.replace(config=config)
  batch, key = make_batch(), jax.random.PRNGKey(4)
  new, m = jax.jit(sac.update)(state, batch, key)
  ref, m_ref = jax.jit(sac.update)(sac_state, batch, key)
  _assert_trees_close(new.critic_params, ref.critic_params)
  _, _, _, k_actor = jax.random.split(key, 4)
  grads, _ = jax.grad(sac.actor_loss, has_aux=True)(
    sac_state.actor_params, sac_state.critic_params, sac_state, batch, k_actor
  )
  expected, _ = agent_lib.apply_gradients(
    sac_state.actor_tx, grads, sac_state.actor_opt_state, sac_state.actor_params
  )
  _assert_trees_close(new.actor_params, expected)
  np.testing.assert_allclose(m["loss/critic"], m_ref["loss/critic"], rtol=1e-5)
  np.testing.assert_allclose(m["loss/alpha"], m_ref["loss/alpha"], rtol=1e-5)


def test_ddpg_reuse_critic_features_is_the_joint_step(ddpg_state):
  config = agent_lib.with_options(ddpg_state.config, reuse_critic_features=True)
  batch = make_batch()
  new, _ = jax.jit(ddpg.update)(ddpg_state.replace(config=config), batch, jax.random.PRNGKey(4))
  ref, _ = jax.jit(ddpg.update)(ddpg_state, batch, jax.random.PRNGKey(4))
  _assert_trees_close(new.critic_params, ref.critic_params)
  grads = jax.grad(ddpg.actor_loss)(
    ddpg_state.actor_params, ddpg_state.critic_params, ddpg_state, batch
  )
  expected, _ = agent_lib.apply_gradients(
    ddpg_state.actor_tx, grads, ddpg_state.actor_opt_state, ddpg_state.actor_params
  )
  _assert_trees_close(new.actor_params, expected)


def test_all_options_together_run_finite_in_bf16():
  config = agent_lib.with_options(
    CONFIG,
    compute_dtype="bfloat16",
    fused_critics=True,
    reuse_critic_features=True,
    concat_actor_obs=True,
  )
  state = sac.init(jax.random.PRNGKey(1), jnp.zeros((1, S)), 2, config)
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(state.critic_params))
  new, m = jax.jit(sac.update)(state, make_batch(), jax.random.PRNGKey(0))
  assert all(np.isfinite(float(v)) for v in m.values())
  floats = [
    x for x in jax.tree.leaves(new.critic_opt_state) if jnp.issubdtype(x.dtype, jnp.floating)
  ]
  assert floats and all(x.dtype == jnp.float32 for x in floats)


def test_keys_added_later_keep_old_fingerprints():
  """A run checkpointed before `flat_optimizer` existed resumes: at its default the key is left
  out of the fingerprint (the hash is the one the older code computed); set, it counts."""
  import hashlib
  import json

  from rsdrl import config as config_lib

  d = {k: v for k, v in CONFIG.to_dict().items() if k not in config_lib.RESUMABLE_KEYS}
  for key in ("flat_optimizer", "conv_impl"):
    del d[key]
  old = hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]
  assert CONFIG.fingerprint() == old
  assert CONFIG.replace(flat_optimizer=True).fingerprint() != old
  assert CONFIG.replace(conv_impl="patches").fingerprint() != old
