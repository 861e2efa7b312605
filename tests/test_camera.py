"""The camera's closed-form casts (`envs.camera.ray_boxes`, the ground plane) against `mjx.ray`.

Random scenes on the car's own model with three obstacle boxes: random camera poses, boxes
ahead of the camera at random positions, half of them in a random orientation (the env's are
axis-aligned, the closed form takes any box frame), one scene with the camera inside a box.
16x16 images, every scene in one vmapped call: one compile per camera.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import camera as camera_lib
from envs import car
from envs import weather as weather_lib

NUM_SCENES = 8
NUM_OBSTACLES = 3
SPEC = camera_lib.CameraSpec(16, 16, 90.0, (0.8, 0.0, 0.9), 12.0, 50.0)


def _random_rotation(key):
  q = jax.random.normal(key, (4,))
  return envs.control.quat_to_mat(q)


def _yaw_pitch(yaw, pitch):
  cy, sy, cp, sp = jnp.cos(yaw), jnp.sin(yaw), jnp.cos(pitch), jnp.sin(pitch)
  rz = jnp.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
  ry = jnp.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
  return rz @ ry


def _scene(key, template, obstacle_geoms, size):
  """(data with the boxes placed, camera origin, camera rotation) of one random scene."""
  k_o, k_yaw, k_pitch, k_dist, k_lat, k_z, k_rot, k_turn = jax.random.split(key, 8)
  origin = jnp.concatenate(
    [jax.random.uniform(k_o, (2,), minval=-3, maxval=3), jnp.array([0.9])]
  ) + jnp.array([0.0, 0.0, 0.6]) * jax.random.uniform(k_o, ())
  rotation = _yaw_pitch(
    jax.random.uniform(k_yaw, (), minval=-np.pi, maxval=np.pi),
    jax.random.uniform(k_pitch, (), minval=-0.1, maxval=0.1),
  )
  forward, left = rotation[:, 0], rotation[:, 1]
  ahead = jax.random.uniform(k_dist, (NUM_OBSTACLES,), minval=1.5, maxval=15.0)
  lateral = ahead * jax.random.uniform(k_lat, (NUM_OBSTACLES,), minval=-0.8, maxval=0.8)
  centres = origin + ahead[:, None] * forward + lateral[:, None] * left
  centres = centres.at[:, 2].set(
    jax.random.uniform(k_z, (NUM_OBSTACLES,), minval=-0.2, maxval=1.5) * size
  )
  turned = jax.random.bernoulli(k_turn, 0.5, (NUM_OBSTACLES,))
  frames = jax.vmap(_random_rotation)(jax.random.split(k_rot, NUM_OBSTACLES))
  frames = jnp.where(turned[:, None, None], frames, jnp.eye(3))
  d = template.replace(
    geom_xpos=template.geom_xpos.at[obstacle_geoms].set(centres),
    geom_xmat=template.geom_xmat.at[obstacle_geoms].set(frames),
  )
  return d, origin, rotation


@pytest.fixture(scope="module")
def scenes():
  size = 0.8  # larger than the env's 0.4 so that many pixels see a box at 16x16
  mj_model = car.model(NUM_OBSTACLES, obstacle_size=size)
  model = mjx.put_model(mj_model)
  mj_data = mujoco.MjData(mj_model)
  mujoco.mj_forward(mj_model, mj_data)
  template = mjx.put_data(mj_model, mj_data)
  name2id = lambda kind, name: mujoco.mj_name2id(mj_model, kind, name)
  obstacle_geoms = np.array(
    [name2id(mujoco.mjtObj.mjOBJ_GEOM, f"obstacle{i}") for i in range(NUM_OBSTACLES)]
  )
  ground = name2id(mujoco.mjtObj.mjOBJ_GEOM, "ground")
  keys = jax.random.split(jax.random.PRNGKey(0), NUM_SCENES)
  d, origin, rotation = jax.jit(jax.vmap(lambda k: _scene(k, template, obstacle_geoms, size)))(keys)
  # Scene 0: the camera inside obstacle 0 (a cast meets a box from inside at its exit).
  inside = origin[0] + jnp.array([0.3, -0.2, 0.1])
  d = d.replace(geom_xpos=d.geom_xpos.at[0, obstacle_geoms[0]].set(inside))

  def camera(**kw):
    return camera_lib.RayCamera(
      SPEC, model, ground, car.GROUP_SCENE, car.GROUP_OBSTACLE, noise=False, **kw
    )

  return {
    "data": d,
    "origin": origin,
    "rotation": rotation,
    "camera": camera,
    "ground": ground,
    "obstacles": obstacle_geoms,
  }


def _cast(camera, scenes):
  cast = jax.jit(jax.vmap(camera.depth_and_geom))
  return jax.device_get(cast(scenes["data"], scenes["origin"], scenes["rotation"]))


def test_closed_form_boxes_match_mjx_ray(scenes):
  closed = _cast(scenes["camera"](), scenes)
  ray = _cast(scenes["camera"](obstacles_with_mjx_ray=True), scenes)
  everything = _cast(
    scenes["camera"](obstacles_with_mjx_ray=True, ground_with_mjx_ray=True), scenes
  )
  dist, geom = closed
  on_box = np.isin(geom, scenes["obstacles"])
  # The scenes are not vacuous: boxes, ground and sky all appear; from inside a box (scene 0)
  # most rays meet that box (at its exit).
  assert on_box.sum() > 0.1 * geom.size and (geom == scenes["ground"]).sum() > 0.1 * geom.size
  assert (geom == -1).sum() > 0
  assert (geom[0] == scenes["obstacles"][0]).mean() > 0.5
  for ref_dist, ref_geom in (ray, everything):
    np.testing.assert_array_equal(geom, ref_geom)
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-4, atol=1e-6)
  assert np.all(dist[geom == -1] == -1.0) and np.all(dist[geom >= 0] > 0)


def test_closed_form_render_is_the_mjx_ray_render(scenes):
  """The whole image (colours, depth, fog) is the same whichever way the boxes are cast."""
  weather = weather_lib.default()
  lookup = lambda pts: (pts[:, 1] - 1.0, jnp.sin(pts[:, 0]))  # a straight road along x

  def images(camera):
    def render(d, origin, rotation):
      return camera.render(d, origin, rotation, lookup, 4.0, weather, jax.random.PRNGKey(0))

    rgb, depth = jax.jit(jax.vmap(render))(scenes["data"], scenes["origin"], scenes["rotation"])
    return jax.device_get(jax.jit(jax.vmap(camera.to_uint8))(rgb, depth))

  closed = images(scenes["camera"]())
  ray = images(scenes["camera"](obstacles_with_mjx_ray=True))
  # uint8 rounding: a pixel may sit on a rounding boundary, never more than one level off.
  assert np.abs(closed.astype(int) - ray.astype(int)).max() <= 1
  assert (closed != ray).mean() < 0.01


def test_env_config_selects_the_obstacle_cast():
  base = {"obs": "fusion", "image_height": 16, "image_width": 16, "layouts": "random"}
  closed = envs.load("CarTrackObstacles", config_overrides=base).camera
  ray = envs.load(
    "CarTrackObstacles", config_overrides={**base, "camera_obstacles_with_mjx_ray": True}
  ).camera
  assert closed._boxes is not None and len(closed._boxes[0]) == 3 and closed._cast_geoms == 0
  assert ray._boxes is None and ray._cast_geoms == 3
  assert envs.load("CarTrack", config_overrides=base).camera._boxes is None  # no obstacles


def test_closed_form_refuses_obstacles_that_are_not_boxes():
  xml = f"""<mujoco><asset><material name="m" rgba="1 0 0 1"/></asset><worldbody>
    <geom name="ground" type="plane" size="0 0 1" group="{car.GROUP_SCENE}"/>
    <body mocap="true" pos="5 0 0.5">
      <geom type="sphere" size="0.5" group="{car.GROUP_OBSTACLE}"/>
    </body>
  </worldbody></mujoco>"""
  model = mjx.put_model(mujoco.MjModel.from_xml_string(xml))
  with pytest.raises(ValueError, match="obstacles_with_mjx_ray=True"):
    camera_lib.RayCamera(SPEC, model, 0, car.GROUP_SCENE, car.GROUP_OBSTACLE)
  camera_lib.RayCamera(
    SPEC, model, 0, car.GROUP_SCENE, car.GROUP_OBSTACLE, obstacles_with_mjx_ray=True
  )
