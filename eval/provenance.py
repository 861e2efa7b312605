"""Which code produced a result file: the commit every bench and table JSON records."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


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
