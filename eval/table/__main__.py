"""Table I, in parts: six configurations x seeds under one protocol, each part trained, scored on
the 25 held-out routes and kept as OUT/parts/<part>.json; a done part never runs again.

    python -m eval.table --list                      # the parts and which are done
    python -m eval.table --time-limit 540            # run pending parts that fit, then report
    python -m eval.table --part sac-fusion.s0-2      # one part (3 seeds, vmapped), then report
    python -m eval.table --seeds-per-part 1 --part sac-fusion.s0    # a part of one seed
    python -m eval.table --report                    # only rewrite the report from done parts
    python -m eval.table --rescore                   # score the kept agents again, no training
    python -m eval.table --small --out /tmp/t1       # the tiny CPU variant (tests, SMALL=1)

A part stopped by --time-limit before its budget is still scored, and marked incomplete in its
JSON and in the table (--redo-incomplete reruns it). The report (OUT/table1.md, table1.json,
rewards.png, paths.png, speed_error.png) is rewritten after every part from whatever is done.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import jax

from eval.table.parts import Interrupted, rescore, run_table
from eval.table.protocol import (
  PROTOCOLS,
  RESULTS,
  check_not_stale,
  load_parts,
  overlapping,
  part_named,
  parts,
  stale_keys,
  with_seeds_per_part,
)
from eval.table.report import report
from rsdrl.checkpoint import RunError


def _parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m eval.table",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  parser.add_argument("--protocol", choices=sorted(PROTOCOLS), help="default: paper")
  parser.add_argument("--small", action="store_true", help="the tiny CPU protocol (SMALL=1)")
  parser.add_argument("--out", help="output folder (default: docs/results/table1, or a temp dir)")
  parser.add_argument("--runs", default="runs/table1", help="folder of the training runs")
  parser.add_argument("--part", action="append", help="run only this part or row (repeatable)")
  parser.add_argument("--time-limit", type=float, help="seconds for this command, in total")
  parser.add_argument(
    "--score-reserve",
    type=float,
    help="seconds of the time left that each part's training leaves for its scoring (default: "
    "15%% of it plus 30 s; 5%% plus 30 s where the scoring compiles beside the training, as on "
    "a GPU)",
  )
  parser.add_argument("--redo-incomplete", action="store_true")
  parser.add_argument("--no-extra", action="store_true", help="only the six main rows")
  parser.add_argument(
    "--seeds-per-part",
    type=int,
    help="seeds trained side by side (vmapped) in each image and fusion part, one program "
    "(default: the protocol's, 3 for the paper; 1 needs a third of the replay memory); a part "
    "names its seeds, e.g. sac-fusion.s0-2 or sac-fusion.s0",
  )
  parser.add_argument("--list", action="store_true", help="list the parts and their status")
  parser.add_argument("--report", action="store_true", help="only rewrite the report")
  parser.add_argument(
    "--no-compile-cache",
    action="store_true",
    help="do not keep compiled programs in RUNS/jax_cache (jax's persistent cache, which lets "
    "the parts of a row reuse each other's compiles; JAX_COMPILATION_CACHE_DIR, if set, wins)",
  )
  parser.add_argument(
    "--no-compile-ahead",
    action="store_true",
    help="compile a part's first chunk, evaluations and scoring when first called, not in "
    "threads beside its init and training (rsdrl.ahead; the default off a CPU)",
  )
  parser.add_argument(
    "--rescore",
    action="store_true",
    help="score the done parts again from their kept agents (OUT/agents/), no training",
  )
  return parser


def _list(protocol: dict, out: Path, extra: bool) -> int:
  """Prints every part and its state (pending, done, incomplete, stale)."""
  try:
    done = load_parts(out)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  for p in parts(protocol, extra):
    state = "pending"
    if p.name in done:
      state = "done" if done[p.name]["complete"] else "incomplete"
      if stale_keys(protocol, done[p.name]):
        state += ", under other settings (stale)"
    elif others := overlapping(protocol, done, p):
      state = f"seeds done in {', '.join(others)}" + _seeds_left(protocol, p, others)
    print(f"{p.name:<32} {state}")
  return 0


def _seeds_left(protocol: dict, part, others: list[str]) -> str:
  """The command for the seeds of ``part`` that its done parts ``others`` lack, if any."""
  done = {s for name in others for s in part_named(protocol, name).seeds}
  left = [s for s in part.seeds if s not in done]
  if not left:
    return ""
  names = " ".join(f"--part {part.row.name}.s{s}" for s in left)
  return f"; left: --seeds-per-part 1 {names}"


def _compile_cache(args) -> None:
  """jax's persistent compilation cache in RUNS/jax_cache: the seeds of a row, and a rescore
  after its parts, compile the same programs (seeds and parameters are arguments)."""
  if args.no_compile_cache or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    return
  jax.config.update("jax_compilation_cache_dir", str(Path(args.runs) / "jax_cache"))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _memory_hint(protocol: dict, error: Exception) -> str:
  """For a part refused for memory while the image rows train several seeds per part: the
  flag that trains one seed per part."""
  if not isinstance(error, MemoryError) or protocol["seeds_per_part"]["image"] < 2:
    return ""
  return "; or train one seed per part: --seeds-per-part 1 (make table SEEDS_PER_PART=1)"


def main(argv=None) -> int:
  parser = _parser()
  args = parser.parse_args(argv)
  if args.small and args.protocol is not None:
    parser.error("--small is the small protocol: give --small or --protocol, not both")
  if args.time_limit is not None and not args.time_limit > 0:
    parser.error(f"--time-limit must be positive seconds, got {args.time_limit}")
  if args.score_reserve is not None:
    if args.time_limit is None:
      parser.error("--score-reserve is a share of --time-limit: give --time-limit as well")
    if not 0 <= args.score_reserve < args.time_limit:
      parser.error(
        f"--score-reserve must be seconds in [0, {args.time_limit:g}) (below --time-limit), "
        f"got {args.score_reserve:g}"
      )
  protocol = PROTOCOLS["small" if args.small else args.protocol or "paper"]
  if args.seeds_per_part is not None:
    try:
      protocol = with_seeds_per_part(protocol, args.seeds_per_part)
    except ValueError as e:
      parser.error(f"--seeds-per-part: {e}")
  if args.out:
    out = Path(args.out)
  elif protocol["name"] == "paper":
    out = RESULTS
  else:
    out = Path(tempfile.gettempdir()) / f"rsdrl-table1-{protocol['name']}"
  if out.exists() and not out.is_dir():
    parser.error(f"--out {out} is a file; expected the table's folder")
  if args.list:
    return _list(protocol, out, not args.no_extra)
  try:
    if args.report:
      done = load_parts(out)
      if not done:  # nothing to report: leave a committed table as it is
        raise ValueError(f"no parts done under {out / 'parts'}: nothing to report")
      check_not_stale(protocol, out, done)
      report(protocol, out)
      return 0
    _compile_cache(args)
    if args.rescore:
      rescore(protocol, out, args.part)
      return 0
    run_table(
      protocol,
      out,
      Path(args.runs),
      args.part,
      args.time_limit,
      args.redo_incomplete,
      extra=not args.no_extra,
      compile_ahead=False if args.no_compile_ahead else None,
      score_reserve=args.score_reserve,
    )
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  except (RunError, MemoryError) as e:  # a part's run refused (folder, memory)
    print(f"error: {e}{_memory_hint(protocol, e)}", file=sys.stderr)
    return 1
  except Interrupted as e:
    print(f"stopped by {e}: the table's report was not rewritten", file=sys.stderr)
    return 128 + e.signum
  return 0


if __name__ == "__main__":
  sys.exit(main())
