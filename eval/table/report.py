"""Table I's report from the done parts: the rows as mean and std over seeds, the Markdown
table beside the paper's values, the training return at equal env steps, table1.json, and the
figures (``eval.table.plots``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval import evaluate
from eval.table.plots import plot_paths, plot_rewards, plot_speed_error, speed_error_points
from eval.table.protocol import EXTRA_ROWS, MAIN_ROWS, PAPER_TABLE, load_parts

STAT_KEYS = (
  "rmse_mean",
  "step_abs_min",
  "step_abs_max",
  "step_abs_std",
  "rmse_min",
  "rmse_max",
  "rmse_std",
  "route_completion",
)
INCOMPLETE = " (incomplete: stopped before the budget)"


def _over_seeds(values) -> dict:
  """Mean and sample standard deviation (ddof=1; 0 for one seed) over seeds."""
  v = np.asarray(values, np.float64)
  std = float(v.std(ddof=1)) if v.size > 1 else 0.0
  return {"mean": float(v.mean()), "std": std, "per_seed": v.tolist()}


def _steps_per_route(seeds: list[dict]) -> dict:
  """Held-out control steps per route: the same routes for every row, so fewer is faster."""
  return _over_seeds([s["summary"]["steps"] / s["summary"]["routes"] for s in seeds])


def _val_best_entry(with_vb: list[dict]) -> dict:
  """The extra reading, over the seeds of the parts that have it."""
  final = [s for p in with_vb for s in p["eval"]]
  vb = [s for p in with_vb for s in p["val_best"]["eval"]]
  return {
    "seeds": len(vb),
    "rmse_mean": _over_seeds([s["summary"]["rmse_mean"] for s in vb]),
    "final_rmse_mean": _over_seeds([s["summary"]["rmse_mean"] for s in final]),
    "failed": int(sum(s["summary"]["failed"] for s in vb)),
    "routes": int(sum(s["summary"]["routes"] for s in vb)),
    "steps_per_route": _steps_per_route(vb),
    "chosen_at_env_steps": [e for p in with_vb for e in p["val_best"]["chosen_at_env_steps"]],
  }


def _train_map_entry(with_tm: list[dict]) -> dict:
  """The training-map reading of the final agents, over the seeds of the parts that have it."""
  seeds = [s for p in with_tm for s in p["train_map"]["final"]]
  return {
    "seeds": len(seeds),
    "rmse_mean": _over_seeds([s["summary"]["rmse_mean"] for s in seeds]),
    "held_out_rmse_mean": _over_seeds(
      [s["summary"]["rmse_mean"] for p in with_tm for s in p["eval"]]
    ),
    "failed": int(sum(s["summary"]["failed"] for s in seeds)),
    "routes": int(sum(s["summary"]["routes"] for s in seeds)),
    "steps_per_route": _steps_per_route(seeds),
  }


def _row_stats(payloads: list[dict], seeds: list[dict]) -> dict:
  """A row's statistics over the seeds of its done parts."""
  entry = {k: _over_seeds([s["summary"][k] for s in seeds]) for k in STAT_KEYS}
  entry["routes"] = int(sum(s["summary"]["routes"] for s in seeds))
  entry["steps_per_route"] = _steps_per_route(seeds)
  entry["failed"] = int(sum(s["summary"]["failed"] for s in seeds))
  entry["episodes_per_seed"] = [p["trained"]["episodes_per_seed"] for p in payloads]
  entry["agent_kept_at_budget"] = [bool(p["budget"].get("agent_kept_at_budget")) for p in payloads]
  entry["complete"] = all(p["complete"] for p in payloads)
  with_vb = [p for p in payloads if "val_best" in p]
  if with_vb:
    entry["val_best"] = _val_best_entry(with_vb)
  with_tm = [p for p in payloads if "train_map" in p]
  if with_tm:
    entry["train_map"] = _train_map_entry(with_tm)
  entry["devices"] = sorted({p["device"] for p in payloads})
  entry["commits"] = sorted({p["commit"] for p in payloads})
  return entry


def aggregate(protocol: dict, done: dict[str, dict]) -> list[dict]:
  """One entry per row: mean and std over seeds of each statistic, failures summed."""
  rows = []
  for row in MAIN_ROWS + EXTRA_ROWS:
    payloads = [p for p in done.values() if p["row"] == row.name]
    seeds = [s for p in payloads for s in p["eval"]]
    entry = {
      "row": row.name,
      "label": row.label,
      "main": row in MAIN_ROWS,
      "paper": PAPER_TABLE.get(row.name),
      "seeds": len(seeds),
    }
    if seeds:
      entry.update(_row_stats(payloads, seeds))
    rows.append(entry)
  return rows


