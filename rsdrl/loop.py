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
import threading
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rsdrl import checkpoint, presets, run_folder
from rsdrl.checkpoint import RunError
from rsdrl.config import Config
from rsdrl.trainer import epoch_metrics, make_mesh, make_train


class StopFlag:
  """The first SIGINT/SIGTERM asks the loop to save and stop after the current chunk; a second
  one ends the process at once, with exit status 128 + the signal and nothing saved since the
  last checkpoint.

  Python runs a signal's handler only between bytecodes of the main thread, so while that thread
  is inside XLA (the first chunk's compile: minutes for images on a CPU) neither signal would be
  seen, and two signals that arrive then count as one. A watchdog thread reads the signals
  from ``signal.set_wakeup_fd``, which the interpreter writes at delivery: it says at once that
  the stop is pending, and on the second signal it ends the process itself."""

  def __init__(self):
    self.signum = None
    self._old = {}
    self._wakeup = None  # (the pipe's write end, the previous wakeup fd) while watching

  def __enter__(self):
    for sig in (signal.SIGINT, signal.SIGTERM):
      try:
        self._old[sig] = signal.signal(sig, self._handle)
      except ValueError:  # not the main thread: no handlers, no watchdog
        return self
    read, write = os.pipe()
    os.set_blocking(write, False)
    previous = signal.set_wakeup_fd(write, warn_on_full_buffer=False)
    self._wakeup = (write, previous)
    threading.Thread(target=self._watch, args=(read,), daemon=True, name="rsdrl-stop").start()
    return self

  def _handle(self, signum, frame):
    if self.signum is None:  # the second one is the watchdog's
      self.signum = signum

  @staticmethod
  def _watch(read: int) -> None:
    seen = 0
    while data := os.read(read, 64):  # b"" once __exit__ closes the write end
      for signum in data:
        if signum not in (signal.SIGINT, signal.SIGTERM):
          continue
        name = signal.Signals(signum).name
        seen += 1
        if seen == 1:
          os.write(2, f"\n{name}: stopping after the current chunk (again: at once)\n".encode())
        else:
          os.write(2, f"\n{name} again: stopped at once, nothing saved\n".encode())
          os._exit(128 + signum)
    os.close(read)

  def agreed(self):
    """The stop request of any process (all processes must stop at the same chunk, since a
    checkpoint is a collective); the local one when there is a single process."""
    if jax.process_count() == 1:
      return self.signum
    from jax.experimental import multihost_utils

    seen = multihost_utils.process_allgather(np.int32(self.signum or 0))
    self.signum = int(np.max(seen)) or None
    return self.signum

  def __exit__(self, *exc):
    if self._wakeup is not None:
      write, previous = self._wakeup
      signal.set_wakeup_fd(previous)
      os.close(write)  # the watchdog reads b"", closes its end and ends
      self._wakeup = None
    for sig, old in self._old.items():
      signal.signal(sig, old)


def _all_finite(tree) -> jax.Array:
  leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


_all_finite_jit = jax.jit(_all_finite)


def _check_finite(metrics: dict, agent_state, env_steps: int, last_saved) -> None:
  bad = [k for k, v in metrics.items() if k.startswith("loss/") and not np.all(np.isfinite(v))]
  if not bad and not bool(_all_finite_jit(agent_state)):
    bad = ["agent state (parameters / optimiser / temperature)"]
  if bad:
    kept = (
      f"the checkpoint at env step {last_saved} is the last good one"
      if last_saved is not None
      else "no checkpoint was written"
    )
    raise RunError(
      f"non-finite {', '.join(bad)} at env step {env_steps}; stopped without saving this "
      f"state: {kept}"
    )


def train_record(metrics: dict, episode_keys: frozenset) -> dict:
  """The metrics.jsonl means over the seeds of an epoch's per-seed metrics: a per-episode stat
  (``episode_keys``) over the seeds that ended an episode this epoch only (a seed with none has
  zeros there), and left out when no seed ended one."""
  ended = np.asarray(metrics["train/episodes_in_epoch"]).reshape(-1) > 0
  record = {}
  for k, v in metrics.items():
    v = np.asarray(v).reshape(-1)
    if k not in episode_keys:
      record[k] = float(np.mean(v))
    elif ended.any():
      record[k] = float(np.mean(v[ended] if v.size == ended.size else v))
  return record


