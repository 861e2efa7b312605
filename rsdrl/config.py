"""One flat, frozen training config: algorithm, networks, replay, loop and logging.

A ``Config`` validates itself on construction (``__post_init__``), so an invalid one cannot
exist: every range and finiteness check runs once, whenever a config is built or changed with
``replace``, always before anything is traced. Keys left ``None`` are "chosen by the preset":
``rsdrl.presets.resolve`` fills them from the backend (thousands of envs on a GPU, a few dozen
on a CPU) and from a named protocol. Each key's documentation is in its field's metadata
(``FIELDS[name].metadata["doc"]``), which the CLI's ``--help`` prints beside the resolved value.

A ``Config`` never parses strings: ``parse_overrides`` turns ``--set key=value`` into typed
values by each key's type, called once at the edge (``train/cli.py``, the benchmarks). Env-side keys live in ``env_overrides`` (as sorted ``(key, value)``
pairs, so the config stays hashable) and are handed to ``envs.make`` untouched, where the env's
own config checks them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import typing
from typing import Any

ALGOS = ("sac", "ddpg")
COMPUTE_DTYPES = ("float32", "bfloat16")
CONV_IMPLS = ("lax", "patches", "rows")

# Keys that may change between a checkpoint and its resume: budgets, logging, bookkeeping.
RESUMABLE_KEYS = frozenset(
  {
    "total_steps",
    "total_episodes",
    "checkpoint_every",
    "eval_every",
    "eval_envs",
    "eval_steps",
    "val_every",
    "val_envs",
    "progress",
    "log_every",
    "chunk_steps",
    "devices",
  }
)


# Keys added after runs were checkpointed: left out of the fingerprint while at their default, so
# that those runs (whose configs lack them, i.e. hold the default) still resume.
LATER_KEYS = frozenset({"flat_optimizer", "conv_impl"})


def _key(default, doc: str, check: str = "", choices: tuple = ()):
  """A config field. ``check``: "pos" (> 0), "nonneg" (>= 0), "unit" ([0, 1]), "frac" ((0, 1]);
  every float is also checked for finiteness. ``choices``: the valid values of a string."""
  return dataclasses.field(
    default=default, metadata={"doc": doc, "check": check, "choices": choices}
  )


@dataclasses.dataclass(frozen=True)
class Config:
  """All knobs of a run. ``None``: chosen by the preset (``rsdrl.presets.resolve``)."""

  # What to train.
  algo: str = _key("sac", "learning algorithm", choices=ALGOS)
  obs: str = _key("fusion", "observation: camera + tracking sensor, camera only, or sensor only")
  env: str = _key("CarTrack", "env name in the envs registry, or MODULE:NAME")
  seed: int = _key(0, "random seed", "nonneg")
  num_seeds: int = _key(1, "independent seeds trained side by side under vmap", "pos")
  devices: int | None = _key(
    None,
    "devices of the data mesh (envs and replay split over them, gradients averaged). None: all "
    "devices of every host; N: the first N (num_envs and batch_size must divide by it)",
    "pos",
  )

  # Budget and loop shape.
  total_steps: int | None = _key(None, "budget: env transitions over all envs (one seed)", "pos")
  total_episodes: int | None = _key(
    None,
    "budget in finished episodes per seed: a seed that has finished this many keeps its agent "
    "as it was then (no more updates), and training stops at the first epoch end where every "
    "seed has",
    "pos",
  )
  num_envs: int | None = _key(None, "parallel envs per seed, over all devices", "pos")
  steps_per_epoch: int | None = _key(
    None,
    "vectorised env steps per epoch (logging, eval and checkpoints happen between epochs)",
    "pos",
  )
  chunk_steps: int | None = _key(
    None,
    "vectorised env steps per jitted call; a stop request (SIGINT/SIGTERM) is seen between calls. "
    "None: the largest divisor of steps_per_epoch that is at most 10",
    "pos",
  )
  updates_per_step: int | None = _key(None, "gradient steps per vectorised env step", "pos")
  learning_starts: int | None = _key(
    None, "env transitions of uniform random actions before learning starts", "nonneg"
  )
  batch_size: int | None = _key(None, "transitions per gradient step", "pos")

  # Optimisation (paper: Adam, lr 1e-4).
  learning_rate: float = _key(1e-4, "Adam learning rate of the actor (paper: 1e-4)", "pos")
  critic_learning_rate: float | None = _key(None, "None: learning_rate", "pos")
  alpha_learning_rate: float | None = _key(None, "None: learning_rate", "pos")
  discount: float = _key(0.99, "discount gamma", "unit")
  tau: float = _key(0.005, "Polyak factor: target <- (1 - tau) target + tau online", "frac")
  max_grad_norm: float = _key(0.0, "global gradient-norm clip; 0: no clipping", "nonneg")

  # SAC.
  init_alpha: float = _key(1.0, "initial SAC temperature alpha", "pos")
  learn_alpha: bool = _key(True, "tune alpha towards target_entropy (False: alpha fixed)")
  target_entropy: float | None = _key(None, "None: -action_size (-2 on CarTrack)")
  # DDPG.
  exploration_noise: float = _key(0.1, "std of DDPG's Gaussian action noise", "nonneg")

  # Networks (paper Sec. "Sensor Data Fusion").
  image_features: int = _key(100, "image branch output features (paper: 100)", "pos")
  sensor_features: int = _key(16, "sensor branch output features (paper: 16)", "pos")
  block_channels: tuple = _key((32, 64), "channels of each residual block", "pos")
  block_strides: tuple = _key((2, 2), "stride of each residual block", "pos")
  convs_per_block: int = _key(2, "convolutions in each residual block", "pos")
  hidden_sizes: tuple = _key((256, 256), "MLP widths of the actor and critic heads", "pos")
  shared_encoder: bool = _key(False, "critics share one encoder, the actor reads it (SAC-AE/DrQ)")
  augment: bool = _key(False, "DrQ random shift (pad 4, random crop) of sampled images")
  # Learner speed options (rsdrl/agent_lib.py, docs/perf_notes.md); the defaults are exact.
  compute_dtype: str = _key(
    "float32", "arithmetic of convs and dense layers (params stay float32)", choices=COMPUTE_DTYPES
  )
  fused_critics: bool = _key(False, "the twin critics as one vmapped ensemble (exact)")
  reuse_critic_features: bool = _key(
    False, "actor loss against the pre-update critics, reusing their features (brax's order)"
  )
  concat_actor_obs: bool = _key(False, "the actor on obs and next_obs in one batch (exact)")
  flat_optimizer: bool = _key(False, "Adam on one flat vector per network (optax.flatten)")
  conv_impl: str = _key(
    "lax",
    "conv arithmetic: lax (lax.conv_general_dilated), patches (strided slices and one matrix "
    "product, which a vmap over seeds or critics batches as a GEMM, not a grouped conv) or rows "
    "(patches with the slices along the width only, for convs of row stride 1 that do not "
    "widen)",
    choices=CONV_IMPLS,
  )

  # Replay.
  replay_capacity: int | None = _key(None, "replay transitions over all envs of a seed", "pos")
  checkpoint_buffer: bool | None = _key(
    None, "save the replay buffer and env state in checkpoints (exact resume). None: when <= 1 GiB"
  )

  # Logging, eval, checkpoints (in epochs).
  checkpoint_every: int = _key(10, "epochs between checkpoints; 0: only at the end", "nonneg")
  eval_every: int = _key(10, "epochs between evaluations on held-out layouts; 0: none", "nonneg")
  eval_envs: int = _key(16, "episodes of each periodic evaluation", "pos")
  eval_steps: int = _key(1000, "step limit of each periodic evaluation", "pos")
  val_every: int = _key(
    0,
    "epochs between validations on the validation layouts, which keep each seed's "
    "validation-best agent in val_best/ (eval_steps steps each); 0: none",
    "nonneg",
  )
  val_envs: int = _key(32, "episodes of each validation (the same ones every time)", "pos")
  log_every: int = _key(1, "epochs between metrics.jsonl / TensorBoard records", "pos")
  progress: bool = _key(True, "show a progress bar")

  # Env-side overrides, as sorted (key, value) pairs so the config stays hashable.
  env_overrides: tuple = ()

  def __post_init__(self):
    _validate(self)

  def replace(self, **kwargs) -> Config:
    return dataclasses.replace(self, **kwargs)

  def to_dict(self) -> dict:
    d = dataclasses.asdict(self)
    d["env_overrides"] = dict(self.env_overrides)
    return d

  @classmethod
  def from_dict(cls, d: dict) -> Config:
    d = {k: v for k, v in d.items() if k in FIELDS}
    d["env_overrides"] = tuple(sorted(dict(d.get("env_overrides", {})).items()))
    for name, value in d.items():
      if isinstance(value, list):
        d[name] = tuple(value)
    return cls(**d)

  @property
  def critic_lr(self) -> float:
    """The critics' learning rate (``critic_learning_rate``; None: ``learning_rate``)."""
    return self.learning_rate if self.critic_learning_rate is None else self.critic_learning_rate

  @property
  def alpha_lr(self) -> float:
    """The temperature's learning rate (``alpha_learning_rate``; None: ``learning_rate``)."""
    return self.learning_rate if self.alpha_learning_rate is None else self.alpha_learning_rate

  @property
  def resolved(self) -> bool:
    """True when no key is left to the preset."""
    return all(getattr(self, k) is not None for k in PRESET_KEYS)

  def fingerprint(self) -> str:
    """Hash of everything a checkpoint's shapes and semantics depend on."""
    d = {
      k: v
      for k, v in self.to_dict().items()
      if k not in RESUMABLE_KEYS and not (k in LATER_KEYS and v == FIELDS[k].default)
    }
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


