"""Why the later agents drive faster and less accurately: the return each agent earns, discounted.

For every seed of a run trained with ``val_every``, its final and its validation-best agent drive
the same validation routes: steps per route, lateral RMSE, the undiscounted return and the
discounted return sum_t gamma^t r_t at several discounts, the run's own among them. The reward
pays about the speed every step, so the undiscounted return of a route is nearly the same at any
speed, while under a horizon 1 / (1 - gamma) shorter than a route, arriving sooner is worth more
than driving closer to the lane centre.

    python -m eval.table.speed_trade --run RUN --out docs/results/table1/speed_trade/PART.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from eval import evaluate, provenance
from eval.agents import rollout_route_sets, seed_slice
from eval.table.scoring import discounted_returns
from rsdrl import checkpoint
from rsdrl import val_best as val_best_lib

DISCOUNTS = (0.99, 0.995, 0.998, 0.999, 1.0)


def agent_summary(per_route: dict, discounts) -> dict:
  """Means over the routes of one agent's rollout (a `seed_slice` of `rollout_route_sets`)."""
  returns = discounted_returns(per_route["reward"], per_route["alive"], discounts)
  goal = np.asarray(per_route["goal_reached"]) > 0.5
  return {
    "steps_per_route": float(np.mean(per_route["steps"])),
    "lateral_rmse": float(np.mean(per_route["rmse"])),
    "goal_rate": float(goal.mean()),
    "return": float(np.mean(per_route["episode_return"])),
    "discounted_return": {str(g): float(np.mean(v)) for g, v in returns.items()},
  }


def compare(
  run_dir: Path, routes: int, discounts=DISCOUNTS, log=print, max_steps: int | None = None
) -> dict:
  """Both agents of every seed of ``run_dir`` on ``routes`` validation routes of at most
  ``max_steps`` steps (None: the env's episode length)."""
  config = checkpoint.read_config(run_dir)
  found = val_best_lib.read_val_best(run_dir)
  if found is None:
    raise checkpoint.RunError(
      f"{run_dir / 'val_best'} has no validation-best agents: train with val_every > 0"
    )
  meta = found[0]
  discounts = tuple(sorted({*discounts, config.discount}))
  # The validation routes, driven by the scoring's program (the held-out env's: the two differ
  # only in their layouts, which enter as data), so that after a part's scoring nothing compiles.
  val_env = evaluate.held_out_env(config, validation=True)
  start = time.perf_counter()
  rollouts = rollout_route_sets(
    run_dir,
    config,
    {"val": val_env},
    routes,
    max_steps,
    ("final", "val_best"),
    program_env=evaluate.held_out_env(config),
  )["val"]
  seeds = []
  for i in range(config.num_seeds):
    entry = {"seed_index": i, "seed": config.seed + i}
    for which, per_seed in rollouts.items():
      entry[which] = agent_summary(seed_slice(per_seed, i), discounts)
    entry["val_best"]["chosen_at_env_steps"] = meta["chosen_at_env_steps"][i]
    seeds.append(entry)
  # Per discount: how many seeds' final agent earns more than their validation-best one.
  prefers_final = {
    str(g): sum(
      s["final"]["discounted_return"][str(g)] > s["val_best"]["discounted_return"][str(g)]
      for s in seeds
    )
    for g in discounts
  }
  payload = {
    "run": str(run_dir),
    "algo": config.algo,
    "obs": config.obs,
    "run_discount": config.discount,
    "split": "val",
    "routes": routes,
    "discounts": list(discounts),
    "seeds": seeds,
    "final_earns_more": prefers_final,
    "seconds": time.perf_counter() - start,
    "device": str(jax.devices()[0]),
    "commit": provenance.commit(),
  }
  for s in seeds:
    for which in ("final", "val_best"):
      a = s[which]
      g = " ".join(f"{float(k):g}: {v:.0f}" for k, v in a["discounted_return"].items())
      log(
        f"seed {s['seed']} {which:8s} {a['steps_per_route']:.0f} steps, RMSE "
        f"{a['lateral_rmse']:.3f} m, goals {100 * a['goal_rate']:.0f}%, return {a['return']:.0f}; "
        f"discounted {g}"
      )
  log(f"seeds whose final agent earns more, per discount: {prefers_final}")
  return payload


def main(argv=None):
  parser = argparse.ArgumentParser(prog="python -m eval.table.speed_trade", description=__doc__)
  parser.add_argument("--run", required=True, help="a run folder trained with val_every")
  parser.add_argument("--routes", type=int, default=32, help="validation routes per agent")
  parser.add_argument("--out", help="write the JSON here")
  args = parser.parse_args(argv)
  if args.routes <= 0:
    parser.error(f"--routes must be positive, got {args.routes}")
  if args.out and (problem := provenance.output_problem(args.out)):
    parser.error(f"--out {args.out}: {problem}")
  try:
    payload = compare(Path(args.run), args.routes)
  except (checkpoint.RunError, FileNotFoundError, ValueError) as e:
    parser.error(f"--run {args.run}: {e}")
  if args.out:
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    evaluate.write_json(Path(args.out), payload)
    print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
