"""rsdrl: residual sensor-fusion SAC / DDPG in JAX (networks, agents, replay, training loop).

``rsdrl.train(...)`` and ``rsdrl.load_policy(run_dir)`` (``rsdrl/api.py``) are imported on first
use, so that ``import rsdrl`` stays light.
"""

__all__ = ["load_policy", "train"]


def __getattr__(name: str):
  if name in __all__:
    from rsdrl import api

    return getattr(api, name)
  raise AttributeError(f"module 'rsdrl' has no attribute {name!r}")


def __dir__():
  return sorted([*globals(), *__all__])