def eval_record(evaluated: dict, prefix: str = "eval") -> dict:
  """The metrics.jsonl entries of one held-out evaluation (or validation, ``prefix="val"``):
  (num_seeds,) arrays -> the mean over the seeds and, with several seeds, each seed's value
  under `seeds/` (null for a seed none of whose evaluation episodes ended, whose zeros would
  otherwise pull the mean and the band down)."""
  count = f"{prefix}/episodes"
  num = np.asarray(next(iter(evaluated.values()))).size
  ended = np.asarray(evaluated.get(count, np.ones(num))).reshape(-1) > 0
  record = {}
  for k, v in evaluated.items():
    v = np.asarray(v).reshape(-1)
    keep = ended if ended.any() and k != count else np.ones_like(ended)
    record[k] = float(np.mean(v[keep]))
    if v.size > 1:  # per-seed values beside the mean (seed bands, spread)
      record[f"seeds/{k}"] = [float(x) if e or k == count else None for x, e in zip(v, ended)]
  return record


# The validation metrics a run with val_every needs: ValBest chooses by lateral_rmse among the
# validations with every goal_reached; episode_length is the speed the reports draw beside it.
VAL_METRICS = ("lateral_rmse", "goal_reached", "episode_length")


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


class ValBest:
  """Each seed's validation-best agent, kept on the host: the agent of the validation with the
  lowest lateral RMSE among those at which every episode ended at its goal. A seed with no such
  validation yet has none, and its latest agent is written in its place."""

  RULE = (
    "lowest val/lateral_rmse among the validations at which all val_envs episodes reached "
    "their goal; a seed with none: its final agent"
  )

  def __init__(self, num_seeds: int, val_envs: int):
    self.val_envs = val_envs
    self.score = np.full(num_seeds, np.inf)
    self.env_steps: list = [None] * num_seeds
    self.agent = None  # host agent state, leading seed axis

  def update(self, evaluated: dict, agent_state, env_steps: int) -> np.ndarray:
    """Takes one validation's (num_seeds,) metrics; keeps the agents that improved (returned)."""
    rmse = np.asarray(evaluated["val/lateral_rmse"], np.float64).reshape(-1)
    goal = np.asarray(evaluated["val/goal_reached"], np.float64).reshape(-1)
    ended = np.asarray(evaluated["val/episodes"]).reshape(-1)
    improved = (ended >= self.val_envs) & (goal >= 1.0 - 1e-6) & (rmse < self.score)
    if improved.any():
      self.agent = self._merge(improved, _host_copy(agent_state), self.agent)
      self.score[improved] = rmse[improved]
      for i in np.flatnonzero(improved):
        self.env_steps[i] = env_steps
    return improved

  def _merge(self, take, new, old):
    if old is None:
      return new
    return jax.tree.map(
      lambda n, o: np.where(take.reshape((-1,) + (1,) * (np.ndim(n) - 1)), n, o), new, old
    )

  def agents(self, agent_state):
    """The agents to write: each seed's best, or its current agent where it has none."""
    return self._merge(~np.isfinite(self.score), _host_copy(agent_state), self.agent)

  def meta(self, config) -> dict:
    return {
      "rule": self.RULE,
      # What makes two validations comparable: a resume with other values starts again.
      "val_envs": config.val_envs,
      "eval_steps": config.eval_steps,
      "val_lateral_rmse": [float(s) if np.isfinite(s) else None for s in self.score],
      "chosen_at_env_steps": list(self.env_steps),
    }

  def load(self, meta: dict, agent_state) -> None:
    self.score = np.array([np.inf if s is None else s for s in meta["val_lateral_rmse"]])
    self.env_steps = list(meta["chosen_at_env_steps"])
    self.agent = _host_copy(agent_state)


def _host_copy(tree):
  """Host arrays that own their memory (a CPU device_get may alias a buffer the next jitted call
  donates)."""
  return jax.tree.map(lambda x: np.array(x, copy=True), jax.device_get(tree))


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


def _write_probe(run_dir: Path) -> None:
  try:
    run_dir.mkdir(parents=True, exist_ok=True)
    probe = run_dir / f".write-test-{jax.process_index()}"
    probe.write_text("ok")
    probe.unlink()
  except OSError as e:
    raise RunError(f"cannot write to run folder {run_dir}: {e.strerror or e}") from None


