"""Registry of agents: each module exposes ``init``, ``act`` and ``update`` (see rsdrl.sac)."""

from __future__ import annotations

from types import ModuleType

from rsdrl import ddpg, sac
from rsdrl.config import ALGOS

_AGENTS = {"sac": sac, "ddpg": ddpg}
assert tuple(_AGENTS) == ALGOS


def get(algo: str) -> ModuleType:
  if algo not in _AGENTS:
    raise ValueError(f"unknown algo {algo!r}; valid choices: {', '.join(_AGENTS)}")
  return _AGENTS[algo]
