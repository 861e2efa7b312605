"""CarTrack in the brax ecosystem: brax's own PPO and SAC trainers, its registry, its metric
convention (per-step increments that brax sums over an episode), and `envs.brax_compat`.

The trainer tests call brax exactly as a user would, with nothing patched: `import envs`
alone must make them work (see envs/brax_compat.py). Budgets are the smallest that run one
training epoch (and, for SAC, one evaluation by brax's evaluator); the MJX step compiled into
each training epoch and into the evaluator is most of their time on a CPU.
"""

import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import brax_compat
from envs.control import lane_keeping_action

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---- metric convention -------------------------------------------------------------------
def _rollout(num_envs=6, num_steps=70):
  """One episode per env of the bare env (a mix of goals, lane departures and time limits),
  then the same actions replayed under `envs.AutoReset`."""
  env = envs.load(
    "CarTrack",
    config_overrides={"obs": "sensor", "route_min": 6.0, "route_max": 9.0, "episode_length": 60},
  )
  auto = envs.wrap_for_training(env)
  # 0: lane keeping (goal), 1: full left lock (lane departure), 2: no throttle (time limit).
  mode = jnp.arange(num_envs) % 3

  def policy(obs):
    keep = jax.vmap(lane_keeping_action)(obs)
    coast = keep.at[:, 0].set(-1.0)
    left = jnp.broadcast_to(jnp.array([0.0, 1.0]), keep.shape)
    pick = lambda a, b: jnp.where((mode == 1)[:, None], a, b)
    return pick(left, jnp.where((mode == 2)[:, None], coast, keep))

  @jax.jit
  def run(key):
    keys = jax.random.split(key, num_envs)

    def bare_step(carry, _):
      state, alive = carry
      action = policy(state.obs)
      nxt = jax.vmap(env.step)(state, action)
      record = {
        "alive": alive,
        "action": action,
        "reward": nxt.reward,
        "lateral": nxt.obs[:, 3],
        "done": nxt.done,
        "truncation": nxt.info["truncation"],
        "metrics": nxt.metrics,
        "info": {
          k: nxt.info[k]
          for k in ("episode_return", "distance", "lateral_sq_sum", "progress", "step_count")
        },
        "route_length": nxt.info["route_length"],
      }
      return (nxt, alive * (1.0 - nxt.done)), record

    _, bare = jax.lax.scan(
      bare_step, (jax.vmap(env.reset)(keys), jnp.ones(num_envs)), None, length=num_steps
    )

    def auto_step(carry, action):
      state, first_episode = carry
      nxt = jax.vmap(auto.step)(state, action)
      return (nxt, first_episode * (1.0 - nxt.done)), (first_episode, nxt.metrics)

    _, (auto_alive, auto_metrics) = jax.lax.scan(
      auto_step, (jax.vmap(auto.reset)(keys), jnp.ones(num_envs)), bare["action"]
    )
    return bare, auto_alive, auto_metrics

  return env, jax.device_get(run(jax.random.PRNGKey(0)))


@pytest.fixture(scope="module")
def rollout():
  return _rollout()