def _check_episode_budget(config: Config, meta: dict, episodes: np.ndarray) -> None:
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
  _write_probe(run_dir)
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
      _check_episode_budget(config, meta, np.asarray(state.seeds.episodes))
    except RunError:
      mngr.close()
      raise
    last_saved = int(state.iteration) * sizes.num_envs
    log(f"resumed {run_dir} at env step {last_saved}")
    if config.val_every:
      val_best = _resume_val_best(run_dir, state, sizes, config, last_saved, log)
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
  writer, jsonl = _open_logs(run_dir, primary, resume, last_saved, log)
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
          _check_finite({}, state.seeds.agent, env_steps, last_saved)
          stopped_by = signal.Signals(stop.signum).name
          last_saved = save(epoch_i, {"partial_chunks": [_to_json(c) for c in chunks]})
          log(
            f"\n{stopped_by}: saved a checkpoint at env step {env_steps} in {run_dir}{resume_hint}"
          )
          break
        metrics_host = epoch_metrics(chunks, sizes.updates_per_step)
        grad = int(np.sum(metrics_host["train/grad_steps_in_epoch"])) * sizes.num_seeds
        _check_finite(metrics_host, state.seeds.agent, env_steps, last_saved)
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


def _open_logs(run_dir: Path, primary: bool, resume: bool, last_saved, log: Callable):
  """(TensorBoard writer, metrics log) of process 0, the others' write nothing. A resume cuts
  ``metrics.jsonl`` back to the step it resumes from, and TensorBoard hides the events past it
  (``purge_step``: a SessionLog START at the next step)."""
  if not primary:
    return _NoWriter(), run_folder.MetricsLog(None)
  from tensorboardX import SummaryWriter

  jsonl_path = run_dir / "metrics.jsonl"
  run_folder.truncate_metrics(jsonl_path, last_saved or 0, log)
  purge = (last_saved or 0) + 1 if resume else None
  return SummaryWriter(str(run_dir / "tb"), purge_step=purge), run_folder.MetricsLog(jsonl_path)


class _NoWriter:
  """The TensorBoard writer of the processes other than 0."""

  def add_scalar(self, *args):
    pass

  def close(self):
    pass


def cache_size(fn):
  """Compiled executables of a jitted function (1: no recompiles). A private jax API: None where
  it is absent (tests that rely on it skip loudly)."""
  size = getattr(fn, "_cache_size", None)
  return size() if callable(size) else None


def _resume_val_best(run_dir: Path, state, sizes, config, step: int, log) -> ValBest:
  """The validation-best agents saved with the checkpoint a run resumes from; a val_best/ of
  another step (the checkpoint fell back past a corrupt one) is moved aside and the selection
  starts again."""
  val_best = ValBest(sizes.num_seeds, config.val_envs)
  if not checkpoint.steps(run_dir, "val_best"):
    return val_best
  try:
    meta, agents = checkpoint.read_val_best(run_dir, jax.device_get(state.seeds.agent))
  except Exception as e:  # noqa: BLE001  (unreadable files: orbax raises many kinds)
    meta, agents, why = None, None, f"they cannot be read ({str(e).strip()[:200]})"
  else:
    same = {k: (meta.get(k), getattr(config, k)) for k in ("val_envs", "eval_steps")}
    changed = {k: v for k, v in same.items() if v[0] != v[1]}
    if meta.get("env_steps") == step and not changed:
      val_best.load(meta, agents)
      return val_best
    why = (
      f"they were saved at env step {meta.get('env_steps')}, the checkpoint resumed is at {step}"
      if meta.get("env_steps") != step
      else "validated with " + ", ".join(f"{k}={a} (now {b})" for k, (a, b) in changed.items())
    )
  aside = run_dir / "stale_val_best"
  aside.mkdir(exist_ok=True)
  name = str(checkpoint.steps(run_dir, "val_best")[0])
  target, n = aside / name, 1
  while target.exists():  # an earlier one of the same step stays too
    n += 1
    target = aside / f"{name}-{n}"
  try:
    os.replace(run_dir / "val_best", target)
  except OSError as e:
    raise RunError(f"cannot move {run_dir / 'val_best'} aside to {target}: {e}") from None
  log(
    f"warning: the validation-best agents under {run_dir / 'val_best'}: {why}; moved them to "
    f"{target}; the selection starts again"
  )
  return val_best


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
