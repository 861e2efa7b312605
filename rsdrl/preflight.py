"""The checks of a run before it compiles (and of a resume as it restores): the run folder, the
validation env, the layout splits, the episode budget. Each refusal is a one-line ``RunError``."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from rsdrl import checkpoint, run_folder
from rsdrl.checkpoint import RunError
from rsdrl.config import Config
from rsdrl.val_best import VAL_METRICS


def check_val_env(config: Config, val_env) -> None:
  """Refuses ``val_every`` without a validation env, over several processes, or with a
  validation env that lacks the metrics ``ValBest`` chooses by."""
  if config.val_every and val_env is None:
    raise RunError(
      f"val_every={config.val_every} needs a validation env (run(..., val_env=...)), "
      "e.g. envs.make(name, overrides, validation=True)"
    )
  if config.val_every and jax.process_count() > 1:
    raise RunError("val_every runs in one process only; set val_every=0 across hosts")
  if config.val_every:
    metrics = jax.eval_shape(val_env.reset, jax.random.PRNGKey(0)).metrics
    missing = sorted(set(VAL_METRICS) - set(metrics))
    if missing:
      raise RunError(
        f"val_every needs the validation env to report {', '.join(VAL_METRICS)} in its "
        f"metrics; it lacks {', '.join(missing)}"
      )


def _env_config(env):
  """The config of a (possibly wrapped) env, None where it has none (custom envs, the probe)."""
  return getattr(getattr(env, "unwrapped", env), "config", None)


def split_warnings(config: Config, env, val_env=None) -> list[str]:
  """Warnings about the layout splits a run reads (before it starts): training on the layouts
  that score (``layouts="eval"``) or, with ``val_every``, choose (``"val"``), and validations
  cut shorter than an episode. Envs without a ``config.layouts`` (custom ones, the probe) get none."""
  out = []
  layouts = getattr(_env_config(env), "layouts", None)
  if layouts == "eval" or (layouts == "val" and config.val_every):
    role = "score the held-out routes" if layouts == "eval" else "choose val_best"
    out.append(
      f"training on layouts={layouts!r}, the layouts that {role}: that score is no longer "
      "of unseen layouts (train on layouts='train' or 'random')"
    )
  if config.val_every and val_env is not None:
    length = getattr(_env_config(val_env), "episode_length", None)
    if length is not None and config.eval_steps < length:
      out.append(
        f"eval_steps={config.eval_steps} is below the validation env's episode_length="
        f"{length}: a validation episode not at its goal by then counts as not reached, and "
        "a validation with one such episode cannot choose val_best"
      )
  return out


def no_update_warning(config: Config, sizes) -> str | None:
  """Why a run of these ``sizes`` (the trainer's) makes no gradient step, or None."""
  if sizes.random_iters < sizes.num_epochs * sizes.steps_per_epoch:
    return None
  return (
    f"the budget ({sizes.num_epochs * sizes.steps_per_epoch * sizes.num_envs:,} env steps in "
    f"whole epochs) ends within the random steps before learning_starts "
    f"({config.learning_starts:,}): the run makes no gradient step (raise --steps, or "
    "--set learning_starts=N)"
  )


def prepare_run_dir(run_dir: Path, resume: bool, lock: bool = False) -> dict | None:
  """Checks the folder before anything is compiled; returns the checkpoint meta to resume
  from (None: start fresh). Raises RunError with a one-line message. A folder another trainer
  holds (``RUN/.lock``) is refused first; with ``lock`` process 0 creates the folder and takes
  its lock (``rsdrl.run_folder``) for the rest of the process."""
  if run_dir.exists() and not run_dir.is_dir():
    raise RunError(f"run folder {run_dir} is a file, not a folder: choose another --run")
  if resume and not run_dir.is_dir():
    raise RunError(f"--resume: run folder {run_dir} does not exist")
  primary = jax.process_index() == 0  # the one process that writes the logs holds the lock
  if primary and (run_dir / run_folder.LOCK_NAME).exists():
    run_folder.lock(run_dir)
  meta = _check_run_dir(run_dir, resume)
  # Again once locked: another trainer may have written between the check and the lock.
  if lock and primary and run_folder.lock(run_dir, create=True):
    meta = _check_run_dir(run_dir, resume)
  return meta


def _check_run_dir(run_dir: Path, resume: bool) -> dict | None:
  if resume:
    try:
      meta = checkpoint.read_meta(run_dir)  # None: no checkpoint yet, start fresh
    except checkpoint.CorruptCheckpoint:
      return {"corrupt": True}  # restore falls back to an earlier step
    if meta is None and checkpoint.steps_aside(run_dir):
      raise RunError(
        f"--resume: no checkpoint left in {run_dir}: every one proved unreadable and is in "
        f"{run_dir / 'corrupt_checkpoints'}; starting again would drop the run's metrics: train "
        "a new --run, or move that folder and metrics.jsonl aside to start this one again"
      )
    known = ("config.json", "metrics.jsonl", "checkpoints")
    if (
      meta is None
      and not run_folder.is_empty(run_dir)
      and not any((run_dir / k).exists() for k in known)
    ):
      raise RunError(
        f"--resume: {run_dir} is not a run folder (no config.json, metrics.jsonl or "
        "checkpoints/ in it); its files are left as they are: choose another --run"
      )
    return meta
  if run_dir.exists() and not run_folder.is_empty(run_dir):
    raise RunError(
      f"run folder {run_dir} exists and is not empty; pass --resume to continue it (a folder "
      "without a checkpoint yet starts again from the beginning) or choose another --run"
    )
  return None


def write_probe(run_dir: Path) -> None:
  try:
    run_dir.mkdir(parents=True, exist_ok=True)
    probe = run_dir / f".write-test-{jax.process_index()}"
    probe.write_text("ok")
    probe.unlink()
  except OSError as e:
    raise RunError(f"cannot write to run folder {run_dir}: {e.strerror or e}") from None


def check_episode_budget(config: Config, meta: dict, episodes: np.ndarray) -> None:
  """Refuses a resume whose ``total_episodes`` is below what a seed has already trained past: its
  agent was not kept at the new budget and cannot be taken back to it."""
  budget = config.total_episodes
  before = Config.from_dict(meta["config"]).total_episodes
  if not budget or (before and budget >= before):
    return
  past = [i for i, n in enumerate(episodes.tolist()) if n > budget]
  if past:
    raise RunError(
      f"total_episodes={budget} is below the {int(episodes.max())} episodes that seed(s) "
      f"{past} of this checkpoint already trained through (its budget was "
      f"{before or 'none'}); a seed cannot be taken back to an earlier budget. Resume with "
      + (f"total_episodes >= {before}" if before else "no total_episodes")
      + ", or train a new run"
    )
