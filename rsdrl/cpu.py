"""CPU-backend workarounds of the trainer: compiling run-once programs without LLVM's
optimisations (``jit_once``), and the env step in chunks small enough for jaxlib's CPU LAPACK
kernels (``cpu_step_chunk``, ``batched``)."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

# Compile options of programs that run once per run (the trainer's init: every network's
# initialisation with its threefry draws, the envs' reset, the buffer's allocation). On the CPU,
# LLVM's optimisations take most of a network init's compile time and buy nothing for a program
# that runs once (`RSDRL_COMPILE_LOG` in tests/conftest.py logs compile times). The values agree
# up to float rounding (about 2% of the params differ, by up to 4 ulp; tests/test_networks.py),
# so a CPU run's initial params differ in their last bits from those of the code before this
# option. Other backends compile them as usual.
RUN_ONCE_OPTIONS = {"xla_backend_optimization_level": 0}


class jit_once:
  """``jax.jit(fn, **jit_kwargs)`` for a function called once or a few times per process: on the
  CPU backend each new signature of uncommitted array arguments is lowered and compiled with
  ``RUN_ONCE_OPTIONS`` (jax's persistent compilation cache applies as usual). Every other call
  (another backend, keyword arguments, committed arrays, which ``jax.jit`` would reshard, or
  tracers) goes to the plain ``jax.jit``. No static arguments."""

  def __init__(self, fn: Callable, **jit_kwargs):
    if {"static_argnums", "static_argnames"} & set(jit_kwargs):
      raise ValueError("jit_once takes no static arguments: close over them instead")
    self.jitted = jax.jit(fn, **jit_kwargs)
    self._compiled: dict = {}

  def __call__(self, *args, **kwargs):
    leaves, treedef = jax.tree.flatten(args)
    if (
      kwargs
      or jax.default_backend() != "cpu"
      or any(isinstance(x, jax.core.Tracer) or getattr(x, "committed", False) for x in leaves)
    ):
      return self.jitted(*args, **kwargs)
    signature = (treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves))
    if signature not in self._compiled:
      self._compiled[signature] = self.jitted.lower(*args).compile(RUN_ONCE_OPTIONS)
    return self._compiled[signature](*args)


# jaxlib's CPU LAPACK kernels (the Cholesky that MJX runs for the mass matrix, the Newton solver
# and the implicit integrator) split a batch worth more than about 200k FLOP into tasks on XLA's
# intra-op thread pool, and block the pool thread that runs them until those tasks finish
# (`GetLapackBatchChunkSize` / `ParallelBatchMap` in jaxlib's lapack_kernels.cc). An MJX step
# has two such factorizations that do not depend on each other; when both run at once on a
# two-thread pool (a 2-core machine), each thread waits for tasks that no free thread is left to
# run, and the process hangs for ever, idle (docs/architecture.md, "CPU env steps in chunks").
# Under the threshold the kernel runs inline, so on a CPU the env step runs in chunks small
# enough for that.
_LAPACK_PARALLEL_FLOP = 200_000


def cpu_step_chunk(nv: int | None, num_envs: int, num_seeds: int) -> int | None:
  """Envs per chunk of one seed's vectorised env step on a CPU, such that ``num_seeds`` x chunk
  batched nv x nv Choleskys stay under jaxlib's parallel split (347 matrices for the car's
  nv = 12); None when no chunking is needed (every env fits, or the env has no ``nv``)."""
  if nv is None:
    return None
  limit = (_LAPACK_PARALLEL_FLOP - 1) // max(1, nv**3 // 3)
  chunk = max(1, limit // num_seeds)
  return None if num_envs <= chunk else chunk


def batched(fn, chunk: int | None):
  """``jax.vmap(fn)`` over the leading axis of every argument, or with ``chunk`` a loop
  (``lax.map``) over chunks of ``chunk``, plus one vmap of the remainder: the same values from
  batched kernels of at most ``chunk``. (Not ``lax.map(batch_size=)``, whose reshape fails on
  the env state's zero-size leaves.)"""
  vfn = jax.vmap(fn)
  if chunk is None:
    return vfn

  def run(*args):
    n = jax.tree.leaves(args)[0].shape[0]
    k, rest = divmod(n, chunk)
    head = jax.tree.map(lambda x: x[: k * chunk].reshape((k, chunk) + x.shape[1:]), args)
    out = jax.lax.map(lambda a: vfn(*a), head)
    out = jax.tree.map(lambda y: y.reshape((k * chunk,) + y.shape[2:]), out)
    if rest:
      tail = vfn(*jax.tree.map(lambda x: x[k * chunk :], args))
      out = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), out, tail)
    return out

  return run


__all__ = ["RUN_ONCE_OPTIONS", "batched", "cpu_step_chunk", "jit_once"]
