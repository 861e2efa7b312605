"""Programs compiled ahead, in threads: a fresh run's first chunk while its init compiles and
runs, and while the device trains, the programs the run needs later (its evaluations,
validations, a part's scoring), so that the training does not wait for them. jit keeps what
``lower(...).compile()`` built, so the later call with arguments of the same shapes, dtypes,
weak types and shardings runs it at once."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable

import jax


def by_default() -> bool:
  """Off a CPU: there the training already keeps the cores busy."""
  return jax.default_backend() != "cpu"


def abstract(tree):
  """The shapes, dtypes, weak types and, of committed arrays, shardings of ``tree``'s arrays
  (what a compile reads, and the program's cache key: an uncommitted array's default placement
  keys another program than the same sharding given), so that a thread lowers with them while
  the caller goes on (and may donate the arrays)."""

  def one(x):
    weak = getattr(getattr(x, "aval", None), "weak_type", False)
    committed = isinstance(x, jax.Array) and x.committed
    sharding = x.sharding if committed else None
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding, weak_type=weak)

  return jax.tree.map(one, tree)


class CompileAhead:
  """Runs ``jobs`` ({name: callable}), taken in order by ``workers`` daemon threads, once
  ``start_once()`` is called (the loop starts the later programs' jobs once its first chunk has
  run, so that their tracing does not hold the Python lock the first chunk's trace needs; XLA's
  compile releases it, so two workers compile side by side). ``wait(*names)`` waits for those
  jobs (all by default) and returns {name: seconds}, None for a job that failed (logged as a
  warning: its program then compiles when first called, as without this). ``results`` holds
  each job's return value; ``started`` whether the workers have started."""

  def __init__(self, jobs: dict[str, Callable], log: Callable = print, workers: int = 1):
    self.jobs, self.log, self.workers = dict(jobs), log, workers
    self.seconds: dict[str, float | None] = {}
    self.results: dict = {}
    self.started = False
    self._done = {name: threading.Event() for name in self.jobs}
    self._queue: queue.SimpleQueue = queue.SimpleQueue()

  def start_once(self) -> None:
    if self.started:
      return
    self.started = True
    for name in self.jobs:
      self._queue.put(name)
    for _ in range(min(self.workers, len(self.jobs))):
      threading.Thread(target=self._work, name="compile-ahead", daemon=True).start()

  def _work(self) -> None:
    while True:
      try:
        name = self._queue.get_nowait()
      except queue.Empty:
        return
      start = time.perf_counter()
      try:
        self.results[name] = self.jobs[name]()
        self.seconds[name] = round(time.perf_counter() - start, 3)
      except Exception as e:  # noqa: BLE001 - a failure here only moves the compile later
        self.seconds[name] = None
        self.log(f"warning: compiling {name} ahead failed ({e!r}); it compiles when first run")
      self._done[name].set()

  def wait(self, *names: str) -> dict[str, float | None]:
    self.start_once()
    for name in names or self.jobs:
      self._done[name].wait()
    return {n: self.seconds[n] for n in names or self.jobs}

  def wait_timed(self, *names: str) -> dict:
    """Waits for those of ``names`` that are jobs (none: returns at once): {"seconds": {job:
    seconds}, "waited_s": how long this waited}."""
    start, names = time.perf_counter(), [n for n in names if n in self.jobs]
    seconds = self.wait(*names) if names else {}
    return {"seconds": seconds, "waited_s": round(time.perf_counter() - start, 3)}


def trainer_jobs(trainer, state, config) -> dict[str, Callable]:
  """The programs of ``trainer`` (``rsdrl.trainer.make_train``) that ``config``'s run calls
  after its chunks, its evaluation (``eval_every``) and validation (``val_every``), for
  ``state``, as ``CompileAhead`` jobs."""
  s, key = abstract(state), jax.eval_shape(jax.random.PRNGKey, 0)  # an evaluation key
  if trainer.evaluations is not None:  # both in one rollout (``rsdrl.evaluations``)
    return {"evaluations": lambda: _compile(trainer.evaluations, s, key)}
  jobs = {}
  if config.eval_every:
    jobs["evaluate"] = lambda: _compile(trainer.evaluate, s, key)
  if config.val_every and trainer.validate is not None:
    jobs["validate"] = lambda: _compile(trainer.validate, s)
  return jobs


def chunk_job(trainer, key) -> dict[str, Callable]:
  """The trainer's chunk for the state ``trainer.init(key)`` returns, from its shapes and
  shardings alone, as a ``CompileAhead`` job: started before the init, it traces and compiles
  the first chunk while the init compiles and runs."""
  shapes = jax.eval_shape(trainer.init, key)
  s = jax.tree.map(
    lambda x, sharding: jax.ShapeDtypeStruct(
      x.shape, x.dtype, sharding=sharding, weak_type=x.weak_type
    ),
    shapes,
    trainer.shardings,
  )
  return {"chunk": lambda: _compile(trainer.chunk, s)}


def chunk_beside_init(trainer, key, log: Callable = print) -> CompileAhead:
  """``chunk_job``'s ``CompileAhead``, started: called just before ``trainer.init(key)``."""
  compiling = CompileAhead(chunk_job(trainer, key), log)
  compiling.start_once()
  return compiling


def _compile(jitted, *args) -> None:
  jitted.lower(*args).compile()


__all__ = [
  "CompileAhead",
  "abstract",
  "by_default",
  "chunk_beside_init",
  "chunk_job",
  "trainer_jobs",
]
