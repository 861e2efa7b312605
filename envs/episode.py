"""A CarTrack episode's bookkeeping: the running values in `info` and the per-step metrics.

`state.metrics` holds brax's per-step increments: summed over an episode's steps they give the
episode's statistic (`EPISODE_METRICS`; docs/training.md, "Metrics").
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

EPISODE_METRICS = (
  "episode_return",
  "episode_length",
  "goal_reached",
  "collision",
  "lane_departure",
  "distance",
  "lateral_rmse",
  "route_completion",
)

# The running values that restart at the route's first state after a done step.
_RUNNING = ("progress", "step_count", "last_action", "episode_return", "distance", "lateral_sq_sum")


def start_info(rng, layout, track, proj, route_length, obstacles, weather) -> dict[str, Any]:
  """`info` of a fresh episode on `track`, starting at the projection `proj` of the car."""
  zero = jnp.float32(0.0)
  return {
    "rng": rng,
    "layout": jnp.asarray(layout, jnp.int32),
    "track": track,
    "track_index": proj.index,
    "arc": proj.arc,
    "progress": zero,
    "route_length": route_length,
    "obstacles": obstacles,
    "weather": weather,
    "start_index": proj.index,
    "start_arc": proj.arc,
    "step_count": jnp.int32(0),
    "ended": zero,
    "last_action": jnp.zeros(2),
    "truncation": zero,
    "episode_return": zero,
    "distance": zero,
    "lateral_sq_sum": zero,
  }


def start_metrics() -> dict[str, jax.Array]:
  return {k: jnp.float32(0.0) for k in EPISODE_METRICS}


def restart_if_ended(info: dict) -> dict:
  """After a done step, the episode's running values restart from the route's first state.

  brax's `AutoResetWrapper` puts back the first `pipeline_state` but keeps `info`; the route
  (track, start, length, obstacles, weather) is the same, so only these values go back."""
  ended = info["ended"] > 0
  start = {k: jnp.zeros_like(info[k]) for k in _RUNNING}
  start.update(track_index=info["start_index"], arc=info["start_arc"])
  info.update({k: jnp.where(ended, v, info[k]) for k, v in start.items()})
  return info


def record_step(
  metrics,
  info,
  *,
  reward,
  goal,
  collision,
  lane_departure,
  truncation,
  done,
  proj,
  progress,
  step_distance,
  last_action,
):
  """(metrics, info) after one step: the per-step increments and the running values.

  `collision` and `lane_departure` are the step's booleans (a lane departure counts as a lane
  departure, not as a collision); `proj` is the car's projection on the track."""
  steps = info["step_count"] + 1
  lateral_sq_sum = info["lateral_sq_sum"] + proj.lateral**2
  # The two ratios telescope from their value one step ago, which is 0 at an episode's start.
  completion = lambda p: jnp.clip(p / info["route_length"], 0.0, 1.0)
  prev_rmse = jnp.sqrt(info["lateral_sq_sum"] / jnp.maximum(info["step_count"], 1))
  metrics = dict(metrics)  # brax's wrappers keep their own keys here
  metrics.update(
    episode_return=reward,
    episode_length=jnp.float32(1.0),
    goal_reached=goal.astype(jnp.float32),
    collision=(collision & ~lane_departure).astype(jnp.float32),
    lane_departure=lane_departure.astype(jnp.float32),
    distance=step_distance,
    lateral_rmse=jnp.sqrt(lateral_sq_sum / steps) - prev_rmse,
    route_completion=completion(progress) - completion(info["progress"]),
  )
  info = dict(info)
  info.update(
    rng=jax.random.fold_in(info["rng"], 1),
    track_index=proj.index,
    arc=proj.arc,
    progress=progress,
    step_count=steps,
    ended=done,
    last_action=last_action,
    truncation=truncation.astype(jnp.float32),
    episode_return=info["episode_return"] + reward,
    distance=info["distance"] + step_distance,
    lateral_sq_sum=lateral_sq_sum,
  )
  return metrics, info
