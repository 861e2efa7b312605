"""Where a block's compile time goes: jax's tracing, lowering and XLA-compile seconds from its
monitoring events (the scoring bench's split, and a Table I part's scoring)."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager

import jax.monitoring


@contextmanager
def compile_seconds(lowered: list | None = None):
  """{event: seconds} of jax's compile-stage duration events (tracing, lowering to MLIR, XLA's
  compile, named by the event's last part) while the block runs, filled in when it ends. A
  nested jit's trace lies inside its caller's: each stage counts the union of its intervals.
  ``lowered``: a list that gets the name of every program lowered meanwhile (each one jit's
  in-memory cache did not hold, e.g. ``jit(run)``), whether XLA then compiled it or loaded it
  from the persistent cache. The events are the process's: other threads' count too."""
  spans = defaultdict(list)
  totals = {}

  def listen(event, seconds, fun_name=None, **_):
    if event.startswith("/jax/core/compile/"):
      end = time.perf_counter()
      stage = event.rsplit("/", 1)[-1]
      spans[stage].append((end - seconds, end))
      if lowered is not None and stage == "jaxpr_to_mlir_module_duration":
        lowered.append(fun_name)

  jax.monitoring.register_event_duration_secs_listener(listen)
  try:
    yield totals
  finally:
    jax.monitoring.unregister_event_duration_listener(listen)
    totals.update({k: _union_seconds(v) for k, v in sorted(spans.items())})


def _union_seconds(intervals: list[tuple[float, float]]) -> float:
  """Total length of the union of (start, end) intervals."""
  total, reach = 0.0, float("-inf")
  for start, end in sorted(intervals):
    total += max(0.0, end - max(start, reach))
    reach = max(reach, end)
  return total
