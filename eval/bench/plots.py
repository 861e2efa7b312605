"""Where throughput saturates: plots from the committed benchmark JSONs.

    python -m eval.bench.plots                    # every docs/results/bench_*.json -> docs/results/
    python -m eval.bench.plots --env A.json --learner B.json --out-dir DIR

Two figures:
  bench_env_scaling.png      env steps/s against the number of envs, one panel per device,
                             one line per case (physics, sensor, fusion, ...) and file;
  bench_learner_scaling.png  the learner's ms per update and transitions per second
                             (batch x updates/s) against the batch size, one line per
                             algo / obs / variant and file.
A JSON with a single batch size gives single points; the sweeps of `make bench-gpu` fill them in.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

from eval.curves import pyplot
from eval.provenance import RESULTS


def _device(data: dict) -> str:
  m = data.get("machine", {})
  return m.get("device") or m.get("backend") or "?"


def env_series(paths) -> dict:
  """device -> label -> sorted [(envs, env steps/s)] from eval.bench.env JSONs."""
  out = defaultdict(lambda: defaultdict(list))
  for path in paths:
    data = json.loads(Path(path).read_text())
    for r in data.get("results", []):
      label = f"{r['case']} [{Path(path).stem}]"
      out[_device(data)][label].append((r["batch"], r["env_steps_per_s"]))
  return {d: {k: sorted(v) for k, v in series.items()} for d, series in out.items()}


def learner_series(paths) -> dict:
  """label -> sorted [(batch, ms per update)] from eval.bench JSONs' isolated updates."""
  out = defaultdict(list)
  for path in paths:
    data = json.loads(Path(path).read_text())
    for r in data.get("updates", []):
      label = f"{r['algo']} {r['obs']} {r['variant']} [{_device(data)}, {Path(path).stem}]"
      out[label].append((r["batch"], r["ms_per_update"]))
  return {k: sorted(v) for k, v in out.items()}


def _plot(ax, series: dict, transform=lambda x, y: y):
  for i, (label, pts) in enumerate(sorted(series.items())):
    x = [p[0] for p in pts]
    y = [transform(*p) for p in pts]
    ax.plot(x, y, marker="o", color=f"C{i % 10}", ls="-" if i < 10 else "--", label=label)
  ax.set_xscale("log", base=2)
  ax.set_yscale("log")
  ax.grid(alpha=0.3, which="both")


def plot(env_paths, learner_paths, out_dir: Path) -> list[Path]:
  plt = pyplot()

  written = []
  out_dir.mkdir(parents=True, exist_ok=True)

  def save(fig, name):
    fig.tight_layout()
    written.append(out_dir / name)
    fig.savefig(written[-1], dpi=100)
    plt.close(fig)

  env = env_series(env_paths)
  if env:
    # One panel per device: a CPU and a GPU differ by 100x in both axes.
    fig, axes = plt.subplots(1, len(env), figsize=(6.5 * len(env), 4.8), squeeze=False)
    for ax, device in zip(axes[0], sorted(env)):
      _plot(ax, env[device])
      ax.set_title(device, fontsize=10)
      ax.set_xlabel("parallel envs")
      ax.set_ylabel("env steps / s")
      ax.legend(fontsize=6, loc="best")
    save(fig, "bench_env_scaling.png")
  learner = learner_series(learner_paths)
  if learner:
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5))
    _plot(a, learner)
    a.set_xlabel("batch size")
    a.set_ylabel("ms per update")
    _plot(b, learner, lambda batch, ms: batch / ms * 1e3)
    b.set_xlabel("batch size")
    b.set_ylabel("transitions / s through the learner")
    a.legend(fontsize=6, loc="upper left")
    save(fig, "bench_learner_scaling.png")
  return written


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m eval.bench.plots", description=__doc__)
  p.add_argument("--env", nargs="*", default=None, help="eval.bench.env JSONs")
  p.add_argument("--learner", nargs="*", default=None, help="eval.bench JSONs")
  p.add_argument("--out-dir", default=str(RESULTS))
  args = p.parse_args(argv)
  finished = [
    q for q in sorted(RESULTS.glob("bench_*.json")) if not q.name.endswith(".partial.json")
  ]
  env = (
    args.env if args.env is not None else [q for q in finished if q.name.startswith("bench_env_")]
  )
  learner = (
    args.learner
    if args.learner is not None
    else [q for q in finished if not q.name.startswith("bench_env_")]
  )
  missing = [str(q) for q in [*env, *learner] if not Path(q).is_file()]
  if missing:
    p.error(f"no such file: {', '.join(missing)}")
  written = plot(env, learner, Path(args.out_dir))
  if not written:
    p.error("no env results or isolated updates in the given files")
  for path in written:
    print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
