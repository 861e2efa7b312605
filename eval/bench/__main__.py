"""Learner benchmark: gradient steps/s of SAC / DDPG per learner variant, obs mode and batch size,
the full training loop's speed, the device memory of buffer and networks, and each update's
floor from XLA's cost analysis.

    python -m eval.bench [--tiny] [--algos sac ddpg] [--obs fusion] [--batch 512]
                         [--variants baseline bf16 fused reuse fast] [--loop-variants ...]
                         [--sections updates memory loop brax_sac] [--brax-sac] [--sbs-* ...]
                         [--profile N]

Sections (each row names its settings; the JSON also holds the machine and every argument):
``updates``, ``memory`` and ``loop`` (eval/bench/learner.py), ``brax_sac``: this project's SAC
beside brax's (eval/bench/vs_brax.py), ``time_to_agent`` (eval/bench/time_to_agent.py).
Variants are learner options (``rsdrl.agent_lib.LearnerOptions``); ``baseline`` is the original
code path (float32, per-critic networks, actor against the updated critics).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys

import jax

import envs  # first: its quiet mjx import (envs/brax_compat.py)
from eval import provenance
from eval.bench import learner, time_to_agent, vs_brax
from eval.bench.common import VARIANTS, machine_info
from eval.bench.profile import keep_command_buffers
from rsdrl import presets
from rsdrl.config import ALGOS

SECTIONS = ("updates", "memory", "loop", "brax_sac", "time_to_agent")
DEFAULT_SECTIONS = ["updates", "memory", "loop"]

# The options: argparse keywords by name (--name-with-dashes). Those without a default of their
# own take it from DEFAULTS once the backend is known.
OPTIONS = {
  "tiny": {"action": "store_true", "help": "tiny CPU sizes (the schema test)"},
  "algos": {"nargs": "+", "choices": ALGOS},
  "obs": {"nargs": "+", "choices": envs.OBS_MODES},
  "batch": {"type": int, "nargs": "+"},
  "variants": {"nargs": "+", "choices": sorted(VARIANTS)},
  "sweep_variants": {
    "nargs": "*",
    "choices": sorted(VARIANTS),
    "help": "variants also timed at every --sweep-batch (default: baseline and fast)",
  },
  "sweep_batch": {"type": int, "nargs": "*"},
  "image_size": {"type": int},
  "updates": {"type": int, "help": "timed calls per repeat"},
  "repeats": {"type": int, "default": 3},
  "profile": {
    "type": int,
    "default": 0,
    "metavar": "N",
    "help": "also trace N updates of each case with jax.profiler: kernels, busy time, gaps",
  },
  "buffer_capacity": {"type": int},
  "memory_capacity": {"type": int},
  "memory_envs": {"type": int},
  "loop_variants": {"nargs": "*", "choices": sorted(VARIANTS)},
  "loop_obs": {"nargs": "*", "choices": envs.OBS_MODES},
  "loop_envs": {"type": int},
  "loop_steps_per_epoch": {"type": int},
  "loop_updates_per_step": {"type": int},
  "loop_batch": {"type": int},
  "loop_rows": {"type": int, "help": "replay rows per env in the loop"},
  "loop_epochs": {"type": int},
  "sections": {
    "nargs": "+",
    "choices": SECTIONS,
    "help": "sections to run (default: updates memory loop; --brax-sac adds brax_sac)",
  },
  "brax_sac": {"action": "store_true", "help": "add the brax SAC side-by-side"},
  "sbs_num_envs": {"type": int, "help": "side by side: envs"},
  "sbs_batch": {"type": int},
  "sbs_updates_per_step": {"type": int},
  "sbs_replay": {"type": int, "help": "replay transitions"},
  "sbs_learning_starts": {"type": int, "help": "random prefill"},
  "sbs_steps": {"type": int, "help": "env-step budget"},
  "sbs_steps_per_epoch": {"type": int, "help": "ours: steps per epoch"},
  "sbs_brax_epochs": {"type": int, "help": "brax: epochs (>= 2: steady)"},
  "sbs_hidden": {"type": int, "nargs": "+"},
  "sbs_episode_length": {"type": int, "help": "None: the env's (1000)"},
  "sbs_routes": {"type": int, "help": "held-out routes (25)"},
  "sbs_brax_first": {"action": "store_true", "help": "run brax's trainer first"},
  "tta_obs": {"choices": envs.OBS_MODES},
  "tta_protocol": {
    "default": "cpu-quick",
    "choices": sorted(presets.PROTOCOLS),
    "help": "time to agent: the protocol (rsdrl/presets.py)",
  },
  "tta_variant": {"choices": sorted(VARIANTS)},
  "tta_set": {"nargs": "*", "metavar": "KEY=VALUE", "help": "time to agent: --set keys"},
  "out": {"help": "JSON path, or a folder for its bench_<backend>.json (default docs/results/)"},
}

# Defaults of the options left None on the command line: (--tiny, GPU, CPU). --tiny is the CPU
# schema test's sizes; the side by side (sbs_*) takes the backend's training preset
# (rsdrl.presets.BACKENDS), sensor obs.
DEFAULTS = {
  "algos": (list(ALGOS), list(ALGOS), list(ALGOS)),
  "obs": (["sensor", "fusion"], ["fusion"], ["fusion"]),
  "batch": ([8], [512], [512]),
  "variants": (["baseline", "fast"], list(VARIANTS), ["baseline", "fast"]),
  "sweep_variants": ([], ["baseline", "fast"], ["baseline", "fast"]),
  "sweep_batch": ([], [256, 1024, 2048], [64]),
  "image_size": (8, 64, 64),
  "updates": (2, 30, 3),
  "buffer_capacity": (64, 100_000, 2_000),
  "memory_capacity": (256, 1_000_000, 20_000),
  "memory_envs": (4, 2048, 32),
  "loop_variants": ([], ["baseline", "fast"], ["baseline", "fast"]),
  "loop_obs": (["sensor"], ["fusion"], ["sensor"]),
  "loop_envs": (4, 2048, 32),
  "loop_steps_per_epoch": (4, 50, 20),
  "loop_updates_per_step": (1, 8, 4),
  "loop_batch": (8, 512, 256),
  "loop_rows": (16, 100, 200),
  "loop_epochs": (1, 3, 2),
  "sbs_num_envs": (4, 2048, 32),
  "sbs_batch": (8, 512, 256),
  "sbs_updates_per_step": (1, 8, 4),
  "sbs_replay": (256, 1_000_000, 100_000),
  "sbs_learning_starts": (0, 100_000, 5_000),
  "sbs_steps": (48, 5_000_000, 150_000),
  "sbs_steps_per_epoch": (12, 50, 100),
  "sbs_brax_epochs": (1, 2, 2),
  "sbs_hidden": ([8], [256, 256], [256, 256]),
  "sbs_episode_length": (20, 0, 0),
  "sbs_routes": (2, 25, 25),
  "tta_obs": ("sensor", "fusion", "sensor"),
  "tta_variant": ("baseline", "fast", "baseline"),
}


# Options whose 0 means "the default" (none, off); every other number must be at least 1.
ZERO_OK = ("sbs_episode_length", "sbs_learning_starts", "profile")


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
    prog="python -m eval.bench",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  for name, keywords in OPTIONS.items():
    p.add_argument("--" + name.replace("_", "-"), **keywords)
  return p


def _check(args, p: argparse.ArgumentParser) -> None:
  """Every number and path, before the first section compiles anything."""
  for name, value in sorted(vars(args).items()):
    values = value if isinstance(value, list) else [value]
    least = 0 if name in ZERO_OK else 1
    if any(isinstance(v, int) and not isinstance(v, bool) and v < least for v in values):
      p.error(f"--{name.replace('_', '-')} must be at least {least}, got {value}")
  if "time_to_agent" in args.sections:
    try:
      time_to_agent.time_to_agent_config(args)
    except ValueError as e:
      p.error(f"--tta-set: {e}")
  name = f"bench_{jax.default_backend()}.json"
  args.out = args.out or str(provenance.RESULTS / name)
  if not args.out.endswith(".json"):  # a folder, as eval.bench.env takes: its bench_<backend>.json
    args.out = os.path.join(args.out, name)
  if problem := provenance.output_problem(args.out):
    p.error(f"--out {args.out}: {problem}")


def parse_args(argv=None):
  p = build_parser()
  args = p.parse_args(argv)
  column = 0 if args.tiny else 1 if jax.default_backend() != "cpu" else 2
  for k, values in DEFAULTS.items():
    if getattr(args, k) is None:
      setattr(args, k, copy.deepcopy(values[column]))
  if args.sections is None:
    args.sections = list(DEFAULT_SECTIONS)
  if args.brax_sac and "brax_sac" not in args.sections:
    args.sections = args.sections + ["brax_sac"]
  _check(args, p)
  return args


def main(argv=None) -> dict:
  keep_command_buffers(sys.argv[1:] if argv is None else argv)  # before jax's backend is up
  args = parse_args(argv)
  info = machine_info()
  card = info["device"]
  out = {
    "machine": info,
    "settings": vars(args),
    "updates": [],
    "loop": [],
    "memory": [],
    "side_by_side": None,
    "time_to_agent": None,
  }
  path = args.out
  # Results so far go to <name>.partial.json after every case (what a killed run measured is
  # kept there); only a finished run replaces <name>.json, so a failure never overwrites it.
  partial = path if path.endswith(".partial.json") else path[: -len(".json")] + ".partial.json"

  def save():
    os.makedirs(os.path.dirname(partial) or ".", exist_ok=True)
    provenance.write_atomic(partial, json.dumps(out, indent=2))

  if "updates" in args.sections:
    learner.run_updates(args, out, save, card)
  if "memory" in args.sections:
    learner.run_memory(args, out, save)
  if "loop" in args.sections:
    learner.run_loop(args, out, save, card)
  if "brax_sac" in args.sections:
    out["side_by_side"] = vs_brax.bench_side_by_side(args)
    save()
    vs_brax.print_side_by_side(out["side_by_side"], card)
  if "time_to_agent" in args.sections:
    out["time_to_agent"] = time_to_agent.bench_time_to_agent(args)
    save()
    time_to_agent.print_time_to_agent(out["time_to_agent"], card)
  save()
  if partial != path:
    os.replace(partial, path)
  learner.print_summary(out, card)
  print(f"wrote {path}")
  return out


if __name__ == "__main__":
  main()
