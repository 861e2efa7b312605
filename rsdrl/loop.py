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
import socket
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from rsdrl import checkpoint, presets, run_folder
from rsdrl.checkpoint import RunError
from rsdrl.config import Config
from rsdrl.logs import cache_size, check_finite, eval_record, open_logs, train_record
from rsdrl.preflight import (
  check_episode_budget,
  check_val_env,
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
) -> dict:
  """Trains ``config`` on ``env`` (training-wrapped) into ``run_dir``; returns the final metrics.
  The periodic ``eval/*`` metrics come from ``eval_env`` (default: ``env``); with ``val_every``
  the ``val/*`` validations from ``val_env`` (the validation layouts), which choose each seed's
  validation-best agent (``RUN/val_best/``, beside each checkpoint). ``resume_hint`` ends the
  line logged when a SIGINT / SIGTERM stops the run (``perf["stopped_by"]`` names it).
  ``on_record(env_steps, record)`` is called with each record written to ``metrics.jsonl``."""
  run_dir = Path(run_dir)
  if not config.resolved:
    config = presets.resolve(config)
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
  sizes = trainer.sizes
  if sizes.random_iters >= sizes.num_epochs * sizes.steps_per_epoch:
    log(
      f"warning: the budget ({sizes.num_epochs * sizes.steps_per_epoch * sizes.num_envs:,} env "
      f"steps in whole epochs) ends within the random steps before learning_starts "
      f"({config.learning_starts:,}): the run makes no gradient step (raise --steps, or "
      "--set learning_starts=N)"
    )
  with_data = checkpoint.saves_data(config, sizes.replay_bytes)
  mngr = checkpoint.manager(run_dir)
  state = trainer.init(jax.random.PRNGKey(config.seed))
  last_saved = None
  val_best = ValBest(sizes.num_seeds, config.val_envs) if config.val_every else None

  def save(epoch: int, extra=None) -> int:
    step = save_checkpoint(mngr, state, config, episodes, epoch, with_data, run_dir, extra)
    if val_best is not None:
      agents = val_best.agents(state.seeds.agent)
      checkpoint.save_val_best(run_dir, step, agents, val_best.meta(config))
    return step

  if meta is not None:
    state, meta = checkpoint.restore(mngr, state, config, sizes, env, run_dir, log=log)
    try:
      check_episode_budget(config, meta, np.asarray(state.seeds.episodes))
    except RunError:
      mngr.close()
      raise
    last_saved = int(state.iteration) * sizes.num_envs
    log(f"resumed {run_dir} at env step {last_saved}")
    if config.val_every:
      val_best = resume_val_best(run_dir, state, sizes, config, last_saved, log)
  elif resume:
    log(f"{run_dir} has no checkpoint yet: starting from the beginning")
  transitions_per_epoch = sizes.num_envs * sizes.steps_per_epoch
  start_epoch = int(state.iteration) // sizes.steps_per_epoch
  if start_epoch >= sizes.num_epochs:  # before config.json: a finished run is left as it was
    mngr.close()
    log(f"{run_dir} already finished at env step {last_saved}; raise --steps to continue it")
    return {
      "env_steps": last_saved,
      "episodes": int(np.sum(state.seeds.episodes)),
      "perf": None,
      "metrics": {},
    }
  if primary:  # after the resume checks: a refused resume leaves the folder as it was
    (run_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
  writer, jsonl = open_logs(run_dir, primary, resume, last_saved, log)
  eval_key = jax.random.PRNGKey(config.seed + 1_000_003)
  for _ in range(start_epoch // config.eval_every if config.eval_every else 0):
    eval_key, _ = jax.random.split(eval_key)  # the evaluations before the resume point
  progress = None
  if config.progress and primary:
    from tqdm import tqdm

    progress = tqdm(
      total=sizes.num_epochs * transitions_per_epoch,
      initial=start_epoch * transitions_per_epoch,
      unit="step",
      unit_scale=True,
      dynamic_ncols=True,
    )
  chunks_per_epoch = sizes.steps_per_epoch // sizes.chunk_steps
  chunk_env = sizes.chunk_steps * sizes.num_envs * sizes.num_seeds
  # Sums of the chunks of a partly done epoch (a stop inside an epoch saves them).
  partial = [_from_json(c) for c in (meta or {}).get("partial_chunks", [])]
  t_loop = time.perf_counter()
  t_steady, steady_env, steady_grad, compile_s = 0.0, 0, 0, None
  total_env, total_grad = 0, 0
  record: dict = {}
  stopped_by = None
  episodes = int(np.sum(jax.device_get(state.seeds.episodes)))
  try:
    with StopFlag() as stop:
      for epoch_i in range(start_epoch, sizes.num_epochs):
        t0 = time.perf_counter()
        chunks, partial = partial, []
        resumed_chunks = len(chunks)  # run before a stop inside this epoch, not timed here
        while len(chunks) < chunks_per_epoch and stop.agreed() is None:
          t_chunk = time.perf_counter()
          state, sums = trainer.chunk(state)
          sums = jax.device_get(sums)
          seconds = time.perf_counter() - t_chunk
          grad = int(sums["learned"]) * sizes.updates_per_step * sizes.num_seeds
          if compile_s is None:
            compile_s = seconds
          else:
            t_steady, steady_env, steady_grad = (
              t_steady + seconds,
              steady_env + chunk_env,
              steady_grad + grad,
            )
          total_env, total_grad = total_env + chunk_env, total_grad + grad
          chunks.append(sums)
        dt = time.perf_counter() - t0
        env_steps = int(state.iteration) * sizes.num_envs
        log_debug(f"epoch {epoch_i + 1}: {dt:.2f}s, traces {trainer.traces['chunk']}")
        if len(chunks) < chunks_per_epoch:
          # Stopped inside an epoch: save the state and the epoch's sums so far, log nothing.
          check_finite({}, state.seeds.agent, env_steps, last_saved)
          stopped_by = signal.Signals(stop.signum).name
          last_saved = save(epoch_i, {"partial_chunks": [_to_json(c) for c in chunks]})
          log(
            f"\n{stopped_by}: saved a checkpoint at env step {env_steps} in {run_dir}{resume_hint}"
          )
          break
        metrics_host = epoch_metrics(chunks, sizes.updates_per_step)
        grad = int(np.sum(metrics_host["train/grad_steps_in_epoch"])) * sizes.num_seeds
        check_finite(metrics_host, state.seeds.agent, env_steps, last_saved)
        per_seed_episodes = np.asarray(jax.device_get(state.seeds.episodes))
        episodes = int(np.sum(per_seed_episodes))
        record = train_record(metrics_host, trainer.episode_keys)
        timed = (chunks_per_epoch - resumed_chunks) / chunks_per_epoch  # of this epoch's work
        record.update(
          {
            "perf/env_sps": timed * transitions_per_epoch * sizes.num_seeds / dt,
            "perf/grad_sps": timed * grad / dt,
            "train/episodes": episodes,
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
        enough = bool(config.total_episodes) and per_seed_episodes.min() >= config.total_episodes
        last = epoch_i + 1 == sizes.num_epochs or enough
        if config.eval_every and (epoch_i + 1) % config.eval_every == 0:
          eval_key, k = jax.random.split(eval_key)
          record.update(eval_record(jax.device_get(trainer.evaluate(state, k))))
        if val_best is not None and ((epoch_i + 1) % config.val_every == 0 or last):
          validated = jax.device_get(trainer.validate(state))
          val_best.update(validated, state.seeds.agent, env_steps)
          record.update(eval_record(validated, "val"))
        if (epoch_i + 1) % config.log_every == 0 or epoch_i + 1 == sizes.num_epochs:
          for k, v in record.items():
            if not k.startswith("seeds/"):
              writer.add_scalar(k, v, env_steps)
          jsonl.append({"epoch": epoch_i + 1, "env_steps": env_steps, **record})
          if on_record is not None and primary:
            on_record(env_steps, dict(record))
        if progress is not None:
          progress.update(transitions_per_epoch)
          ret = record.get("train/episode_return")
          progress.set_postfix(
            sps=f"{record['perf/env_sps']:.0f}",
            episodes=episodes,
            ret="-" if ret is None else f"{ret:.2f}",
          )
        every = config.checkpoint_every and (epoch_i + 1) % config.checkpoint_every == 0
        stopping = stop.agreed() is not None
        if stopping or last or every:
          last_saved = save(epoch_i + 1)
        if stopping:
          stopped_by = signal.Signals(stop.signum).name
          log(
            f"\n{stopped_by}: saved a checkpoint at env step {env_steps} in {run_dir}{resume_hint}"
          )
          break
        if enough:
          log(f"every seed finished {config.total_episodes} episodes at env step {env_steps}")
          break
  finally:
    if progress is not None:
      progress.close()
    jsonl.close()
    writer.close()
    mngr.close()
  wall = time.perf_counter() - t_loop
  dev = trainer.mesh.devices.flat[0]
  perf = {
    "env_sps": steady_env / t_steady if t_steady else total_env / wall,
    "grad_sps": steady_grad / t_steady if t_steady else total_grad / wall,
    # Transitions through the learner per second: what data parallelism multiplies (a gradient
    # step on D devices takes a D times larger global batch at the same per-device settings).
    "grad_sample_sps": (steady_grad / t_steady if t_steady else total_grad / wall)
    * sizes.batch_size,
    "env_sps_incl_compile": total_env / wall,
    "grad_sps_incl_compile": total_grad / wall,
    "first_chunk_s": compile_s,
    "wall_s": wall,
    "env_steps": total_env,
    "grad_steps": total_grad,
    "num_envs": sizes.num_envs,
    "num_seeds": sizes.num_seeds,
    "chunk_steps": sizes.chunk_steps,
    "env_chunk": sizes.env_chunk,
    "replay_bytes": sizes.replay_bytes,
    "env_state_bytes": sizes.env_state_bytes,
    "device": dev.device_kind,
    "num_devices": sizes.num_devices,
    "num_processes": jax.process_count(),
    "backend": jax.default_backend(),
    "host": socket.gethostname(),
    "stopped_by": stopped_by,
    "chunk_traces": trainer.traces["chunk"],
    "chunk_executables": cache_size(trainer.chunk),
  }
  if primary:
    (run_dir / "perf.json").write_text(json.dumps(perf, indent=2))
  return {
    "env_steps": int(state.iteration) * sizes.num_envs,
    "episodes": episodes,
    "perf": perf,
    "metrics": record,
  }


def save_checkpoint(mngr, state, config, episodes, epoch, with_data, run_dir, extra=None) -> int:
  extra = {"episodes": episodes, "epoch": epoch, **(extra or {})}
  return checkpoint.save(mngr, state, config, extra, with_data, run_dir)


def _to_json(tree):
  return jax.tree.map(lambda x: np.asarray(x).tolist(), tree)


def _from_json(tree):
  """Inverse of ``_to_json`` for chunk sums: float32 values, the iteration count an int."""
  out = jax.tree.map(
    lambda x: np.asarray(x, np.float32), tree, is_leaf=lambda x: isinstance(x, list)
  )
  out["learned"] = np.asarray(tree["learned"], np.int32)
  return out
