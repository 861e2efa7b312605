"""CarTrack camera: depth, horizon, images, closed-form ground vs mjx.ray, road map vs search."""

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import track as track_lib
from tests.env_helpers import _on_route, _with_pose, _yaw  # noqa: F401


# ---- camera ---------------------------------------------------------------------------------
def _single(state, i=0):
  return jax.tree.map(lambda x: x[i], state)


def test_camera_depth_of_a_box_at_known_distance(fusion_env):
  env, reset, step, render = fusion_env
  state = _single(reset(jax.random.split(jax.random.PRNGKey(0), 2)))
  state = _with_pose(state, 0.0, 0.0, 0.0)
  size, mount = env.config.obstacle_size, np.asarray(env.config.camera_mount)
  face_x = 6.0  # the box's near face, metres ahead of the camera
  centre = jnp.array([mount[0] + face_x + size, 0.0, size])
  d = state.pipeline_state
  idx = env._obstacle_geoms[0]
  d = d.replace(geom_xpos=d.geom_xpos.at[idx].set(centre), mocap_pos=d.mocap_pos.at[0].set(centre))
  state = state.replace(pipeline_state=d)
  rgb, depth = render(state)
  origin = np.array([0.0, 0.0, 0.45]) + mount
  dist, geom = env.camera.depth_and_geom(d, jnp.asarray(origin), jnp.eye(3))
  dirs = env.camera._dirs
  on_box = np.asarray(geom) == idx
  assert on_box.sum() >= 4
  expected = face_x / np.asarray(dirs)[:, 0]
  np.testing.assert_allclose(np.asarray(depth).reshape(-1)[on_box], expected[on_box], rtol=0.01)
  ground = np.asarray(geom) == 0
  expected_ground = origin[2] / -np.asarray(dirs)[:, 2]
  np.testing.assert_allclose(np.asarray(dist)[ground], expected_ground[ground], rtol=0.01)
  # The uint8 depth channel is the same depth on the documented scale.
  img = env.camera.to_uint8(rgb, depth)
  np.testing.assert_allclose(
    np.asarray(img[..., 3], np.float32) / 255 * env.config.max_depth,
    np.asarray(depth),
    atol=env.config.max_depth / 255,
  )


def test_road_below_horizon_sky_above(fusion_env):
  env, reset, step, render = fusion_env
  state = _on_route(_single(reset(jax.random.split(jax.random.PRNGKey(1), 2))))
  rgb, depth = render(state)
  rgb, depth = np.asarray(rgb), np.asarray(depth)
  assert np.all(depth[0] == env.config.max_depth)  # top row: sky
  np.testing.assert_allclose(rgb[0].mean(0), np.asarray(envs.weather.default().sky), atol=0.2)
  bottom = rgb[-1, rgb.shape[1] // 2]  # bottom centre: asphalt ahead of the car (grey)
  assert np.all(depth[-1] < 5.0)
  assert np.ptp(bottom) < 0.05 and 0.2 < bottom.mean() < 0.5


def test_turning_the_car_changes_the_image(fusion_env):
  env, reset, step, render = fusion_env
  state = _on_route(_single(reset(jax.random.split(jax.random.PRNGKey(2), 2))))
  turned = _with_pose(state, *np.asarray(state.pipeline_state.qpos[:2]), _yaw(state) + 0.3)
  a, _ = render(state)
  b, _ = render(turned)
  assert np.abs(np.asarray(a) - np.asarray(b)).mean() > 0.02


def test_batch_observation_shapes_and_dtypes(fusion_env):
  env, reset, step, render = fusion_env
  state = reset(jax.random.split(jax.random.PRNGKey(3), 2))
  state = step(state, jnp.zeros((2, 2)))
  assert state.obs["image"].shape == (2, 24, 32, 4) and state.obs["image"].dtype == jnp.uint8
  assert state.obs["sensor"].shape == (2, envs.SENSOR_SIZE)
  assert state.obs["sensor"].dtype == jnp.float32
  assert env.observation_size == {"image": (24, 32, 4), "sensor": (envs.SENSOR_SIZE,)}
  assert state.reward.shape == (2,) and state.done.shape == (2,)


def test_closed_form_ground_matches_mjx_ray_and_road_map_matches_search():
  base = {"obs": "fusion", "image_height": 16, "image_width": 16}
  env = envs.load("CarTrack", config_overrides=base)
  with_ray = envs.load("CarTrack", config_overrides={**base, "camera_ground_with_mjx_ray": True})
  # Jitted: op by op, the reset and the casts compile each primitive on its own (20 s).
  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  d = state.pipeline_state
  origin, rot = jax.jit(env.camera_pose)(d)
  a_dist, a_geom = jax.jit(env.camera.depth_and_geom)(d, origin, rot)
  b_dist, b_geom = jax.jit(with_ray.camera.depth_and_geom)(d, origin, rot)
  np.testing.assert_array_equal(a_geom, b_geom)
  np.testing.assert_allclose(a_dist, b_dist, rtol=1e-5)
  # The precomputed road map gives the windowed search's lateral offset near the road.
  track, layout = state.info["track"], state.info["layout"]
  idx = state.info["track_index"]
  pts = track.points[(idx + 8) % track.points.shape[0]] + 3.0 * jax.random.normal(
    jax.random.PRNGKey(1), (400, 2)
  )
  lat_map, dash_map = jax.jit(track_lib.sample_road_map)(env._road_map, layout, pts)
  lat_search, arc = jax.jit(track_lib.road_field, static_argnums=(3, 4))(track, pts, idx, 40, 4)
  near = np.abs(np.asarray(lat_search)) < 5.0  # the map clips beyond 6 m (all grass)
  assert near.sum() > 200
  np.testing.assert_allclose(np.asarray(lat_map)[near], np.asarray(lat_search)[near], atol=0.02)
  agree = (np.asarray(dash_map) > 0) == (np.asarray(track_lib.dash_phase(track, arc)) > 0)
  assert agree.mean() > 0.97  # differs only within a cell of a dash's ends
