"""CarTrack: drive a route along a procedural track, from a raycast RGB-D camera and a tracking sensor.

The env composes the car model (`envs.car`), the track geometry (`envs.track`), the camera
(`envs.camera`), the weather (`envs.weather`), the paper's reward (`envs.control`) and the
episode's bookkeeping (`envs.episode`) into brax's `Env` interface. Actions, observations,
reward, termination and metrics: docs/training.md, "The environment".
"""

from __future__ import annotations

import copy
import functools
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from envs import camera as camera_lib
from envs import car, episode
from envs import sensor as sensor_lib
from envs import track as track_lib
from envs import weather as weather_lib
from envs.control import (
  _quat_yaw,
  pure_pursuit,
  quat_to_mat,
  shaped_reward,
)
from envs.driving_config import (
  _RANDOM_SEED_OFFSET,
  SENSOR_SIZE,
  Config,
)


@functools.lru_cache(maxsize=4)
def _cached_road_map(split: str, count: int, track_kwargs: tuple) -> track_lib.RoadMap:
  """Road maps of a named layout bank, built once per process (a few seconds on a CPU)."""
  bank = track_lib.bank(track_lib.layout_seeds(split, count), **dict(track_kwargs))
  return track_lib.build_road_map(bank)


@functools.lru_cache(maxsize=8)
def _shared_mjx_model(model_settings: tuple) -> mjx.Model:
  """The MJX car model built from ``model_settings`` (`car.model`'s arguments), once per process."""
  return mjx.put_model(car.model(*model_settings))


@functools.lru_cache(maxsize=8)
def _shared_physics(model_settings: tuple, substeps: int):
  """One jitted control period of MJX physics per car model: ``(mjx_data) -> mjx_data``, with
  that model (`_shared_mjx_model`) closed over. Every env with the same model shares it, so jax
  traces MJX's step once per process rather than once per program that steps an env (the train,
  validation and held-out envs of a run are different env objects with the same model; trace
  times per test: `RSDRL_COMPILE_LOG=DIR make test`). Called inside the caller's jit, it is a
  nested call that XLA inlines: the same compiled program."""
  model = _shared_mjx_model(model_settings)
  return jax.jit(lambda d: jax.lax.fori_loop(0, substeps, lambda _, x: mjx.step(model, x), d))