def _pm(stat: dict | None, scale: float = 1.0, digits: int = 3) -> str:
  """mean ± sample std; the mean alone for one seed (no spread to show)."""
  if stat is None:
    return "-"
  if len(stat.get("per_seed", ())) == 1:
    return f"{scale * stat['mean']:.{digits}f}"
  return f"{scale * stat['mean']:.{digits}f} ± {scale * stat['std']:.{digits}f}"


HEAD = (
  "| Method | Paper mean / min / max / std [m] | RMSE mean [m] | Min [m] | Max [m] | std [m] "
  "| RMSE across routes: min / max / std [m] | Failed routes | Route completion "
  "| Steps per route | Seeds | Episodes per seed |"
)


def _row_line(protocol: dict, r: dict) -> str:
  """One row of Table I: ours beside the paper's values."""
  paper = " / ".join(f"{v:.3f}" for v in r["paper"]) if r["paper"] else "-"
  if not r["seeds"]:
    return f"| {r['label']} | {paper} | not run |" + " |" * 9
  spread = " / ".join(_pm(r[k]) for k in ("rmse_min", "rmse_max", "rmse_std"))
  mark = "" if r["complete"] else INCOMPLETE
  kept = r.get("agent_kept_at_budget") or [False] * len(r["episodes_per_seed"])
  budget = protocol["episodes"]  # a part stopped short of it kept nothing "at the budget"
  episodes = ", ".join(
    f"{e:.0f}" + "*" * (k and e >= budget - 1e-9) for e, k in zip(r["episodes_per_seed"], kept)
  )
  return (
    f"| {r['label']}{mark} | {paper} | {_pm(r['rmse_mean'])} | {_pm(r['step_abs_min'])} | "
    f"{_pm(r['step_abs_max'])} | {_pm(r['step_abs_std'])} | {spread} | "
    f"{r['failed']} / {r['routes']} | {_pm(r['route_completion'], 100, 1)}% | "
    f"{_pm(r.get('steps_per_route'), digits=0)} | {r['seeds']} | "
    f"{episodes} |"
  )


def _val_best_lines(with_vb: list[dict]) -> list[str]:
  """The validation-best reading beside the final checkpoint of the same seeds."""
  lines = [
    "",
    (
      "Validation-best agents (an extra reading, not the protocol's score): each seed's agent "
      "of its lowest lateral RMSE on the fixed episodes of the validation layouts (disjoint "
      "from training and held-out), among the validations where every episode reached its "
      "goal, scored on the same held-out routes; beside it the final checkpoint of the same "
      "seeds. Chosen at: the env step of the chosen agent (final: no validation qualified)."
    ),
    "",
    (
      "| Method | Seeds | Final: RMSE mean [m] | Validation-best: RMSE mean [m] "
      "| Failed routes | Steps per route | Chosen at env steps |"
    ),
    "|" + "---|" * 7,
  ]
  for r in with_vb:
    vb = r["val_best"]
    label = r["label"] + ("" if r["complete"] else INCOMPLETE)
    chosen = ", ".join("final" if e is None else f"{e:,}" for e in vb["chosen_at_env_steps"])
    lines.append(
      f"| {label} | {vb['seeds']} | {_pm(vb['final_rmse_mean'])} | {_pm(vb['rmse_mean'])} "
      f"| {vb['failed']} / {vb['routes']} | {_pm(vb['steps_per_route'], digits=0)} | {chosen} |"
    )
  return lines


def _train_map_lines(with_tm: list[dict]) -> list[str]:
  lines = [
    "",
    (
      "Training-map reading (the paper's 25 routes on the map its agents trained on): the "
      "final agents on 25 fixed routes of the training layouts, default weather; beside it the "
      "same seeds' held-out RMSE (the protocol's score)."
    ),
    "",
    "| Method | Seeds | Held-out: RMSE mean [m] | Training map: RMSE mean [m] | Failed routes "
    "| Steps per route |",
    "|" + "---|" * 6,
  ]
  for r in with_tm:
    tm = r["train_map"]
    label = r["label"] + ("" if r["complete"] else INCOMPLETE)
    lines.append(
      f"| {label} | {tm['seeds']} | {_pm(tm['held_out_rmse_mean'])} | {_pm(tm['rmse_mean'])} "
      f"| {tm['failed']} / {tm['routes']} | {_pm(tm['steps_per_route'], digits=0)} |"
    )
  return lines


