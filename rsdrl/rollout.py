"""One rollout of a policy over a batch of envs: the trainer's evaluations and validations and
the held-out route sweep (``eval.evaluate``) all drive through it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class Rollout(NamedTuple):
  state: Any  # the batch's env state after the last step
  alive: jax.Array  # (B,) bool: still in its first episode after the last step
  sums: dict  # (B,) per metric: the sum of ``state.metrics`` over the env's counted steps
  acc: Any  # the caller's accumulators (``accumulate``), or None
  trace: Any  # the outputs of ``record`` stacked over steps (leading (T,) axis), or None


def rollout(
  step: Callable,
  policy: Callable,
  state,
  length: int,
  accumulate: Callable | None = None,
  acc: Any = None,
  record: Callable | None = None,
  until_done: bool = True,
) -> Rollout:
  """Drives ``policy(obs) -> actions`` from the batch ``state`` for at most ``length`` steps of
  the batched ``step(state, actions) -> state``. An env's counted steps run from the start up to
  and including the step that ends its first episode; later steps are masked out, and the
  rollout stops once every env's first episode has ended (the masked steps left would change
  nothing it returns but ``state``), or with ``until_done=False`` runs all ``length`` steps.

  ``accumulate(acc, next_state, live) -> acc`` and ``record(next_state, live) -> pytree`` see
  every step, ``live`` (B,) float32 being 1 on counted steps and 0 after. The trace holds
  ``length`` records, zeros after the step where the rollout stopped (``live`` 0 there).
  """

  def advance(state, alive, sums, acc):
    nxt = step(state, policy(state.obs))
    live = alive.astype(jnp.float32)
    sums = {k: sums[k] + nxt.metrics[k] * live for k in sums}
    if accumulate is not None:
      acc = accumulate(acc, nxt, live)
    return nxt, live, alive & (nxt.done == 0), sums, acc

  def body(carry):
    t, state, alive, sums, acc, trace = carry
    nxt, live, alive, sums, acc = advance(state, alive, sums, acc)
    if record is not None:
      trace = jax.tree.map(lambda buf, x: buf.at[t].set(x), trace, record(nxt, live))
    return t + 1, nxt, alive, sums, acc, trace

  batch = state.done.shape[0]
  alive = jnp.ones(batch, bool)
  zeros = {k: jnp.zeros(batch) for k in state.metrics}
  trace = None
  if record is not None:
    # A step returns a state of the batch state's shapes (the loop's carry), so the records'
    # shapes come from the batch state without tracing a step for them.
    shapes = jax.eval_shape(lambda s: record(s, alive * 1.0), state)
    trace = jax.tree.map(lambda x: jnp.zeros((length, *x.shape), x.dtype), shapes)
  carry = (jnp.int32(0), state, alive, zeros, acc, trace)
  keep_going = lambda c: (c[0] < length) & (jnp.any(c[2]) | (not until_done))
  _, state, alive, sums, acc, trace = jax.lax.while_loop(keep_going, body, carry)
  return Rollout(state, alive, sums, acc, trace)


def first_episode_means(result: Rollout, prefix: str) -> dict:
  """``<prefix>/<metric>``: the mean over the envs whose first episode ended of its metric sums,
  and ``<prefix>/episodes``: how many ended."""
  finished = 1.0 - result.alive.astype(jnp.float32)
  count = finished.sum()
  out = {
    f"{prefix}/{k}": (v * finished).sum() / jnp.maximum(count, 1.0) for k, v in result.sums.items()
  }
  out[f"{prefix}/episodes"] = count
  return out


__all__ = ["Rollout", "first_episode_means", "rollout"]
