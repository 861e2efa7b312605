"""The jitted off-policy trainer (Alg. 1): ``make_train(config, env) -> Trainer``.

``make_train`` checks every derived size in Python, then returns pure functions:
``init(key) -> TrainState`` and ``chunk(state) -> (state, sums)``. A chunk is a ``lax.scan``
over ``chunk_steps`` iterations of

    vectorised env step of all envs (the env auto-resets) -> replay insert ->
    ``updates_per_step`` gradient steps (a nested scan; skipped by ``lax.cond`` before learning starts)

for ``num_seeds`` independent seeds under ``vmap``. An epoch is ``steps_per_epoch /
chunk_steps`` calls of the same compiled chunk, so the host loop (``rsdrl.loop``) can act on a
stop request within one chunk. Actions are uniform random for the first ``learning_starts``
transitions. The iteration counter is shared by the seeds (not vmapped), so the ``lax.cond``
stays a real branch.

Data parallel over the ``data`` mesh of ``rsdrl.sharding``, one program for 1..N devices
(docs/architecture.md, "Data parallel by sharding").

Episode statistics follow brax's convention (per-step metrics summed over an episode): a
per-env running sum (``SeedState.tally``) is reported for the envs whose episode ended.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from rsdrl import agents, presets, replay
from rsdrl import evaluations as evaluations_lib
from rsdrl.cpu import batched, cpu_step_chunk, jit_once
from rsdrl.sharding import DATA, check_divisible, make_mesh, state_shardings
from rsdrl.config import Config, random_steps


@struct.dataclass
class SeedState:
  """Everything one seed owns; a leading ``num_seeds`` axis in ``TrainState``."""

  agent: Any
  env_state: Any
  buffer: replay.ReplayState
  key: jax.Array
  episodes: jax.Array  # () int32, episodes completed
  tally: dict  # {metric: (num_envs,) float32}, running sums over each env's current episode


@struct.dataclass
class TrainState:
  seeds: SeedState  # every leaf has a leading (num_seeds,) axis
  iteration: jax.Array  # () int32, vectorised env steps taken (env_steps = iteration * num_envs)
  learn_from: jax.Array  # () int32, first iteration with gradient steps


class Sizes(NamedTuple):
  num_envs: int
  num_seeds: int
  steps_per_epoch: int
  chunk_steps: int
  updates_per_step: int
  batch_size: int
  capacity_per_env: int
  random_iters: int  # iterations of uniform random actions (learning_starts / num_envs)
  num_epochs: int
  action_size: int
  replay_bytes: int  # all seeds' buffers (over all devices)
  env_state_bytes: int  # all seeds' env batches (over all devices)
  num_devices: int  # devices of the data mesh
  sample_shards: int  # blocks of env columns a batch is drawn from (replay.sample)
  env_chunk: int | None = None  # envs per chunk of the CPU env step (cpu_step_chunk); None: all


VAL_KEY = 2_000_003  # the key of the validation episodes: the same for every run and seed


class Trainer(NamedTuple):
  init: Callable  # key -> TrainState; jitted (jit_once)
  chunk: Callable  # TrainState -> (TrainState, sums); jitted, donates its argument
  evaluate: Callable  # (TrainState, key) -> metrics; jitted
  # TrainState -> "val/*" metrics on the fixed validation episodes; jitted; None without val_env
  validate: Callable | None
  # (TrainState, key) -> (evaluate's, validate's metrics) in one rollout; jitted; None where the
  # two cannot share one (``rsdrl.evaluations.share_one_rollout``)
  evaluations: Callable | None
  sizes: Sizes
  mesh: Mesh  # the data mesh
  shardings: Any  # a TrainState of NamedSharding (state_shardings)
  agent: Any  # the agent module (init / act / update)
  episode_keys: frozenset  # "train/<stat>" keys of the per-episode stats (absent when none ended)
  traces: dict  # {"chunk": number of times the chunk function was traced}


def _nbytes(tree) -> int:
  return sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def derive_sizes(
  config: Config, env, obs_spec, env_state_shape, num_devices: int = 1, sample_shards: int = 1
) -> Sizes:
  """Derived sizes and the memory check (per device), in Python before anything is traced."""
  n = config.num_envs
  check_divisible(config, num_devices, sample_shards)
  env_bytes = _nbytes(env_state_shape) * config.num_seeds
  # The sampled batch (obs and next obs of every transition, every seed): a lower bound of the
  # learner's memory (its activations are larger), enough to refuse a batch that cannot fit.
  batch_bytes = replay.estimate_bytes(obs_spec, 2 * config.batch_size, env.action_size)
  batch_bytes *= config.num_seeds
  have, where = replay.available_bytes()
  if batch_bytes // num_devices > 0.8 * have:
    raise MemoryError(
      f"batch_size={config.batch_size}: the sampled transitions of {config.num_seeds} seed(s) "
      f"alone need {batch_bytes / num_devices / 2**30:.2f} GiB but only {have / 2**30:.2f} GiB "
      f"of {where} is available (limit 80%); lower --set batch_size"
    )
  need = replay.check_fits(
    obs_spec,
    config.replay_capacity,
    env.action_size,
    copies=config.num_seeds,
    extra_bytes=env_bytes,
    extra_what=f"{config.num_seeds} x {n} env states",
    shards=num_devices,
    num_envs=n,
  )
  per_epoch = n * config.steps_per_epoch
  return Sizes(
    num_envs=n,
    num_seeds=config.num_seeds,
    steps_per_epoch=config.steps_per_epoch,
    chunk_steps=config.chunk_steps,
    updates_per_step=config.updates_per_step,
    batch_size=config.batch_size,
    capacity_per_env=replay.capacity_per_env(config.replay_capacity, n),
    random_iters=random_steps(config.learning_starts, n),
    num_epochs=max(1, math.ceil(config.total_steps / per_epoch)),
    action_size=env.action_size,
    replay_bytes=need,
    env_state_bytes=env_bytes,
    num_devices=num_devices,
    sample_shards=sample_shards,
  )


def _first(tree):
  return jax.tree.map(lambda x: x[:1], tree)


def _make_env_step(agent, step_envs, sizes: Sizes):
  """One seed's vectorised env step (random actions before ``random_iters``) and the per-env
  episode tallies: ``(seed_state, iteration) -> (seed_state, transition, (sums, count))``, the
  transition (``replay.insert``'s arguments) for the chunk to write into the buffers."""
  n, a_size = sizes.num_envs, sizes.action_size

  def env_step(s: SeedState, iteration):
    key, k_act, k_rand = jax.random.split(s.key, 3)
    obs = s.env_state.obs
    policy_action = agent.act(s.agent, obs, k_act, deterministic=False)
    random_action = jax.random.uniform(k_rand, (n, a_size), minval=-1.0, maxval=1.0)
    action = jnp.where(iteration < sizes.random_iters, random_action, policy_action)
    next_state = step_envs(s.env_state, action)
    done = next_state.done
    truncated = next_state.info["truncation"] * done
    terminated = done * (1.0 - truncated)
    episode = {k: s.tally[k] + next_state.metrics[k] for k in s.tally}
    sums = {k: (v * done).sum() for k, v in episode.items()}
    tally = {k: v * (1.0 - done) for k, v in episode.items()}
    count = done.sum()
    s = s.replace(
      env_state=next_state, key=key, episodes=s.episodes + count.astype(jnp.int32), tally=tally
    )
    return s, (obs, action, next_state.reward, terminated, truncated), (sums, count)

  return env_step


def _make_updates(agent, sizes: Sizes, by_batch):
  """``updates_per_step`` gradient steps of one seed on batches of its replay buffer."""

  def updates(s: SeedState):
    def one(carry, _):
      agent_state, key = carry
      key, k_sample, k_update = jax.random.split(key, 3)
      batch = replay.sample(s.buffer, k_sample, sizes.batch_size, sizes.sample_shards)
      # Each device keeps the rows it gathered: the loss's batch mean becomes an all-reduce.
      batch = jax.lax.with_sharding_constraint(batch, by_batch)
      agent_state, m = agent.update(agent_state, batch, k_update)
      return (agent_state, key), m

    (agent_state, key), ms = jax.lax.scan(
      one, (s.agent, s.key), None, length=sizes.updates_per_step
    )
    return s.replace(agent=agent_state, key=key), jax.tree.map(jnp.mean, ms)

  return updates


def _make_chunk(config: Config, sizes: Sizes, env_step, updates, traces: dict):
  """``chunk(state) -> (state, sums)``: ``chunk_steps`` iterations of every seed's env step and,
  once learning has started, its updates; counts its traces in ``traces["chunk"]``."""

  def chunk(state: TrainState):
    """``chunk_steps`` iterations; returns sums (per seed) that ``epoch_metrics`` combines."""
    traces["chunk"] += 1  # Python side effect: runs once per trace, never per call
    vupdates = jax.jit(jax.vmap(updates))  # one trace for the loss shape and the cond's branch
    loss_shape = jax.eval_shape(vupdates, state.seeds)[1]

    def skip(seeds):
      return seeds, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), loss_shape)

    def body(carry, _):
      seeds, it = carry
      seeds, transition, stats = jax.vmap(env_step, in_axes=(0, None))(seeds, it)
      # The seeds' buffers fill in lockstep: one in-place write of the stack, not a scatter.
      seeds = seeds.replace(buffer=replay.insert_stacked(seeds.buffer, *transition))
      learn = it >= state.learn_from
      updated, losses = jax.lax.cond(learn, vupdates, skip, seeds)
      applied = jnp.broadcast_to(learn, seeds.episodes.shape).astype(jnp.float32)
      if config.total_episodes:
        # A seed that has finished its episode budget keeps its agent as it was then, while the
        # slowest seed finishes: every seed is scored on the data of its own budget.
        keep = seeds.episodes >= config.total_episodes  # (num_seeds,)
        agent = jax.tree.map(
          lambda old, new: jnp.where(keep.reshape((-1,) + (1,) * (new.ndim - 1)), old, new),
          seeds.agent,
          updated.agent,
        )
        updated = updated.replace(agent=agent)
        applied = applied * (1.0 - keep)
      return (updated, it + 1), (stats, losses, learn, applied)

    (seeds, it), ((sums, counts), losses, learned, applied) = jax.lax.scan(
      body, (state.seeds, state.iteration), None, length=sizes.chunk_steps
    )
    out = {
      "episode_sums": jax.tree.map(lambda v: v.sum(0), sums),  # (num_seeds,) each
      "episodes": counts.sum(0),  # (num_seeds,)
      # Losses of the updates each seed kept (not those a seed past its budget discards).
      "loss_sums": {k: (v * applied).sum(0) for k, v in losses.items()},
      "applied": applied.sum(0),  # (num_seeds,) iterations whose updates the seed kept
      "learned": learned.sum(),  # () iterations with gradient steps computed
    }
    return TrainState(seeds, it, state.learn_from), out

  return chunk