FIELDS = {f.name: f for f in dataclasses.fields(Config)}
# Keys the preset must fill (the optional keys whose None has no meaning of its own).
PRESET_KEYS = (
  "total_steps",
  "num_envs",
  "steps_per_epoch",
  "chunk_steps",
  "updates_per_step",
  "learning_starts",
  "batch_size",
  "replay_capacity",
)


# jax.random.PRNGKey keeps 32 bits of a seed: larger ones would alias smaller ones.
_SEED_LIMIT = 2**32


def _validate(config: Config) -> None:
  """Type, range and finiteness of every set key, then the cross-key rules once resolved.
  Raises ValueError naming the key, the value and what is valid."""
  for name, f in FIELDS.items():
    value = getattr(config, name)
    if value is None or name == "env_overrides":
      continue
    check, choices = f.metadata.get("check", ""), f.metadata.get("choices", ())
    if choices and value not in choices:
      raise ValueError(f"unknown {name} {value!r}; valid choices: {', '.join(choices)}")
    values = value if isinstance(value, tuple) else (value,)
    if isinstance(value, tuple) and not value:
      raise ValueError(f"config key {name!r} must not be empty")
    if isinstance(value, tuple) and not all(
      isinstance(v, int) and not isinstance(v, bool) for v in value
    ):  # widths, channels and strides
      raise ValueError(f"config key {name!r} must be whole numbers, got {value!r}")
    for v in values:
      if isinstance(v, bool) or not isinstance(v, (int, float)):
        continue
      if isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"config key {name!r} must be a finite number, got {value!r}")
      if check == "pos" and not v > 0:
        kind = "integer" if isinstance(v, int) else "number"
        raise ValueError(f"config key {name!r} must be a positive {kind}, got {value!r}")
      if check == "nonneg" and not v >= 0:
        raise ValueError(f"config key {name!r} must be >= 0, got {value!r}")
      if check == "unit" and not 0.0 <= v <= 1.0:
        raise ValueError(f"config key {name!r} must be in [0, 1], got {value!r}")
      if check == "frac" and not 0.0 < v <= 1.0:
        raise ValueError(f"config key {name!r} must be in (0, 1], got {value!r}")
  if not config.seed < _SEED_LIMIT:
    raise ValueError(
      f"config key 'seed' must be below 2**32 = {_SEED_LIMIT} (the PRNG key keeps 32 bits of "
      f"it), got {config.seed}"
    )
  if len(config.block_channels) != len(config.block_strides):
    raise ValueError(
      "config keys 'block_channels' and 'block_strides' must have one entry per block, got "
      f"{config.block_channels} and {config.block_strides}"
    )
  if config.resolved:
    _validate_sizes(config)


