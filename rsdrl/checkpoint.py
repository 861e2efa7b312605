"""Orbax checkpoints of a run: save, restore, compatibility, and loading an agent for eval.

A checkpoint (``RUN/checkpoints/<env_steps>/``) holds up to four orbax items:

* ``meta`` (JSON): the run's config, its fingerprint, the iteration and episode counts;
* ``agent``: the agent state of every seed (what ``rsdrl.agent_load.load_agent`` reads);
* ``loop``: the loop's keys and counters;
* ``data`` (when the config's ``checkpoint_buffer`` resolves to True): the env batch, the replay
  buffer and the per-env episode tallies, so that a resumed run continues exactly as if it
  had never stopped. Without it a resume starts a fresh env batch and refills
  ``learning_starts`` random transitions before learning again.

Sharded state (``rsdrl.trainer``'s data mesh) is saved as global arrays, each shard written once
(by the process that owns it; replicated leaves by one device), and every process calls
``save`` / ``restore`` together. A restore reads onto the shardings of the fresh state it is
given, so the device count may change between save and resume.

A step that cannot be read (truncated or garbage files) is named in the error; a resume falls
back to the newest readable step and moves the bad one aside to ``RUN/corrupt_checkpoints/``.

With ``val_every`` on, ``RUN/val_best/<env_steps>/`` (written beside each checkpoint, at the
same step) holds each seed's validation-best agent state (``agent``, the same layout as a
checkpoint's) and ``meta`` (JSON): the selection rule and each seed's validation score and env
step (written and read by ``rsdrl.val_best``);
``rsdrl.agent_load.load_agent(..., which="val_best")`` loads it.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import serialization

from rsdrl.config import RESUMABLE_KEYS, Config

BUFFER_AUTO_BYTES = 2**30  # checkpoint_buffer=None: save buffer and env state up to this size


class RunError(RuntimeError):
  """A refused command (existing run folder, incompatible or unreadable checkpoint, NaN)."""


class CorruptCheckpoint(RunError):
  """A checkpoint step exists but cannot be read."""


def saves_data(config: Config, replay_bytes: int) -> bool:
  """Whether checkpoints carry the env batch and the buffer (``checkpoint_buffer``)."""
  if config.checkpoint_buffer is None:
    return replay_bytes <= BUFFER_AUTO_BYTES
  return config.checkpoint_buffer


WHICH = ("final", "val_best")  # the agents load_agent reads: the newest checkpoint's, or val_best
_FOLDERS = {"final": "checkpoints", "val_best": "val_best"}


def _not_the_read_only_note(record: logging.LogRecord) -> bool:
  """absl's log filter: drops orbax's warning that a manager opened read only is read only."""
  return not str(record.msg).startswith("Given directory is read only")


# How tensorstore and the OS word a write that failed for want of space.
_FULL_DISK = ("RESOURCE_EXHAUSTED", "No space left on device", "Disk quota exceeded")


def _not_a_full_disk_echo(record: logging.LogRecord) -> bool:
  """absl's and asyncio's log filter: drops the tracebacks of orbax's writer threads and tasks
  on a full disk (one per array), which ``save`` reports as one RunError."""
  try:
    text = record.getMessage()
  except (TypeError, ValueError):
    text = str(record.msg)
  if record.exc_info and record.exc_info[1] is not None:
    text += str(record.exc_info[1])
  return not any(s in text for s in _FULL_DISK)


def manager(run_dir: Path, read_only: bool = False, which: str = "final"):
  import orbax.checkpoint as ocp

  absl_log = logging.getLogger("absl")
  if _not_the_read_only_note not in absl_log.filters:
    absl_log.addFilter(_not_the_read_only_note)
  for log in (absl_log, logging.getLogger("asyncio")):
    if _not_a_full_disk_echo not in log.filters:
      log.addFilter(_not_a_full_disk_echo)

  keep = 2 if which == "final" else 1
  # Read only: the options orbax would otherwise override, each with a warning.
  options = ocp.CheckpointManagerOptions(
    max_to_keep=None if read_only else keep,
    save_interval_steps=0 if read_only else 1,
    create=not read_only,
    read_only=read_only,
  )
  return ocp.CheckpointManager((Path(run_dir) / _FOLDERS[which]).absolute(), options=options)


def steps(run_dir: Path, which: str = "final") -> list[int]:
  """Saved steps, newest first (from the folder names; nothing is read)."""
  folder = Path(run_dir) / _FOLDERS[which]
  if not folder.is_dir():
    return []
  return sorted((int(p.name) for p in folder.iterdir() if p.name.isdigit()), reverse=True)


def steps_aside(run_dir: Path) -> list[int]:
  """Steps a resume found unreadable and moved to RUN/corrupt_checkpoints/ (``<step>`` or
  ``<step>-<n>``), newest first."""
  folder = Path(run_dir) / "corrupt_checkpoints"
  if not folder.is_dir():
    return []
  found = (p.name.split("-")[0] for p in folder.iterdir())
  return sorted((int(name) for name in found if name.isdigit()), reverse=True)


def _items(state, with_data: bool) -> dict:
  items = {
    "agent": serialization.to_state_dict(state.seeds.agent),
    "loop": {
      "key": state.seeds.key,
      "episodes": state.seeds.episodes,
      "iteration": state.iteration,
      "learn_from": state.learn_from,
    },
  }
  if with_data:
    # Leaves, not a state dict: env states hold types flax cannot serialise by name.
    # Zero-size leaves (e.g. no obstacles) cannot be saved; they come from the template.
    data = (state.seeds.env_state, state.seeds.buffer, state.seeds.tally)
    items["data"] = {"leaves": [x for x in jax.tree.leaves(data) if x.size]}
  return items


def save(mngr, state, config: Config, extra: dict, with_data: bool, run_dir: Path) -> int:
  """Writes a checkpoint at the state's env step; raises RunError naming the path on I/O errors."""
  import orbax.checkpoint as ocp

  step = int(state.iteration) * config.num_envs
  meta = {
    "config": config.to_dict(),
    "fingerprint": config.fingerprint(),
    "iteration": int(state.iteration),
    "env_steps": step,
    "with_data": with_data,
    **extra,
  }
  args = {k: ocp.args.StandardSave(v) for k, v in _items(state, with_data).items()}
  try:
    mngr.save(step, args=ocp.args.Composite(meta=ocp.args.JsonSave(meta), **args), force=True)
    mngr.wait_until_finished()
  except Exception as e:  # noqa: BLE001 - orbax wraps a full disk in a ValueError
    _raise_write_error(e, f"checkpoint {step}", Path(run_dir) / "checkpoints", step)
  return step