def _make_init(agent, config: Config, sizes: Sizes, reset_batch):
  """``init(key) -> TrainState``: every seed's envs reset, agent, empty buffer and tallies."""
  n, a_size = config.num_envs, sizes.action_size

  def init_seed(key):
    k_env, k_agent, k_loop = jax.random.split(key, 3)
    env_state = reset_batch(k_env)
    agent_state = agent.init(k_agent, _first(env_state.obs), a_size, config)
    buffer = replay.init(env_state.obs, a_size, config.replay_capacity, n)
    tally = {k: jnp.zeros((n,), jnp.float32) for k in env_state.metrics}
    return SeedState(agent_state, env_state, buffer, k_loop, jnp.zeros((), jnp.int32), tally)

  def init(key) -> TrainState:
    seeds = jax.vmap(init_seed)(jax.random.split(key, sizes.num_seeds))
    return TrainState(seeds, jnp.zeros((), jnp.int32), jnp.asarray(sizes.random_iters, jnp.int32))

  return init


def make_train(
  config: Config,
  env,
  eval_env=None,
  mesh: Mesh | None = None,
  sample_shards: int | None = None,
  val_env=None,
) -> Trainer:
  """``env``: a brax Env already wrapped for training (auto-reset, time limit inside).
  ``eval_env``: the env of the periodic evaluation (e.g. held-out layouts); ``env`` if None.
  ``val_env``: the env of the validations that choose the validation-best checkpoint
  (validation layouts; ``val_every``); none if None.
  ``mesh``: the data mesh (default: ``make_mesh(config.devices)``). ``sample_shards``: blocks
  of env columns each batch is drawn from (default: one per device; see ``replay.sample``).
  A config with keys left ``None`` is resolved with the backend's preset first."""
  if not config.resolved:
    config = presets.resolve(config)
  mesh = make_mesh(config.devices) if mesh is None else mesh
  num_devices = mesh.devices.size
  sample_shards = num_devices if sample_shards is None else sample_shards
  eval_env = env if eval_env is None else eval_env
  agent = agents.get(config.algo)
  n = config.num_envs
  # Chunked on a single-device CPU only: a chunked loop would cut across the env axis's sharding.
  chunk_envs = mesh.devices.flat[0].platform == "cpu" and num_devices == 1

  def env_chunk(e, count, banks=1):
    nv = getattr(e.unwrapped, "nv", None)
    return cpu_step_chunk(nv, count, config.num_seeds * banks) if chunk_envs else None

  chunk = env_chunk(env, n)
  step_envs, reset_envs = batched(env.step, chunk), batched(env.reset, chunk)
  reset_batch = lambda key: reset_envs(jax.random.split(key, n))  # noqa: E731
  reset_shape = jax.eval_shape(reset_batch, jax.random.PRNGKey(0))
  obs_spec = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), reset_shape.obs)
  sizes = derive_sizes(config, env, obs_spec, reset_shape, num_devices, sample_shards)
  sizes = sizes._replace(env_chunk=chunk)
  replicated = NamedSharding(mesh, P())
  by_batch = NamedSharding(mesh, P(DATA))
  episode_keys = frozenset(f"train/{k}" for k in reset_shape.metrics)

  init = _make_init(agent, config, sizes, reset_batch)
  env_step = _make_env_step(agent, step_envs, sizes)
  updates = _make_updates(agent, sizes, by_batch)
  traces = {"chunk": 0}
  chunk = _make_chunk(config, sizes, env_step, updates, traces)

  def make_evaluate(e_env, m: int, prefix: str, same_episodes: bool):
    e_chunk = env_chunk(e_env, m)
    return evaluations_lib.make_evaluate(
      agent, config, sizes, e_env, e_chunk, m, prefix, same_episodes, by_batch
    )

  evaluate = make_evaluate(eval_env, config.eval_envs, "eval", same_episodes=False)

  shardings = state_shardings(mesh, jax.eval_shape(init, jax.random.PRNGKey(0)))
  validate = None
  if val_env is not None:
    # The same episodes at every validation and for every seed, so that the scores compare.
    val_key = jax.random.PRNGKey(VAL_KEY)
    val_fn = make_evaluate(val_env, config.val_envs, "val", same_episodes=True)
    validate = jax.jit(
      lambda state: val_fn(state, val_key), in_shardings=(shardings,), out_shardings=replicated
    )
  evaluations = None
  if evaluations_lib.share_one_rollout(config, eval_env, val_env):
    e_chunk = env_chunk(eval_env, config.eval_envs, banks=2)
    both = evaluations_lib.make_evaluations(
      agent, config, sizes, eval_env, val_env, e_chunk, by_batch, val_key
    )
    evaluations = jax.jit(both, in_shardings=(shardings, replicated), out_shardings=replicated)
  return Trainer(
    init=jit_once(init, in_shardings=(replicated,), out_shardings=shardings),
    chunk=jax.jit(
      chunk, donate_argnums=0, in_shardings=(shardings,), out_shardings=(shardings, replicated)
    ),
    evaluate=jax.jit(evaluate, in_shardings=(shardings, replicated), out_shardings=replicated),
    validate=validate,
    evaluations=evaluations,
    sizes=sizes,
    mesh=mesh,
    shardings=shardings,
    agent=agent,
    episode_keys=episode_keys,
    traces=traces,
  )