@pytest.mark.slow  # two MJX rollout programs to compile
def test_metrics_summed_over_an_episode_are_the_episode_values(rollout):
  _, (bare, auto_alive, auto_metrics) = rollout
  alive = bare["alive"]  # (T, B): 1 up to and including each env's done step
  assert np.all(alive[-1] == 0), "every env must finish its episode within the rollout"
  sums = {k: (v * alive).sum(0) for k, v in bare["metrics"].items()}
  assert set(sums) == set(envs.EPISODE_METRICS)
  last = alive.sum(0).astype(int) - 1  # each env's done step
  at_done = lambda x: x[last, np.arange(x.shape[1])]
  info = {k: at_done(v) for k, v in bare["info"].items()}

  # The running values in info, and the per-episode semantics they had before.
  np.testing.assert_allclose(sums["episode_return"], (bare["reward"] * alive).sum(0), rtol=1e-5)
  np.testing.assert_allclose(sums["episode_return"], info["episode_return"], rtol=1e-5)
  np.testing.assert_array_equal(sums["episode_length"], alive.sum(0))
  np.testing.assert_array_equal(sums["episode_length"], info["step_count"])
  np.testing.assert_allclose(sums["distance"], info["distance"], rtol=1e-5)
  rmse = np.sqrt((bare["lateral"] ** 2 * alive).sum(0) / alive.sum(0))
  np.testing.assert_allclose(sums["lateral_rmse"], rmse, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(
    sums["lateral_rmse"], np.sqrt(info["lateral_sq_sum"] / info["step_count"]), rtol=1e-4
  )
  completion = np.clip(info["progress"] / at_done(bare["route_length"]), 0.0, 1.0)
  np.testing.assert_allclose(sums["route_completion"], completion, atol=1e-5)
  assert np.all((sums["route_completion"] >= 0) & (sums["route_completion"] <= 1 + 1e-6))

  # Outcome flags: 0 or 1 per episode, exactly one outcome per episode.
  for k in ("goal_reached", "collision", "lane_departure"):
    assert set(np.unique(sums[k])) <= {0.0, 1.0}, k
  outcomes = sums["goal_reached"] + sums["collision"] + sums["lane_departure"]
  np.testing.assert_array_equal(outcomes + at_done(bare["truncation"]), np.ones_like(outcomes))
  assert sums["goal_reached"].max() == 1 and sums["lane_departure"].max() == 1
  assert at_done(bare["truncation"]).max() == 1
  np.testing.assert_allclose(sums["route_completion"][sums["goal_reached"] == 1], 1.0, atol=1e-5)

  # Under AutoReset the done step still carries the ended step's increments: the first
  # episode's sums are the bare env's. (Two compiled programs: on a GPU their rounding differs
  # and a crash amplifies it; a lost done step would differ by a whole step's increment.)
  auto_sums = {k: (v * auto_alive).sum(0) for k, v in auto_metrics.items()}
  for k in envs.EPISODE_METRICS:
    np.testing.assert_allclose(auto_sums[k], sums[k], rtol=1e-3, atol=1e-3, err_msg=k)


def test_step_keeps_metric_keys_a_wrapper_added():
  env = envs.load("CarTrack", config_overrides={"obs": "sensor"})

  def reset_and_step(key):
    state = env.reset(key)
    state.metrics["reward"] = state.reward  # what brax's EvalWrapper does at reset
    return env.step(state, jnp.zeros(2))

  out = jax.eval_shape(reset_and_step, jax.random.PRNGKey(0))
  assert set(out.metrics) == set(envs.EPISODE_METRICS) | {"reward"}


# ---- brax's registry and trainers --------------------------------------------------------
@pytest.mark.parametrize("name, obstacles", [("rsdrl_CarTrack", 0), ("rsdrl_CarTrackObstacles", 3)])
def test_brax_registry_names(name, obstacles):
  from brax import envs as brax_envs

  env = brax_envs.get_environment(name, obs="sensor")
  assert isinstance(env, envs.CarTrack) and env.config.num_obstacles == obstacles
  state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))  # traced, not compiled
  assert state.obs.shape == (envs.SENSOR_SIZE,) and set(state.metrics) == set(envs.EPISODE_METRICS)


def _check_brax_eval_metrics(metrics, episode_length):
  m = {k: float(v) for k, v in metrics.items()}
  assert 0.0 <= m["eval/episode_goal_reached"] <= 1.0
  assert 0.0 < m["eval/episode_route_completion"] <= 1.0
  for k in ("collision", "lane_departure"):
    assert 0.0 <= m[f"eval/episode_{k}"] <= 1.0
  # brax's own return (its sum of `reward`) is ours, and its episode length is ours.
  np.testing.assert_allclose(m["eval/episode_episode_return"], m["eval/episode_reward"], rtol=1e-5)
  np.testing.assert_allclose(m["eval/episode_episode_length"], m["eval/avg_episode_length"])
  assert 0 < m["eval/avg_episode_length"] <= episode_length
  assert 0.0 <= m["eval/episode_lateral_rmse"] < 3.0  # metres, inside the lane or just off it
  assert m["eval/episode_distance"] > 0.0


BRAX_EPISODE_LENGTH = 20  # brax's time limit; the env's own (1000) never comes first


@pytest.mark.slow
def test_brax_ppo_trains_on_cartrack():
  """brax's PPO trains one epoch on CarTrack and returns a policy that acts on its observations.

  brax's evaluator on our env (its metric sums) is checked once, in the SAC test below: the
  evaluator is the same for both trainers, and compiling it again here cost about a third of
  this test. `run_evals=False` makes brax report its training metrics instead.

  Episodes of 3 steps inside 5-step unrolls: every env ends one episode and brax's own training
  wrappers (`brax.envs.wrappers.training.wrap`: vmap, episode, auto-reset) reset it mid-unroll,
  with PPO's loss reading their `truncation` flag. (This replaced a separate test that stepped
  the env under those wrappers past its episode length: one MJX program fewer to compile.)
  """
  from brax.training.agents.ppo import networks as ppo_networks
  from brax.training.agents.ppo import train as ppo

  env = envs.load("CarTrack", config_overrides={"obs": "sensor"})
  reports = []
  make_policy, params, _ = ppo.train(
    env,
    num_timesteps=20,
    episode_length=3,
    num_envs=4,
    batch_size=4,
    num_minibatches=1,
    unroll_length=5,
    num_updates_per_batch=1,
    num_evals=1,  # no report before training: one report, after one epoch
    run_evals=False,
    num_eval_envs=4,  # brax still builds its evaluator, and resets this many envs in it
    network_factory=functools.partial(
      ppo_networks.make_ppo_networks,
      policy_hidden_layer_sizes=(8,),
      value_hidden_layer_sizes=(8,),
    ),
    progress_fn=lambda step, metrics: reports.append((step, metrics)),
    seed=0,
  )
  assert len(reports) == 1 and reports[0][0] == 20  # env steps trained: 4 envs x 5 steps
  m = reports[0][1]
  for k in ("total_loss", "policy_loss", "v_loss", "entropy_loss"):
    assert np.isfinite(float(m[f"training/{k}"])), k
  # The trained policy acts on CarTrack's sensor vectors: 2 finite actions each, which depend
  # on the observation.
  obs = jnp.stack([jnp.linspace(-1.0, 1.0, envs.SENSOR_SIZE), jnp.zeros(envs.SENSOR_SIZE)])
  action, _ = make_policy(params, deterministic=True)(obs, jax.random.PRNGKey(1))
  assert action.shape == (2, env.action_size) == (2, 2)
  assert np.all(np.isfinite(action)) and not np.allclose(action[0], action[1])