def random_steps(learning_starts: int, num_envs: int) -> int:
  """Vectorised steps of uniform random actions: at least 2, so the buffer holds a transition."""
  return max(2, math.ceil(learning_starts / num_envs))


def _validate_sizes(config: Config) -> None:
  """The rules between loop sizes; the messages name a fix that the parser accepts."""
  n = config.num_envs
  per_env = max(2, math.ceil(config.replay_capacity / n))
  if config.replay_capacity < 2 * n:
    raise ValueError(
      f"replay_capacity={config.replay_capacity} must hold at least two steps of all {n} envs: "
      f"set --set replay_capacity={2 * n} or more, or lower --num-envs"
    )
  random_iters = random_steps(config.learning_starts, n)
  if random_iters >= per_env:
    fix = f"set --set replay_capacity={(random_iters + 1) * n} or more"
    if per_env > 2:
      fix += f", or --set learning_starts={(per_env - 1) * n} or less"
    raise ValueError(
      f"learning_starts={config.learning_starts} needs {random_iters} steps of each of the {n} envs "
      f"before learning, which does not fit in replay_capacity={config.replay_capacity} "
      f"({per_env} steps of each env): {fix}"
    )
  if config.batch_size > config.replay_capacity:
    raise ValueError(
      f"batch_size={config.batch_size} is above replay_capacity={config.replay_capacity}: a "
      "batch would draw more transitions than the buffer can ever hold: set --set "
      f"batch_size={config.replay_capacity} or less, or --set "
      f"replay_capacity={config.batch_size} or more"
    )
  if config.steps_per_epoch % config.chunk_steps:
    raise ValueError(
      f"chunk_steps={config.chunk_steps} must divide steps_per_epoch={config.steps_per_epoch}"
    )


