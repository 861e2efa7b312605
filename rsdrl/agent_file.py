"""Kept agents: a run's scored agents in one small file that loads without the run folder.

``export(run_dir, path)`` writes ``path`` (flax msgpack): the run's config and, for each agent
set ("final": the newest checkpoint; "val_best": the validation-best agents), every seed's
actor and critic parameters, temperature and step. Target networks and optimiser states are
left out: a kept agent acts and is scored, it does not resume training. ``load(path, env)``
returns what ``rsdrl.agent_load.load_agent`` returns.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from rsdrl import agent_load, checkpoint
from rsdrl.config import Config

FORMAT = "rsdrl-agents/1"
KEPT = ("actor_params", "critic_params", "log_alpha", "step")  # what ``act`` reads, and the step


def _kept(state_dict: dict) -> dict:
  return {k: jax.tree.map(np.asarray, v) for k, v in state_dict.items() if k in KEPT}


def export(
  run_dir: Path, path: Path, env, which=checkpoint.WHICH, extra: dict | None = None
) -> Path:
  """Writes the seeds' agents of each set in ``which`` that the run has to ``path``, with
  ``extra`` (JSON-serialisable; ``read_extra`` returns it)."""
  run_dir, path = Path(run_dir), Path(path)
  config = checkpoint.read_config(run_dir)
  sets, steps = {}, {}
  for w in which:
    if w == "val_best" and not checkpoint.steps(run_dir, w):
      continue
    # Every seed in one restore of the checkpoint, on their stacked seed axis.
    sets[w] = _kept(serialization.to_state_dict(agent_load.load_agents(run_dir, env, w)[1]))
    steps[w] = checkpoint.steps(run_dir, w)[0]
  if not sets:
    raise checkpoint.RunError(f"{run_dir} has no agents to keep (no checkpoint)")
  payload = {
    "format": FORMAT,
    "config": json.dumps(config.to_dict()),
    "env_steps": steps,
    "sets": sets,
    "extra": json.dumps(extra or {}),
  }
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(path.name + ".tmp")
  tmp.write_bytes(serialization.msgpack_serialize(payload))
  tmp.replace(path)
  return path


def read(path: Path) -> dict:
  """The file's payload; ValueError naming the file when it is no kept-agents file."""
  path = Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"{path}: no such kept-agents file (expected a .msgpack file)")
  try:
    payload = serialization.msgpack_restore(path.read_bytes())
  except Exception as e:  # noqa: BLE001 - msgpack raises several kinds on a damaged file
    raise ValueError(f"{path}: not a kept-agents file ({type(e).__name__})") from None
  if not isinstance(payload, dict) or payload.get("format") != FORMAT:
    raise ValueError(f"{path}: not a kept-agents file (expected format {FORMAT!r})")
  return payload


def read_extra(path: Path) -> dict:
  return json.loads(read(path).get("extra", "{}"))


def config_of(path: Path) -> Config:
  return Config.from_dict(json.loads(read(path)["config"]))


def load(path: Path, env, seed_index: int = 0, which: str = "final"):
  """(agent module, agent state of seed ``seed_index``, config) from a kept-agents file; the
  state's target networks and optimiser states are zeros."""
  agent, stacked, config = load_all(path, env, which)
  if not 0 <= seed_index < config.num_seeds:
    raise ValueError(f"seed_index {seed_index} out of range: {path} has {config.num_seeds} seed(s)")
  return agent, jax.tree.map(lambda x: x[seed_index], stacked), config


def load_all(path: Path, env, which: str = "final"):
  """(agent module, every seed's agent state stacked on a leading seed axis, config) from a
  kept-agents file read once; as ``load``, the target networks and optimiser states are zeros."""
  payload = read(path)
  config = Config.from_dict(json.loads(payload["config"]))
  if which not in payload["sets"]:
    raise ValueError(f"{path} has no {which!r} agents; it has {', '.join(payload['sets'])}")
  kept = jax.tree.map(jnp.asarray, payload["sets"][which])
  agent, state = zero_state(config, env, kept, num_seeds=config.num_seeds)
  return agent, state, config


def zero_state(config: Config, env, kept: dict | None = None, num_seeds: int | None = None):
  """(agent module, an agent state of ``config`` on ``env``): zeros, but the entries of
  ``kept`` (a state dict of ``KEPT`` keys). The structure, shapes and dtypes of what ``load``
  returns (with ``num_seeds``: of what ``load_all`` returns, a leading seed axis), so a program
  compiled for one serves the other."""
  agent, shapes = agent_load.template(config, env)
  lead = () if num_seeds is None else (num_seeds,)
  state = jax.tree.map(
    lambda s: jnp.zeros(lead + s.shape, s.dtype), serialization.to_state_dict(shapes)
  )
  state.update(kept or {})
  return agent, serialization.from_state_dict(shapes, state)


__all__ = [
  "FORMAT",
  "KEPT",
  "config_of",
  "export",
  "load",
  "load_all",
  "read",
  "read_extra",
  "zero_state",
]