# The paper's orderings by its Table I numbers (lower RMSE first): (better, worse) row names.
PAPER_ORDERINGS = (
  ("sac-fusion", "sac-image"),
  ("sac-fusion", "sac-sensor"),
  ("ddpg-fusion", "ddpg-image"),
  ("ddpg-fusion", "ddpg-sensor"),
  ("sac-fusion", "ddpg-fusion"),
  ("sac-image", "ddpg-image"),
  ("sac-sensor", "ddpg-sensor"),
  ("sac-sensor", "sac-image"),
  ("ddpg-sensor", "ddpg-image"),
)
RESOLVED_MARGIN = 2.0  # sample stds of the seeds between two rows' means


def orderings(rows: list[dict]) -> list[dict]:
  """Each of the paper's orderings against ours: the margin is (worse - better) / the pooled
  sample std of the two rows' seeds, sqrt((s_a^2 + s_b^2) / 2); "holds" at a margin of at least
  RESOLVED_MARGIN, "does not hold" at most -RESOLVED_MARGIN, else (or with fewer than 2 seeds
  in a row) "not resolved"."""
  by_name = {r["row"]: r for r in rows}
  out = []
  for better, worse in PAPER_ORDERINGS:
    a, b = by_name.get(better, {}), by_name.get(worse, {})
    entry = {"better": better, "worse": worse, "verdict": "not resolved", "margin": None}
    if a.get("seeds", 0) >= 2 and b.get("seeds", 0) >= 2:
      sa, sb = a["rmse_mean"]["std"], b["rmse_mean"]["std"]
      pooled = float(np.sqrt((sa**2 + sb**2) / 2))
      diff = b["rmse_mean"]["mean"] - a["rmse_mean"]["mean"]
      margin = diff / pooled if pooled > 0 else float(np.sign(diff) * np.inf)
      entry["margin"] = margin
      if margin >= RESOLVED_MARGIN:
        entry["verdict"] = "holds"
      elif margin <= -RESOLVED_MARGIN:
        entry["verdict"] = "does not hold"
    entry["seeds"] = (a.get("seeds", 0), b.get("seeds", 0))
    out.append(entry)
  return out


def _ordering_lines(rows: list[dict]) -> list[str]:
  lines = [
    "",
    "## The paper's orderings (by its Table I numbers) in ours",
    "",
    f"Margin: our worse row's mean minus the better one's, in pooled sample stds of the seeds; "
    f"holds at >= {RESOLVED_MARGIN:g}, does not hold at <= -{RESOLVED_MARGIN:g}, else (or with "
    "fewer than 2 seeds in a row) not resolved.",
    "",
    "| Paper's ordering | Seeds | Margin | In ours |",
    "|---|---|---|---|",
  ]
  for o in orderings(rows):
    margin = "-" if o["margin"] is None else f"{o['margin']:+.1f}"
    seeds = f"{o['seeds'][0]}, {o['seeds'][1]}"
    lines.append(f"| {o['better']} < {o['worse']} | {seeds} | {margin} | {o['verdict']} |")
  return lines


def markdown(protocol: dict, rows: list[dict]) -> str:
  lines = [
    f"# Table I under the `{protocol['name']}` protocol",
    "",
    "Ours: mean ± sample std (ddof=1) over seeds. RMSE mean: the per-route RMSE of the lateral error, averaged "
    f"over the {protocol['eval']['routes']} held-out routes. Min, Max, std: of the absolute "
    "lateral error per step, pooled over the routes (the paper's columns). Failed routes "
    "(no goal) are counted over all seeds and keep their driven steps in every statistic. "
    "Steps per route: held-out control steps per route, the same routes for every row (fewer "
    "is faster; the reward pays speed, and a faster car has a larger lateral error).",
    "",
    HEAD,
    "|" + "---|" * 12,
  ]
  lines += [_row_line(protocol, r) for r in rows if r["main"]]
  extra = [r for r in rows if not r["main"] and r["seeds"]]
  if extra:
    lines += ["", "Extra rows (ours, not in the paper):", "", HEAD, "|" + "---|" * 12]
    lines += [_row_line(protocol, r) for r in extra]
  with_vb = [r for r in rows if r.get("val_best")]
  if with_vb:
    lines += _val_best_lines(with_vb)
  with_tm = [r for r in rows if r.get("train_map")]
  if with_tm:
    lines += _train_map_lines(with_tm)
  lines += _ordering_lines(rows)
  devices = sorted({d for r in rows for d in r.get("devices", [])})
  commits = sorted({c for r in rows for c in r.get("commits", [])})
  lines += [
    "",
    f"Budget: {protocol['episodes']} episodes per seed. Devices: {', '.join(devices) or '-'}. "
    f"Commits: {', '.join(commits) or '-'}. Raw numbers: table1.json and parts/*.json.",
    "Episodes per seed are those its envs finished; vmapped seeds run until the slowest has "
    "the budget. *: the seed's agent was kept as it was at the budget (no updates after it); "
    "unmarked: it learned on to the episodes shown.",
  ]
  return "\n".join(lines) + "\n"


