"""Learning curves from runs' metrics.jsonl: route completion and episode return vs env steps.

python -m eval.curves --run runs/A --run runs/B --out docs/results/learning_curves.png
python -m eval.curves --metrics docs/results/gpu_h200_sac_fusion/metrics.jsonl --label "SAC fusion" ...
python -m eval.curves --diagnostics --run runs/A ...   # SAC's temperature, entropy, Q, losses

A run folder's label is its name; `--metrics` files take their labels from `--label`, in order.

`plot_episode_curves` draws the paper's figure (smoothed return per episode against episodes,
one line per configuration with a band over seeds) for Table I (`eval.table`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from eval.provenance import RESULTS, output_problem


def pyplot():
  """matplotlib's pyplot on the Agg backend. Imported on first use, not at the top: matplotlib
  is heavy, and only the figures need it."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  return plt


def _is_number(row: dict, key: str) -> bool:
  return isinstance(row.get(key), (int, float))


def _seed_band(rows: list[dict], key: str):
  """(env_steps, min, max) over the seeds of `seeds/<key>` (vmapped seeds' own values), or None.

  Seeds without a value at a row (null: no episode ended) are left out of that row's band; a
  row with fewer than two values is a gap in it (NaN), not a bridge."""
  pts = []
  for r in rows:
    if f"seeds/{key}" not in r or not _is_number(r, "env_steps"):
      continue
    values = [v for v in r[f"seeds/{key}"] or () if isinstance(v, (int, float))]
    lo_hi = (min(values), max(values)) if len(values) > 1 else (np.nan, np.nan)  # a gap
    pts.append((r["env_steps"], *lo_hi))
  if not any(np.isfinite(p[1]) for p in pts):
    return None
  return np.asarray(pts, np.float64).T


def read_metrics(path: Path) -> list[dict]:
  """The rows of a metrics.jsonl, with ``train/metres_per_step`` (the mean speed of the epoch's
  finished training episodes: distance over length) where both are logged."""
  rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
  for r in rows:
    dist, length = r.get("train/distance"), r.get("train/episode_length")
    if isinstance(dist, (int, float)) and isinstance(length, (int, float)) and length > 0:
      r["train/metres_per_step"] = dist / length
  return rows


def seed_curves(episodes, returns, grid: np.ndarray) -> np.ndarray:
  """(S, G) per-seed returns interpolated onto `grid` (episodes), NaN outside each seed's range.

  episodes, returns: (E, S), per logged epoch the seed's finished episodes so far and the mean
  return of the episodes that finished in that epoch."""
  episodes = np.asarray(episodes, np.float64).reshape(len(episodes), -1)
  returns = np.asarray(returns, np.float64).reshape(len(returns), -1)
  out = np.full((episodes.shape[1], grid.size), np.nan)
  for s in range(episodes.shape[1]):
    x, y = episodes[:, s], returns[:, s]
    keep = np.isfinite(y)
    x, y = x[keep], y[keep]
    if x.size == 0:
      continue
    inside = (grid >= x[0]) & (grid <= x[-1])
    out[s, inside] = np.interp(grid[inside], x, y)
  return out


def smooth(values: np.ndarray, window: int) -> np.ndarray:
  """Centred moving average along the last axis that skips NaNs (and keeps them)."""
  if window <= 1:
    return values
  kernel = np.ones(window)
  finite = np.isfinite(values)
  num = np.apply_along_axis(
    lambda v: np.convolve(v, kernel, "same"), -1, np.where(finite, values, 0.0)
  )
  den = np.apply_along_axis(lambda v: np.convolve(v, kernel, "same"), -1, finite * 1.0)
  return np.where(finite, num / np.maximum(den, 1e-12), np.nan)


