"""The host loop around the trainer: ``run(config, env, run_dir)``.

Between chunks (``chunk_steps`` env steps, a few seconds at most) it checks for a stop request
(SIGINT / SIGTERM: save and stop); between epochs it logs (TensorBoard and ``metrics.jsonl``),
evaluates, checkpoints and checks that the whole learner state is finite. ``perf.json`` holds
the run's throughput. Every refusal is a ``RunError`` with a one-line message; nothing already
written is lost: a resume truncates ``metrics.jsonl`` to the step it resumes from.

Over several devices (the trainer's data mesh) nothing changes here: the chunk's sums and the
counters come back replicated. Over several processes (``rsdrl.distributed``) every process
runs this loop and takes part in each checkpoint; only process 0 writes the logs,
``config.json`` and ``perf.json``, and a stop request seen by any process stops all of them.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path

import jax
import numpy as np

from rsdrl import ahead as ahead_lib
from rsdrl import checkpoint, presets, run_folder
from rsdrl import evaluations as evaluations_lib
from rsdrl import val_best as val_best_lib
from rsdrl.checkpoint import RunError
from rsdrl.compile_events import compile_seconds
from rsdrl.config import Config
from rsdrl.logs import (
  Throughput,
  check_finite,
  eval_record,
  open_logs,
  sums_from_json,
  sums_to_json,
  train_record,
)
from rsdrl.preflight import (
  check_episode_budget,
  check_val_env,
  no_update_warning,
  prepare_run_dir,
  split_warnings,
  write_probe,
)
from rsdrl.stop import StopFlag
from rsdrl.trainer import epoch_metrics, make_mesh, make_train
from rsdrl.val_best import ValBest, resume_val_best


def run(
  config: Config,
  env,
  run_dir: str | os.PathLike,
  resume: bool = False,
  log: Callable = print,
  log_debug: Callable = lambda msg: None,
  eval_env=None,
  val_env=None,
  resume_hint: str = "; resume with --resume",
  on_record: Callable | None = None,
  compile_ahead: bool | None = None,
  ahead_jobs: dict | None = None,
) -> dict:
  """Trains ``config`` on ``env`` (training-wrapped) into ``run_dir``; returns the final metrics.
  The periodic ``eval/*`` metrics come from ``eval_env`` (default: ``env``); with ``val_every``
  the ``val/*`` validations from ``val_env`` (the validation layouts), which choose each seed's
  validation-best agent (``RUN/val_best/``, beside each checkpoint). ``resume_hint`` ends the
  line logged when a SIGINT / SIGTERM stops the run (``perf["stopped_by"]`` names it).
  ``on_record(env_steps, record)`` is called with each record written to ``metrics.jsonl``.
  ``compile_ahead`` (``rsdrl.ahead``; by default off a CPU): compile a fresh run's first chunk in
  a thread while the init runs (``perf["chunk_compiled_ahead"]``), then the evaluation and
  validation programs and ``ahead_jobs`` ({name: callable}) while the later chunks run
  (``perf["compiled_ahead"]``: their seconds, the first evaluation's wait and what it still
  compiled); the result's ``"ahead"`` is the latter's ``CompileAhead``, None without."""
  run_dir = Path(run_dir)
  if not config.resolved:
    config = presets.resolve(config)
  t0 = time.perf_counter()
  trainer, meta = _setup(config, env, run_dir, resume, log, eval_env, val_env)
  t1 = time.perf_counter()
  ahead = ahead_lib.by_default() if compile_ahead is None else compile_ahead
  # A fresh run's first chunk (a resumed run may end before its first: finished, or refused).
  key, fresh = jax.random.PRNGKey(config.seed), ahead and meta is None
  chunk_ahead = ahead_lib.chunk_beside_init(trainer, key, log) if fresh else None
  training = _Run(config, run_dir, trainer, log, log_debug, resume_hint, on_record)
  training.chunk_ahead = chunk_ahead
  jax.block_until_ready(training.state)
  setup_s = {"trainer": round(t1 - t0, 3), "init": round(time.perf_counter() - t1, 3)}
  meta = training.restore(meta, resume, env)
  sizes = trainer.sizes
  start_epoch = int(training.state.iteration) // sizes.steps_per_epoch
  if start_epoch >= sizes.num_epochs:  # before config.json: a finished run is left as it was
    training.mngr.close()
    log(
      f"{run_dir} already finished at env step {training.last_saved}; raise --steps to continue it"
    )
    return {
      "env_steps": training.last_saved,
      "episodes": int(np.sum(training.state.seeds.episodes)),
      "perf": None,
      "metrics": {},
    }
  if training.primary:  # after the resume checks: a refused resume leaves the folder as it was
    (run_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
  if ahead:
    jobs = {**ahead_lib.trainer_jobs(trainer, training.state, config), **(ahead_jobs or {})}
    # Two workers: the evaluations' programs and the caller's jobs compile side by side.
    training.ahead = ahead_lib.CompileAhead(jobs, log, workers=2)
  perf = training.epochs(start_epoch, meta, resume).perf(trainer, training.stopped_by)
  perf["compiled_ahead"], perf["setup_s"] = training.ahead_report, setup_s
  perf["chunk_compiled_ahead"] = training.chunk_ahead_report
  if training.primary:
    (run_dir / "perf.json").write_text(json.dumps(perf, indent=2))
  return {
    "env_steps": int(training.state.iteration) * sizes.num_envs,
    "episodes": training.episodes,
    "perf": perf,
    "metrics": training.record,
    "ahead": training.ahead,
  }


def _setup(config: Config, env, run_dir: Path, resume: bool, log: Callable, eval_env, val_env):
  """The refusals and warnings before anything is compiled, then the trainer: (trainer, the
  checkpoint meta to resume from or None)."""
  check_val_env(config, val_env)
  for warning in split_warnings(config, env, val_env):
    log(f"warning: {warning}")
  created = not run_dir.exists()
  meta = prepare_run_dir(run_dir, resume, lock=True)
  if meta is not None and not meta.get("corrupt"):
    checkpoint.check_compatible(config, meta)
  primary = jax.process_index() == 0
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils

    # Every process has checked the folder before the first one writes to it.
    multihost_utils.sync_global_devices("rsdrl: run folder checked")
  write_probe(run_dir)
  try:
    mesh = make_mesh(config.devices)
    trainer = make_train(
      config, env, eval_env, mesh=mesh, val_env=val_env if config.val_every else None
    )
  except (ValueError, MemoryError) as e:  # the sizes against the devices, before compiling
    if created and primary:
      run_folder.remove_if_empty(run_dir)  # refused before anything was written
    if isinstance(e, MemoryError):
      raise
    raise RunError(str(e)) from None
  if warning := no_update_warning(config, trainer.sizes):
    log(f"warning: {warning}")
  return trainer, meta


class _Run:
  """One run once its trainer is built: the trainer state, its checkpoints, and what the epochs
  carry from one to the next (the last record, the episode count, the evaluation key)."""

  def __init__(self, config, run_dir, trainer, log, log_debug, resume_hint, on_record):
    self.config, self.run_dir, self.trainer, self.sizes = config, run_dir, trainer, trainer.sizes
    self.log, self.log_debug = log, log_debug
    self.resume_hint, self.on_record = resume_hint, on_record
    self.primary = jax.process_index() == 0
    self.with_data = checkpoint.saves_data(config, self.sizes.replay_bytes)
    self.mngr = checkpoint.manager(run_dir)
    self.state = trainer.init(jax.random.PRNGKey(config.seed))
    self.last_saved = None
    self.val_best = ValBest(self.sizes.num_seeds, config.val_envs) if config.val_every else None
    self.chunks_per_epoch = self.sizes.steps_per_epoch // self.sizes.chunk_steps
    self.transitions_per_epoch = self.sizes.num_envs * self.sizes.steps_per_epoch
    self.episodes = None  # the seeds' episodes at the last epoch's end, counted as epochs start
    self.record: dict = {}
    self.stopped_by = None
    self.ahead, self.ahead_report = None, None  # programs compiled ahead (``rsdrl.ahead``)
    self.throughput = Throughput()  # replaced as the epochs start
    self.chunk_ahead, self.chunk_ahead_report = None, None  # the first chunk, beside the init

  def save(self, epoch: int, extra=None) -> int:
    """A checkpoint of the state, and the validation-best agents beside it; returns its step."""
    extra = {"episodes": self.episodes, "epoch": epoch, **(extra or {})}
    with self.throughput.timed("checkpoint"):
      step = checkpoint.save(
        self.mngr, self.state, self.config, extra, self.with_data, self.run_dir
      )
      if self.val_best is not None:
        agents = self.val_best.agents(self.state.seeds.agent)
        val_best_lib.save_val_best(self.run_dir, step, agents, self.val_best.meta(self.config))
    return step

  def restore(self, meta: dict | None, resume: bool, env) -> dict | None:
    """The state of the checkpoint that ``meta`` names (None: a fresh start); returns the meta of
    the checkpoint restored."""
    if meta is not None:
      config, run_dir = self.config, self.run_dir
      self.state, meta = checkpoint.restore(
        self.mngr, self.state, config, self.sizes, env, run_dir, log=self.log
      )
      try:
        check_episode_budget(config, meta, np.asarray(self.state.seeds.episodes))
      except RunError:
        self.mngr.close()
        raise
      self.last_saved = int(self.state.iteration) * self.sizes.num_envs
      self.log(f"resumed {run_dir} at env step {self.last_saved}")
      if config.val_every:
        self.val_best = resume_val_best(
          run_dir, self.state, self.sizes, config, self.last_saved, self.log
        )
    elif resume:
      self.log(f"{self.run_dir} has no checkpoint yet: starting from the beginning")
    return meta

  def epochs(self, start_epoch: int, meta: dict | None, resume: bool) -> Throughput:
    """Trains from ``start_epoch`` until the last epoch, the episode budget or a stop request,
    with the logs open throughout; returns the chunk times."""
    config = self.config
    self.writer, self.jsonl = open_logs(
      self.run_dir, self.primary, resume, self.last_saved, self.log
    )
    self.eval_key = jax.random.PRNGKey(config.seed + 1_000_003)
    for _ in range(start_epoch // config.eval_every if config.eval_every else 0):
      self.eval_key, _ = jax.random.split(self.eval_key)  # the evaluations before the resume point
    self.progress = self._progress_bar(start_epoch)
    # Sums of the chunks of a partly done epoch (a stop inside an epoch saves them).
    partial = [sums_from_json(c) for c in (meta or {}).get("partial_chunks", [])]
    self.throughput = Throughput()
    self.episodes = int(np.sum(jax.device_get(self.state.seeds.episodes)))
    try:
      with StopFlag() as stop:
        for epoch_i in range(start_epoch, self.sizes.num_epochs):
          chunks, partial = partial, []
          if self._epoch(epoch_i, chunks, stop):
            break
    finally:
      if self.progress is not None:
        self.progress.close()
      self.jsonl.close()
      self.writer.close()
      with self.throughput.timed("checkpoint"):  # waits for the last save to be written
        self.mngr.close()
    return self.throughput

  def _progress_bar(self, start_epoch: int):
    if not (self.config.progress and self.primary):
      return None
    from tqdm import tqdm

    return tqdm(
      total=self.sizes.num_epochs * self.transitions_per_epoch,
      initial=start_epoch * self.transitions_per_epoch,
      unit="step",
      unit_scale=True,
      dynamic_ncols=True,
    )

  def _epoch(self, epoch_i: int, chunks: list, stop: StopFlag) -> bool:
    """One epoch after the ``chunks`` a stop inside it left: its chunks, record, evaluation,
    validation, logs and checkpoint. True: the run stops after it."""
    config = self.config
    t0 = time.perf_counter()
    resumed_chunks = len(chunks)  # run before a stop inside this epoch, not timed here
    self._chunks(chunks, stop)
    dt = time.perf_counter() - t0
    env_steps = int(self.state.iteration) * self.sizes.num_envs
    self.log_debug(f"epoch {epoch_i + 1}: {dt:.2f}s, traces {self.trainer.traces['chunk']}")
    if len(chunks) < self.chunks_per_epoch:
      # Stopped inside an epoch: save the state and the epoch's sums so far, log nothing.
      check_finite({}, self.state.seeds.agent, env_steps, self.last_saved)
      self.last_saved = self.save(epoch_i, {"partial_chunks": [sums_to_json(c) for c in chunks]})
      self._stopped(stop, env_steps)
      return True
    with self.throughput.timed("records"):
      per_seed_episodes = self._train_record(chunks, dt, resumed_chunks, env_steps)
    enough = bool(config.total_episodes) and per_seed_episodes.min() >= config.total_episodes
    last = epoch_i + 1 == self.sizes.num_epochs or enough
    self._evaluate(epoch_i, last, env_steps)
    with self.throughput.timed("records"):
      self._write(epoch_i, env_steps)
    every = config.checkpoint_every and (epoch_i + 1) % config.checkpoint_every == 0
    stopping = stop.agreed() is not None
    if stopping or last or every:
      self.last_saved = self.save(epoch_i + 1)
    if stopping:
      self._stopped(stop, env_steps)
      return True
    if enough:
      self.log(f"every seed finished {config.total_episodes} episodes at env step {env_steps}")
      return True
    return False

  def _chunks(self, chunks: list, stop: StopFlag) -> None:
    """Runs chunks, their sums appended to ``chunks``, until the epoch is whole or a stop is
    agreed."""
    sizes = self.sizes
    chunk_env = sizes.chunk_steps * sizes.num_envs * sizes.num_seeds
    while len(chunks) < self.chunks_per_epoch and stop.agreed() is None:
      t_chunk = time.perf_counter()
      first = self.throughput.compile_s is None  # its compile's stages go to perf.json
      if first and self.chunk_ahead is not None:  # a call during its compile would compile again
        self.chunk_ahead_report = self.chunk_ahead.wait_timed("chunk")
      with compile_seconds() if first else nullcontext() as stages:
        self.state, sums = self.trainer.chunk(self.state)
        sums = jax.device_get(sums)
      seconds = time.perf_counter() - t_chunk
      grad = int(sums["learned"]) * sizes.updates_per_step * sizes.num_seeds
      self.throughput.add(seconds, chunk_env, grad, stages)
      chunks.append(sums)
      if self.ahead is not None:
        self.ahead.start_once()  # after the first chunk's trace and compile

  def _train_record(self, chunks: list, dt: float, resumed_chunks: int, env_steps: int):
    """The finite checks, then the whole epoch's training record (``self.record``); returns each
    seed's episodes."""
    sizes = self.sizes
    metrics_host = epoch_metrics(chunks, sizes.updates_per_step)
    grad = int(np.sum(metrics_host["train/grad_steps_in_epoch"])) * sizes.num_seeds
    check_finite(metrics_host, self.state.seeds.agent, env_steps, self.last_saved)
    per_seed_episodes = np.asarray(jax.device_get(self.state.seeds.episodes))
    self.episodes = int(np.sum(per_seed_episodes))
    record = train_record(metrics_host, self.trainer.episode_keys)
    timed = (self.chunks_per_epoch - resumed_chunks) / self.chunks_per_epoch  # of this epoch
    record.update(
      {
        "perf/env_sps": timed * self.transitions_per_epoch * sizes.num_seeds / dt,
        "perf/grad_sps": timed * grad / dt,
        "train/episodes": self.episodes,
        "train/env_steps": env_steps,
      }
    )
    if sizes.num_seeds > 1 and "train/episode_return" in metrics_host:
      # Per-seed curves: null where a seed finished no episode this epoch.
      ended = np.asarray(metrics_host["train/episodes_in_epoch"]) > 0
      returns = np.asarray(metrics_host["train/episode_return"])
      record["seeds/train/episodes"] = per_seed_episodes.tolist()
      record["seeds/train/episode_return"] = [
        float(v) if e else None for v, e in zip(returns, ended)
      ]
    self.record = record
    return per_seed_episodes

  def _evaluate(self, epoch_i: int, last: bool, env_steps: int) -> None:
    """The held-out evaluation and the validation due after this epoch, into ``self.record``."""
    config, record = self.config, self.record
    due_eval = bool(config.eval_every) and (epoch_i + 1) % config.eval_every == 0
    due_val = self.val_best is not None and ((epoch_i + 1) % config.val_every == 0 or last)
    # Waits for its programs compiled ahead (at once after the first); the first records how
    # long, and what it still compiled itself (nothing, when those were the programs it runs).
    due = evaluations_lib.programs(self.trainer, due_eval, due_val)
    report = None if self.ahead is None else self.ahead.wait_timed(*due)
    first = report is not None and self.ahead_report is None and bool(due)
    lowered: list = []
    with compile_seconds(lowered) as compiled:
      t0 = time.perf_counter()
      key = self.eval_key  # a validation alone leaves the key stream where it is
      if due_eval:
        self.eval_key, key = jax.random.split(self.eval_key)
      evaluated, validated = evaluations_lib.run_due(
        self.trainer, self.state, key, due_eval, due_val, self.throughput.timed
      )
      if due:  # this epoch's evaluation and validation, to their results on the host
        record["perf/evaluations_s"] = time.perf_counter() - t0
      if evaluated is not None:
        record.update(eval_record(evaluated))
      if validated is not None:
        with self.throughput.timed("val_best"):
          self.val_best.update(validated, self.state.seeds.agent, env_steps)
        record.update(eval_record(validated, "val"))
    if due:  # the seconds of jax's compile stages meanwhile (other threads' count too)
      record["perf/evaluations_compile_s"] = float(sum(compiled.values()))
    if first:
      report["first_call_compile_s"] = {k: round(v, 3) for k, v in compiled.items()}
      report["first_call_lowered"] = sorted(set(lowered))  # other threads' programs too
      self.ahead_report = report

  def _write(self, epoch_i: int, env_steps: int) -> None:
    """The epoch's record to TensorBoard, ``metrics.jsonl`` and ``on_record`` where due; the
    progress bar."""
    record = self.record
    if (epoch_i + 1) % self.config.log_every == 0 or epoch_i + 1 == self.sizes.num_epochs:
      for k, v in record.items():
        if not k.startswith("seeds/"):
          self.writer.add_scalar(k, v, env_steps)
      self.jsonl.append({"epoch": epoch_i + 1, "env_steps": env_steps, **record})
      if self.on_record is not None and self.primary:
        self.on_record(env_steps, dict(record))
    if self.progress is not None:
      self.progress.update(self.transitions_per_epoch)
      ret = record.get("train/episode_return")
      self.progress.set_postfix(
        sps=f"{record['perf/env_sps']:.0f}",
        episodes=self.episodes,
        ret="-" if ret is None else f"{ret:.2f}",
      )

  def _stopped(self, stop: StopFlag, env_steps: int) -> None:
    """Names the signal that stopped the run (``perf["stopped_by"]``) in the log."""
    self.stopped_by = signal.Signals(stop.signum).name
    self.log(
      f"\n{self.stopped_by}: saved a checkpoint at env step {env_steps} in "
      f"{self.run_dir}{self.resume_hint}"
    )
