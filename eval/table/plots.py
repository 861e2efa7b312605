"""Table I's figures: the reward curves, the best and worst held-out route of each row, and
each seed's held-out RMSE against its held-out steps per route."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval import curves


def plot_rewards(rows: list[dict], done: dict[str, dict], path: Path, budget: int) -> None:
  """Smoothed return per episode against episodes (0..budget) of the main rows, seed bands."""
  series = {}
  for r in rows:
    if r["main"] and r["seeds"]:
      series[r["label"]] = [
        {
          "episodes": [c["episodes"] for c in p["curve"]],
          "returns": [c["episode_return"] for c in p["curve"]],
          "seeds": len(p["seeds"]),
        }
        for p in done.values()
        if p["row"] == r["row"] and p["curve"]
      ]
  curves.plot_episode_curves(series, path, budget)


def plot_paths(rows: list[dict], done: dict[str, dict], path: Path) -> None:
  plt = curves.pyplot()

  shown = [r for r in rows if r["seeds"]]
  fig, axes = plt.subplots(
    max(len(shown), 1), 2, figsize=(8, 3.2 * max(len(shown), 1)), squeeze=False
  )
  for ax_row, r in zip(axes, shown):
    seeds = [s for p in done.values() if p["row"] == r["row"] for s in p["eval"]]
    best = min((s["best"] for s in seeds), key=lambda t: t["rmse"])
    worst = max((s["worst"] for s in seeds), key=lambda t: (not t["goal_reached"], t["rmse"]))
    for ax, trace, kind in ((ax_row[0], best, "best"), (ax_row[1], worst, "worst")):
      ideal, driven = np.asarray(trace["ideal"]), np.asarray(trace["path"]).reshape(-1, 2)
      ax.plot(ideal[:, 0], ideal[:, 1], color="0.6", lw=6, alpha=0.5, label="ideal route")
      ax.plot(driven[:, 0], driven[:, 1], color="C3", lw=1.2, label="driven")
      ax.plot(*ideal[0], "go", ms=4, label="start")
      ax.set_aspect("equal", adjustable="datalim")
      end = "goal" if trace["goal_reached"] else "failed"
      ax.set_title(
        f"{r['label']}\n{kind} route {trace['route']}: RMSE {trace['rmse']:.3f} m, {end}",
        fontsize=8,
      )
      ax.tick_params(labelsize=7)
  if shown:
    axes[0][0].legend(fontsize=7, loc="best")
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


def speed_error_points(rows: list[dict], done: dict[str, dict]) -> dict[str, list[tuple]]:
  """Per row label, one (held-out steps per route, RMSE mean [m], failed routes, route
  completion) per seed."""
  points = {}
  for r in rows:
    for p in done.values():
      if p["row"] != r["row"]:
        continue
      for seed in p["eval"]:
        s = seed["summary"]
        points.setdefault(r["label"], []).append(
          (s["steps"] / s["routes"], s["rmse_mean"], s["failed"], s["route_completion"])
        )
  return points


SPEED_ERROR_MIN_COMPLETION = 0.95  # the zoomed panel: seeds whose steps per route mean speed


def plot_speed_error(points: dict[str, list[tuple]], path: Path) -> None:
  """The held-out RMSE against held-out steps per route, one marker per seed (hollow: some
  route failed): rows scored at different speeds sit at different points of the trade. Left:
  every seed; right: the seeds that drove at least 95% of the routes' length, where fewer steps
  per route means a faster car rather than an earlier crash."""
  plt = curves.pyplot()

  fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
  markers = "osD^v<>Ph*X"
  for i, (label, pts) in enumerate(points.items()):
    steps, rmse, failed, completion = np.asarray(pts, np.float64).T
    colour, marker = f"C{i % 10}", markers[i % len(markers)]
    for ax, keep in (
      (axes[0], np.ones_like(steps, bool)),
      (axes[1], completion >= SPEED_ERROR_MIN_COMPLETION),
    ):
      ok, bad = keep & (failed == 0), keep & (failed > 0)
      ax.scatter(
        steps[ok],
        rmse[ok],
        color=colour,
        marker=marker,
        s=30,
        label=label if ax is axes[0] else None,
      )
      ax.scatter(steps[bad], rmse[bad], facecolors="none", edgecolors=colour, marker=marker, s=30)
  axes[0].set_title("every seed's scored agent (hollow: at least one route failed)", fontsize=9)
  axes[1].set_title(f"seeds with route completion >= {SPEED_ERROR_MIN_COMPLETION:.0%}", fontsize=9)
  for ax in axes:
    ax.set_xlabel("held-out control steps per route (fewer is faster)", fontsize=8)
    ax.set_ylabel("held-out lateral RMSE, mean over routes [m]", fontsize=8)
    ax.grid(alpha=0.3)
    ax.tick_params(labelsize=7)
  if points:
    axes[0].legend(fontsize=6, loc="best")
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)
