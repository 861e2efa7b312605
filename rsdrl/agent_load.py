"""Loading a run's agents to act and score: its final agents (the newest checkpoint) or its
validation-best ones, one step read once (``agent_step``; one seed: ``load_agent``, every seed
in one restore: ``load_agents``); ``template``: the agent state's structure for a config and
env, nothing computed."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
from flax import serialization

from rsdrl import agents, checkpoint
from rsdrl.config import Config


def template(config: Config, env):
  """(agent module, the agent state's structure and shapes) for ``config`` on ``env``."""
  obs_shape = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
  obs_example = jax.tree.map(lambda x: jnp.zeros((1,) + x.shape, x.dtype), obs_shape)
  agent = agents.get(config.algo)
  return agent, jax.eval_shape(
    lambda key: agent.init(key, obs_example, env.action_size, config), jax.random.PRNGKey(0)
  )


def agent_step(run_dir: Path, which: str) -> int:
  """The newest step of ``which``'s agents; RunError where there is none that belongs to the
  newest checkpoint."""
  if which == "final":
    found = checkpoint.steps(run_dir)
    if not found:
      raise FileNotFoundError(
        f"no checkpoint under {Path(run_dir) / 'checkpoints'}; train a run first (make train "
        "RUN=...)"
      )
    return found[0]
  if not checkpoint.steps(run_dir, which):
    raise checkpoint.RunError(
      f"{Path(run_dir) / 'val_best'} has no validation-best agents: the run trained with "
      "val_every=0 or stopped before its first checkpoint"
    )
  # Written beside each checkpoint: one of another step belongs to another stretch of the
  # run (resumed with val_every=0, or cut between the two saves), whose "final" agents differ.
  saved, newest = checkpoint.steps(run_dir, which)[0], (checkpoint.steps(run_dir) or [None])[0]
  if saved != newest:
    raise checkpoint.RunError(
      f"the validation-best agents under {Path(run_dir) / 'val_best'} are of env step "
      f"{saved}, the newest checkpoint of {newest}: they do not belong to this checkpoint"
    )
  return saved


def load_agent(
  run_dir: Path, env, seed_index: int = 0, which: str = "final", step: int | None = None
):
  """(agent module, agent state of seed ``seed_index``, run config) from a run's newest
  readable checkpoint (``which="final"``) or its validation-best agents (``"val_best"``), or
  those of env step ``step``: the config and the agent come from that one step, read once.
  ``env``: an env with the run's observation (e.g. its held-out variant)."""
  step, config = _step_and_config(run_dir, which, step)
  if not 0 <= seed_index < config.num_seeds:
    raise ValueError(
      f"seed_index {seed_index} out of range: the run trained {config.num_seeds} seed(s)"
    )
  agent, stacked = _restore(run_dir, env, which, step, config)
  return agent, jax.tree.map(lambda x: x[seed_index], stacked), config


def load_agents(run_dir: Path, env, which: str = "final", step: int | None = None):
  """(agent module, every seed's agent state stacked on a leading seed axis, run config), as
  ``load_agent`` reads them, in one restore of the checkpoint."""
  step, config = _step_and_config(run_dir, which, step)
  return (*_restore(run_dir, env, which, step, config), config)


def _step_and_config(run_dir: Path, which: str, step: int | None):
  if which not in checkpoint.WHICH:
    raise ValueError(f"which={which!r} is not valid; expected one of {checkpoint.WHICH}")
  step = agent_step(run_dir, which) if step is None else step
  return step, checkpoint.read_config(run_dir, step)


def _restore(run_dir: Path, env, which: str, step: int, config: Config):
  """(agent module, the seeds' agent states of ``step`` stacked), in one restore."""
  import orbax.checkpoint as ocp

  # The state's structure and shapes only (its values come from the checkpoint): no init to run.
  agent, shapes = template(config, env)
  # Onto this process's first device, whatever mesh the run was saved from.
  device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  stacked = jax.tree.map(
    lambda x: jax.ShapeDtypeStruct((config.num_seeds,) + x.shape, x.dtype, sharding=device),
    serialization.to_state_dict(shapes),
  )
  mngr = checkpoint.manager(run_dir, read_only=True, which=which)
  try:
    restored = mngr.restore(step, args=ocp.args.Composite(agent=ocp.args.StandardRestore(stacked)))
  except Exception as e:  # noqa: BLE001
    restored, message = None, checkpoint._corrupt_message(run_dir, step, e, which)
  finally:
    mngr.close()
  if restored is None:  # raised outside the except: orbax's error is not kept alive
    raise checkpoint.CorruptCheckpoint(message)
  return agent, serialization.from_state_dict(shapes, restored["agent"])


__all__ = ["agent_step", "load_agent", "load_agents", "template"]
