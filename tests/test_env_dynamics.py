"""CarTrack: reward, termination and physics, under jit and vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.control import shaped_reward
from tests.env_helpers import _on_route, _with_pose, _yaw  # noqa: F401


# ---- reward and termination -----------------------------------------------------------------
@pytest.mark.parametrize(
  "v,phi,d,expected",
  [
    (10.0, 0.0, 0.0, 10.0),
    (10.0, np.pi / 6, 0.5, 10 * np.cos(np.pi / 6) - 10 * np.sin(np.pi / 6) - 5.0),
    (5.0, np.pi / 2, 1.0, -10.0),
    (8.0, -np.pi / 4, -0.25, 8 * np.cos(np.pi / 4) - 8 * np.sin(np.pi / 4) - 2.0),
    (0.0, 1.0, 1.5, 0.0),
  ],
)
def test_shaped_reward_matches_hand_values(v, phi, d, expected):
  np.testing.assert_allclose(
    shaped_reward(jnp.float32(v), jnp.float32(phi), jnp.float32(d)), expected, rtol=1e-5, atol=1e-5
  )


def test_step_reward_is_the_formula_of_the_resulting_state(sensor_env):
  env, reset, step = sensor_env
  state = step(reset(jax.random.PRNGKey(3)), jnp.array([0.2, 0.0]))
  sensor = state.obs
  speed = float(jnp.linalg.norm(state.pipeline_state.qvel[0:2]))
  expected = shaped_reward(jnp.float32(speed), sensor[4], sensor[3])
  assert float(state.done) == 0.0
  np.testing.assert_allclose(state.reward, expected, rtol=1e-4, atol=1e-4)


def test_lane_departure_terminates_with_crash_reward(sensor_env):
  env, reset, step = sensor_env
  state = _on_route(reset(jax.random.PRNGKey(0)), lateral=2.6)
  out = step(state, jnp.zeros(2))
  assert float(out.done) == 1.0 and float(out.info["truncation"]) == 0.0
  assert float(out.reward) == env.config.crash_reward
  assert float(out.metrics["lane_departure"]) == 1.0 and float(out.metrics["goal_reached"]) == 0.0


def test_obstacle_collision_terminates_with_crash_reward(sensor_env):
  env, reset, step = sensor_env
  state = _on_route(reset(jax.random.PRNGKey(1)))
  d = state.pipeline_state
  yaw = 2 * jnp.arctan2(d.qpos[6], d.qpos[3])
  ahead = d.qpos[0:2] + 2.5 * jnp.array([jnp.cos(yaw), jnp.sin(yaw)])
  obstacles = state.info["obstacles"].at[0].set(ahead)
  state = state.replace(info={**state.info, "obstacles": obstacles})
  out = step(state, jnp.zeros(2))
  assert float(out.done) == 1.0 and float(out.info["truncation"]) == 0.0
  assert float(out.reward) == env.config.crash_reward
  assert float(out.metrics["collision"]) == 1.0


def test_goal_gives_bonus_and_terminates(sensor_env):
  env, reset, step = sensor_env
  state = _on_route(reset(jax.random.PRNGKey(2)))
  state = state.replace(info={**state.info, "route_length": jnp.float32(0.05)})
  out = step(state, jnp.array([1.0, 0.0]))
  assert float(out.done) == 1.0 and float(out.info["truncation"]) == 0.0
  assert float(out.reward) == env.config.goal_reward
  assert float(out.metrics["goal_reached"]) == 1.0
  assert float(out.metrics["route_completion"]) == 1.0


def test_leaving_the_lane_at_the_goal_is_a_crash_not_a_goal(sensor_env):
  env, reset, step = sensor_env
  state = _on_route(reset(jax.random.PRNGKey(2)), lateral=2.6)
  state = state.replace(info={**state.info, "route_length": jnp.float32(0.05)})
  out = step(state, jnp.array([1.0, 0.0]))
  assert float(out.done) == 1.0 and float(out.reward) == env.config.crash_reward
  assert float(out.metrics["goal_reached"]) == 0.0 and float(out.metrics["lane_departure"]) == 1.0


def test_time_limit_is_truncation_not_termination(sensor_env):
  env, reset, step = sensor_env
  state = _on_route(reset(jax.random.PRNGKey(4)))
  state = state.replace(info={**state.info, "step_count": jnp.int32(env.config.episode_length - 1)})
  out = step(state, jnp.array([0.0, 0.0]))
  assert float(out.done) == 1.0 and float(out.info["truncation"]) == 1.0
  assert float(out.reward) not in (env.config.crash_reward, env.config.goal_reward)
  assert float(out.metrics["lane_departure"]) == 0.0 and float(out.metrics["collision"]) == 0.0


def test_nan_and_out_of_range_actions_do_not_propagate(sensor_env):
  env, reset, step = sensor_env
  state = reset(jax.random.PRNGKey(5))
  nan_out = step(state, jnp.array([jnp.nan, jnp.nan]))
  zero_out = step(state, jnp.zeros(2))
  assert np.all(np.isfinite(nan_out.obs)) and np.isfinite(float(nan_out.reward))
  np.testing.assert_allclose(nan_out.obs, zero_out.obs, atol=1e-5)
  big = step(state, jnp.array([50.0, -50.0]))
  clipped = step(state, jnp.array([1.0, -1.0]))
  np.testing.assert_allclose(big.obs, clipped.obs, atol=1e-5)


# ---- physics --------------------------------------------------------------------------------
def _drive(step, state, action, n):
  for _ in range(n):
    state = step(state, action)
  return state


def _speed(state):
  return float(jnp.linalg.norm(state.pipeline_state.qvel[0:2]))


def test_full_throttle_accelerates_and_zero_throttle_coasts_down(sensor_env):
  # Far from any track geometry: physics does not care where the lane is (the bare env keeps
  # stepping after `done`), so this is a straight, flat road.
  env, reset, step = sensor_env
  state = _with_pose(reset(jax.random.PRNGKey(6)), 0.0, 0.0, 0.0, speed=3.0)
  fast = _drive(step, state, jnp.array([1.0, 0.0]), 50)  # 2 s of full throttle
  assert _speed(fast) > 7.0
  assert abs(float(fast.pipeline_state.qpos[1])) < 0.1  # went straight
  coast = _drive(step, fast, jnp.array([-1.0, 0.0]), 50)  # throttle 0
  assert _speed(coast) < _speed(fast) - 0.5
  assert _speed(coast) > 0.0


def test_steering_left_turns_left(sensor_env):
  env, reset, step = sensor_env
  state = _with_pose(reset(jax.random.PRNGKey(7)), 0.0, 0.0, 0.0, speed=5.0)
  left = _drive(step, state, jnp.array([0.0, 0.5]), 25)
  right = _drive(step, state, jnp.array([0.0, -0.5]), 25)
  assert _yaw(left) > 0.2 and float(left.pipeline_state.qpos[1]) > 0.5
  assert _yaw(right) < -0.2 and float(right.pipeline_state.qpos[1]) < -0.5


@pytest.mark.slow  # 1000 steps from Python: about 18 s even with the step compiled
def test_no_nan_over_thousands_of_random_steps(training_sensor_env):
  env, reset, step = training_sensor_env  # the step the test below runs again
  batch, steps = 32, 500  # 16k random steps
  state = reset(jax.random.split(jax.random.PRNGKey(0), batch))
  actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, batch, 2), minval=-1.0, maxval=1.0)

  @jax.jit
  def tally(s, bad, episodes):  # one call per step: the checks' own dispatches cost
    finite = (
      jnp.all(jnp.isfinite(s.obs))
      & jnp.all(jnp.isfinite(s.reward))
      & jnp.all(jnp.isfinite(s.pipeline_state.qpos))
    )
    return bad | ~finite, episodes + s.done.sum()

  bad, episodes = jnp.array(False), jnp.array(0.0)
  for t in range(steps):
    state = step(state, actions[t])
    bad, episodes = tally(state, bad, episodes)
  assert not bool(bad)
  assert float(episodes) > batch  # random driving ends episodes; auto-reset starts new ones


# ---- a batch under jit and vmap (the training step the test above compiles) ---------------
def test_batch_of_layouts_steps_in_one_call_and_traces_once(training_sensor_env):
  env, reset, step = training_sensor_env
  state = reset(jax.random.split(jax.random.PRNGKey(0), 32))
  pts = np.asarray(state.info["track"].points)
  assert len({pts[i].tobytes() for i in range(32)}) > 1  # different layouts in one batch
  state = step(state, jnp.zeros((32, 2), jnp.float32))
  traced = step._cache_size()  # the fixture's step is shared: count from here
  for i in range(1, 3):
    state = step(state, jnp.full((32, 2), 0.1 * i, jnp.float32))
  assert step._cache_size() == traced  # new layouts, new actions: no new trace
  assert state.obs.shape == (32, envs.SENSOR_SIZE)
