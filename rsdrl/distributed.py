"""Several processes (hosts) as one JAX program: ``initialize()`` at the start of an entry point.

JAX's own distributed runtime (``jax.distributed.initialize``) is started when the environment
describes a multi-process job, in one of two usual ways:

* ``JAX_COORDINATOR_ADDRESS=host:port``, ``JAX_NUM_PROCESSES=P`` and ``JAX_PROCESS_ID=i``
  (``JAX_LOCAL_DEVICE_IDS`` optionally), set by hand or by a launcher on every host;
* a SLURM step of several tasks (``SLURM_NTASKS > 1``), which JAX reads itself.

Otherwise nothing happens (one process). Afterwards ``jax.devices()`` lists the devices of every
process, and ``rsdrl.trainer.make_mesh`` puts them all in the ``data`` mesh. It must run before
anything touches a jax backend (``jax.devices()``, ``jax.default_backend()``, any computation).
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import jax

ENV_KEYS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def initialize(environ: Mapping[str, str] = os.environ) -> bool:
  """Starts the distributed runtime if ``environ`` describes several processes; True if it did.
  Raises ValueError naming the missing variable when the JAX_* set is incomplete."""
  if any(k in environ for k in ENV_KEYS):
    missing = [k for k in ENV_KEYS if k not in environ]
    if missing:
      raise ValueError(
        f"multi-process run: {', '.join(missing)} not set (set all of {', '.join(ENV_KEYS)})"
      )
    jax.distributed.initialize(
      coordinator_address=environ["JAX_COORDINATOR_ADDRESS"],
      num_processes=int(environ["JAX_NUM_PROCESSES"]),
      process_id=int(environ["JAX_PROCESS_ID"]),
    )
    return True
  if int(environ.get("SLURM_NTASKS", "1")) > 1 and "SLURM_JOB_ID" in environ:
    jax.distributed.initialize()  # JAX's SLURM detection fills in the rest
    return True
  return False
