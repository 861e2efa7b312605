"""The tracking sensor: the car's kinematics against its route, and the 16-value vector an
agent observes.

Tracking sensor, shape (16,), float32, units scaled so that each value is of order one. Three
variants (`Config.sensor`, `SENSOR_VARIANTS`); every one is 16 floats, unused slots are 0:
  "lookahead" (default; ours, not the paper's: it hands the agent the road ahead):
    0 forward speed [10 m/s]          1 lateral (sideslip) speed [m/s]     2 yaw rate [rad/s]
    3 lateral offset d [m], + left    4 heading error phi [rad], + left    5 steering angle [lock]
    6 last throttle command [0, 1]    7 route distance left [100 m]
    8..15 centreline points 5, 10, 15 and 20 m ahead along the road, (x, y) each in the car's
          frame (x forward, y left) [10 m]
  "route" (the paper's present state, read in the route frame; the Table I protocol's):
    0..7 as "lookahead"; 8..15 zero. Nothing depends on the road beyond the car's own
    projection onto it, so only the camera sees what comes next.
  "world" (the stricter reading: what a tracker reports, no route-relative values):
    0 forward speed [10 m/s]          1 lateral (sideslip) speed [m/s]     2 yaw rate [rad/s]
    3, 4 position x, y in the world frame [100 m] (layouts are loops around the origin)
    5, 6 cos, sin of the yaw         7, 8 velocity x, y in the world frame [10 m/s]
    9 steering angle [lock]          10 last throttle command [0, 1]      11..15 zero
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import track as track_lib
from envs.control import _wrap_angle, quat_to_mat
from envs.driving_config import _LOOKAHEAD, SENSOR_SIZE


def kinematics(d, info) -> dict:
  """One env's pose and motion against its route: position, rotation, yaw, upright, speed,
  heading error and the projection onto the lane centre (``track.project``)."""
  position = d.qpos[0:2]
  rot = quat_to_mat(d.qpos[3:7])
  yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
  proj = track_lib.project(info["track"], position, info["track_index"])
  return {
    "position": position,
    "rotation": rot,
    "yaw": yaw,
    "upright": rot[2, 2],
    "speed": jnp.linalg.norm(d.qvel[0:2]),
    "heading_error": _wrap_angle(yaw - proj.heading),
    "proj": proj,
  }


def tracking_sensor(variant: str, d, info, steering) -> jax.Array:
  """The (16,) float32 sensor vector of ``variant`` for one env (MJX data ``d``, its ``info``
  and its steering angle in units of the lock)."""
  kin = kinematics(d, info)
  rot, yaw, proj = kin["rotation"], kin["yaw"], kin["proj"]
  v_body = rot.T @ d.qvel[0:3]
  throttle = info["last_action"][0]
  if variant == "world":
    values = [
      v_body[0] / 10.0,
      v_body[1],
      d.qvel[5],
      kin["position"][0] / 100.0,
      kin["position"][1] / 100.0,
      jnp.cos(yaw),
      jnp.sin(yaw),
      d.qvel[0] / 10.0,
      d.qvel[1] / 10.0,
      steering,
      throttle,
    ]
    present = jnp.stack(values)
    return jnp.pad(present, (0, SENSOR_SIZE - len(values))).astype(jnp.float32)
  present = jnp.stack(
    [
      v_body[0] / 10.0,
      v_body[1],
      d.qvel[5],
      proj.lateral,
      kin["heading_error"],
      steering,
      throttle,
      (info["route_length"] - info["progress"]) / 100.0,
    ]
  )
  if variant == "route":
    return jnp.pad(present, (0, SENSOR_SIZE - present.shape[0])).astype(jnp.float32)
  track = info["track"]
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  to_car = jnp.array([[c, s], [-s, c]])
  ahead = jnp.stack([track_lib.point_at(track, proj.arc + a)[0] for a in _LOOKAHEAD])
  ahead = (ahead - kin["position"]) @ to_car.T
  return jnp.concatenate([present, ahead.reshape(-1) / 10.0]).astype(jnp.float32)


__all__ = ["kinematics", "tracking_sensor"]