class CarTrack(Env):
  """The driving env (brax `Env`): `reset(rng) -> State`, `step(state, action) -> State`."""

  def __init__(self, config: Config | None = None):
    config = config or Config()
    self.config = config
    model_settings = (
      config.num_obstacles,
      config.timestep,
      config.max_wheel_torque,
      config.obstacle_size,
    )
    self._mj_model = car.model(*model_settings)
    self._model = _shared_mjx_model(model_settings)  # the model its physics steps
    self._physics = _shared_physics(model_settings, config.substeps)
    mj_data = mujoco.MjData(self._mj_model)
    mujoco.mj_forward(self._mj_model, mj_data)
    self._template = mjx.put_data(self._mj_model, mj_data)
    name2id = lambda kind, name: mujoco.mj_name2id(self._mj_model, kind, name)
    self._chassis = name2id(mujoco.mjtObj.mjOBJ_BODY, "chassis")
    self._obstacle_geoms = np.array(
      [name2id(mujoco.mjtObj.mjOBJ_GEOM, f"obstacle{i}") for i in range(config.num_obstacles)],
      dtype=np.int32,
    )
    self._steer_qpos = self._mj_model.jnt_qposadr[name2id(mujoco.mjtObj.mjOBJ_JOINT, "steer_fl")]
    self._spin_dofs = np.array(
      [
        self._mj_model.jnt_dofadr[name2id(mujoco.mjtObj.mjOBJ_JOINT, f"spin_{w}")]
        for w in ("fl", "fr", "rl", "rr")
      ]
    )
    track_kwargs = dict(
      num_waypoints=config.num_waypoints, radius=config.track_radius, lane_width=config.lane_width
    )
    self._track_kwargs = track_kwargs
    if config.layouts == "random":
      self._bank = None
    else:
      count = config.num_train_layouts if config.layouts == "train" else config.num_eval_layouts
      self._bank = track_lib.bank(track_lib.layout_seeds(config.layouts, count), **track_kwargs)
    self._camera, self._road_map = None, None
    if config.obs != "sensor":
      spec = camera_lib.CameraSpec(
        config.image_height,
        config.image_width,
        config.fov_deg,
        tuple(config.camera_mount),
        config.camera_pitch_deg,
        config.max_depth,
      )
      ground = name2id(mujoco.mjtObj.mjOBJ_GEOM, "ground")
      self._camera = camera_lib.RayCamera(
        spec,
        self._model,
        ground,
        car.GROUP_SCENE,
        car.GROUP_OBSTACLE,
        ground_with_mjx_ray=config.camera_ground_with_mjx_ray,
        obstacles_with_mjx_ray=config.camera_obstacles_with_mjx_ray,
        noise=config.randomize_weather,
      )
      # Enough centreline segments to cover the camera's range ahead of the car (used
      # for random layouts, which have no precomputed road map).
      spacing = 2 * np.pi * config.track_radius * 0.8 / config.num_waypoints
      window = int(np.ceil(config.max_depth * 1.2 / spacing)) + 6
      self._road_window = min(window, config.num_waypoints)
      self._road_map = (
        None
        if self._bank is None
        else _cached_road_map(config.layouts, self.num_layouts, tuple(sorted(track_kwargs.items())))
      )

  def route_data(self, layouts) -> tuple | None:
    """Bank layouts ``layouts`` as data, entry i holding layout ``layouts[i]``: the tracks and
    the camera's road maps. ``on_routes(data)`` drives them from a function argument, so one
    compiled rollout serves route sets of several envs (held-out, validation, training map)."""
    if self._bank is None:
      return None  # random layouts: each reset draws its own track
    layouts = np.asarray(layouts)
    tracks = track_lib.take(self._bank, layouts)
    if self._road_map is None:
      return tracks, None
    return tracks, (self._road_map.field[layouts], self._road_map.origin[layouts])

  def on_routes(self, data: tuple | None) -> CarTrack:
    """This env on the layouts of ``route_data`` (arrays or tracers): ``reset_to(rng, i)``
    starts on its entry i."""
    if data is None:
      return self
    env = copy.copy(self)
    env._bank, road = data
    if road is not None:
      env._road_map = track_lib.RoadMap(*road, self._road_map.resolution)
    return env

  def banks_data(self, *others: CarTrack) -> tuple:
    """The whole layout banks of this env and of ``others`` (this env on other layouts) stacked
    along a leading axis: under ``jax.vmap``, ``on_routes`` of it drives the banks side by side,
    each reset drawing from its bank what that env's reset draws."""
    datas = [e.route_data(np.arange(e.num_layouts)) for e in (self, *others)]
    return track_lib.stack_route_data(datas)

  # ---- brax Env interface -----------------------------------------------------------------
  @property
  def observation_size(self):
    channels = 4 if self.config.camera_depth else 3
    image = (self.config.image_height, self.config.image_width, channels)
    return {
      "fusion": {"image": image, "sensor": (SENSOR_SIZE,)},
      "image": image,
      "sensor": SENSOR_SIZE,
    }[self.config.obs]

  @property
  def action_size(self) -> int:
    return 2

  @property
  def backend(self) -> str:
    return "mjx"

  @property
  def mj_model(self) -> mujoco.MjModel:
    return self._mj_model

  @property
  def nv(self) -> int:
    """Degrees of freedom: the size of the matrices MJX factors every step (mass matrix, Newton
    Hessian, implicit integrator); `rsdrl.cpu.cpu_step_chunk` sizes CPU batches by it."""
    return self._mj_model.nv

  @property
  def num_layouts(self) -> int:
    return 0 if self._bank is None else int(self._bank.points.shape[0])

  def reset(self, rng: jax.Array) -> State:
    return self.observe(self.initial_state(rng))

  def reset_to(self, rng: jax.Array, layout: jax.Array) -> State:
    """Reset onto bank layout `layout` (the eval harness's fixed routes)."""
    return self.observe(self.initial_state(rng, layout))

  def step(self, state: State, action: jax.Array) -> State:
    return self.observe(self.advance(state, action))

  # ---- the parts, used by `envs.wrappers` to render once per step under auto-reset --------
  def initial_state(self, rng: jax.Array, layout: jax.Array | None = None) -> State:
    """A fresh episode's state with obs left empty (see `observe`)."""
    cfg = self.config
    k_layout, k_start, k_len, k_obs, k_weather, k_next = jax.random.split(rng, 6)
    if self._bank is None:
      seed = _RANDOM_SEED_OFFSET + jax.random.randint(k_layout, (), 0, 2**30)
      track = track_lib.generate(seed, **self._track_kwargs)
      layout = jnp.int32(0)
    else:
      if layout is None:
        layout = jax.random.randint(k_layout, (), 0, self.num_layouts)
      track = track_lib.take(self._bank, layout)
    start_arc = jax.random.uniform(k_start, (), maxval=track.length)
    route_length = jax.random.uniform(k_len, (), minval=cfg.route_min, maxval=cfg.route_max)
    pos, heading = track_lib.point_at(track, start_arc)

    # The barrier keeps XLA from constant-folding renders of the template at compile time.
    d = jax.lax.optimization_barrier(self._template)
    qpos = d.qpos.at[0:2].set(pos).at[3:7].set(_quat_yaw(heading))
    qvel = (
      jnp.zeros_like(d.qvel)
      .at[0:2]
      .set(cfg.start_speed * jnp.array([jnp.cos(heading), jnp.sin(heading)]))
    )
    qvel = qvel.at[self._spin_dofs].set(cfg.start_speed / car.WHEEL_RADIUS)
    obstacles = self._place_obstacles(k_obs, track, start_arc, route_length)
    mocap_pos = jnp.concatenate(
      [obstacles, jnp.full((cfg.num_obstacles, 1), cfg.obstacle_size)], -1
    )
    geom_xpos = d.geom_xpos.at[self._obstacle_geoms].set(mocap_pos)
    d = d.replace(qpos=qpos, qvel=qvel, mocap_pos=mocap_pos, geom_xpos=geom_xpos)

    weather = weather_lib.sample(k_weather) if cfg.randomize_weather else weather_lib.default()
    proj = track_lib.project(track, pos, track_lib.nearest_index(track, pos))
    info = episode.start_info(k_next, layout, track, proj, route_length, obstacles, weather)
    zero = jnp.float32(0.0)
    return State(
      pipeline_state=d, obs=None, reward=zero, done=zero, metrics=episode.start_metrics(), info=info
    )

  def _place_obstacles(self, key, track, start_arc, route_length):
    n = self.config.num_obstacles
    if n == 0:
      return jnp.zeros((0, 2))
    k_arc, k_side, k_lat = jax.random.split(key, 3)
    # Spread along the route (never in the first 25 m), beside the lane centre so that a
    # car holding the centre line passes; drifting towards one hits it.
    arcs = start_arc + jax.random.uniform(k_arc, (n,), minval=25.0, maxval=route_length)
    side = jnp.where(jax.random.bernoulli(k_side, 0.5, (n,)), 1.0, -1.0)
    lateral = side * jax.random.uniform(k_lat, (n,), minval=1.45, maxval=2.1)
    return jax.vmap(lambda a, l: track_lib.point_at(track, a, l)[0])(arcs, lateral)

  def advance(self, state: State, action: jax.Array) -> State:
    """Physics, reward and termination for one control step; obs is left stale."""
    cfg = self.config
    info = episode.restart_if_ended(dict(state.info))
    action = jnp.clip(jnp.nan_to_num(action.astype(jnp.float32), nan=0.0), -1.0, 1.0)
    throttle = (action[0] + 1.0) / 2.0
    steer = action[1] * car.STEER_LOCK
    d = state.pipeline_state
    vel = d.qvel[0:2]
    drag = -cfg.aero_drag * jnp.linalg.norm(vel) * vel
    xfrc = jnp.zeros_like(d.xfrc_applied).at[self._chassis, 0:2].set(drag)
    d = self.physics_step(
      d.replace(xfrc_applied=xfrc), jnp.array([steer, steer, throttle, throttle])
    )

    track = info["track"]
    kin = sensor_lib.kinematics(d, info)
    proj = kin["proj"]
    delta = jnp.mod(proj.arc - info["arc"] + track.length / 2, track.length) - track.length / 2
    progress = info["progress"] + delta
    speed, heading_error, lateral = kin["speed"], kin["heading_error"], proj.lateral

    lane_departure = jnp.abs(lateral) > track.lane_width / 2
    collision = self._collides(kin["position"], kin["yaw"], info["obstacles"]) | (
      kin["upright"] < 0.5
    )
    goal = progress >= info["route_length"]
    finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
    collision = collision | ~finite
    crash = lane_departure | collision
    goal = goal & ~crash  # leaving the lane on the last metre is a crash, not a goal
    terminated = crash | goal
    reward = shaped_reward(speed, heading_error, lateral)
    reward = jnp.where(crash, cfg.crash_reward, jnp.where(goal, cfg.goal_reward, reward))
    reward = jnp.nan_to_num(reward)
    steps = info["step_count"] + 1
    truncation = (steps >= cfg.episode_length) & ~terminated
    done = (terminated | truncation).astype(jnp.float32)

    metrics, info = episode.record_step(
      state.metrics,
      info,
      reward=reward,
      goal=goal,
      collision=collision,
      lane_departure=lane_departure,
      truncation=truncation,
      done=done,
      proj=proj,
      progress=progress,
      step_distance=speed * cfg.timestep * cfg.substeps,
      last_action=jnp.array([throttle, action[1]]),
    )
    # Keep a diverged physics state out of the next step (the episode ends here anyway).
    d = jax.tree.map(lambda x: jnp.where(finite, x, jnp.nan_to_num(x)), d)
    return state.replace(pipeline_state=d, reward=reward, done=done, metrics=metrics, info=info)

  def position(self, state: State) -> jax.Array:
    """The car's (x, y) on the ground [m] (one env's state)."""
    return state.pipeline_state.qpos[0:2]

  def lateral_offset(self, state: State) -> jax.Array:
    """The car's signed offset from its lane centre [m] (one env's state), whatever the sensor
    variant observes."""
    info = state.info
    return track_lib.project(info["track"], self.position(state), info["track_index"]).lateral

  def _collides(self, position, yaw, obstacles):
    if self.config.num_obstacles == 0:
      return jnp.bool_(False)
    forward = jnp.array([jnp.cos(yaw), jnp.sin(yaw)])
    centres = position + jnp.array([[car.FOOTPRINT_OFFSET], [-car.FOOTPRINT_OFFSET]]) * forward
    gap = jnp.linalg.norm(centres[:, None, :] - obstacles[None], axis=-1)
    return jnp.any(gap < car.FOOTPRINT_RADIUS + self.config.obstacle_size)

  def sensor(self, state: State) -> jax.Array:
    """The tracking-sensor vector of variant `config.sensor` (`envs/sensor.py`)."""
    d, info = state.pipeline_state, state.info
    steering = d.qpos[self._steer_qpos] / car.STEER_LOCK
    return sensor_lib.tracking_sensor(self.config.sensor, d, info, steering)

  @property
  def mjx_model(self) -> mjx.Model:
    return self._model

  @property
  def camera(self) -> camera_lib.RayCamera | None:
    """The ray camera (None with obs='sensor')."""
    return self._camera

  def physics_step(self, d: mjx.Data, ctrl: jax.Array) -> mjx.Data:
    """One control period of physics: `substeps` MJX steps under the actuator command `ctrl`
    (steer left, steer right, throttle left, throttle right)."""
    return self._physics(d.replace(ctrl=ctrl))

  def camera_pose(self, d: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """(origin (3,), chassis rotation (3, 3)) of the camera in the world frame."""
    rot = quat_to_mat(d.qpos[3:7])
    return d.qpos[0:3] + rot @ jnp.asarray(self.config.camera_mount), rot

  def render(self, state: State):
    """Float RGB (H, W, 3) in [0, 1] and depth (H, W) [m] of the car's camera."""
    if self._camera is None:
      raise ValueError("obs='sensor' has no camera; load the env with obs='fusion' or 'image'")
    d, info = state.pipeline_state, state.info
    origin, rot = self.camera_pose(d)
    track = info["track"]
    if self._road_map is not None:
      lookup = lambda pts: track_lib.sample_road_map(self._road_map, info["layout"], pts)
    else:

      def lookup(pts):
        lateral, arc = track_lib.road_field(track, pts, info["track_index"], self._road_window, 4)
        return lateral, track_lib.dash_phase(track, arc)

    return self._camera.render(
      d, origin, rot, lookup, track.lane_width, info["weather"], jax.random.fold_in(info["rng"], 7)
    )

  def reference_action(self, state: State, target_speed: float = 8.0) -> jax.Array:
    """A pure-pursuit lane keeper from the true state and route (every sensor variant): steer
    towards the centreline 10 m ahead, hold `target_speed`. The reference driver of eval and
    frames; a sanity row, not a learner."""
    d, info = state.pipeline_state, state.info
    kin = sensor_lib.kinematics(d, info)
    c, s = jnp.cos(kin["yaw"]), jnp.sin(kin["yaw"])
    ahead = track_lib.point_at(info["track"], kin["proj"].arc + 10.0)[0] - kin["position"]
    ahead_car = jnp.stack([c * ahead[0] + s * ahead[1], -s * ahead[0] + c * ahead[1]])
    return pure_pursuit(ahead_car, kin["speed"], target_speed)

  def observe(self, state: State) -> State:
    """Fills `state.obs` from the current physics and track state."""
    mode = self.config.obs
    if mode == "sensor":
      return state.replace(obs=self.sensor(state))
    image = self._camera.to_uint8(*self.render(state))
    if not self.config.camera_depth:
      image = image[..., :3]
    if mode == "image":
      return state.replace(obs=image)
    return state.replace(obs={"image": image, "sensor": self.sensor(state)})
