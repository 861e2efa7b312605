"""A run folder against two trainers, a full disk, a torn metrics line, every checkpoint corrupt,
and an eval while it trains (rsdrl/run_folder.py, on the probe env)."""

import errno
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import envs
import rsdrl.loop
import rsdrl.preflight
from rsdrl import agent_load, checkpoint, run_folder
from rsdrl.checkpoint import RunError
from tests.cli_args import PROBE, SMALL
from train import cli


def records(run):
  return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def without_perf(rows):
  return [{k: v for k, v in r.items() if not k.startswith("perf/")} for r in rows]


def files(run):
  return {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".lock"}


def hold_lock(run):
  """Another process holding the run folder's lock as a trainer does (rsdrl.run_folder.lock:
  flock on RUN/.lock, its PID inside), without importing jax: the process."""
  code = (
    "import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT); "
    "fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB); os.write(fd, b'%d\\n' % os.getpid()); "
    "print('locked', flush=True); sys.stdin.read()"
  )
  proc = subprocess.Popen(
    [sys.executable, "-c", code, str(run / run_folder.LOCK_NAME)],
    stdin=subprocess.PIPE,
    stdout=subprocess.PIPE,
    text=True,
  )
  assert proc.stdout.readline().strip() == "locked"
  return proc


def test_a_second_trainer_is_refused_before_compile(tmp_path, capsys, no_compile):
  run = tmp_path / "run"
  run.mkdir()
  (run / "config.json").write_text("{}")
  (run / "metrics.jsonl").write_text('{"epoch": 1, "env_steps": 160}\n')
  before = files(run)
  holder = hold_lock(run)
  try:
    for argv in (PROBE + SMALL + ["--run", str(run)], ["--run", str(run), "--resume"]):
      assert cli.main(argv) == 1, argv
      err = capsys.readouterr().err
      assert err.count("\n") == 1, err
      assert f"run folder {run} is in use by another trainer (PID {holder.pid}" in err
    # The lock run() takes, after the command line's checks.
    with pytest.raises(RunError, match="in use by another trainer"):
      rsdrl.preflight.prepare_run_dir(run, resume=True, lock=True)
  finally:
    holder.kill()  # SIGKILL: the kernel releases the lock
    holder.wait()
  assert files(run) == before  # the first trainer's files are as it left them
  assert run_folder.lock(run) is True and run_folder.lock(run) is False  # free, then held here


def test_fresh_folders_lock_and_refusals_leave_no_folder(tmp_path):
  run = tmp_path / "new"
  assert rsdrl.preflight.prepare_run_dir(run, resume=False, lock=True) is None
  assert run_folder.is_empty(run) and (run / run_folder.LOCK_NAME).read_text().strip() == str(
    os.getpid()
  )
  run_folder.remove_if_empty(run)  # what run() does when the sizes are refused
  assert not run.exists()


def test_batch_above_the_replay_capacity_is_refused_before_compile(capsys, no_compile):
  with pytest.raises(SystemExit) as exit_info:
    cli.main(PROBE + SMALL + ["--set", "batch_size=4000"])
  assert exit_info.value.code == 2
  err = capsys.readouterr().err
  assert "batch_size=4000 is above replay_capacity=2000" in err
  assert "--set batch_size=2000 or less, or --set replay_capacity=4000 or more" in err


def test_a_full_disk_at_another_run_file_is_one_line(tmp_path, monkeypatch, capsys):
  def no_space(config, env, run_dir, **kw):
    raise OSError(errno.ENOSPC, "No space left on device", str(run_dir / "perf.json"))

  monkeypatch.setattr(rsdrl.loop, "run", no_space)
  assert cli.main(PROBE + SMALL + ["--run", str(tmp_path / "run")]) == 1
  err = capsys.readouterr().err
  assert err == f"error: {tmp_path / 'run' / 'perf.json'}: No space left on device\n"


def test_eval_out_refuses_two_runs_of_one_folder_name(tmp_path, capsys, no_compile):
  """Their eval JSONs would both be written to --out/<name>/eval.json, one over the other."""
  from eval.__main__ import main as eval_main

  runs = [str(tmp_path / side / "run") for side in ("a", "b")]
  with pytest.raises(SystemExit) as exit_info:
    eval_main(["--run", runs[0], "--run", runs[1], "--out", str(tmp_path / "scores")])
  assert exit_info.value.code == 2 and "share the folder name 'run'" in capsys.readouterr().err
  assert not (tmp_path / "scores").exists()


def test_torn_last_metrics_line_is_dropped_and_a_bad_one_before_it_refused(tmp_path):
  path = tmp_path / "metrics.jsonl"
  whole = [json.dumps({"epoch": i, "env_steps": 160 * i}) for i in (1, 2, 3)]
  path.write_text("\n".join(whole) + '\n{"epoch": 4, "env_st')
  said = []
  run_folder.truncate_metrics(path, 320, said.append)
  assert path.read_text() == whole[0] + "\n" + whole[1] + "\n"
  assert len(said) == 1 and "dropped the torn last line" in said[0] and "line 4" in said[0]
  path.write_text(whole[0] + "\nnot json\n" + whole[1] + "\n")
  with pytest.raises(RunError, match="line 2 is not a metrics record"):
    run_folder.truncate_metrics(path, 320)
  assert path.read_text() == whole[0] + "\nnot json\n" + whole[1] + "\n"  # left as it was


