"""Data-parallel checks on fake CPU devices, run in a process of its own:

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m tests.sharding_check [--keep DIR]
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m tests.sharding_check --bench

(``tests/test_sharding.py`` launches it: the test process already has its one CPU device.)

* the same run on 4 devices and on 1 device, both with 4 sample shards (the 4-device sampling
  scheme, ``replay.sample(shards=4)``, emulated on one device), gives the same losses, episode
  statistics, evaluations and parameters within float tolerance over a few epochs (only the
  order of the cross-device sums differs);
* the replay buffer and the env batch are split over the devices (each holds 1/4 of the env
  columns), the agent state is replicated, and the compiled chunk gathers no replay data across
  devices (no all-gather);
* a checkpoint saved on 4 devices restores onto 1 and 2 devices leaf for leaf, and the run
  resumes on 2 through ``rsdrl.loop.run``;
* a num_envs that does not divide by the devices is refused before anything compiles.

``--bench`` instead times the probe run at 1, 2 and 4 fake devices (same per-device settings)
and writes ``docs/results/sharding_cpu<cores>core_<N>of4fake.json``.
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")

import contextlib  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import socket  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402,F401  (first: its quiet mjx import)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from rsdrl import checkpoint, loop, presets  # noqa: E402
from rsdrl.config import Config  # noqa: E402
from rsdrl.trainer import epoch_metrics, make_mesh, make_train  # noqa: E402
from tests import probe_env  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# Tiny sensor settings (the cheapest compile; the image leaves are sharded by the same rule).
SMALL = dict(
  env="tests.probe_env:Probe",
  obs="sensor",
  num_seeds=1,
  num_envs=8,
  steps_per_epoch=10,
  chunk_steps=5,
  updates_per_step=2,
  learning_starts=32,
  batch_size=16,
  replay_capacity=400,
  total_steps=240,
  hidden_sizes=(16, 16),
  learning_rate=1e-3,
  eval_every=1,
  eval_envs=4,
  eval_steps=12,
  checkpoint_every=1,
  progress=False,
  init_alpha=0.1,
)
EPOCHS = 3


def probe(obs="sensor"):
  return probe_env.wrap_for_training(probe_env.load("Probe", {"obs": obs}))


def train_epochs(config, devices, sample_shards, epochs=EPOCHS):
  """(per-epoch metrics and evaluations, final state, trainer, compiled chunk's HLO text)."""
  trainer = make_train(
    config, probe(config.obs), mesh=make_mesh(devices), sample_shards=sample_shards
  )
  state = trainer.init(jax.random.PRNGKey(config.seed))
  chunk = trainer.chunk.lower(state).compile()  # the executable the epochs run, and its HLO
  records = []
  for i in range(epochs):
    sums = []
    for _ in range(config.steps_per_epoch // config.chunk_steps):
      state, out = chunk(state)
      sums.append(jax.device_get(out))
    metrics = epoch_metrics(sums, config.updates_per_step)
    evaluated = jax.device_get(trainer.evaluate(state, jax.random.PRNGKey(100 + i)))
    records.append({**metrics, **evaluated})
  return records, state, trainer, chunk.as_text()


def check_same_numbers(config, runs) -> dict:
  """4 devices vs 1 device, both with the 4-device sampling scheme."""
  ref = runs[1][0]
  keys = sorted(ref[0])
  assert any(k.startswith("loss/") for k in keys) and "eval/episode_return" in keys, keys
  assert ref[-1]["train/grad_steps_in_epoch"].sum() > 0 and ref[-1]["train/episodes_in_epoch"] > 0
  for epoch, (got, want) in enumerate(zip(runs[4][0], ref)):
    assert sorted(got) == keys
    for k in keys:
      np.testing.assert_allclose(
        got[k], want[k], rtol=1e-4, atol=1e-5, err_msg=f"4 devices, epoch {epoch + 1}: {k}"
      )
  # The same final parameters and optimiser state: both learners took the same steps.
  for a, b in zip(jax.tree.leaves(runs[4][1].seeds.agent), jax.tree.leaves(runs[1][1].seeds.agent)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
  return {
    "epochs": EPOCHS,
    "keys": len(keys),
    "loss/critic": [float(np.mean(r["loss/critic"])) for r in ref],
    "eval/episode_return": [float(np.mean(r["eval/episode_return"])) for r in ref],
  }


def check_split(state, trainer, hlo) -> dict:
  n, devices = trainer.sizes.num_envs, trainer.sizes.num_devices
  assert devices == 4
  data = state.seeds.buffer.data
  out = {}
  for name, leaf in [("reward", data.reward), ("obs", data.obs), ("action", data.action)]:
    shapes = {tuple(s.data.shape) for s in leaf.addressable_shards}
    assert len(leaf.addressable_shards) == 4, name
    # (num_seeds, capacity_per_env, num_envs / 4, ...): each device holds a quarter of the columns.
    assert shapes == {leaf.shape[:2] + (n // 4,) + leaf.shape[3:]}, (name, shapes, leaf.shape)
    assert leaf.sharding.spec[2] == "data" and not leaf.sharding.is_fully_replicated
    columns = sorted(s.index[2].start for s in leaf.addressable_shards)
    assert columns == [0, n // 4, n // 2, 3 * n // 4], columns
    out[name] = {"global": list(leaf.shape), "per_device": list(sorted(shapes)[0])}
  for leaf in jax.tree.leaves(state.seeds.env_state):
    assert {s.data.shape[1] for s in leaf.addressable_shards} == {n // 4}
  for leaf in jax.tree.leaves(state.seeds.agent):
    assert leaf.sharding.is_fully_replicated
  # Envs, inserts and sampling stay on their device: the only collectives are all-reduces
  # (gradients, losses, episode sums), never a gather of replay data or env state.
  assert "all-gather" not in hlo and "all-to-all" not in hlo, "the chunk moves data across devices"
  out["all_reduce_ops"] = hlo.count(" all-reduce(")
  assert out["all_reduce_ops"] > 0
  return out


def check_refusal(tmp: Path) -> str:
  """num_envs=6 on 4 devices: make_train refuses, and so does ``python -m train`` (exit 1, one
  line, before compiling)."""
  try:
    make_train(Config(**{**SMALL, "num_envs": 6}), probe(), mesh=make_mesh(4))
  except ValueError as e:
    assert "num_envs=6" in str(e) and "4 devices" in str(e), e
  else:
    raise AssertionError("num_envs=6 on 4 devices was not refused")
  from train import cli

  err = io.StringIO()
  argv = ["--env", SMALL["env"], "--obs", "sensor", "--num-envs", "6", "--run", str(tmp / "bad")]
  argv += ["--devices", "all", "--set", "progress=false", "--set", "learning_starts=12"]
  with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
    rc = cli.main(argv)
  assert rc == 1 and "num_envs=6 must divide by the 4 devices" in err.getvalue(), err.getvalue()
  assert not (tmp / "bad" / "checkpoints").exists()
  return err.getvalue().strip()


def check_checkpoint(config, runs, keep: Path | None) -> dict:
  """The 4-device state saved once, restored onto 1 and 2 devices leaf for leaf; the loop
  resumes it on 2 devices. ``keep``: also save it there, with its leaves in ``leaves.npz``
  (tests/test_sharding.py restores it in a process that has a single device)."""
  tmp = Path(tempfile.mkdtemp())
  try:
    state4 = runs[4][1]
    if keep is not None:
      mngr = checkpoint.manager(keep)
      extra = {"episodes": int(state4.seeds.episodes.sum()), "epoch": EPOCHS}
      checkpoint.save(mngr, state4, config, extra, True, keep)
      mngr.close()
      leaves = {f"leaf{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state4))}
      np.savez(keep / "leaves.npz", **leaves)
    run_dir = tmp / "run"
    mngr = checkpoint.manager(run_dir)
    episodes = int(state4.seeds.episodes.sum())
    saved_at = checkpoint.save(
      mngr, state4, config, {"episodes": episodes, "epoch": EPOCHS}, True, run_dir
    )
    mngr.close()
    assert checkpoint.steps(run_dir) == [saved_at] and checkpoint.read_meta(run_dir)["with_data"]
    ref_leaves = [np.asarray(x) for x in jax.tree.leaves(state4)]
    out = {"saved_at": saved_at}
    for d in (1, 2):
      trainer = runs[1][2] if d == 1 else make_train(config, probe(), mesh=make_mesh(d))
      mngr = checkpoint.manager(run_dir, read_only=True)
      fresh = trainer.init(jax.random.PRNGKey(0))
      got, _ = checkpoint.restore(mngr, fresh, config, trainer.sizes, None, run_dir)
      mngr.close()
      leaves = jax.tree.leaves(got)
      assert len(leaves) == len(ref_leaves)
      for a, b in zip(leaves, ref_leaves):
        assert len(a.sharding.device_set) == d
        np.testing.assert_array_equal(np.asarray(a), b)
      reward = got.seeds.buffer.data.reward
      assert {s.data.shape[2] for s in reward.addressable_shards} == {config.num_envs // d}
      out[f"restored_on_{d}"] = "equal"
    # The loop resumes it on 2 devices for one more epoch.
    more = config.replace(
      total_steps=(EPOCHS + 1) * config.steps_per_epoch * config.num_envs, eval_every=0
    )
    result = loop.run(more.replace(devices=2), probe(), run_dir, resume=True, log=lambda m: None)
    assert result["env_steps"] == saved_at + config.steps_per_epoch * config.num_envs, result
    assert result["perf"]["num_devices"] == 2 and np.isfinite(result["metrics"]["loss/critic"])
    assert checkpoint.steps(run_dir)[0] == result["env_steps"]
    out["resumed_on_2_to"] = result["env_steps"]
    return out
  finally:
    shutil.rmtree(tmp, ignore_errors=True)


NOTE = (
  "4 fake XLA CPU devices (--xla_force_host_platform_device_count=4) sharing the same 2 "
  "cores: the device count multiplies the work, not the hardware, so no speed-up is expected; "
  "same per-device settings (16 envs, batch 64 per device), probe env, obs=sensor, steady "
  "state after the first (compiling) chunk. Written by python -m tests.sharding_check --bench."
)


def bench(devices_list=(1, 2, 4), per_device_envs=16, epochs=15) -> list[dict]:
  """Probe runs at each device count with the same per-device envs and batch."""
  out = []
  for d in devices_list:
    config = Config(
      **{
        **SMALL,
        "obs": "sensor",
        "num_envs": per_device_envs * d,
        "batch_size": 64 * d,
        "learning_starts": 32 * d,
        "replay_capacity": 400 * d,
        "steps_per_epoch": 20,
        "chunk_steps": 10,
        "total_steps": epochs * 20 * per_device_envs * d,
        "eval_every": 0,
        "checkpoint_every": 0,
        "devices": d,
      }
    )
    tmp = Path(tempfile.mkdtemp())
    try:
      perf = loop.run(config, probe("sensor"), tmp / "run", log=lambda m: None)["perf"]
    finally:
      shutil.rmtree(tmp, ignore_errors=True)
    record = {
      "host": socket.gethostname(),
      "backend": jax.default_backend(),
      "cpu_cores": os.cpu_count(),
      "fake_devices": jax.device_count(),
      "num_devices": d,
      "num_envs": config.num_envs,
      "batch_size": config.batch_size,
      "updates_per_step": config.updates_per_step,
      **{
        k: perf[k]
        for k in ("env_sps", "grad_sps", "grad_sample_sps", "first_chunk_s", "wall_s", "env_steps")
      },
      "note": NOTE,
    }
    out.append(record)
    print(json.dumps(record), flush=True)
  return out


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  assert jax.device_count() == 4, f"needs 4 fake devices, got {jax.devices()}"
  if "--bench" in argv:
    results = bench()
    folder = ROOT / "docs" / "results"
    for r in results:
      path = folder / f"sharding_cpu{r['cpu_cores']}core_{r['num_devices']}of4fake.json"
      path.write_text(json.dumps(r, indent=2) + "\n")
    return 0
  keep = Path(argv[argv.index("--keep") + 1]) if "--keep" in argv else None
  config = presets.resolve(Config(**SMALL))
  runs = {d: train_epochs(config, d, sample_shards=4) for d in (4, 1)}
  tmp = Path(tempfile.mkdtemp())
  try:
    refusal = check_refusal(tmp)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  summary = {
    "same_numbers": check_same_numbers(config, runs),
    "split": check_split(*runs[4][1:]),
    "refusal": refusal,
    "checkpoint": check_checkpoint(config, runs, keep),
  }
  print(json.dumps(summary, default=str))
  return 0


if __name__ == "__main__":
  sys.exit(main())
