"""Held-out route evaluation: one jitted rollout of every route at once, and the paper's RMSE.

The route set: route i (i < 25 by default, the paper's 25 routes) starts on held-out layout
i % num_eval_layouts (`layouts="eval"`, disjoint from the training layouts), from a start point
and a route length drawn from the fixed key fold_in(PRNGKey(ROUTE_SEED), i), in the default
(evaluation) weather. Every policy sees exactly the same routes.

Per route: the RMSE of the lateral offset from the lane centre over the driven steps (the
paper's "RMSE between the actual route and the ideal route from the waypoints"), the min and
max of its absolute value, the route completion (fraction of the route driven), whether the
goal was reached, and how the episode ended. Table I (`pool_statistics`): the mean of the
per-route RMSE; Min, Max and std of the absolute lateral error per step, pooled over the routes
(the paper's columns), and the spread of the per-route RMSE across routes (an extra). Failed
routes are counted and keep their driven steps in every statistic; none is dropped.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import track as track_lib
from eval import provenance
from rsdrl import rollout as rollout_lib

ROUTE_SEED = 2023
NUM_ROUTES = 25


def held_out_env(config, validation: bool = False):
  """The held-out route env of a run's config (`rsdrl.config.Config`): the run's env settings,
  evaluation layouts, fixed weather, no auto-reset. ``validation=True``: the validation layouts
  instead (the same routes, for diagnostics that must not read the held-out ones)."""
  overrides = {**dict(config.env_overrides), "obs": config.obs}
  return envs.make(
    config.env, overrides, held_out=not validation, validation=validation, wrap=False
  )


def train_map_env(config):
  """The run's own training layouts as a route env: the same fixed routes (starts and lengths
  from ``route_keys``) on the first training layouts, in the default weather, no auto-reset."""
  overrides = {**dict(config.env_overrides), "obs": config.obs, "randomize_weather": False}
  return envs.make(config.env, overrides, wrap=False)


def route_keys(num_routes: int = NUM_ROUTES):
  return jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(ROUTE_SEED), i))(
    jnp.arange(num_routes)
  )


def check_routes(env) -> None:
  """ValueError unless ``env`` has the held-out routes this module drives (CarTrack's)."""
  if not hasattr(env, "reset_to") or not hasattr(getattr(env, "config", None), "num_eval_layouts"):
    raise ValueError(
      f"the route evaluation drives CarTrack's routes (env.reset_to, env.config.num_eval_layouts); "
      f"{type(env).__name__} has none: evaluate a CarTrack or CarTrackObstacles run"
    )


def _zero_accumulators(num_routes: int) -> dict:
  zeros = jnp.zeros(num_routes)
  return {
    "steps": zeros,
    "abs_sum": zeros,
    "abs_sq_sum": zeros,
    "abs_min": jnp.full(num_routes, jnp.inf),
    "abs_max": zeros,
    "episode_return": zeros,
    "progress": zeros,
  }


def _accumulate(acc: dict, nxt, live, err) -> dict:
  """One step of the routes' accumulators; ``err``: the absolute lateral error [m]."""
  alive = live > 0
  return {
    "steps": acc["steps"] + live,
    "abs_sum": acc["abs_sum"] + live * err,
    "abs_sq_sum": acc["abs_sq_sum"] + live * err**2,
    "abs_min": jnp.where(alive, jnp.minimum(acc["abs_min"], err), acc["abs_min"]),
    "abs_max": jnp.where(alive, jnp.maximum(acc["abs_max"], err), acc["abs_max"]),
    "episode_return": acc["episode_return"] + live * nxt.reward,
    "progress": jnp.where(alive, nxt.info["progress"], acc["progress"]),
  }


def _error_stats(acc: dict) -> dict:
  """Each route's lateral RMSE and the accumulators of its absolute lateral error."""
  return {
    "rmse": jnp.sqrt(acc["abs_sq_sum"] / jnp.maximum(acc["steps"], 1)),
    **{k: acc[k] for k in ("abs_sum", "abs_sq_sum", "abs_min", "abs_max")},
    "max_offset": acc["abs_max"],
    "steps": acc["steps"],
  }


def _route_stats(result: rollout_lib.Rollout, start) -> dict:
  """The per-route values of ``make_rollout`` from a rollout and the routes' start state."""
  acc, sums = result.acc, result.sums
  return {
    **_error_stats(acc),
    "route_completion": jnp.clip(acc["progress"] / start.info["route_length"], 0.0, 1.0),
    "goal_reached": jnp.clip(sums["goal_reached"], 0.0, 1.0),
    "collision": jnp.clip(sums["collision"], 0.0, 1.0),
    "lane_departure": jnp.clip(sums["lane_departure"], 0.0, 1.0),
    "episode_return": acc["episode_return"],
    "timed_out": result.alive.astype(jnp.float32),
    **{f"sum/{k}": v for k, v in sums.items()},
  }


def _route_traces(steps, start, trace_points: int) -> dict:
  """Per-step traces (routes first) and each route's ideal path from its start."""
  lateral, position, reward, live = steps  # each with a leading (T,) axis
  fractions = jnp.linspace(0.0, 1.0, trace_points)

  def ideal(track, start_arc, length):
    return jax.vmap(lambda f: track_lib.point_at(track, start_arc + f * length)[0])(fractions)

  info = start.info
  return {
    "lateral": lateral.T,
    "position": jnp.swapaxes(position, 0, 1),
    "reward": reward.T,
    "alive": live.T,
    "route_xy": jax.vmap(ideal)(info["track"], info["arc"], info["route_length"]),
  }


def make_rollout(
  env,
  policy: Callable,
  num_routes: int = NUM_ROUTES,
  max_steps: int | None = None,
  trace: bool = False,
  trace_points: int = 128,
  until_done: bool = True,
):
  """Jitted `rollout(*args) -> per-route stats` of `policy(obs, *args) -> action` (batched) on
  the routes. Passing the agent's parameters as `args` (rather than closing over them) lets one
  compiled rollout score many checkpoints or seeds, e.g. under `jax.vmap`. The routes enter as
  an argument too: `rollout.run(data, *args)` is the function before jit and `rollout.data`
  these routes (`route_data`), so one compiled `run` drives another env's routes of the same
  shapes (`eval.table.scoring.rollout_route_sets`).

  A route's steps are those from its start up to and including the step that ends it (goal,
  crash or the time limit); later steps are masked out. Every value below is accumulated
  over those steps only, so it is the same whether `state.metrics` holds per-step increments
  (brax's convention, summed here) or running per-episode values (their flags are 0 until
  the last step, where the sum and the last value agree):
    rmse, abs_sum, abs_sq_sum, abs_min, abs_max, steps: the lateral offset's per-route
      accumulators (`pool_statistics` turns them into Table I);
    episode_return (sum of rewards), route_completion (progress / route length, in [0, 1]),
    goal_reached, collision, lane_departure (0/1), timed_out (still driving at max_steps);
    sum/<metric>: the sum of `state.metrics[<metric>]` over the route's steps.
  With `trace=True` also per step: lateral (R, T) [m], position (R, T, 2) [m], reward (R, T),
  alive (R, T) (1 on the route's steps), and route_xy (R, trace_points, 2): the ideal route,
  the lane centre from the start over the route's length. The rollout ends when every route
  has (`until_done=False`: after `max_steps` steps whatever happens).
  """
  check_routes(env)
  max_steps = max_steps or env.config.episode_length
  keys = route_keys(num_routes)

  lateral_of, position_of = jax.vmap(env.lateral_offset), jax.vmap(env.position)

  def accumulate(acc, nxt, live):
    return _accumulate(acc, nxt, live, jnp.abs(lateral_of(nxt)))

  def record(nxt, live):
    return lateral_of(nxt), position_of(nxt), nxt.reward, live

  def run(data, *policy_args):
    on = env.on_routes(data)
    state = jax.vmap(on.reset_to)(keys, jnp.arange(num_routes))
    result = rollout_lib.rollout(
      jax.vmap(on.step),
      lambda obs: policy(obs, *policy_args),
      state,
      max_steps,
      accumulate,
      _zero_accumulators(num_routes),
      record if trace else None,
      until_done,
    )
    out = _route_stats(result, state)
    if trace:
      out.update(_route_traces(result.trace, state, trace_points))
    return out

  jitted = jax.jit(run)

  def rollout(*policy_args):
    return jitted(rollout.data, *policy_args)

  rollout.run, rollout.data = run, route_data(env, num_routes)
  return rollout


def route_data(env, num_routes: int = NUM_ROUTES):
  """The layouts of ``env``'s first ``num_routes`` routes (route i on layout i %
  num_eval_layouts) as ``make_rollout``'s route argument."""
  return env.route_data(np.arange(num_routes) % env.config.num_eval_layouts)


def lateral_statistics(lateral, alive) -> dict:
  """Per-route accumulators of the absolute lateral error from a per-step trace, by the same
  per-step update as `make_rollout`'s (a route's error counts on its live steps).

  lateral: (R, T) signed offsets [m]; alive: (R, T), 1 on the steps that count (the route's
  steps up to its end), 0 after."""
  lateral, live = jnp.asarray(lateral, jnp.float32), jnp.asarray(alive, jnp.float32)
  zeros = jnp.zeros(lateral.shape[0])
  stand_in = SimpleNamespace(reward=zeros, info={"progress": zeros})  # the error's accumulators

  def step(acc, step_values):
    offset, step_live = step_values
    return _accumulate(acc, stand_in, step_live, jnp.abs(offset)), None

  acc, _ = jax.lax.scan(step, _zero_accumulators(lateral.shape[0]), (lateral.T, live.T))
  return {k: np.asarray(v, np.float64) for k, v in _error_stats(acc).items()}


def pool_statistics(per_route: dict) -> dict:
  """Table I's error statistics from per-route accumulators (see `make_rollout`).

  Two readings of the paper's Min / Max / std, both reported:
    step_abs_min, step_abs_max, step_abs_std: of the absolute lateral error over every step
      of every route, pooled (the paper: "the maximum and minimum error recorded along the
      route, as well as the error standard deviation ... from the initial to the terminal
      point"); step_abs_mean and step_rmse are the pooled mean and RMSE;
    rmse_mean, rmse_min, rmse_max, rmse_std: of the per-route RMSE across routes (the paper's
      "Mean" column is rmse_mean in both readings).
  Failed routes (no goal) keep their driven steps in every statistic."""
  r = {k: np.asarray(v, np.float64) for k, v in per_route.items()}
  rmse, steps = r["rmse"], r["steps"]
  total = max(float(steps.sum()), 1.0)
  mean = float(r["abs_sum"].sum()) / total
  mean_sq = float(r["abs_sq_sum"].sum()) / total
  return {
    "rmse_mean": float(rmse.mean()),
    "rmse_min": float(rmse.min()),
    "rmse_max": float(rmse.max()),
    "rmse_std": float(rmse.std()),
    "step_abs_min": float(r["abs_min"].min()),
    "step_abs_max": float(r["abs_max"].max()),
    "step_abs_mean": mean,
    "step_abs_std": float(np.sqrt(max(mean_sq - mean**2, 0.0))),
    "step_rmse": float(np.sqrt(mean_sq)),
    "steps": int(steps.sum()),
  }


def summarize(per_route: dict) -> dict:
  """Table I statistics (`pool_statistics`), plus completion and outcome counts and rates."""
  r = {k: np.asarray(v, np.float64) for k, v in per_route.items()}
  goal = r["goal_reached"] > 0.5
  return {
    "routes": int(goal.size),
    **pool_statistics(per_route),
    "max_offset": float(r["abs_max"].max()),
    "route_completion": float(r["route_completion"].mean()),
    "goals": int(goal.sum()),
    "failed": int((~goal).sum()),
    "failed_routes": [int(i) for i in np.flatnonzero(~goal)],
    "goal_rate": float(goal.mean()),
    "collision_rate": float(r["collision"].mean()),
    "lane_departure_rate": float(r["lane_departure"].mean()),
    "timeout_rate": float(r["timed_out"].mean()),
    "episode_return": float(r["episode_return"].mean()),
  }


def reference_policy(obs):
  """The pure-pursuit lane keeper on the tracking sensor (a sanity row, not a learner)."""
  from envs.control import lane_keeping_action

  sensor = obs["sensor"] if isinstance(obs, dict) else obs
  return jax.vmap(lane_keeping_action)(sensor)


def policy_from_run(
  run_dir: str | Path, seed_index: int = 0, which: str = "final", step: int | None = None
):
  """(deterministic batched policy, run config) from the latest checkpoint of a run, or from
  its validation-best agent (``which="val_best"``); ``step``: of that env step (the config and
  the agent both come from it)."""
  from rsdrl import agent_load, checkpoint

  if step is None:
    step = agent_load.agent_step(Path(run_dir), which)
  config = checkpoint.read_config(Path(run_dir), step)
  agent_module, agent_state, config = agent_load.load_agent(
    Path(run_dir), held_out_env(config), seed_index, which, step
  )

  def policy(obs):
    return agent_module.act(agent_state, obs, jax.random.PRNGKey(0), deterministic=True)

  return policy, config


def heldout(make_policy: Callable, params, env=None, routes: int = NUM_ROUTES) -> dict:
  """The `summarize` dict (RMSE and outcomes) of ``make_policy(params, deterministic=True)`` on
  the first ``routes`` held-out routes. ``make_policy``: from ``rsdrl.train`` or
  ``rsdrl.load_policy``, or brax's (its policies' (action, extras) are read too). ``env``: a
  held-out env, an env name, or None: both built from ``make_policy.config`` (rsdrl's)."""
  if env is None or isinstance(env, str):
    config = getattr(make_policy, "config", None)
    if config is None:
      raise ValueError(
        "this make_policy carries no config: pass the held-out env, e.g. "
        "envs.make(name, {'obs': ...}, held_out=True, wrap=False)"
      )
    env = held_out_env(config if env is None else config.replace(env=env))
  env = getattr(env, "unwrapped", env)  # the routes reset and step the bare env
  key = jax.random.PRNGKey(0)

  def policy(obs, params):
    action = make_policy(params, deterministic=True)(obs, key)
    return action[0] if isinstance(action, tuple) else action

  per_route = jax.device_get(make_rollout(env, policy, routes)(params))
  return summarize(per_route)


def markdown_table(rows: list[tuple[str, dict]]) -> str:
  lines = [
    "| Method | RMSE mean [m] | RMSE min | RMSE max | RMSE std | route completion | goal | lane departure | collision |",
    "|---|---|---|---|---|---|---|---|---|",
  ]
  for name, s in rows:
    lines.append(
      f"| {name} | {s['rmse_mean']:.3f} | {s['rmse_min']:.3f} | {s['rmse_max']:.3f} | "
      f"{s['rmse_std']:.3f} | {100 * s['route_completion']:.1f}% | {100 * s['goal_rate']:.0f}% | "
      f"{100 * s['lane_departure_rate']:.0f}% | {100 * s['collision_rate']:.0f}% |"
    )
  return "\n".join(lines) + "\n"


def write_json(path: Path, payload: dict) -> None:
  provenance.write_atomic(path, json.dumps(payload, indent=2))