def _is_write_error(error: BaseException) -> bool:
  """An I/O failure (a full disk, a missing or read-only folder), as orbax raises it: an OSError,
  or tensorstore's RESOURCE_EXHAUSTED and the like inside a ValueError."""
  text = str(error)
  return isinstance(error, OSError) or any(s in text for s in (*_FULL_DISK, "PERMISSION_DENIED"))


def _raise_write_error(error: BaseException, what: str, folder: Path, step: int):
  """RunError in one line (the reason and the free space), after removing the partial
  ``<step>.orbax-checkpoint-tmp*`` folder; ``error`` itself where it is no I/O failure."""
  if not _is_write_error(error):
    raise error
  for partial in folder.glob(f"{step}.orbax-checkpoint-tmp*") if folder.is_dir() else ():
    shutil.rmtree(partial, ignore_errors=True)
  from rsdrl.run_folder import write_error_message

  raise RunError(
    write_error_message(f"{what} under {folder}", folder, error)
    + "; what was saved before is kept: free space and resume with --resume"
  ) from None


def _read_meta_at(mngr, step: int, run_dir: Path, advice: bool = True) -> dict:
  import orbax.checkpoint as ocp

  try:
    meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
  except Exception as e:  # noqa: BLE001 - orbax raises many kinds on a damaged step
    message = _corrupt_message(run_dir, step, e, advice=advice)
  else:
    if isinstance(meta, dict) and "fingerprint" in meta:
      return meta
    message = _corrupt_message(run_dir, step, ValueError("no run metadata"), advice=advice)
  raise CorruptCheckpoint(message)  # outside the except: orbax's error is not kept alive


def _corrupt_message(
  run_dir: Path, step: int, error: Exception, which: str = "final", advice: bool = True
) -> str:
  """One line: the step that cannot be read, the first line of why; with ``advice``, what to do."""
  where = Path(run_dir) / _FOLDERS[which] / str(step)
  first = str(error).strip().splitlines()[0][:200] if str(error).strip() else type(error).__name__
  if not where.exists():  # removed while read: the trainer keeps its newest steps only
    return (
      f"{where} was removed while it was read (the run is training and keeps its newest "
      "checkpoints only): run again"
    )
  if which == "val_best":
    return (
      f"the validation-best agents at {where} cannot be read ({first}); the run's checkpoints "
      "are not affected"
    )
  message = f"checkpoint step {step} at {where} cannot be read ({first})"
  if not advice:
    return message
  return message + "; remove or move that folder to resume from an earlier step, or start a new run"


def read_meta(run_dir: Path, fallback: bool = False) -> dict | None:
  """The newest step's metadata, or None when the run has no checkpoint. Raises
  CorruptCheckpoint when the newest step cannot be read, unless ``fallback``: then the newest
  readable step's (RunError when none is readable)."""
  found = steps(run_dir)
  if not found:
    return None
  mngr = manager(run_dir, read_only=True)
  try:
    for step in found:
      try:
        return _read_meta_at(mngr, step, run_dir)
      except CorruptCheckpoint as e:
        if not fallback:
          raise
        error = e
    raise RunError(f"no readable checkpoint under {Path(run_dir) / 'checkpoints'}: {error}")
  finally:
    mngr.close()


def read_config(run_dir: Path, step: int | None = None) -> Config:
  """The config a run was trained with (from its newest checkpoint, or that of ``step``)."""
  if step is not None:
    mngr = manager(run_dir, read_only=True)
    try:
      return Config.from_dict(_read_meta_at(mngr, step, run_dir)["config"])
    finally:
      mngr.close()
  meta = read_meta(run_dir)
  if meta is None:
    raise FileNotFoundError(
      f"no checkpoint under {Path(run_dir) / 'checkpoints'}; train a run first (make train RUN=...)"
    )
  return Config.from_dict(meta["config"])


