"""What a run logs: the metrics.jsonl records, TensorBoard, perf.json, and the finite checks
before each epoch's record."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rsdrl import run_folder
from rsdrl.checkpoint import RunError


def _all_finite(tree) -> jax.Array:
  leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


_all_finite_jit = jax.jit(_all_finite)


def check_finite(metrics: dict, agent_state, env_steps: int, last_saved) -> None:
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


def open_logs(run_dir: Path, primary: bool, resume: bool, last_saved, log: Callable):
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


def sums_to_json(tree):
  """A chunk's sums as JSON (a checkpoint of a stop inside an epoch keeps them)."""
  return jax.tree.map(lambda x: np.asarray(x).tolist(), tree)


def sums_from_json(tree):
  """Inverse of ``sums_to_json``: float32 values, the iteration count an int."""
  out = jax.tree.map(
    lambda x: np.asarray(x, np.float32), tree, is_leaf=lambda x: isinstance(x, list)
  )
  out["learned"] = np.asarray(tree["learned"], np.int32)
  return out


def cache_size(fn):
  """Compiled executables of a jitted function (1: no recompiles). A private jax API: None where
  it is absent (tests that rely on it skip loudly)."""
  size = getattr(fn, "_cache_size", None)
  return size() if callable(size) else None


class Throughput:
  """The chunk times of a run (the first chunk, its compile, apart from the steady ones after it)
  and the ``perf.json`` they give."""

  def __init__(self):
    self.t_loop = time.perf_counter()
    self.t_steady, self.steady_env, self.steady_grad, self.compile_s = 0.0, 0, 0, None
    self.total_env, self.total_grad = 0, 0
    self.first_chunk_stages = {}  # the compile stages' seconds of the first chunk
    self.between_chunks = {}  # {what: seconds} of the loop's work between chunks (``timed``)
    self.between_chunks_calls = {}  # {what: how many blocks}

  def add(self, seconds: float, env: int, grad: int, stages: dict | None = None) -> None:
    """One chunk of ``env`` env steps and ``grad`` gradient steps that took ``seconds``; the
    first chunk's ``stages``: its compile stages' seconds (``compile_seconds``)."""
    if self.compile_s is None:
      self.compile_s, self.first_chunk_stages = seconds, stages or {}
    else:
      self.t_steady, self.steady_env, self.steady_grad = (
        self.t_steady + seconds,
        self.steady_env + env,
        self.steady_grad + grad,
      )
    self.total_env, self.total_grad = self.total_env + env, self.total_grad + grad

  @contextmanager
  def timed(self, what: str):
    """Adds the block's seconds to ``what``'s in ``perf["between_chunks_s"]``, and one to its
    count in ``perf["between_chunks_calls"]``."""
    start = time.perf_counter()
    try:
      yield
    finally:
      spent = time.perf_counter() - start
      self.between_chunks[what] = self.between_chunks.get(what, 0.0) + spent
      self.between_chunks_calls[what] = self.between_chunks_calls.get(what, 0) + 1

  def perf(self, trainer, stopped_by) -> dict:
    """The run's throughput, the sizes it ran at and where it ran (``perf.json``)."""
    wall = time.perf_counter() - self.t_loop
    sizes = trainer.sizes
    t_steady, total_env, total_grad = self.t_steady, self.total_env, self.total_grad
    return {
      "env_sps": self.steady_env / t_steady if t_steady else total_env / wall,
      "grad_sps": self.steady_grad / t_steady if t_steady else total_grad / wall,
      # Transitions through the learner per second: what data parallelism multiplies (a gradient
      # step on D devices takes a D times larger global batch at the same per-device settings).
      "grad_sample_sps": (self.steady_grad / t_steady if t_steady else total_grad / wall)
      * sizes.batch_size,
      "env_sps_incl_compile": total_env / wall,
      "grad_sps_incl_compile": total_grad / wall,
      "first_chunk_s": self.compile_s,
      "first_chunk_compile_s": {k: round(v, 3) for k, v in self.first_chunk_stages.items()},
      "wall_s": wall,
      # The loop's work between chunks: the records (with the finite checks and the logs), the
      # evaluations, validations and checkpoints; the rest of wall_s is the chunks' and the first
      # evaluation's wait for its programs compiled ahead (``compiled_ahead["waited_s"]``).
      "between_chunks_s": {k: round(v, 3) for k, v in sorted(self.between_chunks.items())},
      "between_chunks_calls": dict(sorted(self.between_chunks_calls.items())),
      "env_steps": total_env,
      "grad_steps": total_grad,
      "num_envs": sizes.num_envs,
      "num_seeds": sizes.num_seeds,
      "chunk_steps": sizes.chunk_steps,
      "env_chunk": sizes.env_chunk,
      "replay_bytes": sizes.replay_bytes,
      "env_state_bytes": sizes.env_state_bytes,
      "device": trainer.mesh.devices.flat[0].device_kind,
      "num_devices": sizes.num_devices,
      "num_processes": jax.process_count(),
      "backend": jax.default_backend(),
      "host": socket.gethostname(),
      "stopped_by": stopped_by,
      "chunk_traces": trainer.traces["chunk"],
      "chunk_executables": cache_size(trainer.chunk),
    }
