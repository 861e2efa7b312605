"""``python -m train``: parse options, resolve the preset, build the env, call ``rsdrl.loop.run``.

This is the edge where strings become values: ``--set key=value`` is parsed here, once, by the
type of the key (``rsdrl.config.parse_overrides``: ``Config``'s types for training keys, the
env's config for ``env.*`` keys). Every check (algo, obs, config keys and values, env name
and env keys, memory, run folder, checkpoint compatibility) happens before anything is
compiled.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path

import envs
from rsdrl import presets
from rsdrl.config import ALGOS, FIELDS, PRESET_KEYS, Config, parse_overrides, parse_value

_CLI_KEYS = {
  "algo": "algo",
  "obs": "obs",
  "env": "env",
  "seed": "seed",
  "steps": "total_steps",
  "num_envs": "num_envs",
}


def _config_table() -> str:
  """Every key, its documentation, and what it resolves to on this backend (and the other)."""
  here = presets.backend_name()
  other = "cpu" if here == "gpu" else "gpu"
  resolved = {b: presets.resolve(Config(obs="fusion"), backend=b) for b in (here, other)}
  lines = []
  for name, f in FIELDS.items():
    if name == "env_overrides":
      continue
    value = getattr(resolved[here], name)
    shown = ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
    if name in PRESET_KEYS and getattr(resolved[other], name) != value:
      shown += f" ({other}: {getattr(resolved[other], name)})"
    lines.append(f"  {name:<21} {shown:<22} {f.metadata.get('doc', '')}")
  return "\n".join(lines)


def _int_option(key: str):
  """An argparse type for an integer option that reads like ``--set``: 2e6 and 2_000_000 too."""

  def parse(text: str) -> int:
    try:
      return parse_value(key, text, int)
    except ValueError as e:
      raise argparse.ArgumentTypeError(str(e)) from None

  return parse


def _devices(text: str):
  """``--devices``: "all" (every device) or a positive count."""
  if text.strip().lower() == "all":
    return "all"
  try:
    count = int(text)
  except ValueError:
    count = 0
  if count < 1:
    raise argparse.ArgumentTypeError(f"expected 'all' or a positive count, got {text!r}")
  return count


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m train",
    formatter_class=argparse.RawDescriptionHelpFormatter,
    description="Train SAC or DDPG with the residual sensor-fusion encoder on a brax env.",
    epilog=(
      f"config keys for --set KEY=VALUE, with the values they resolve to on this machine "
      f"({presets.backend_name()}; obs=fusion, see rsdrl/presets.py):\n"
      + _config_table()
      + "\n\nenv keys: --set env.KEY=VALUE is passed to envs.make(ENV, {KEY: VALUE}), e.g. "
      "--set env.image_height=32.\nENV may also be MODULE:NAME for a module with load() and "
      "wrap_for_training() like envs (e.g. tests.probe_env:Probe)."
    ),
  )
  parser.add_argument(
    "--algo", choices=ALGOS, default=None, help="learning algorithm (default: sac)"
  )
  parser.add_argument(
    "--obs",
    choices=envs.OBS_MODES,
    default=None,
    help=(
      "observation: camera + tracking sensor, camera only, or sensor only (default: fusion; "
      "`make train` passes sensor where nvidia-smi finds no GPU)"
    ),
  )
  parser.add_argument(
    "--env", default=None, help="env name in the envs registry (default: CarTrack)"
  )
  parser.add_argument(
    "--seed", type=_int_option("seed"), default=None, help="random seed (default: 0)"
  )
  parser.add_argument(
    "--steps",
    type=_int_option("total_steps"),
    default=None,
    help="budget: total env transitions (config total_steps)",
  )
  parser.add_argument(
    "--num-envs", type=_int_option("num_envs"), default=None, help="parallel envs (config num_envs)"
  )
  parser.add_argument(
    "--devices",
    type=_devices,
    default=None,
    metavar="all|N",
    help="devices of the data mesh: all of every host, or the first N (config devices)",
  )
  parser.add_argument(
    "--protocol",
    choices=sorted(presets.PROTOCOLS),
    default=None,
    help="a named experiment protocol (rsdrl/presets.py): fixed settings shared by its rows",
  )
  parser.add_argument(
    "--run",
    default=None,
    help="run folder (default: runs/<env>-<algo>-<obs>-seed<seed>-<timestamp>)",
  )
  parser.add_argument(
    "--resume",
    action="store_true",
    help="continue the run in --run from its latest checkpoint (its stored config is the base)",
  )
  parser.add_argument(
    "--set",
    action="append",
    default=[],
    metavar="KEY=VALUE",
    help="override a config key (repeatable); env.KEY=VALUE for env keys",
  )
  return parser


def _set_value(pairs, key: str):
  """The text of the last ``--set key=...``, or None."""
  texts = [
    p.split("=", 1)[1].strip() for p in pairs if "=" in p and p.split("=", 1)[0].strip() == key
  ]
  return texts[-1] if texts else None


def _read_config_json(run_dir: Path, parser) -> dict | None:
  """A run folder's config.json (written when the run started), or None where it has none."""
  path = run_dir / "config.json"
  if not path.is_file():
    return None
  try:
    stored = json.loads(path.read_text())
  except (OSError, ValueError) as e:
    parser.error(f"--resume: cannot read {path}: {e}; its files are left as they are")
  if not isinstance(stored, dict):
    parser.error(f"--resume: {path} holds no config (a JSON object of config keys)")
  return stored


