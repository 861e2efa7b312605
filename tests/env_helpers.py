"""Helpers of the env tests (tests/test_env_*.py); their fixtures are in conftest.py."""

import jax.numpy as jnp
import numpy as np
from envs import track as track_lib
from envs.control import _quat_yaw


def _with_pose(state, x, y, yaw, speed=0.0):
  d = state.pipeline_state
  qpos = d.qpos.at[0:2].set(jnp.array([x, y])).at[3:7].set(_quat_yaw(jnp.float32(yaw)))
  qvel = jnp.zeros_like(d.qvel).at[0:2].set(speed * jnp.array([np.cos(yaw), np.sin(yaw)]))
  return state.replace(pipeline_state=d.replace(qpos=qpos, qvel=qvel))


def _on_route(state, lateral=0.0):
  """Pose the car on its route's start, offset sideways by `lateral` metres."""
  track = state.info["track"]
  pos, heading = track_lib.point_at(track, state.info["arc"], lateral)
  return _with_pose(state, float(pos[0]), float(pos[1]), float(heading), speed=5.0)


def _yaw(state):
  q = state.pipeline_state.qpos
  return float(2 * jnp.arctan2(q[6], q[3]))
