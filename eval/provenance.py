"""Which code produced a result file (the commit every bench and table JSON records), and whether
a result file can be written where a command was told to write it (checked before the work)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results"  # the committed result files (defaults of every --out)


def commit(short: bool = True) -> str:
  """This checkout's commit, with "+dirty" when tracked files differ from it; RSDRL_COMMIT
  where set (a copied tree whose git metadata is stale, such as the GPU machine's); "unknown"
  outside a git checkout."""
  if os.environ.get("RSDRL_COMMIT"):
    return os.environ["RSDRL_COMMIT"]

  def git(*args):
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout.strip()

  try:
    head = git("rev-parse", *(["--short"] if short else []), "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no")
  except OSError:
    return "unknown"
  return head + ("+dirty" if dirty else "") if head else "unknown"


def write_atomic(path, text: str) -> None:
  """Writes ``text`` to ``path`` through a temporary file beside it: a reader (or a command
  killed midway) sees the old file or the new one, never a part of it."""
  path = Path(path)
  tmp = path.with_name(path.name + ".tmp")
  try:
    tmp.write_text(text)
    tmp.replace(path)
  except OSError:
    tmp.unlink(missing_ok=True)  # a full disk leaves no partial file
    raise


def output_problem(path) -> str | None:
  """Why a result file cannot be written at ``path``, or None. The commands check their output
  paths with this before any compile, so that a bad path never costs a finished measurement."""
  p = Path(path)
  if p.is_dir():
    return f"{p} is a directory; expected the path of a file to write"
  if p.exists() and not os.access(p, os.W_OK):
    return f"{p} exists and is not writable"
  folder = p.parent
  while not folder.exists() and folder != folder.parent:
    folder = folder.parent  # the nearest existing folder, under which the rest is created
  if not folder.is_dir():
    return f"cannot create {p.parent}: {folder} is a file, not a folder"
  if not os.access(folder, os.W_OK | os.X_OK):
    return f"cannot write under {folder} (permission denied)"
  return None
