"""Fixed-seed reference runs: a refactor must leave their ``metrics.jsonl`` unchanged.

    python -m tests.golden            # rewrites tests/golden/*.jsonl (only after a deliberate change)

Each case is a short ``python -m train`` command line (run in-process). ``tests/test_golden.py``
reruns them and compares every logged value except timings (``perf/*``) with the committed
files, so that restructuring code cannot silently change what a run computes.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

GOLDEN = Path(__file__).resolve().parent / "golden"

_COMMON = [
  "--seed",
  "3",
  "--set",
  "progress=false",
  "--set",
  "batch_size=32",
  "--set",
  "hidden_sizes=32,32",
  "--set",
  "updates_per_step=1",
]
# The probe env's settings shared by its cases.
_PROBE = [
  "--obs",
  "sensor",
  "--env",
  "tests.probe_env:Probe",
  "--num-envs",
  "8",
  "--set",
  "steps_per_epoch=20",
  "--set",
  "learning_starts=64",
  "--set",
  "replay_capacity=2000",
]
CASES = {
  # The probe env: SAC on the sensor vector, with the periodic evaluation.
  "probe_sac_sensor": [
    "--algo",
    "sac",
    *_PROBE,
    "--steps",
    "480",
    "--set",
    "eval_every=1",
    "--set",
    "eval_envs=4",
    "--set",
    "eval_steps=12",
    *_COMMON,
  ],
  # The probe env: DDPG on the sensor vector (its own losses, noise and target actor).
  "probe_ddpg_sensor": [
    "--algo",
    "ddpg",
    *_PROBE,
    "--steps",
    "320",
    "--set",
    "eval_every=0",
    *_COMMON,
  ],
  # The real env, the paper's configuration: SAC on CarTrack's camera image fused with the
  # sensor (16x16 RGB-D), episodes ending within the run (short episodes).
  "cartrack_sac_fusion": [
    "--algo",
    "sac",
    "--obs",
    "fusion",
    "--env",
    "CarTrack",
    "--num-envs",
    "4",
    "--steps",
    "400",
    "--set",
    "steps_per_epoch=50",
    "--set",
    "learning_starts=40",
    "--set",
    "replay_capacity=1000",
    "--set",
    "eval_every=0",
    "--set",
    "block_channels=8",
    "--set",
    "block_strides=2",
    "--set",
    "env.episode_length=30",
    "--set",
    "env.image_height=16",
    "--set",
    "env.image_width=16",
    *_COMMON,
  ],
}


def run_case(name: str, workdir: Path) -> list[dict]:
  """Runs case ``name`` into ``workdir`` and returns its records without timings."""
  from train import cli

  run = workdir / name
  code = cli.main(CASES[name] + ["--run", str(run)])
  if code != 0:
    raise RuntimeError(f"golden case {name} exited with {code}")
  records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
  return [{k: v for k, v in r.items() if not k.startswith("perf/")} for r in records]


def main(argv=None) -> int:
  names = (argv if argv is not None else sys.argv[1:]) or list(CASES)
  GOLDEN.mkdir(exist_ok=True)
  with tempfile.TemporaryDirectory() as tmp:
    for name in names:
      records = run_case(name, Path(tmp))
      (GOLDEN / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
      print(f"wrote {GOLDEN / name}.jsonl ({len(records)} records)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
