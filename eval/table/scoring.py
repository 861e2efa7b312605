"""Scoring a part's seeds on its readings' routes (through `eval.agents.rollout_route_sets`, one
compiled rollout), and the per-seed results a part records (summary, discounted return, route
traces)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval import evaluate
from eval.agents import compile_route_sets, rollout_route_sets, seed_slice

READINGS = ("held_out", "train_map")  # the route sets a part is scored on (see ``reading_env``)


def reading_env(config, reading: str):
  """The route env of a reading: "held_out", the 25 held-out layouts (the protocol's score);
  "train_map", 25 fixed routes of the training layouts (the paper's "routes designated on the
  map" its agents trained on), both in the default weather."""
  if reading == "held_out":
    return evaluate.held_out_env(config)
  if reading == "train_map":
    return evaluate.train_map_env(config)
  raise ValueError(f"unknown reading {reading!r}; valid: {', '.join(READINGS)}")


def discounted_returns(reward, alive, discounts) -> dict:
  """{gamma: per-route sum_t gamma^t r_t over the route's steps} from (R, T) traces."""
  reward = np.where(np.asarray(alive) > 0, np.asarray(reward, np.float64), 0.0)
  t = np.arange(reward.shape[1])
  return {g: (reward * float(g) ** t).sum(1) for g in discounts}


def route_envs_of(config, readings=READINGS) -> dict:
  return {r: reading_env(config, r) for r in readings}


def compile_scoring(config, protocol: dict, which: tuple[str, ...] = ("final",)) -> dict:
  """Builds the readings' route envs and compiles the program that ``evaluate_run`` runs for
  agents of ``config`` (nothing is run): ``evaluate_run`` with the envs returned then starts
  from the compiled program. A part does this in a thread while its seeds train."""
  route_envs = route_envs_of(config)
  e = protocol["eval"]
  compile_route_sets(config, route_envs, e["routes"], e["max_steps"], which)
  return route_envs


def evaluate_run(
  source: Path,
  config,
  protocol: dict,
  which: tuple[str, ...] = ("final",),
  readings=READINGS,
  route_envs: dict | None = None,
) -> dict[str, dict[str, list[dict]]]:
  """Scores every seed of a run's final checkpoint and / or its validation-best agents (the
  sets in ``which``; ``source``: the run folder or its kept-agents file) on the routes of each
  reading (one compile): ``{reading: {which: per-seed results}}``. ``route_envs``: the
  readings' envs if built already ({reading: env}, e.g. by ``compile_scoring``)."""
  route_envs = route_envs or route_envs_of(config, readings)
  e = protocol["eval"]
  per_reading = rollout_route_sets(source, config, route_envs, e["routes"], e["max_steps"], which)
  return {
    r: {w: seed_results(per_seed, config) for w, per_seed in per_set.items()}
    for r, per_set in per_reading.items()
  }


def seed_results(per_seed: dict, config) -> list[dict]:
  """Per-seed summaries, discounted returns and best / worst route traces of a rollout."""
  results = []
  for i in range(config.num_seeds):
    per_route = seed_slice(per_seed, i)
    best, worst = best_and_worst(per_route)
    scalars = {k: v.tolist() for k, v in per_route.items() if v.ndim == 1}
    # The objective the agent was trained for, beside the undiscounted return the summary has
    # (eval/table/speed_trade.py): the mean over the routes of sum_t gamma^t r_t.
    discounted = discounted_returns(per_route["reward"], per_route["alive"], (config.discount,))[
      config.discount
    ]
    results.append(
      {
        "seed_index": i,
        "summary": evaluate.summarize(per_route),
        "discounted_return": {"discount": config.discount, "mean": float(discounted.mean())},
        "per_route": scalars,
        "best": route_trace(per_route, best),
        "worst": route_trace(per_route, worst),
      }
    )
  return results


def best_and_worst(per_route: dict) -> tuple[int, int]:
  """Best: lowest RMSE among completed routes (any if none); worst: a failed route if any
  (highest RMSE among them), else the highest RMSE."""
  rmse = np.asarray(per_route["rmse"], np.float64)
  goal = np.asarray(per_route["goal_reached"]) > 0.5
  ok = np.flatnonzero(goal) if goal.any() else np.arange(rmse.size)
  bad = np.flatnonzero(~goal) if (~goal).any() else np.arange(rmse.size)
  return int(ok[np.argmin(rmse[ok])]), int(bad[np.argmax(rmse[bad])])


def route_trace(per_route: dict, i: int, stride: int = 1) -> dict:
  """Route ``i``'s driven path over its ideal route, with its RMSE and whether it reached the
  goal (the report's path plots)."""
  alive = np.asarray(per_route["alive"][i]) > 0
  path = np.asarray(per_route["position"][i])[alive][::stride]
  return {
    "route": int(i),
    "rmse": float(per_route["rmse"][i]),
    "goal_reached": bool(per_route["goal_reached"][i] > 0.5),
    "path": np.round(path, 3).tolist(),
    "ideal": np.round(np.asarray(per_route["route_xy"][i]), 3).tolist(),
  }