def check_compatible(config: Config, meta: dict) -> None:
  """Refuses a checkpoint written under another algo / obs / config (fingerprint mismatch)."""
  if meta["fingerprint"] == config.fingerprint():
    return
  stored = Config.from_dict(meta["config"]).to_dict()
  now = config.to_dict()
  diffs = [
    f"{k}: checkpoint {v!r} vs now {now[k]!r}"
    for k, v in stored.items()
    if now[k] != v and k not in RESUMABLE_KEYS
  ]
  raise RunError(
    "checkpoint was written with another config and cannot be resumed with this one; "
    "differences: " + ("; ".join(diffs) or "(fingerprint only)")
  )


def restore(mngr, state, config: Config, sizes, env, run_dir: Path, log: Callable = print):
  """``state`` (a fresh ``TrainState``, on the current mesh) with the newest readable checkpoint
  restored into it, with ``state``'s shardings; returns (state, meta). Unreadable newer steps are
  moved aside with a message."""
  import orbax.checkpoint as ocp

  shardings = jax.tree.map(lambda x: x.sharding, state)
  first = None  # the first step's reason, the one a failure of every step names
  for step in steps(run_dir):
    try:
      meta = _read_meta_at(mngr, step, run_dir, advice=False)
      with_data = bool(meta.get("with_data", False))
      template = _items(state, with_data)
      # Shapes, dtypes and the fresh state's shardings: orbax reads each device's slice of the
      # saved global arrays, so a run saved on 4 devices restores onto 1 or 2.
      abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
      args = {k: ocp.args.StandardRestore(v) for k, v in abstract.items()}
      restored = mngr.restore(step, args=ocp.args.Composite(**args))
      break
    except CorruptCheckpoint as e:
      error = str(e)
    except Exception as e:  # noqa: BLE001
      error = _corrupt_message(run_dir, step, e, advice=False)
    first = first or error
    target = _move_aside(run_dir, step)
    mngr.reload()
    log(f"warning: {error}; moved it to {target}, trying the previous step")
  else:
    raise RunError(
      f"no readable checkpoint left under {Path(run_dir) / 'checkpoints'} ({first}); every step "
      f"is in {Path(run_dir) / 'corrupt_checkpoints'}: train a new --run"
    )
  seeds = state.seeds
  loop = restored["loop"]
  iteration = jnp.asarray(loop["iteration"], jnp.int32)
  agent_state = serialization.from_state_dict(seeds.agent, restored["agent"])
  if with_data:
    template_leaves, treedef = jax.tree.flatten((seeds.env_state, seeds.buffer, seeds.tally))
    saved = iter(restored["data"]["leaves"])
    leaves = [next(saved) if x.size else x for x in template_leaves]
    env_state, buffer, tally = jax.tree.unflatten(treedef, leaves)
    learn_from = jnp.asarray(loop["learn_from"], jnp.int32)
  else:
    buffer, tally = seeds.buffer, seeds.tally  # empty: refill before learning
    learn_from = iteration + sizes.random_iters
    # A fresh env batch, reset from a key not used before.
    env_keys = jax.vmap(lambda k: jax.random.fold_in(k, iteration))(loop["key"])
    reset = lambda k: jax.vmap(env.reset)(jax.random.split(k, sizes.num_envs))  # noqa: E731
    env_state = jax.jit(jax.vmap(reset), out_shardings=shardings.seeds.env_state)(env_keys)
  seeds = seeds.replace(
    agent=agent_state,
    env_state=env_state,
    buffer=buffer,
    tally=tally,
    key=jnp.asarray(loop["key"]),
    episodes=jnp.asarray(loop["episodes"], jnp.int32),
  )
  state = state.replace(seeds=seeds, iteration=iteration, learn_from=learn_from)
  # Every leaf onto the fresh state's sharding (the current data mesh, whatever the device
  # count the checkpoint was written on), committed like jit outputs are: a mix of committed and
  # uncommitted arrays would make the first and second chunk calls compile separately.
  return jax.device_put(state, shardings), meta


def _move_aside(run_dir: Path, step: int) -> Path:
  """Moves checkpoint ``step`` to RUN/corrupt_checkpoints/ (``<step>-2`` etc. beside an earlier
  one of the same step); returns where it went."""
  aside = Path(run_dir) / "corrupt_checkpoints"
  aside.mkdir(exist_ok=True)
  target, n = aside / str(step), 1
  while target.exists():
    n += 1
    target = aside / f"{step}-{n}"
  shutil.move(str(Path(run_dir) / "checkpoints" / str(step)), str(target))
  return target


__all__ = [
  "BUFFER_AUTO_BYTES",
  "CorruptCheckpoint",
  "RunError",
  "check_compatible",
  "manager",
  "read_config",
  "read_meta",
  "restore",
  "save",
  "saves_data",
  "steps",
  "steps_aside",
]