def plot_episode_curves(series: dict, out: Path, budget: int, points: int = 200) -> None:
  """One line per label: mean over seeds of the smoothed return per episode, +- std band.

  series: label -> list of runs (parts), each {"episodes": (E, C), "returns": (E, C),
  "seeds": S}, one column per seed (C = S), or C = 1 where the loop logged the seed mean only
  (then the band is over runs, not seeds)."""
  plt = pyplot()

  grid = np.linspace(0.0, float(budget), points)
  fig, ax = plt.subplots(figsize=(7, 4.2))
  for i, (label, runs) in enumerate(series.items()):
    if not runs:
      continue
    curves = np.concatenate([seed_curves(r["episodes"], r["returns"], grid) for r in runs], 0)
    curves = smooth(curves, max(points // 20, 1))
    counted = np.isfinite(curves).sum(0)
    filled = np.where(np.isfinite(curves), curves, 0.0)
    mean = np.where(counted > 0, filled.sum(0) / np.maximum(counted, 1), np.nan)
    var = np.where(counted > 1, (filled - mean) ** 2 * np.isfinite(curves), 0.0).sum(0)
    std = np.sqrt(var / np.maximum(counted, 1))
    seeds = sum(r["seeds"] for r in runs)
    per_seed = curves.shape[0] == seeds
    what = f"{seeds} seed{'s' if seeds > 1 else ''}" + ("" if per_seed else ", seed mean")
    few = int((counted > 0).sum()) < 10
    ax.plot(grid, mean, color=f"C{i}", label=f"{label} ({what})", marker="o" if few else None)
    ax.fill_between(grid, mean - std, mean + std, color=f"C{i}", alpha=0.2, lw=0)
  ax.set_xlim(0, budget)
  ax.set_xlabel("episodes (per seed)")
  ax.set_ylabel("return per episode (smoothed)")
  ax.grid(alpha=0.3)
  if series:
    ax.legend(fontsize=8, loc="lower right")
  fig.tight_layout()
  Path(out).parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(out, dpi=110)
  plt.close(fig)


CURVE_KEYS = ("train/route_completion", "train/episode_return")
# What a drift late in training shows in: the held-out and training error, the temperature and
# the policy entropy, the Q scale and the critic loss.
DIAGNOSTIC_KEYS = (
  "eval/lateral_rmse",
  "train/lateral_rmse",
  "train/alpha",
  "train/entropy",
  "train/q_mean",
  "loss/critic",
)


def plot_metric_panels(series: dict, keys, out: Path, x_key: str = "env_steps") -> None:
  """One panel per key (a metric of metrics.jsonl) against env steps, one line per label, with
  the band from the lowest to the highest seed where the rows log per-seed values (`seeds/<key>`).

  series: label -> rows of a metrics.jsonl; rows without a key are skipped in its panel (the
  periodic evaluations are logged every few epochs only). With another `x_key` (for example
  eval/episode_length) each key is drawn against that metric instead, its points joined in
  training order from an open marker (the first) to a filled one (the last): where a row moves
  along the x axis as it trains, the panel compares rows at equal x."""
  plt = pyplot()

  cols = min(len(keys), 3)
  rows_n = -(-len(keys) // cols)
  fig, axes = plt.subplots(rows_n, cols, figsize=(4.6 * cols, 3.2 * rows_n), squeeze=False)
  for ax, key in zip(axes.flat, keys):
    for i, (label, rows) in enumerate(series.items()):
      pts = [(r[x_key], r[key]) for r in rows if _is_number(r, key) and _is_number(r, x_key)]
      if not pts:
        continue
      x, y = np.asarray(pts, np.float64).T
      if x_key == "env_steps":
        ax.plot(x / 1e6, y, color=f"C{i}", label=label, marker="o" if len(pts) < 30 else None)
        band = _seed_band(rows, key)
        if band is not None:
          ax.fill_between(band[0] / 1e6, band[1], band[2], color=f"C{i}", alpha=0.2, lw=0)
      else:
        ax.plot(x, y, color=f"C{i}", label=label, marker=".", lw=0.8)
        ax.plot(x[0], y[0], "o", mfc="none", color=f"C{i}")
        ax.plot(x[-1], y[-1], "o", color=f"C{i}")
    ax.set_title(key, fontsize=9)
    ax.set_xlabel("env steps [M]" if x_key == "env_steps" else x_key, fontsize=8)
    ax.grid(alpha=0.3)
  for ax in list(axes.flat)[len(keys) :]:
    ax.axis("off")
  axes.flat[0].legend(fontsize=7)
  fig.tight_layout()
  Path(out).parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(out, dpi=100)
  plt.close(fig)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m eval.curves", description=__doc__)
  p.add_argument("--run", action="append", default=[], help="run folder (repeatable)")
  p.add_argument("--metrics", action="append", default=[], help="a metrics.jsonl (repeatable)")
  p.add_argument("--label", action="append", default=[], help="label of each --metrics, in order")
  p.add_argument("--diagnostics", action="store_true", help="the SAC diagnostic panels")
  p.add_argument("--keys", nargs="+", default=None, help="metrics to plot (default: see --help)")
  p.add_argument(
    "--x",
    default="env_steps",
    help="the metric on the x axis (default env_steps; eval/episode_length: keys at equal speed)",
  )
  p.add_argument("--out", default=str(RESULTS / "learning_curves.png"))
  args = p.parse_args(argv)
  if len(args.label) > len(args.metrics):
    p.error(f"{len(args.label)} --label for {len(args.metrics)} --metrics")
  paths = [(Path(r).name, Path(r) / "metrics.jsonl") for r in args.run]
  paths += [
    (args.label[i] if i < len(args.label) else Path(m).parent.name, Path(m))
    for i, m in enumerate(args.metrics)
  ]
  if not paths:
    p.error("give at least one --run or --metrics")
  if Path(args.out).suffix.lower() not in (".png", ".pdf", ".svg"):
    p.error(f"--out {args.out}: expected a .png, .pdf or .svg file path")
  if problem := output_problem(args.out):
    p.error(f"--out {args.out}: {problem}")
  labels = [label for label, _ in paths]
  twice = sorted({label for label in labels if labels.count(label) > 1})
  if twice:
    p.error(f"two series labelled {', '.join(twice)}: give each --metrics its own --label")
  missing = [str(path) for _, path in paths if not path.is_file()]
  if missing:
    p.error(f"no metrics file: {', '.join(missing)}")
  keys = args.keys or (DIAGNOSTIC_KEYS if args.diagnostics else CURVE_KEYS)
  series = {}
  for label, path in paths:
    try:
      series[label] = read_metrics(path)
    except (ValueError, UnicodeDecodeError, AttributeError) as e:
      p.error(f"{path}: not a metrics.jsonl (one JSON object per line): {e}")
  logged = sorted({k for rows in series.values() for r in rows for k in r if _is_number(r, k)})
  unknown = [k for k in args.keys or [] if k not in logged]
  if unknown:
    p.error(f"--keys {' '.join(unknown)}: no series logs it; numeric metrics: {', '.join(logged)}")
  if args.x != "env_steps":
    lacking = [
      label for label, rows in series.items() if not any(_is_number(r, args.x) for r in rows)
    ]
    if len(lacking) == len(series):
      p.error(f"--x {args.x}: no series logs it as a number; numeric metrics: {', '.join(logged)}")
    if lacking:
      print(f"--x {args.x}: not logged by {', '.join(lacking)}: left out", file=sys.stderr)
  plot_metric_panels(series, keys, args.out, args.x)
  print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
