"""The tiny `python -m train` options on the probe env that the CLI tests share (the same
settings: the compiled chunk is shared through the compilation cache)."""

PROBE = ["--env", "tests.probe_env:Probe", "--obs", "sensor", "--num-envs", "8"]
SMALL = [
  "--set",
  "steps_per_epoch=20",
  "--set",
  "learning_starts=64",
  "--set",
  "hidden_sizes=16,16",
  "--set",
  "batch_size=32",
  "--set",
  "replay_capacity=2000",
  "--set",
  "progress=false",
  "--set",
  "checkpoint_every=2",
  "--set",
  "eval_every=4",
  "--set",
  "eval_steps=12",
  "--set",
  "eval_envs=4",
]
