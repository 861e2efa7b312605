"""rsdrl environments: the MJX car-on-track world (brax `Env` interface).

    import envs
    env = envs.load("CarTrack", config_overrides={"obs": "sensor"})
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))

Registered names (`envs.names()`): "CarTrack" (the default world, no obstacles) and
"CarTrackObstacles" (three obstacles per route and randomised weather). Both are registered
with brax too, as "rsdrl_CarTrack" and "rsdrl_CarTrackObstacles".
"""

from __future__ import annotations

from envs import brax_compat  # noqa: F401  (first: quiets mjx's import, fixes brax on jax>=0.10)
import dataclasses
import importlib
import sys
import typing
import warnings
from typing import Any
from collections.abc import Mapping

from brax import envs as brax_envs

from envs.episode import EPISODE_METRICS
from envs.driving import CarTrack
from envs.driving_config import OBS_MODES, SENSOR_SIZE, Config
from envs.wrappers import AutoReset, wrap_for_training

_REGISTRY: dict[str, dict[str, Any]] = {
  "CarTrack": {},
  "CarTrackObstacles": {"num_obstacles": 3, "randomize_weather": True},
}


def names() -> tuple[str, ...]:
  return tuple(_REGISTRY)


def default_config(name: str = "CarTrack") -> Config:
  """The named env's config (a frozen dataclass; `dataclasses.replace` or overrides change it)."""
  if name not in _REGISTRY:
    raise ValueError(f"unknown env {name!r}; valid names: {', '.join(names())}")
  return dataclasses.replace(Config(), **_REGISTRY[name])


def make_config(
  name: str = "CarTrack",
  config: Config | None = None,
  config_overrides: Mapping[str, Any] | None = None,
) -> Config:
  """Validated config: `config` (or the named default) with `config_overrides` applied. Values
  must already be typed (the CLI parses strings once, at the edge)."""
  config = config or default_config(name)
  overrides = dict(config_overrides or {})
  valid = [f.name for f in dataclasses.fields(Config)]
  unknown = sorted(set(overrides) - set(valid))
  if unknown:
    raise ValueError(f"unknown env config key(s) {unknown}; valid keys: {', '.join(valid)}")
  return dataclasses.replace(config, **overrides)  # Config validates itself


def held_out_overrides() -> dict[str, Any]:
  """Config overrides of the evaluation variant of any env: the held-out layouts (disjoint
  from training) in the fixed default weather."""
  return {"layouts": "eval", "randomize_weather": False}


def validation_overrides() -> dict[str, Any]:
  """Config overrides of the validation variant of any env: the validation layouts (disjoint
  from training and from the held-out ones) in the fixed default weather. They choose the
  validation-best checkpoint (`val_every`); the held-out layouts only ever score it."""
  return {"layouts": "val", "randomize_weather": False}


def load(
  name: str = "CarTrack",
  config: Config | None = None,
  config_overrides: Mapping[str, Any] | None = None,
) -> CarTrack:
  """Builds the named env. Bad names or values raise before anything is compiled."""
  return CarTrack(make_config(name, config, config_overrides))


def _module_of(spec: str):
  """(module, env name) of an env spec: a registry name, or MODULE:NAME for another module
  that follows the same convention (`load(name, config_overrides)`, `wrap_for_training(env)`,
  optionally `held_out_overrides()`)."""
  if ":" not in spec:
    return sys.modules[__name__], spec
  module_name, name = spec.split(":", 1)
  try:
    module = importlib.import_module(module_name)
  except ImportError as e:
    raise ValueError(f"cannot import env module {module_name!r}: {e}") from None
  missing = [f for f in ("load", "wrap_for_training") if not callable(getattr(module, f, None))]
  if missing:
    raise ValueError(f"env module {module_name!r} has no {' / '.join(missing)}()")
  return module, name


def make(
  spec: str = "CarTrack",
  config_overrides: Mapping[str, Any] | None = None,
  *,
  held_out: bool = False,
  validation: bool = False,
  wrap: bool = True,
):
  """The one way to build an env from a spec (a registry name or MODULE:NAME), as training
  (`wrap=True`: auto-reset) and evaluation use it. `held_out=True` gives the evaluation variant
  (held-out layouts, fixed weather) where the module has one, else the same env;
  `validation=True` the validation variant (`validation_overrides`) likewise. Raises
  ValueError naming the valid choices on a bad name or key, before anything is compiled."""
  module, name = _module_of(spec)
  overrides = dict(config_overrides or {})
  if held_out and validation:
    raise ValueError("an env is either the held-out variant or the validation one, not both")
  if held_out and hasattr(module, "held_out_overrides"):
    overrides.update(module.held_out_overrides())
  if validation and hasattr(module, "validation_overrides"):
    overrides.update(module.validation_overrides())
  elif validation:
    warnings.warn(
      f"env module {module.__name__!r} has no validation_overrides(): its validation env is "
      "its training env, so val_best is chosen on the training layouts",
      stacklevel=2,
    )
  env = module.load(name, config_overrides=overrides)
  return module.wrap_for_training(env) if wrap else env


def config_types(spec: str) -> dict[str, type] | None:
  """{key: type} of an env spec's config keys (for the CLI's parser), None where unknown."""
  module, name = _module_of(spec)
  if module is not sys.modules[__name__]:
    return None
  hints = typing.get_type_hints(Config)
  return {f.name: hints[f.name] for f in dataclasses.fields(default_config(name))}


for _name in _REGISTRY:
  brax_envs.register_environment(
    f"rsdrl_{_name}", lambda _n=_name, **kw: load(_n, config_overrides=kw)
  )

__all__ = [
  "EPISODE_METRICS",
  "OBS_MODES",
  "SENSOR_SIZE",
  "AutoReset",
  "CarTrack",
  "Config",
  "config_types",
  "default_config",
  "held_out_overrides",
  "load",
  "make",
  "make_config",
  "names",
  "validation_overrides",
  "wrap_for_training",
]
