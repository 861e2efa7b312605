"""Where a compiled call's time goes: a `jax.profiler` trace, summarised per call.

`profile_calls(fn, n)` runs `fn()` n times under `jax.profiler.trace` (its Perfetto JSON, which
jaxlib writes without TensorBoard) and `summarize_trace` reads the events back: on a GPU the
kernels on the device's streams (CUPTI's activity records), on a CPU the XLA thunks on the
host's executor threads. Per call it gives the wall clock, the time some kernel was running
(the union of the kernel intervals: the device's busy time), the gaps between (wall minus busy:
launch and dispatch overhead, host work), the number of kernels, and the kernels grouped by
kind (convolution, matrix product, copy, other fusions) and by name, largest first.

    python -m eval.bench --sections updates --profile 10 ...   # a `profile` per update case
    python -m eval.bench_env --cases physics fusion --profile 1 ...   # per vectorised env step

Tracing slows what it traces (every kernel is an event; on a CPU, where XLA runs thousands of
small thunks per env step, by several times), so the trace's own wall clock is not the timing:
compare its busy and gap shares, and read speed from the untraced timing beside it. On a CPU the
thunks of a `while` loop are nested in its event, so the kernel sum there counts some twice.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time

import jax

# Kernel kinds by name (cuDNN / cuBLAS / CUTLASS / XLA's own kernels; XLA CPU thunk names).
_KINDS = (
  ("convolution", re.compile(r"conv|cudnn|implicit_gemm|wgrad|dgrad|fprop", re.IGNORECASE)),
  ("matmul", re.compile(r"gemm|cublas|cutlass|nvjet|dot|matmul", re.IGNORECASE)),
  ("copy", re.compile(r"memcpy|memset|copy|transpose", re.IGNORECASE)),
)
# Device threads that repeat the streams' kernels as XLA ops or modules (derived lines).
_DERIVED = re.compile(r"XLA Ops|XLA Modules|Steps|TensorFlow|Framework|Source", re.IGNORECASE)
_HOST_SKIP = re.compile(r"^python$|PjRtCpuClient|^\$", re.IGNORECASE)
# Host events that enclose the thunks (or mark their ends) rather than being one.
_HOST_WRAPPERS = re.compile(r"ThunkExecutor|ThreadpoolListener|^end: ")


def kind(name: str) -> str:
  for k, pattern in _KINDS:
    if pattern.search(name):
      return k
  return "other"


def _union(intervals) -> float:
  total, end = 0.0, None
  for s, e in sorted(intervals):
    if end is None or s > end:
      total += e - s
      end = e
    elif e > end:
      total += e - end
      end = e
  return total


def summarize_trace(events: list[dict], calls: int, wall_s: float, top: int = 15) -> dict:
  """Per-call figures from Perfetto trace events (microsecond `ts` / `dur`)."""
  procs, threads = {}, {}
  for e in events:
    if e.get("ph") == "M" and e.get("name") == "process_name":
      procs[e["pid"]] = e["args"]["name"]
    elif e.get("ph") == "M" and e.get("name") == "thread_name":
      threads[(e["pid"], e.get("tid"))] = e["args"]["name"]
  device = {p for p, n in procs.items() if n.startswith("/device:")}
  if device:
    source = "device streams"
    keep = {k for k, n in threads.items() if k[0] in device and not _DERIVED.search(n)}
    streams = {k for k in keep if "stream" in threads[k].lower()}
    keep = streams or keep  # the streams' own lines where the trace names them
  else:
    source = "host executor threads (no device in the trace)"
    keep = {k for k, n in threads.items() if not _HOST_SKIP.search(n)}
  kernels = [
    e
    for e in events
    if e.get("ph") == "X"
    and (e.get("pid"), e.get("tid")) in keep
    and e.get("dur", 0) >= 0
    and (device or not _HOST_WRAPPERS.search(e.get("name", "")))
  ]
  by_name = collections.defaultdict(lambda: [0, 0.0])
  by_kind = collections.defaultdict(lambda: [0, 0.0])
  for e in kernels:
    by_name[e["name"]][0] += 1
    by_name[e["name"]][1] += e["dur"]
    by_kind[kind(e["name"])][0] += 1
    by_kind[kind(e["name"])][1] += e["dur"]
  busy_us = _union((e["ts"], e["ts"] + e["dur"]) for e in kernels)
  wall_ms = wall_s / calls * 1e3
  busy_ms = busy_us / calls / 1e3
  names = sorted(by_name.items(), key=lambda kv: -kv[1][1])
  return {
    "source": source,
    "threads": sorted(threads[k] for k in keep),
    "calls": calls,
    "wall_ms_per_call": wall_ms,
    "busy_ms_per_call": busy_ms,
    "kernel_ms_per_call": sum(d for _, d in by_name.values()) / calls / 1e3,
    "gap_ms_per_call": wall_ms - busy_ms,
    "busy_fraction": busy_ms / wall_ms if wall_ms > 0 else None,
    "kernels_per_call": len(kernels) / calls,
    "mean_kernel_us": (sum(d for _, d in by_name.values()) / len(kernels)) if kernels else None,
    "by_kind": {
      k: {"count_per_call": c / calls, "ms_per_call": d / calls / 1e3}
      for k, (c, d) in sorted(by_kind.items(), key=lambda kv: -kv[1][1])
    },
    "top": [
      {
        "name": n[:160],
        "kind": kind(n),
        "count_per_call": c / calls,
        "ms_per_call": d / calls / 1e3,
        "mean_us": d / c,
      }
      for n, (c, d) in names[:top]
    ],
  }


def read_trace(folder: str) -> list[dict]:
  """The trace's events: jaxlib's Perfetto JSON, else the profiler's own `*.trace.json.gz`."""
  find = lambda pattern: glob.glob(os.path.join(folder, "**", pattern), recursive=True)
  files = find("perfetto_trace.json.gz") or find("*.trace.json.gz")
  if not files:
    raise RuntimeError(f"jax.profiler wrote no perfetto_trace.json.gz under {folder}")
  with gzip.open(max(files, key=os.path.getmtime), "rt") as f:
    data = json.load(f)
  return data["traceEvents"] if isinstance(data, dict) else data


def profile_calls(fn, calls: int, top: int = 15, units_per_call: int = 1) -> dict:
  """Traces `calls` calls of `fn` (already compiled and warm; it returns arrays to wait on).

  The figures are per unit, `units_per_call` units per call (e.g. the env steps of a scan)."""
  wall = None
  with tempfile.TemporaryDirectory() as folder:
    # A profiler that fails (no CUPTI, another jaxlib) costs the reading, not the bench run.
    try:
      with jax.profiler.trace(folder, create_perfetto_trace=True):
        t0 = time.perf_counter()
        out = None
        for _ in range(calls):
          out = fn()
        jax.block_until_ready(out)
        wall = time.perf_counter() - t0
      events = read_trace(folder)
    except Exception as e:  # noqa: BLE001 - any profiler failure is recorded, not raised
      ms = None if wall is None else wall / calls * 1e3
      return {"error": f"{type(e).__name__}: {e}", "calls": calls, "wall_ms_per_call": ms}
  return {**summarize_trace(events, calls * units_per_call, wall, top), "traced_calls": calls}
