"""Each seed's validation-best agent: ``ValBest``, and its reading back on a resume."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from rsdrl import checkpoint
from rsdrl.checkpoint import RunError

# The validation metrics a run with val_every needs: ValBest chooses by lateral_rmse among the
# validations with every goal_reached; episode_length is the speed the reports draw beside it.
VAL_METRICS = ("lateral_rmse", "goal_reached", "episode_length")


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


def resume_val_best(run_dir: Path, state, sizes, config, step: int, log) -> ValBest:
  """The validation-best agents saved with the checkpoint a run resumes from; a val_best/ of
  another step (the checkpoint fell back past a corrupt one) is moved aside and the selection
  starts again."""
  val_best = ValBest(sizes.num_seeds, config.val_envs)
  if not checkpoint.steps(run_dir, "val_best"):
    return val_best
  try:
    meta, agents = read_val_best(run_dir, jax.device_get(state.seeds.agent))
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


def save_val_best(run_dir: Path, step: int, agent_state, meta: dict) -> None:
  """Writes the seeds' validation-best agent states (host arrays, leading seed axis) and their
  ``meta`` at ``step`` (the checkpoint's env step) under RUN/val_best/."""
  import orbax.checkpoint as ocp

  if step in checkpoint.steps(run_dir, "val_best"):
    # Only a save at the step a run resumed from (a stop before its first chunk): no
    # validation has run since those agents were read from it.
    return
  mngr = checkpoint.manager(run_dir, which="val_best")
  try:
    args = ocp.args.Composite(
      meta=ocp.args.JsonSave({**meta, "env_steps": step}),
      agent=ocp.args.StandardSave(serialization.to_state_dict(agent_state)),
    )
    mngr.save(step, args=args, force=True)
    mngr.wait_until_finished()
  except Exception as e:  # noqa: BLE001 - orbax wraps a full disk in a ValueError
    checkpoint._raise_write_error(
      e, f"the validation-best agents {step}", Path(run_dir) / "val_best", step
    )
  finally:
    mngr.close()


def read_val_best(run_dir: Path, agent_template=None) -> tuple[dict, object] | None:
  """(meta, agent state) of the newest RUN/val_best/ step, or None where there is none. The
  agent state (host arrays) has ``agent_template``'s structure; None without a template."""
  import orbax.checkpoint as ocp

  found = checkpoint.steps(run_dir, "val_best")
  if not found:
    return None
  items = {"meta": ocp.args.JsonRestore()}
  if agent_template is not None:
    abstract = jax.tree.map(
      lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype),
      serialization.to_state_dict(agent_template),
    )
    items["agent"] = ocp.args.StandardRestore(abstract)
  mngr = checkpoint.manager(run_dir, read_only=True, which="val_best")
  try:
    restored = mngr.restore(found[0], args=ocp.args.Composite(**items))
  finally:
    mngr.close()
  if agent_template is None:
    return dict(restored["meta"]), None
  agent = serialization.from_state_dict(agent_template, jax.device_get(restored["agent"]))
  return dict(restored["meta"]), agent