_HINTS = typing.get_type_hints(Config)
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def parse_value(key: str, text: str, hint: Any = None) -> Any:
  """``text`` as a value of type ``hint`` (a type hint; None: a literal bool / int / float /
  str); ValueError naming the key and the expected type."""
  text = text.strip()
  args = [a for a in typing.get_args(hint) if a is not type(None)]
  optional = type(None) in typing.get_args(hint)
  typ = args[0] if args else hint
  if optional and text.lower() in ("none", "null"):
    return None
  try:
    if typ is None:  # untyped: the most specific literal
      for cast in (lambda t: parse_value(key, t, bool), int, float):
        try:
          return cast(text)
        except ValueError:
          pass
      return text
    if typ is bool:
      if text.lower() in _TRUE + _FALSE:
        return text.lower() in _TRUE
      raise ValueError
    if typ is int:
      number = float(text.replace("_", ""))
      if not number.is_integer():
        raise ValueError
      return int(number)
    if typ is float:
      return float(text)
    if typ is tuple:
      parts = [p for p in text.strip("()[] ").split(",") if p.strip()]
      numbers = [float(p) for p in parts]
      return tuple(int(x) if x.is_integer() and "." not in p else x for x, p in zip(numbers, parts))
    return text
  except (ValueError, OverflowError):
    name = getattr(typ, "__name__", str(typ))
    raise ValueError(f"bad value {text!r} for config key {key!r}: expected {name}") from None


def parse_overrides(pairs, env_types: dict | None) -> tuple[dict, dict]:
  """``["batch_size=128", "env.image_height=32"]`` -> (training overrides, env overrides),
  typed; ValueError naming the key and the valid keys. ``env_types``: {key: type} of the env's
  config (``envs.config_types``), None to take env values as literals."""
  agent, env = {}, {}
  for pair in pairs:
    if "=" not in pair:
      raise ValueError(f"--set expects KEY=VALUE, got {pair!r}")
    key, text = (part.strip() for part in pair.split("=", 1))
    if key.startswith("env."):
      key = key[4:]
      if key == "obs":
        raise ValueError("set the observation with --obs, not env.obs")
      if env_types is not None and key not in env_types:
        raise ValueError(
          f"unknown env config key {key!r}; valid keys: "
          + ", ".join(sorted(k for k in env_types if k != "obs"))
        )
      env[key] = parse_value(f"env.{key}", text, env_types[key] if env_types else None)
    else:
      if key not in FIELDS or key == "env_overrides":
        valid = ", ".join(sorted(k for k in FIELDS if k != "env_overrides"))
        raise ValueError(f"unknown config key {key!r}; valid keys: {valid}")
      agent[key] = parse_value(key, text, _HINTS[key])
  return agent, env
