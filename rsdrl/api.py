"""``rsdrl.train``: the trainer's Python entry, in the shape of brax's ``train`` functions.

    import rsdrl
    make_policy, params, metrics = rsdrl.train(obs="sensor", total_steps=200_000)
    action = make_policy(params)(state.obs, key)

It resolves the config as ``python -m train`` does (a named protocol, the keys given, then the
backend preset), builds the envs with ``envs.make`` unless given one, trains with
``rsdrl.loop.run`` into ``run_dir`` (None: a temporary folder, removed afterwards) and loads the
final agent from its checkpoint. This module and ``load_policy`` are the only parts of ``rsdrl``
that build envs: like ``train/cli.py`` they are an entry point, and import ``envs`` when called.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from rsdrl.config import FIELDS, Config


def make_config(
  config: Config | Mapping | None = None,
  protocol: str | None = None,
  env_overrides: Mapping[str, Any] | None = None,
  **config_keys,
) -> Config:
  """The resolved Config: ``protocol``'s keys (for the obs trained), then ``config`` (a Config
  or a mapping of keys), then ``config_keys`` and ``env_overrides`` (env keys), then the
  backend preset for the keys still unset. ValueError on an unknown key or a bad value."""
  from rsdrl import presets

  keys = dict(config) if isinstance(config, Mapping) else {}
  keys.update(config_keys)
  unknown = sorted(set(keys) - set(FIELDS) | ({"env_overrides"} & set(keys)))
  if unknown:
    valid = ", ".join(sorted(k for k in FIELDS if k != "env_overrides"))
    raise ValueError(f"unknown config key(s) {unknown}; valid keys: {valid}")
  keys = {k: tuple(v) if isinstance(v, list) else v for k, v in keys.items()}
  if isinstance(config, Config):
    if protocol is not None:
      raise ValueError("pass protocol= or a Config, not both (a Config holds its protocol's keys)")
    base = config
  elif protocol is not None:
    base = presets.protocol_base(protocol, keys.get("obs", Config.obs))
  else:
    base = Config()
  merged = {**dict(base.env_overrides), **dict(env_overrides or {})}
  keys["env_overrides"] = tuple(sorted(merged.items()))
  return presets.resolve(base.replace(**keys))


def _envs_of(config: Config, env, asked_obs: str | None = None):
  """(config, training env, evaluation env, validation env or None) for ``env``: None or a
  spec (registry name or MODULE:NAME) builds them with ``envs.make``; an env object is trained
  on as given (a bare CarTrack gets the training auto-reset, its held-out variant evaluates, and
  its settings become the config's env keys)."""
  import envs

  if env is None or isinstance(env, str):
    config = config if env is None else config.replace(env=env)
    overrides = {**dict(config.env_overrides), "obs": config.obs}
    train_env = envs.make(config.env, overrides)
    eval_env = envs.make(config.env, overrides, held_out=True)
    val_env = envs.make(config.env, overrides, validation=True) if config.val_every else None
    return config, train_env, eval_env, val_env
  base = getattr(env, "unwrapped", env)
  if not isinstance(base, envs.CarTrack):
    return config, env, env, env if config.val_every else None
  if base.config.obs != config.obs:
    if asked_obs is not None:
      raise ValueError(f"obs={asked_obs!r}, but the env given has obs={base.config.obs!r}")
    config = config.replace(obs=base.config.obs)
  # The env's own settings, so that the run's config (and make_policy.config) rebuilds it.
  default = envs.Config()
  own = {
    f.name: getattr(base.config, f.name)
    for f in dataclasses.fields(base.config)
    if f.name != "obs" and getattr(base.config, f.name) != getattr(default, f.name)
  }
  config = config.replace(env="CarTrack", env_overrides=tuple(sorted(own.items())))
  train_env = env if env is not base else envs.wrap_for_training(env)

  def variant(overrides):
    return envs.wrap_for_training(envs.CarTrack(dataclasses.replace(base.config, **overrides)))

  val_env = variant(envs.validation_overrides()) if config.val_every else None
  return config, train_env, variant(envs.held_out_overrides()), val_env


def policy_factory(agent_module, config: Config, obs_spec) -> Callable:
  """``make_policy(params, deterministic=True) -> policy(obs, key) -> action`` of an agent
  module (``rsdrl.sac`` or ``rsdrl.ddpg``). The policy takes one observation or a batch
  (``obs_spec``: the shapes of one); ``make_policy.config`` is the run's config."""
  import jax

  single_ndim = [len(x.shape) for x in jax.tree.leaves(obs_spec)]

  def make_policy(params, deterministic: bool = True):
    def policy(obs, key):
      single = [x.ndim for x in jax.tree.leaves(obs)] == single_ndim
      batch = jax.tree.map(lambda x: x[None], obs) if single else obs
      action = agent_module.act(params, batch, key, deterministic=deterministic)
      return action[0] if single else action

    return policy

  make_policy.config = config
  return make_policy


def load_policy(run_dir: str | os.PathLike, which: str = "final", seed_index: int = 0):
  """(make_policy, params) of a run folder's newest checkpoint (``which="val_best"``: its
  validation-best agent), seed ``seed_index``; see ``policy_factory``."""
  import jax

  import envs
  from rsdrl import agent_load, checkpoint

  config = checkpoint.read_config(Path(run_dir))
  overrides = {**dict(config.env_overrides), "obs": config.obs}
  env = envs.make(config.env, overrides, held_out=True, wrap=False)
  agent, params, config = agent_load.load_agent(Path(run_dir), env, seed_index, which)
  obs_spec = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
  return policy_factory(agent, config, obs_spec), params


def train(
  config: Config | Mapping | None = None,
  env=None,
  run_dir: str | os.PathLike | None = None,
  progress_fn: Callable[[int, dict], None] | None = None,
  *,
  protocol: str | None = None,
  env_overrides: Mapping[str, Any] | None = None,
  resume: bool = False,
  log: Callable = print,
  **config_keys,
):
  """Trains an agent; returns ``(make_policy, params, metrics)`` as brax's trainers do.

  config: a ``Config``, a mapping of its keys, or None; ``**config_keys`` are more keys
    (``obs="fusion"``, ``total_steps=2_000_000``, ``seed=1``...), ``protocol`` a named
    protocol (``"paper"``, ``"cpu-quick"``: ``rsdrl/presets.py``), ``env_overrides`` env keys
    (``{"image_height": 32}``); keys left unset get the backend preset, as in ``python -m train``.
  env: None (the config's env), an env spec, or a brax env object (e.g. ``envs.load(...)``).
  run_dir: the run folder (checkpoints, ``metrics.jsonl``, TensorBoard); None: a temporary one.
  progress_fn: called as ``progress_fn(env_steps, metrics)`` after each logged epoch.
  make_policy(params, deterministic=True): ``policy(obs, key) -> action`` for one observation
    or a batch; params: the final agent state (seed 0); metrics: the last epoch's record
    (``metrics.jsonl``'s keys) with ``env_steps`` and ``episodes``.
  Raises ``rsdrl.checkpoint.RunError`` (a one-line reason) or ValueError before compiling."""
  asked = config_keys.get("obs", config.get("obs") if isinstance(config, Mapping) else None)
  config = make_config(config, protocol, env_overrides, **config_keys)
  config, train_env, eval_env, val_env = _envs_of(config, env, asked)
  with tempfile.TemporaryDirectory(prefix="rsdrl-") as tmp:
    folder = Path(run_dir) if run_dir is not None else Path(tmp) / "run"
    return _train_into(
      config, train_env, eval_env, val_env, folder, progress_fn, resume, log, run_dir is None
    )


def _train_into(config, train_env, eval_env, val_env, folder, progress_fn, resume, log, temp):
  import jax

  from rsdrl import agent_load, loop

  result = loop.run(
    config,
    train_env,
    folder,
    resume=resume,
    log=log,
    eval_env=eval_env,
    val_env=val_env,
    on_record=progress_fn,
    resume_hint="" if temp else "; resume with rsdrl.train(..., resume=True)",
  )
  agent, params, config = agent_load.load_agent(folder, eval_env)
  obs_spec = jax.eval_shape(eval_env.reset, jax.random.PRNGKey(0)).obs
  metrics = {**result["metrics"], "env_steps": result["env_steps"], "episodes": result["episodes"]}
  return policy_factory(agent, config, obs_spec), params, metrics
