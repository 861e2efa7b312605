"""From nothing to a driving agent: ``make train PROTOCOL=<--tta-protocol>`` with a learner
variant (and ``--tta-set`` keys), timed from building the trainer to the last epoch (compile
included), then the held-out evaluation of its final policy, timed apart."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

import envs  # first: its quiet mjx import (envs/brax_compat.py)
from eval import evaluate
from eval.bench.common import VARIANTS, run_ours
from rsdrl import presets
from rsdrl.config import Config, parse_overrides

TARGET = {"route_completion": 0.95, "goal_rate": 0.95}


def time_to_agent_config(args) -> Config:
  """The time-to-agent run's config: the protocol (for its obs), then the learner variant,
  then ``--tta-set``; later keys win."""
  sets, env_sets = parse_overrides(args.tta_set or [], envs.config_types("CarTrack"))
  obs = sets.pop("obs", args.tta_obs)
  config = presets.protocol_base(args.tta_protocol, obs)
  return config.replace(
    **{"algo": "sac", **VARIANTS[args.tta_variant], **sets},
    env_overrides=tuple(sorted({**dict(config.env_overrides), **env_sets}.items())),
  )


def bench_time_to_agent(args) -> dict:
  """The run of ``time_to_agent_config``, then its held-out summary against ``TARGET``."""
  config = time_to_agent_config(args)
  record, policy = run_ours(config)
  held_out = evaluate.held_out_env(presets.resolve(config))
  rollout = evaluate.make_rollout(held_out, lambda obs, _: policy(obs), num_routes=args.sbs_routes)
  t0 = time.perf_counter()
  summary = evaluate.summarize(jax.device_get(rollout(jnp.int32(0))))
  return {
    **record,
    "protocol": args.tta_protocol,
    "variant": args.tta_variant,
    "overrides": list(args.tta_set or []),
    "eval_s": time.perf_counter() - t0,
    "held_out": summary,
    "target": dict(TARGET),
    "reached": bool(
      summary["route_completion"] >= TARGET["route_completion"]
      and summary["goal_rate"] >= TARGET["goal_rate"]
    ),
  }


def print_time_to_agent(r: dict, card: str) -> None:
  h = r["held_out"]
  print(
    f"time to agent ({r['protocol']}, {r['config']['obs']}, {r['variant']}): "
    f"{r['wall_s']:.1f} s wall (first epoch {r['first_epoch_s']:.1f} s), "
    f"{r['env_steps']} env steps, {r['grad_steps']} grad steps; held out: completion "
    f"{100 * h['route_completion']:.1f}%, goal {100 * h['goal_rate']:.0f}%, "
    f"RMSE {h['rmse_mean']:.3f} m [{card}]",
    flush=True,
  )
