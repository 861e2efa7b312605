"""Programs compiled ahead in a thread (rsdrl.ahead): the later call compiles nothing, and a job
that fails only logs a warning."""

import jax
import jax.numpy as jnp
import numpy as np

from rsdrl import ahead
from rsdrl.compile_events import compile_seconds


def test_a_program_compiled_ahead_runs_without_a_compile_and_a_failed_job_is_only_logged():
  f = jax.jit(lambda x, k: jnp.tanh(x @ x.T) + jax.random.normal(k, x.shape[:1]))
  # A committed array (as the trainer's state is) and an uncommitted key (as an evaluation's).
  x = jax.device_put(np.ones((5, 3), np.float32), jax.devices()[0])
  key = jax.random.PRNGKey(1)
  spec, key_spec = ahead.abstract(x), ahead.abstract(key)
  assert (spec.shape, spec.dtype, spec.sharding) == (x.shape, x.dtype, x.sharding)
  assert key_spec.sharding is None  # an uncommitted array's placement is not pinned

  def fails():
    raise RuntimeError("no such program")

  def compiles():
    f.lower(spec, key_spec).compile()
    return "compiled"

  logs = []
  jobs = {
    "broken": fails,
    "f": compiles,
  }
  compiling = ahead.CompileAhead(jobs, logs.append, workers=2)
  assert not compiling.started  # started by the first chunk (or a wait), not when built
  compiling.start_once()
  seconds = compiling.wait()
  assert seconds["broken"] is None and seconds["f"] > 0 and compiling.results["f"] == "compiled"
  assert len(logs) == 1 and "warning: compiling broken ahead failed" in logs[0]
  lowered = []
  with compile_seconds(lowered) as compiled:
    out = f(x, key)
  assert compiled == {} and lowered == []  # traced, lowered and compiled by the thread
  fresh = jax.jit(lambda x: x * 2.0)
  with compile_seconds(lowered):
    fresh(x)
  assert lowered == ["jit(<lambda>)"]  # what compile_seconds(lowered) names
  np.testing.assert_allclose(
    out, np.tanh(np.full((5, 5), 3.0)) + np.asarray(jax.random.normal(key, (5,))), rtol=1e-6
  )
