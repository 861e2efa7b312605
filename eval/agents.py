"""Every seed's agents of a run folder or a kept-agents file driving route sets in one
compiled, vmapped rollout: the scoring behind Table I, `python -m eval --agents`, the speed
trade and the scoring bench."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from envs import track as track_lib
from eval import evaluate
from rsdrl import agent_file
from rsdrl.agent_load import load_agents
from rsdrl.cpu import cpu_step_chunk


def load_seeds(source: Path, env, which: str):
  """(agent module, every seed's agent state stacked on a leading seed axis) from a run folder
  or a kept-agents file, read once."""
  if Path(source).is_file():
    return agent_file.load_all(source, env, which)[:2]
  return load_agents(source, env, which)[:2]


def rollout_route_sets(
  source: Path,
  config,
  route_envs: dict,
  routes: int,
  max_steps,
  which=("final",),
  one_batch: bool | None = None,
  until_done: bool = True,
  program_env=None,
) -> dict[str, dict[str, dict]]:
  """Every seed's agents of ``source`` (a run folder or its kept-agents file) driving
  ``routes`` routes of each env of ``route_envs`` ({name: env}, envs of one config but their
  layouts) with the per-step traces, for each agent set in ``which`` ("final": the newest
  checkpoint, "val_best": the validation-best agents): ``{name: {which: host arrays with a
  leading seed axis}}``. One trace and one compile serve every agent set and every route set
  (the agents differ only in their parameters, the route sets only in their layouts, both
  passed as arguments; road maps grown to one size; a route set on random layouts, with no
  layouts to pass, gets a program of its own): one run per route set, the agent sets
  side by side (``one_batch``, by default off a CPU; False: one run per agent set too).
  ``until_done``: `eval.evaluate.make_rollout`'s. ``program_env``: the env whose rollout is
  compiled (default: the first of ``route_envs``); an env of the same config but its layouts
  drives the same program, e.g. the held-out one the scoring compiled."""
  which = _as_sets(which)
  first = next(iter(route_envs.values())) if program_env is None else program_env
  if own := _own_programs(route_envs, first):
    # A route set on random layouts has no layouts to pass as data: it drives its own program.
    args = (routes, max_steps, which, one_batch, until_done)
    shared = {n: e for n, e in route_envs.items() if n not in own}
    out = rollout_route_sets(source, config, shared, *args, program_env) if shared else {}
    out.update({n: rollout_route_sets(source, config, {n: e}, *args)[n] for n, e in own.items()})
    return {n: out[n] for n in route_envs}
  loaded = {w: load_seeds(source, first, w) for w in which}
  program, one_batch = _setup(first, loaded, config, routes, max_steps, until_done, one_batch)
  states, data = _arguments(program, first, loaded, route_envs, routes)
  run = program["run"]
  if not one_batch:
    return {n: {w: jax.device_get(run(d, s)) for w, s in states.items()} for n, d in data.items()}
  # The agent sets side by side: one run of the compiled rollout per route set.
  both, out = _stack(list(states.values())), {}
  for name, d in data.items():
    res = jax.device_get(run(d, both))
    out[name] = {w: jax.tree.map(lambda x, j=j: x[j], res) for j, w in enumerate(states)}
  return out


def compile_route_sets(
  config, route_envs: dict, routes: int, max_steps, which=("final",), until_done: bool = True
) -> None:
  """Traces and compiles the program ``rollout_route_sets`` runs for agents of ``config`` on
  ``route_envs`` (with its defaults) from agents of zeros, without running it: a later scoring
  of kept agents of the same shapes in this process starts from the compiled program (e.g.
  compiled in a thread while the agents train)."""
  which = _as_sets(which)
  first = next(iter(route_envs.values()))
  if own := _own_programs(route_envs, first):  # as rollout_route_sets runs them
    shared = {n: e for n, e in route_envs.items() if n not in own}
    for group in ([shared] if shared else []) + [{n: e} for n, e in own.items()]:
      compile_route_sets(config, group, routes, max_steps, which, until_done)
    return
  zeros = agent_file.zero_state(config, first, num_seeds=config.num_seeds)
  loaded = {w: zeros for w in which}
  program, one_batch = _setup(first, loaded, config, routes, max_steps, until_done, None)
  states, data = _arguments(program, first, loaded, route_envs, routes)
  # Every route set and agent set has the same shapes (road maps grown to one size).
  agents = _stack(list(states.values())) if one_batch else next(iter(states.values()))
  program["run"].lower(next(iter(data.values())), agents).compile()


def _own_programs(route_envs: dict, first) -> dict:
  """The route envs on random layouts (no bank, so no route data) other than ``first``: each
  draws its tracks in its own resets, so it cannot drive ``first``'s program."""
  return {
    n: e
    for n, e in route_envs.items()
    if e is not first and not getattr(e.unwrapped, "num_layouts", 0)
  }


def _as_sets(which) -> tuple[str, ...]:
  which = (which,) if isinstance(which, str) else tuple(which)
  if not which:
    raise ValueError('rollout_route_sets needs at least one agent set ("final", "val_best")')
  return which


def _setup(first, loaded: dict, config, routes: int, max_steps, until_done, one_batch):
  """(the process's program for these agents on ``first``'s routes, whether it runs the agent
  sets side by side)."""
  agent = next(iter(loaded.values()))[0]
  if one_batch is None:  # a GPU steps a larger batch in about the time; a CPU does not
    one_batch = jax.default_backend() != "cpu"  # (docs/perf_notes.md, "Scoring a part")
  batch = routes * config.num_seeds * len(loaded)
  if jax.default_backend() == "cpu" and cpu_step_chunk(getattr(first, "nv", None), batch, 1):
    one_batch = False  # past the CPU's LAPACK limit in one batch (rsdrl.cpu)
  return _program(first, agent, config, routes, max_steps, until_done, one_batch), one_batch


def _arguments(program: dict, first, loaded: dict, route_envs: dict, routes: int):
  """({agent set: the seeds' states stacked}, {route set: its route data}): the program's
  arguments, in the shapes and types its compile saw."""
  # Each load builds its own template, whose static fields need not compare equal: put the
  # leaves into one structure, the program's first (so one trace serves every set and every
  # later call), as host arrays: a checkpoint restores committed device arrays, a kept-agents
  # file host ones, and jit compiles a program per argument sharding.
  template = next(iter(loaded.values()))[1]
  treedef = program.setdefault("treedef", jax.tree.structure(template))
  states = {
    w: jax.tree.unflatten(treedef, [np.asarray(x) for x in jax.tree.leaves(stacked)])
    for w, (_, stacked) in loaded.items()
  }
  program_data = program["data"]
  data = {
    name: program_data if env is first else evaluate.route_data(env, routes)
    for name, env in route_envs.items()
  }
  # The program's own road map sets the size too, so that its compile serves the route sets.
  data = track_lib.common_road_maps({**data, None: program_data})
  data.pop(None)
  return states, data


def _stack(trees: list):
  return jax.tree.map(lambda *x: jax.numpy.stack(x), *trees)


# The scoring programs of this process, by what they are built from: a part's scoring, its
# re-scoring, `python -m eval --agents` and the speed trade of one run drive the same program
# (jit keeps one compile per argument shape) instead of tracing and compiling it again.
_PROGRAMS: dict = {}


def _program(env, agent, config, routes: int, max_steps, until_done: bool, one_batch: bool):
  """{"run": the jitted rollout over seeds [and agent sets], "data": its routes' data} of
  agents of ``config`` on ``env``'s routes, built once per process for equal envs, configs
  and settings."""
  key = (type(env), env.config, config, routes, max_steps, until_done, one_batch)
  if key not in _PROGRAMS:
    policy_key = jax.random.PRNGKey(0)
    policy = lambda obs, state: agent.act(state, obs, policy_key, deterministic=True)
    rollout = evaluate.make_rollout(
      env, policy, routes, max_steps, trace=True, until_done=until_done
    )
    per_seed = jax.vmap(rollout.run, in_axes=(None, 0))
    run = jax.jit(jax.vmap(per_seed, in_axes=(None, 0)) if one_batch else per_seed)
    _PROGRAMS[key] = {"run": run, "data": rollout.data}
  return _PROGRAMS[key]


def seed_slice(per_seed: dict, i: int) -> dict:
  """Seed ``i``'s arrays of one agent set of a ``rollout_route_sets`` result."""
  return {k: np.asarray(v[i]) for k, v in per_seed.items()}
