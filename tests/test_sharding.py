"""Data parallel on 4 fake CPU devices (``tests/sharding_check.py``, in a process of its own:
the device count is fixed when jax starts, and this process already has its one CPU device).

A 4-device run equals a 1-device run of the same global batch and seed (with the 4-device
sampling scheme) within float tolerance; the buffer is split over the devices; a checkpoint
saved on 4 devices resumes on 1 and on 2 (there, and here in a process with a single device);
a num_envs that does not divide is refused before compiling. Also the ``--devices`` option and
``rsdrl.distributed.initialize``'s reading of the environment."""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from rsdrl import agent_load, checkpoint, distributed
from rsdrl.trainer import make_train
from tests import probe_env
from train import cli

ROOT = Path(__file__).resolve().parents[1]


def test_data_parallel_on_four_fake_devices(tmp_path):
  env = {
    **os.environ,
    "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4",
    "JAX_PLATFORMS": "cpu",
  }
  keep = tmp_path / "saved_on_4"
  proc = subprocess.run(
    [sys.executable, "-m", "tests.sharding_check", "--keep", str(keep)],
    cwd=ROOT,
    env=env,
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
  summary = json.loads(proc.stdout.strip().splitlines()[-1])
  split = summary["split"]["reward"]
  assert split["per_device"][2] * 4 == split["global"][2]
  assert summary["checkpoint"]["restored_on_1"] == summary["checkpoint"]["restored_on_2"] == "equal"

  # The checkpoint saved on 4 devices, restored in this process (one CPU device).
  assert jax.device_count() == 1
  config = checkpoint.read_config(keep)
  env_ = probe_env.wrap_for_training(probe_env.load("Probe", {"obs": config.obs}))
  trainer = make_train(config, env_)
  mngr = checkpoint.manager(keep, read_only=True)
  state, _ = checkpoint.restore(
    mngr, trainer.init(jax.random.PRNGKey(0)), config, trainer.sizes, None, keep
  )
  mngr.close()
  saved = np.load(keep / "leaves.npz")
  leaves = jax.tree.leaves(state)
  assert len(leaves) == len(saved.files)
  for i, leaf in enumerate(leaves):
    np.testing.assert_array_equal(np.asarray(leaf), saved[f"leaf{i}"])
  agent, agent_state, _ = agent_load.load_agent(keep, env_)
  np.testing.assert_array_equal(
    jax.tree.leaves(agent_state)[0], np.asarray(jax.tree.leaves(state.seeds.agent)[0][0])
  )


def test_devices_option():
  parser = cli.build_parser()
  assert parser.parse_args(["--devices", "all"]).devices == "all"
  assert parser.parse_args(["--devices", "2"]).devices == 2
  assert parser.parse_args([]).devices is None
  with pytest.raises(SystemExit):
    parser.parse_args(["--devices", "0"])
  args = parser.parse_args(["--env", "tests.probe_env:Probe", "--devices", "2"])
  assert cli.make_config(args, parser)[0].devices == 2
  args = parser.parse_args(["--env", "tests.probe_env:Probe", "--devices", "all"])
  assert cli.make_config(args, parser)[0].devices is None
  assert cli._devices("ALL") == "all"  # any case
  with pytest.raises(argparse.ArgumentTypeError):
    cli._devices("two")


def test_more_devices_than_visible_fail_before_the_run_line(tmp_path, capsys):
  """This process sees one CPU device: devices=2 is refused before anything is printed or
  written."""
  run = tmp_path / "run"
  argv = ["--env", "tests.probe_env:Probe", "--obs", "sensor", "--devices", "2", "--run", str(run)]
  assert cli.main(argv) == 1
  out, err = capsys.readouterr()
  assert "devices=2 but only 1 cpu device(s) are visible" in err and "run " not in out
  assert not run.exists()


def test_distributed_reads_the_environment(monkeypatch):
  calls = []
  monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
  assert distributed.initialize({}) is False
  assert distributed.initialize({"SLURM_NTASKS": "1", "SLURM_JOB_ID": "7"}) is False
  with pytest.raises(ValueError, match="JAX_PROCESS_ID"):
    distributed.initialize({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2"})
  env = {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}
  assert distributed.initialize(env) is True
  assert calls == [dict(coordinator_address="h:1", num_processes=2, process_id=1)]
  assert distributed.initialize({"SLURM_NTASKS": "2", "SLURM_JOB_ID": "7"}) is True
  assert calls[-1] == {}