def epoch_metrics(chunks: list[dict], updates_per_step: int) -> dict:
  """Combines the (host) sums of an epoch's chunks into per-seed means, as logged."""
  total = jax.tree.map(lambda *xs: sum(xs), *chunks)
  count = total["episodes"]
  metrics = {f"train/{k}": v / np.maximum(count, 1.0) for k, v in total["episode_sums"].items()}
  metrics["train/episodes_in_epoch"] = count
  n_learned = total["learned"]
  n_applied = total.get("applied", n_learned)  # a partial epoch saved before "applied" existed
  metrics.update({k: v / np.maximum(n_applied, 1) for k, v in total["loss_sums"].items()})
  metrics["train/grad_steps_in_epoch"] = n_learned * updates_per_step  # computed (throughput)
  metrics["train/grad_steps_kept_in_epoch"] = n_applied * updates_per_step  # (num_seeds,)
  return metrics


def run_epoch(trainer: Trainer, state: TrainState):
  """One epoch (all its chunks) without the host loop: (state, per-seed metrics)."""
  chunks = []
  for _ in range(trainer.sizes.steps_per_epoch // trainer.sizes.chunk_steps):
    state, sums = trainer.chunk(state)
    chunks.append(jax.device_get(sums))
  return state, epoch_metrics(chunks, trainer.sizes.updates_per_step)
