"""Scoring a run's seeds: every seed's agent driving the same routes in one compiled, vmapped
rollout, and the per-seed results a part records (summary, discounted return, route traces)."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from eval import evaluate
from rsdrl import agent_file
from rsdrl.agent_load import load_agent
from rsdrl.cpu import cpu_step_chunk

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


def _load(source: Path, env, seed: int, which: str):
  """One seed's agent from a run folder or a kept-agents file (``rsdrl.agent_file``)."""
  if Path(source).is_file():
    return agent_file.load(source, env, seed, which)
  return load_agent(source, env, seed, which)


def discounted_returns(reward, alive, discounts) -> dict:
  """{gamma: per-route sum_t gamma^t r_t over the route's steps} from (R, T) traces."""
  reward = np.where(np.asarray(alive) > 0, np.asarray(reward, np.float64), 0.0)
  t = np.arange(reward.shape[1])
  return {g: (reward * float(g) ** t).sum(1) for g in discounts}


def rollout_seeds(
  run_dir: Path, config, env, routes: int, max_steps, which: tuple[str, ...] = ("final",)
) -> dict[str, dict]:
  """Every seed's agent of a run driving ``routes`` routes of ``env`` with the per-step traces,
  for each agent set in ``which`` ("final": the newest checkpoint, "val_best": the
  validation-best agents): ``{which: host arrays with a leading seed axis}``."""
  return rollout_route_sets(run_dir, config, {"": env}, routes, max_steps, which)[""]


def rollout_route_sets(
  source: Path,
  config,
  route_envs: dict,
  routes: int,
  max_steps,
  which=("final",),
  one_batch: bool | None = None,
  until_done: bool = True,
) -> dict[str, dict[str, dict]]:
  """``rollout_seeds`` on the routes of each env of ``route_envs`` ({name: env}, envs of one
  config but their layouts): ``{name: {which: per-seed arrays}}``. One trace and one compile
  serve every agent set and every route set (the agents differ only in their parameters, the
  route sets only in their layouts, both passed as arguments; road maps grown to one size): one
  run per route set, the agent sets side by side (``one_batch``, by default off a CPU; False:
  one run per agent set too). ``until_done``: `eval.evaluate.make_rollout`'s."""
  which = (which,) if isinstance(which, str) else tuple(which)
  if not which:
    raise ValueError('rollout_seeds needs at least one agent set ("final", "val_best")')
  first = next(iter(route_envs.values()))
  loaded = {w: [_load(source, first, i, w) for i in range(config.num_seeds)] for w in which}
  agent, template, _ = loaded[which[0]][0]
  # Each load builds its own template, whose static fields need not compare equal: stack the
  # leaves into the first seed's structure, the same for every set (so one trace serves all).
  treedef = jax.tree.structure(template)
  states = {
    w: jax.tree.unflatten(
      treedef, [jax.numpy.stack(x) for x in zip(*(jax.tree.leaves(s) for _, s, _ in seeds))]
    )
    for w, seeds in loaded.items()
  }
  key = jax.random.PRNGKey(0)
  policy = lambda obs, state: agent.act(state, obs, key, deterministic=True)  # noqa: E731
  rollout = evaluate.make_rollout(
    first, policy, routes, max_steps, trace=True, until_done=until_done
  )
  per_seed = jax.vmap(rollout.run, in_axes=(None, 0))
  data = {
    name: rollout.data if env is first else evaluate.route_data(env, routes)
    for name, env in route_envs.items()
  }
  data = evaluate.common_road_maps(data)
  if one_batch is None:  # a GPU steps a larger batch in about the time; a CPU does not
    one_batch = jax.default_backend() != "cpu"  # (docs/perf_notes.md, "Scoring a part")
  batch = routes * config.num_seeds * len(states)
  if jax.default_backend() == "cpu" and cpu_step_chunk(getattr(first, "nv", None), batch, 1):
    one_batch = False  # past the CPU's LAPACK limit in one batch (rsdrl.cpu)
  if not one_batch:
    run = jax.jit(per_seed)
    return {n: {w: jax.device_get(run(d, s)) for w, s in states.items()} for n, d in data.items()}
  # The agent sets side by side: one run of the compiled rollout per route set.
  stack = lambda trees: jax.tree.map(lambda *x: jax.numpy.stack(x), *trees)  # noqa: E731
  run = jax.jit(jax.vmap(per_seed, in_axes=(None, 0)))
  both = stack(list(states.values()))
  out = {}
  for name, d in data.items():
    res = jax.device_get(run(d, both))
    out[name] = {w: jax.tree.map(lambda x, j=j: x[j], res) for j, w in enumerate(states)}
  return out


def seed_slice(per_seed: dict, i: int) -> dict:
  """Seed ``i``'s arrays of a ``rollout_seeds`` result."""
  return {k: np.asarray(v[i]) for k, v in per_seed.items()}


def evaluate_run(
  source: Path, config, protocol: dict, which: tuple[str, ...] = ("final",), readings=READINGS
) -> dict[str, dict[str, list[dict]]]:
  """Scores every seed of a run's final checkpoint and / or its validation-best agents (the
  sets in ``which``; ``source``: the run folder or its kept-agents file) on the routes of each
  reading (one compile): ``{reading: {which: per-seed results}}``."""
  route_envs = {r: reading_env(config, r) for r in readings}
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
