"""One writer per run folder, and a ``metrics.jsonl`` that a full disk or a kill cannot tear.

``lock(run_dir)`` takes ``RUN/.lock`` (``fcntl.flock``, the holder's PID inside) for the rest of
the process: the kernel drops it when the process ends, a kill -9 included, so no stale lock is
left. Readers (``python -m eval``, the table) take none.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

from rsdrl.checkpoint import RunError

LOCK_NAME = ".lock"
_HELD: dict[str, int] = {}  # resolved run folder -> the open lock file's descriptor


def lock(run_dir: Path, create: bool = False) -> bool:
  """Takes the run folder's lock for this process; False where this process holds it already.
  RunError naming the holder's PID when another process holds it. ``create``: makes the folder
  first."""
  key = str(Path(run_dir).resolve())
  if key in _HELD:
    return False
  path = Path(run_dir) / LOCK_NAME
  try:
    if create:
      Path(run_dir).mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
  except OSError as e:
    raise RunError(f"cannot write to run folder {run_dir}: {e.strerror or e}") from None
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except OSError as e:
    holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
    os.close(fd)
    if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
      raise RunError(f"cannot lock {path}: {e.strerror or e}") from None
    raise RunError(
      f"run folder {run_dir} is in use by another trainer (PID {holder}, which holds {path}): "
      "wait for it to end, or choose another --run"
    ) from None
  os.ftruncate(fd, 0)
  os.write(fd, f"{os.getpid()}\n".encode())
  _HELD[key] = fd
  return True


def is_empty(run_dir: Path) -> bool:
  """Whether the folder holds nothing but its lock file."""
  return all(p.name == LOCK_NAME for p in Path(run_dir).iterdir())


def remove_if_empty(run_dir: Path) -> None:
  """Removes a folder this process created and wrote nothing into (its lock file aside)."""
  if not Path(run_dir).is_dir() or not is_empty(run_dir):
    return
  fd = _HELD.pop(str(Path(run_dir).resolve()), None)
  (Path(run_dir) / LOCK_NAME).unlink(missing_ok=True)
  if fd is not None:
    os.close(fd)
  Path(run_dir).rmdir()


def write_error_message(what: str, path: Path, error: BaseException) -> str:
  """``cannot write WHAT: REASON (N MiB free there)``, one line: the free space on the disk of
  ``path`` (or of its nearest existing parent)."""
  reason = getattr(error, "strerror", None) or str(error).strip().splitlines()[0][:200]
  where = Path(path).absolute()
  while not where.exists() and where != where.parent:
    where = where.parent
  try:
    free = f"{shutil.disk_usage(where).free / 2**20:,.1f} MiB free there"
  except OSError:
    free = "free space unknown"
  return f"cannot write {what}: {reason} ({free})"


def read_metrics(path: Path, log: Callable = print) -> list[str]:
  """The complete lines of ``metrics.jsonl``: a torn last line (a kill or a full disk while it
  was written) is dropped with a warning; RunError for an unreadable line before it."""
  if not path.exists():
    return []
  lines = [line for line in path.read_text().splitlines() if line.strip()]
  whole = []
  for i, line in enumerate(lines):
    try:
      record = json.loads(line)
    except ValueError as e:
      record, error = None, e
    else:
      error = None if isinstance(record, dict) else "not a JSON object"
    if error is None:
      whole.append(line)
    elif i + 1 < len(lines):
      raise RunError(
        f"{path} line {i + 1} is not a metrics record (a JSON object per line): {error}; "
        "repair or remove that line to resume"
      )
    else:
      log(f"warning: dropped the torn last line of {path} (line {i + 1}: {line[:60]!r})")
  return whole


def truncate_metrics(path: Path, env_steps: int, log: Callable = print) -> None:
  """Keeps the records up to ``env_steps`` (a resume replays what came after), through a
  temporary file: a failure leaves the file as it was."""
  if not path.exists():
    return
  keep = [
    line for line in read_metrics(path, log) if json.loads(line).get("env_steps", 0) <= env_steps
  ]
  tmp = path.with_suffix(".jsonl.tmp")
  try:
    tmp.write_text("".join(line + "\n" for line in keep))
    tmp.replace(path)
  except OSError as e:
    tmp.unlink(missing_ok=True)
    raise RunError(write_error_message(str(path), path, e)) from None


class MetricsLog:
  """Appends one JSON record per line to ``path`` (None: nowhere), each line in whole writes:
  a failure truncates the file back to its last complete line and raises RunError."""

  def __init__(self, path: Path | None):
    self.path = path
    self._fd = (
      None if path is None else os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    )

  def append(self, record: dict) -> None:
    if self._fd is None:
      return
    data = (json.dumps(record) + "\n").encode()
    start = os.fstat(self._fd).st_size
    try:
      view = memoryview(data)
      while view:
        view = view[os.write(self._fd, view) :]
    except OSError as e:
      try:
        os.ftruncate(self._fd, start)
      except OSError:
        pass
      raise RunError(
        write_error_message(f"the metrics record to {self.path}", self.path, e)
      ) from None

  def close(self) -> None:
    if self._fd is not None:
      os.close(self._fd)
      self._fd = None