def make_config(args, parser) -> tuple[Config, Path]:
  """The resolved config and the run folder, from the options (and a resumed run's config)."""
  from rsdrl import checkpoint

  base = Config()
  if args.protocol is not None:
    # The protocol's keys for the obs being trained (--obs, or --set obs=...).
    obs = args.obs or _set_value(args.set, "obs") or "fusion"
    try:
      base = presets.protocol_base(args.protocol, obs)
    except ValueError as e:
      parser.error(str(e))
  run_dir = Path(args.run) if args.run else None
  if args.resume:
    if run_dir is None:
      parser.error("--resume needs --run DIR")
    try:
      meta = checkpoint.read_meta(run_dir, fallback=True)
    except checkpoint.RunError as e:
      parser.error(str(e))
    # A run stopped before its first checkpoint keeps the config it was started with (its
    # config.json): resuming it starts again from the beginning under that config.
    stored = meta["config"] if meta is not None else _read_config_json(run_dir, parser)
    if stored is not None:
      if args.protocol is not None:
        parser.error(
          f"--protocol {args.protocol} with --resume: a resumed run keeps the config of its "
          "checkpoint (change single keys with --set), or start a new --run with the protocol"
        )
      base = Config.from_dict(stored)
  env_spec = args.env or base.env
  try:
    env_types = envs.config_types(env_spec) if env_spec else None
    agent_overrides, env_overrides = parse_overrides(args.set, env_types)
  except ValueError as e:
    parser.error(str(e))
  explicit = {
    field: getattr(args, arg) for arg, field in _CLI_KEYS.items() if getattr(args, arg) is not None
  }
  if getattr(args, "devices", None) is not None:
    explicit["devices"] = None if args.devices == "all" else args.devices
  both = sorted(explicit.keys() & agent_overrides.keys())
  if both:
    parser.error(f"set {both} either by option or by --set, not both")
  changes = {**explicit, **agent_overrides}
  changes["env_overrides"] = tuple(sorted({**dict(base.env_overrides), **env_overrides}.items()))
  try:
    config = presets.resolve(base.replace(**changes))
  except ValueError as e:
    parser.error(str(e))
  if run_dir is None:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = f"{config.env.replace(':', '_')}-{config.algo}-{config.obs}-seed{config.seed}-{stamp}"
    run_dir = Path("runs") / name
  return config, run_dir


def load_envs(config: Config):
  """(training env, held-out evaluation env, validation env or None) of a run's config; the
  validation env (validation layouts) only with ``val_every``."""
  overrides = {**dict(config.env_overrides), "obs": config.obs}
  return (
    envs.make(config.env, overrides),
    envs.make(config.env, overrides, held_out=True),
    envs.make(config.env, overrides, validation=True) if config.val_every else None,
  )


def main(argv=None) -> int:
  from rsdrl import distributed

  try:
    distributed.initialize()  # several hosts: before anything touches a jax backend
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  parser = build_parser()
  args = parser.parse_args(argv)
  config, run_dir = make_config(args, parser)
  from rsdrl.checkpoint import RunError
  from rsdrl.loop import run
  from rsdrl.preflight import prepare_run_dir

  try:
    prepare_run_dir(run_dir, args.resume)  # the folder's refusals, before building the envs
  except RunError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  try:
    env, eval_env, val_env = load_envs(config)
  except (ValueError, TypeError) as e:
    parser.error(f"env: {e}")
  import jax

  from rsdrl.trainer import make_mesh

  try:
    make_mesh(config.devices)  # the devices against those visible, before the run line
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  devices = config.devices or jax.device_count()
  print(
    f"run {run_dir}: {config.algo} / {config.obs} on {config.env}, {config.total_steps:,} steps, "
    f"{config.num_envs} envs x {config.num_seeds} seed(s) on {devices} "
    f"{jax.default_backend()} device(s)",
    flush=True,
  )
  try:
    result = run(config, env, run_dir, resume=args.resume, eval_env=eval_env, val_env=val_env)
  except (RunError, MemoryError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  except OSError as e:  # e.g. a full disk at config.json or perf.json
    print(f"error: {e.filename or run_dir}: {e.strerror or e}", file=sys.stderr)
    return 1
  perf = result["perf"]
  if perf is None:
    return 0
  ret = result["metrics"].get("train/episode_return")
  stopped = perf.get("stopped_by")
  print(
    ("done" if stopped is None else f"stopped by {stopped}")
    + f": {result['env_steps']:,} env steps, {result['episodes']:,} episodes"
    + ("" if ret is None or not math.isfinite(ret) else f", last mean return {ret:.3f}")
    + f", {perf['env_sps']:.0f} env steps/s, {perf['grad_sps']:.0f} grad steps/s on {perf['device']}"
  )
  # A stopped run exits as the signal's default action would (130 for SIGINT, 143 for
  # SIGTERM), so that a script tells it from a finished one.
  return 0 if stopped is None else 128 + int(signal.Signals[stopped])