@pytest.mark.slow
def test_brax_sac_trains_on_cartrack():
  from brax.training.agents.sac import networks as sac_networks
  from brax.training.agents.sac import train as sac

  env = envs.load("CarTrack", config_overrides={"obs": "sensor"})
  reports = []
  sac.train(
    env,
    num_timesteps=32,
    episode_length=BRAX_EPISODE_LENGTH,
    num_envs=4,
    batch_size=8,
    min_replay_size=0,  # no prefill program to compile
    max_replay_size=128,
    grad_updates_per_step=1,
    num_evals=1,
    num_eval_envs=4,
    network_factory=functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=(8,)),
    progress_fn=lambda step, metrics: reports.append(metrics),
    seed=0,
  )
  assert reports
  _check_brax_eval_metrics(reports[-1], BRAX_EPISODE_LENGTH)


# ---- envs.brax_compat ----------------------------------------------------------------------
def test_device_put_replicated_shim_matches_the_removed_api():
  x = {"w": jnp.arange(6.0).reshape(2, 3), "n": 3, "a": np.ones(2, np.int32)}
  devices = jax.local_devices()[:1]
  out = brax_compat.device_put_replicated(x, devices)
  assert out["w"].shape == (1, 2, 3) and out["n"].shape == (1,) and out["a"].dtype == np.int32
  np.testing.assert_array_equal(out["w"][0], x["w"])
  assert out["w"].addressable_shards[0].data.shape == (1, 2, 3)  # what brax's _unpmap reads
  assert jax.device_put_replicated is not None  # installed by `import envs` on jax >= 0.10
  with pytest.raises(ValueError):
    brax_compat.device_put_replicated(x, [])
  from jax._src import api as jax_api  # jax's own implementation, where it still exists

  if hasattr(jax_api, "device_put_replicated"):
    ref = jax_api.device_put_replicated(x, devices)
    for k in x:
      assert out[k].shape == ref[k].shape and out[k].dtype == ref[k].dtype, k
      assert out[k].sharding.is_equivalent_to(ref[k].sharding, out[k].ndim), k


def test_device_put_replicated_shim_on_two_devices_and_noop_when_jax_has_it():
  code = (
    "import jax, numpy as np\n"
    "from envs import brax_compat\n"
    "devs = jax.local_devices()\n"
    "out = brax_compat.device_put_replicated(np.arange(3.0), devs)\n"
    "assert out.shape == (2, 3)\n"
    "assert [s.device for s in out.addressable_shards] == devs\n"
    "assert all((np.asarray(s.data) == np.arange(3.0)).all() for s in out.addressable_shards)\n"
    "print(jax.pmap(lambda v: v.sum())(out))\n"
    "own = lambda *a: 'jax own'\n"
    "jax.device_put_replicated = own\n"
    "brax_compat.install()\n"
    "assert jax.device_put_replicated is own\n"
  )
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
  result = subprocess.run(
    [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=False
  )
  assert result.returncode == 0, result.stderr
  assert result.stdout.strip() == "[3. 3.]"


def test_import_is_quiet_but_real_warp_errors_still_print():
  result = subprocess.run(
    [sys.executable, "-c", "import envs"], cwd=ROOT, capture_output=True, text=True, check=False
  )
  assert result.returncode == 0, result.stderr
  assert "warp" not in (result.stdout + result.stderr).lower()
  text = (
    "Failed to import warp: No module named 'warp'\n"
    "Failed to import warp: CUDA driver version is insufficient\n"
    "Failed to import mujoco_warp: No module named 'warp'\n"
    "Failed to import mujoco_warp: cannot import name 'x'"
  )
  assert brax_compat.drop_warp_absent(text).splitlines() == [
    "Failed to import warp: CUDA driver version is insufficient",
    "Failed to import mujoco_warp: cannot import name 'x'",
  ]
