"""Tuned settings, apart from the mechanisms: the backend presets and the named protocols.

``resolve(config, backend)`` is the one function that turns a partial ``Config`` (keys left
``None``) into a complete one, from the backend's preset. (Keys whose ``None`` has a meaning of
its own, such as ``critic_learning_rate``, stay None: ``Config.critic_lr`` reads them.)
``protocol_base(name)`` is the starting Config of a named protocol. An explicit value always
wins. ``--help`` prints what it resolves to on the current backend.
"""

from __future__ import annotations

import jax

from rsdrl.config import Config, random_steps

# Per backend: many envs and a big buffer on an accelerator, a few dozen envs on a CPU.
BACKENDS = {
  "gpu": dict(
    num_envs=2048,
    steps_per_epoch=50,
    updates_per_step=8,
    batch_size=512,
    learning_starts=100_000,
    total_steps=20_000_000,
    replay_capacity=1_000_000,
  ),
  "cpu": dict(
    num_envs=32,
    steps_per_epoch=100,
    updates_per_step=4,
    batch_size=256,
    learning_starts=5_000,
    total_steps=200_000,
    # Smaller where observations carry an image (see resolve).
    replay_capacity=100_000,
  ),
}
CPU_IMAGE_REPLAY_CAPACITY = 20_000
MAX_CHUNK_STEPS = 10

# Named protocols: settings shared by every row of an experiment, so that rows differ only in
# algo and obs. "config": keys of Config; "env": env keys (env_overrides). `protocol_base`
# turns one into a Config; an explicit --set still wins over it.
PROTOCOLS: dict[str, dict] = {
  # The paper's Table I protocol (eval/table/ runs it): Adam 1e-4, a 1e6 buffer, Alg. 1 with
  # a fixed temperature, the same gradient steps per env step for all rows; the tracking
  # sensor's present state only (no look-ahead), the RGB front camera, randomised weather over
  # the 64 training layouts (the held-out evaluation uses the default weather).
  "paper": {
    "config": {
      "learning_rate": 1e-4,
      "replay_capacity": 1_000_000,
      # Fixed alpha = 1.0: the lowest RMSE on the training layouts of a sweep under this
      # protocol (0.2, 0.5, 1.0, learned; docs/perf_notes.md, "The Table I protocol's settings").
      "learn_alpha": False,
      "init_alpha": 1.0,
      # One gradient step per 32 transitions for every row, as 256 envs x 8 updates per
      # vectorised step: about 66k updates per seed (docs/perf_notes.md, "The Table I
      # protocol's settings", for what a part costs on a GPU).
      "num_envs": 256,
      "updates_per_step": 8,
      "batch_size": 256,
      "steps_per_epoch": 50,
      "learning_starts": 5_000,
      "total_episodes": 5_000,
    },
    "env": {
      "sensor": "route",
      "camera_depth": False,
      # 32x32: about 4x fewer conv FLOPs and bytes than 64x64 (docs/perf_notes.md). Sensor
      # rows render no image, so this changes nothing for them.
      "image_height": 32,
      "image_width": 32,
      "randomize_weather": True,
      "layouts": "train",
    },
    # Per obs: learner speed options of the rows with an image (rsdrl.agent_lib.LearnerOptions):
    # bf16 convs and dense layers with float32 params, optimiser state, LayerNorm and losses
    # (1.45x on the fusion update: docs/results/bench_gpu_h200_sac_fusion.json). Not the update
    # order (reuse_critic_features), which would make the algorithm differ between rows.
    "obs_config": {
      "image": {"compute_dtype": "bfloat16"},
      "fusion": {"compute_dtype": "bfloat16"},
    },
  },
}


# A driving agent from the sensor on a 2-core CPU in under a minute, compile included
# (docs/results/cpu_sac_sensor_quick/: 100% of the held-out routes): small heads, a higher
# learning rate, fewer random steps. `make train PROTOCOL=cpu-quick` (OBS=sensor on a CPU).
# It fixes the envs and the update ratio too, so it means the same run on a GPU (the time to
# agent of `make bench`).
PROTOCOLS["cpu-quick"] = {
  "config": {
    "num_envs": 32,
    "updates_per_step": 4,
    "steps_per_epoch": 100,
    "replay_capacity": 100_000,
    "hidden_sizes": (64, 64),
    "learning_rate": 1e-3,
    "batch_size": 128,
    "learning_starts": 2_000,
    "total_steps": 60_000,
    "eval_every": 0,
  },
  "env": {},
}


def protocol_base(name: str, obs: str | None = None) -> Config:
  """The Config of a named protocol (keys it does not fix keep their defaults); with ``obs``,
  that observation's keys of the protocol too (``obs_config``) and ``obs`` itself."""
  if name not in PROTOCOLS:
    raise ValueError(f"unknown protocol {name!r}; valid choices: {', '.join(PROTOCOLS)}")
  p = PROTOCOLS[name]
  keys = dict(p["config"])
  if obs is not None:
    keys.update(p.get("obs_config", {}).get(obs, {}), obs=obs)
  return Config(**keys, env_overrides=tuple(sorted(p["env"].items())))


def backend_name(backend: str | None = None) -> str:
  backend = backend or jax.default_backend()
  return "cpu" if backend == "cpu" else "gpu"


def _chunk(steps_per_epoch: int) -> int:
  return max(d for d in range(1, MAX_CHUNK_STEPS + 1) if steps_per_epoch % d == 0)


def resolve(config: Config, backend: str | None = None) -> Config:
  """``config`` with every key left ``None`` filled in (a protocol's keys are already set in
  ``protocol_base``)."""
  name = backend_name(backend)
  preset = dict(BACKENDS[name])
  if name == "cpu" and config.obs != "sensor":
    preset["replay_capacity"] = CPU_IMAGE_REPLAY_CAPACITY
  filled = {k: v for k, v in preset.items() if getattr(config, k) is None}
  steps_per_epoch = config.steps_per_epoch or preset["steps_per_epoch"]
  if config.chunk_steps is None:
    filled["chunk_steps"] = _chunk(steps_per_epoch)
  if "replay_capacity" in filled:
    # A preset buffer grows to hold the random steps and two steps of every env.
    n = config.num_envs or preset["num_envs"]
    starts = (
      config.learning_starts if config.learning_starts is not None else preset["learning_starts"]
    )
    filled["replay_capacity"] = max(filled["replay_capacity"], (random_steps(starts, n) + 1) * n)
  return config.replace(**filled)
