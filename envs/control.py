"""The paper's per-step reward, the pure-pursuit lane keeper (the reference policy) and the
rotation helpers of the car env."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import car


def _quat_yaw(yaw: jax.Array) -> jax.Array:
  return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


def quat_to_mat(q: jax.Array) -> jax.Array:
  """Rotation matrix (3, 3) of a unit quaternion (w, x, y, z)."""
  w, x, y, z = q / jnp.linalg.norm(q)
  return jnp.array(
    [
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
  )


def _wrap_angle(a: jax.Array) -> jax.Array:
  return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


def shaped_reward(speed: jax.Array, heading_error: jax.Array, lateral: jax.Array) -> jax.Array:
  """The paper's per-step reward: |v cos phi| - |v sin phi| - |v| |d|."""
  return (
    jnp.abs(speed * jnp.cos(heading_error))
    - jnp.abs(speed * jnp.sin(heading_error))
    - jnp.abs(speed) * jnp.abs(lateral)
  )


# Named indices of the "lookahead" sensor variant (see the module docstring).
SENSOR_INDEX = {"forward_speed": 0, "lateral_offset": 3, "heading_error": 4, "ahead_10m": 10}


def pure_pursuit(ahead: jax.Array, speed: jax.Array, target_speed: float = 8.0) -> jax.Array:
  """Action of a pure-pursuit lane keeper: steer along the arc through `ahead` ((x, y) of the
  centreline 10 m ahead in the car's frame [m]) with the car's wheelbase and steering lock,
  and hold `target_speed` [m/s]."""
  curvature = 2.0 * ahead[1] / (ahead[0] ** 2 + ahead[1] ** 2 + 1e-6)
  steer = jnp.clip(jnp.arctan(car.WHEELBASE * curvature) / car.STEER_LOCK, -1.0, 1.0)
  accel = jnp.clip(0.5 * (target_speed - speed), -1.0, 1.0)
  return jnp.stack([accel, steer])


def lane_keeping_action(sensor: jax.Array, target_speed: float = 8.0) -> jax.Array:
  """`pure_pursuit` on the "lookahead" tracking sensor (one env's (16,) vector)."""
  i, j = SENSOR_INDEX["ahead_10m"], SENSOR_INDEX["forward_speed"]
  return pure_pursuit(sensor[i : i + 2] * 10.0, sensor[j] * 10.0, target_speed)