# Env steps per seed at which `returns_at_steps` compares rows: the same data for every row,
# whatever its episode lengths (rows stopped early still line up with the others).
RETURN_MILESTONES = (100_000, 200_000, 350_000, 700_000, 1_000_000, 2_000_000)


def returns_at_steps(
  rows: list[dict], done: dict[str, dict], milestones=RETURN_MILESTONES, window: int = 10
) -> dict[str, list]:
  """Per row label: for each milestone, (mean, std) over the row's seeds of the mean training
  return of the episodes ending in the ``window`` logged epochs up to that many env steps per
  seed; None where a part stopped before it."""
  out = {}
  for r in rows:
    curves = [  # (env steps per logged epoch, returns (epochs, seeds)) of each of the row's parts
      (
        np.array([c["env_steps"] for c in p["curve"]]),
        np.array([[np.nan if v is None else v for v in c["episode_return"]] for c in p["curve"]]),
      )
      for p in done.values()
      if p["row"] == r["row"] and p["curve"]
    ]
    if not curves:
      continue
    values = []
    for m in milestones:
      if any(steps[-1] < m for steps, _ in curves):
        values.append(None)
        continue
      per_seed = []
      for steps, ret in curves:
        i = int(np.searchsorted(steps, m))
        per_seed += list(np.nanmean(ret[max(0, i - window + 1) : i + 1].astype(float), axis=0))
      values.append((float(np.mean(per_seed)), float(np.std(per_seed))))
    out[r["label"]] = values
  return out


def returns_markdown(table: dict[str, list], milestones=RETURN_MILESTONES) -> str:
  head = "| Method | " + " | ".join(f"{m / 1e6:g}M" for m in milestones) + " |"
  lines = [
    "## Training return at equal env steps",
    "",
    "Mean return of the training episodes that ended in the 10 logged epochs up to each number "
    "of env steps per seed, mean ± std over seeds: rows compared on the same data, including "
    "rows stopped before the budget (blank: not reached).",
    "",
    head,
    "|" + "---|" * (len(milestones) + 1),
  ]
  for label, values in table.items():
    cells = ["" if v is None else f"{v[0]:.0f} ± {v[1]:.0f}" for v in values]
    lines.append(f"| {label} | " + " | ".join(cells) + " |")
  return "\n".join(lines) + "\n"


def report(protocol: dict, out: Path, log=print) -> list[dict]:
  """Rewrites table1.md, table1.json, rewards.png, paths.png and speed_error.png from the done
  parts."""
  out.mkdir(parents=True, exist_ok=True)
  done = load_parts(out)
  rows = aggregate(protocol, done)
  returns = returns_at_steps(rows, done)
  (out / "table1.md").write_text(markdown(protocol, rows) + "\n" + returns_markdown(returns))
  evaluate.write_json(
    out / "table1.json",
    {
      "protocol": {k: v for k, v in protocol.items()},
      "rows": rows,
      "returns_at_env_steps": {"env_steps": list(RETURN_MILESTONES), "rows": returns},
      "orderings": orderings(rows),
      "parts": {
        name: {k: p[k] for k in ("row", "seeds", "complete", "device", "commit", "trained")}
        for name, p in done.items()
      },
    },
  )
  plot_rewards(rows, done, out / "rewards.png", protocol["episodes"])
  plot_paths(rows, done, out / "paths.png")
  plot_speed_error(speed_error_points(rows, done), out / "speed_error.png")
  log(
    f"wrote {out}/table1.md, table1.json, rewards.png, paths.png, speed_error.png "
    f"({len(done)} parts done)"
  )
  return rows
