"""The ``data`` mesh of a run and where each leaf of its train state lives on it: the envs and
the replay buffer's env axis split over the devices, everything else replicated; and the
divisibility checks those splits need."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from rsdrl.config import Config

DATA = "data"  # the mesh axis the envs and the replay buffer are split over


def make_mesh(devices: int | None = None) -> Mesh:
  """A 1-D ``data`` mesh over the first ``devices`` of ``jax.devices()`` (None: all of them, on
  every host). Several processes (``rsdrl.distributed``) need every device in the mesh."""
  available = jax.devices()
  if devices is not None and devices > len(available):
    raise ValueError(
      f"devices={devices} but only {len(available)} {jax.default_backend()} device(s) are visible"
    )
  if devices is not None and jax.process_count() > 1 and devices != len(available):
    raise ValueError(
      f"devices={devices}: a run over {jax.process_count()} processes uses all "
      f"{len(available)} devices (leave devices unset)"
    )
  return Mesh(np.array(available[: devices or len(available)]), (DATA,))


def state_shardings(mesh: Mesh, state):
  """Where each leaf of a ``TrainState`` (or its shape) lives: env axes split over ``data``
  (env state and tallies ``(num_seeds, num_envs, ...)``, buffer rows ``(num_seeds, capacity,
  num_envs, ...)``), everything else (agent, keys, counters) replicated."""
  replicated = NamedSharding(mesh, P())
  by_env = NamedSharding(mesh, P(None, DATA))
  by_env_column = NamedSharding(mesh, P(None, None, DATA))
  s = state.seeds
  like = lambda tree, sharding: jax.tree.map(lambda _: sharding, tree)  # noqa: E731
  seeds = s.replace(
    agent=like(s.agent, replicated),
    env_state=like(s.env_state, by_env),
    buffer=s.buffer.replace(
      data=like(s.buffer.data, by_env_column), insert_pos=replicated, count=replicated
    ),
    key=replicated,
    episodes=replicated,
    tally=like(s.tally, by_env),
  )
  return state.replace(seeds=seeds, iteration=replicated, learn_from=replicated)


def check_divisible(config: Config, num_devices: int, sample_shards: int) -> None:
  """The splits must be even; the message names the sizes and a fix (before anything compiles)."""
  if sample_shards % num_devices:
    raise ValueError(f"sample_shards={sample_shards} must be a multiple of {num_devices} devices")
  split = f"the {num_devices} devices of the data mesh"
  if sample_shards != num_devices:
    split = f"the {sample_shards} sample shards"
  for key, value, by in [
    ("num_envs", config.num_envs, num_devices),
    ("num_envs", config.num_envs, sample_shards),
    ("batch_size", config.batch_size, sample_shards),
  ]:
    if value % by:
      what = f"the {by} devices of the data mesh" if by == num_devices else split
      raise ValueError(
        f"{key}={value} must divide by {what} (each device holds {key} / devices): set "
        f"{key} to {by * max(1, round(value / by))}, or --devices to a divisor of {value}"
      )


__all__ = ["DATA", "check_divisible", "make_mesh", "state_shardings"]