def test_a_full_disk_while_a_metrics_line_is_written(tmp_path, monkeypatch):
  path = tmp_path / "metrics.jsonl"
  log = run_folder.MetricsLog(path)
  log.append({"epoch": 1, "env_steps": 160})
  real_write = os.write

  def half_then_full(fd, data):  # writes part of the line, then the disk is full
    if len(data) > 8:
      return real_write(fd, bytes(data[: len(data) // 2]))
    raise OSError(errno.ENOSPC, "No space left on device")

  monkeypatch.setattr(os, "write", half_then_full)
  with pytest.raises(RunError) as error:
    log.append({"epoch": 2, "env_steps": 320, "loss/critic": 1.5})
  monkeypatch.undo()
  message = str(error.value)
  assert message.startswith(f"cannot write the metrics record to {path}: No space left on device")
  assert "MiB free there" in message and "\n" not in message
  assert path.read_text() == '{"epoch": 1, "env_steps": 160}\n'  # back to the last whole line
  log.append({"epoch": 2, "env_steps": 320})  # once there is space again
  log.close()
  assert [r["epoch"] for r in map(json.loads, path.read_text().splitlines())] == [1, 2]


def full_disk_at(monkeypatch, run, at):
  """orbax's save of step ``at`` leaves a partial temp folder and fails as on a full disk."""
  import orbax.checkpoint as ocp

  real = ocp.CheckpointManager.save

  def save(self, step, *a, **k):
    if step != at:
      return real(self, step, *a, **k)
    partial = run / "checkpoints" / f"{step}.orbax-checkpoint-tmp-1700000000"
    (partial / "agent").mkdir(parents=True)
    (partial / "agent" / "part").write_bytes(b"x" * 100)
    # What orbax's writer threads log, one traceback per array, before save raises.
    logging.getLogger("absl").error("_SignalingThread.run() raised: RESOURCE_EXHAUSTED: ...")
    raise ValueError(
      f"RESOURCE_EXHAUSTED: Error writing local file {partial}/agent/part: No space left on "
      "device [source locations='tensorstore/internal/os/file_util_posix.cc:123']\nmore"
    )

  monkeypatch.setattr(ocp.CheckpointManager, "save", save)


def fake_rollout(run, moves):
  """evaluate.make_rollout's stand-in: while it 'drives', the trainer saves a newer step."""

  def make_rollout(env, policy, num_routes, max_steps=None):
    def rollout():
      shutil.copytree(run / "checkpoints" / "640", run / "checkpoints" / "960")
      moves.append(960)
      ones = np.ones(num_routes)
      keys = ("rmse", "steps", "abs_sum", "abs_sq_sum", "abs_min", "abs_max", "episode_return")
      flags = ("route_completion", "goal_reached", "collision", "lane_departure", "timed_out")
      return {k: ones for k in keys + flags}

    return rollout

  return make_rollout


def test_full_disk_torn_line_eval_while_training_and_every_checkpoint_corrupt(
  tmp_path, monkeypatch, capsys, caplog
):
  run = tmp_path / "run"
  # A full disk at the checkpoint of 640: one line, no partial temp folder, nothing lost.
  with monkeypatch.context() as m:
    full_disk_at(m, run, 640)
    no_eval = ["--set", "eval_every=0"]
    assert cli.main(PROBE + SMALL + no_eval + ["--steps", "640", "--run", str(run)]) == 1
  err = capsys.readouterr().err
  assert err.count("\n") == 1, err
  assert f"cannot write checkpoint 640 under {run / 'checkpoints'}: RESOURCE_EXHAUSTED" in err
  assert "MiB free there); what was saved before is kept" in err
  assert not [r for r in caplog.records if "RESOURCE_EXHAUSTED" in r.getMessage()]
  assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["320"]
  first = records(run)
  assert [r["env_steps"] for r in first] == [160, 320, 480, 640]
  # The only checkpoint unreadable (emptied files): a clear error, the folder left as it was.
  shutil.copytree(run / "checkpoints" / "320", tmp_path / "320")
  for f in (run / "checkpoints" / "320").rglob("*"):
    if f.is_file():
      f.write_bytes(b"")
  with pytest.raises(SystemExit):
    cli.main(["--run", str(run), "--resume"])
  err = capsys.readouterr().err
  assert "checkpoint step 320" in err and "cannot be read" in err
  assert (run / "checkpoints" / "320").is_dir() and without_perf(records(run)) == without_perf(
    first
  )
  shutil.rmtree(run / "checkpoints" / "320")
  shutil.copytree(tmp_path / "320", run / "checkpoints" / "320")
  # Killed while a line was written: a torn last line. Once there is space, the resume drops
  # it with a warning and replays 480 and 640 as they were.
  with open(run / "metrics.jsonl", "a") as f:
    f.write('{"epoch": 5, "env_steps": 8')
  assert cli.main(["--run", str(run), "--resume"]) == 0
  out = capsys.readouterr().out
  assert "dropped the torn last line" in out and "resumed" in out
  assert without_perf(records(run)) == without_perf(first)
  assert checkpoint.steps(run) == [640, 320]
  # Garbage in the newest step: the resume names it, moves it aside (saying so, with no advice
  # to move it) and continues from 320 as before.
  for f in (run / "checkpoints" / "640").rglob("*"):
    if f.is_file():
      f.write_bytes(b"garbage")
  assert cli.main(["--run", str(run), "--resume", "--steps", "800"]) == 0
  out = capsys.readouterr().out
  assert "checkpoint step 640" in out and "cannot be read" in out and "remove or move" not in out
  assert f"moved it to {run / 'corrupt_checkpoints' / '640'}, trying the previous step" in out
  assert without_perf(records(run))[:4] == without_perf(first)
  assert [r["env_steps"] for r in records(run)] == [160, 320, 480, 640, 800]
  assert checkpoint.steps(run) == [800, 640] and checkpoint.steps_aside(run) == [640]

  # An eval while the run trains: the step read once, config and agent from it.
  from eval import evaluate
  from eval.__main__ import main as eval_main

  read, real_load = [], agent_load.load_agent

  def load_agent(run_dir, env, seed_index, which, step):
    read.append(step)
    return real_load(run_dir, env, seed_index, which, step)

  def probe_env(config):  # the probe has no routes: a rollout stand-in drives it
    return envs.make(config.env, {"obs": config.obs}, wrap=False)

  monkeypatch.setattr(agent_load, "load_agent", load_agent)
  monkeypatch.setattr(evaluate, "held_out_env", probe_env)
  monkeypatch.setattr(evaluate, "check_routes", lambda env: None)
  moves = []
  monkeypatch.setattr(evaluate, "make_rollout", fake_rollout(run, moves))
  eval_main(["--run", str(run), "--routes", "2"])
  capsys.readouterr()
  assert moves == [960] and read == [800]
  assert json.loads((run / "eval.json").read_text())["checkpoint_step"] == 800
  shutil.rmtree(run / "checkpoints" / "960")
  # A step that vanishes under the reader (the trainer keeps its newest two) is one line.
  with pytest.raises(RunError, match=r"checkpoints/480 was removed while it was read"):
    checkpoint.read_config(run, 480)
  # A read-only run folder: refused before the rollout unless --out names another folder.
  real_access = os.access
  monkeypatch.setattr(os, "access", lambda p, mode: str(p) != str(run) and real_access(p, mode))
  with pytest.raises(SystemExit):
    eval_main(["--run", str(run), "--routes", "2"])
  assert "cannot write its eval JSON there (permission denied); pass --out DIR" in (
    capsys.readouterr().err
  )
  eval_main(["--run", str(run), "--routes", "2", "--out", str(tmp_path / "scores")])
  shutil.rmtree(run / "checkpoints" / "960")
  assert json.loads((tmp_path / "scores" / "run" / "eval.json").read_text())["routes"] == 2
  # A full disk while the eval JSON is written: one line, no partial file left.
  real_write_text = Path.write_text

  def no_space(self, *a, **k):
    if self.name.endswith(".tmp"):
      real_write_text(self, "{")
      raise OSError(errno.ENOSPC, "No space left on device")
    return real_write_text(self, *a, **k)

  monkeypatch.setattr(Path, "write_text", no_space)
  with pytest.raises(SystemExit) as exit_info:
    eval_main(["--run", str(run), "--routes", "2", "--out", str(tmp_path / "full")])
  err = capsys.readouterr().err
  assert exit_info.value.code == 1 and err.count("\n") == 1
  assert f"cannot write {tmp_path / 'full' / 'run' / 'eval.json'}: No space left on device" in err
  assert list((tmp_path / "full" / "run").iterdir()) == []
  shutil.rmtree(run / "checkpoints" / "960")
  monkeypatch.undo()

  # Every checkpoint unreadable: the resume moves them aside and fails in one line that names
  # the first reason; a second resume refuses too, and the history stays whole both times.
  for step in (800, 640):
    for f in (run / "checkpoints" / str(step) / "agent").rglob("*"):
      if f.is_file():
        f.write_bytes(b"garbage")
  kept = (run / "metrics.jsonl").read_bytes()
  assert cli.main(["--run", str(run), "--resume", "--steps", "1120"]) == 1
  captured = capsys.readouterr()
  assert captured.out.count("moved it to") == 2 and "remove or move" not in captured.out
  assert captured.err.count("\n") == 1
  assert "no readable checkpoint left" in captured.err and "step 800" in captured.err
  assert cli.main(["--run", str(run), "--resume", "--steps", "1120"]) == 1
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and "every one proved unreadable" in err
  assert (run / "metrics.jsonl").read_bytes() == kept
  assert checkpoint.steps_aside(run) == [800, 640, 640]  # the second 640 beside the first
