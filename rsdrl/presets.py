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
  # The paper's Table I protocol (eval/table.py runs it): Adam 1e-4, a 1e6 buffer, Alg. 1 with
  # a fixed temperature, the same gradient steps per env step for all rows; the tracking
  # sensor's present state only (no look-ahead), the RGB front camera, randomised weather over
  # the 64 training layouts (the held-out evaluation uses the default weather).
  "paper": {
    "config": {
      "learning_rate": 1e-4,
      "replay_capacity": 1_000_000,
      # Fixed alpha = 1.0, picked by a sweep under this protocol on the TRAINING layouts
      # (docs/results/alpha_sweep_paper_cpu.json: 0.2, 0.5, 1.0, learned; one seed each):
      # 1.0 had the lowest RMSE (0.144 m against 0.204 m at 0.2), the highest return and the
      # smallest critic loss; at 0.2 the policy entropy collapsed to -3. (An earlier sweep in the
      # cpu-quick regime, lr 1e-3 and 60k steps, had picked 0.2: alpha_sweep_cpu.json.)
      "learn_alpha": False,
      "init_alpha": 1.0,
      # One gradient step per 32 transitions (64 envs, 2 updates per vectorised step), for
      # every row. It was one per 8 (64 envs x 8): the sensor rows ran so
      # (docs/results/table1_u8/), but one seed of an image row is then about 265k conv
      # updates, and the 32x32 bf16 SAC fusion update measured 2.6 ms at batch 256 on an H100
      # (docs/results/bench_gpu_sac_32px_protocol.json): 690 s of updates alone, more than
      # one 10-minute GPU command, and a part cannot resume in a later command (its 1e6
      # buffer does not travel). At one per 32 a seed is about 66k updates (about 3 min).
      # SAC fusion reached every held-out goal from 7.3k updates in the time-to-agent bench
      # (docs/results/bench_gpu_time_to_agent.json), so 66k is not starved.
      # 256 envs x 8 updates (the same one per 32) since commit 3cd5745: at 64 x 2, one seed
      # of SAC fusion ran 2,290 env steps/s on an H100 (two parts side by side) and stopped at
      # 1.05M of its ~2.1M env steps in 460 s. At 64 envs the MJX step is latency-bound (the
      # H200 steps 16,384 envs in 10.5 ms), so 4x the envs per vectorised step cost about the
      # same per step, and the loop's time goes to the updates.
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
      # 32x32: about 4x fewer conv FLOPs and bytes than 64x64 (docs/perf_notes.md), so that
      # one seed of an image row fits one 10-minute GPU command. Sensor rows render no image,
      # so this changes nothing for them.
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
