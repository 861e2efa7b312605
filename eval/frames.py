"""Writes camera frames (RGB and depth side by side) to docs/frames/ as PNG files.

    python -m eval.frames [--out docs/frames] [--size 64] [--steps 0 40 80]

Each frame is taken from a held-out route, driving a simple lane-keeping controller that
steers towards the centreline point 10 m ahead, so that frames show curves and lane markings.
"""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

import envs
from eval.curves import pyplot
from eval.provenance import output_problem


def upscale(image: np.ndarray, factor: int) -> np.ndarray:
  return np.repeat(np.repeat(image, factor, axis=0), factor, axis=1)


def main(argv=None):
  parser = argparse.ArgumentParser(
    prog="python -m eval.frames",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  parser.add_argument("--out", default="docs/frames")
  parser.add_argument("--size", type=int, default=64)
  parser.add_argument("--env", default="CarTrackObstacles")
  parser.add_argument("--steps", type=int, nargs="+", default=[0, 150])
  parser.add_argument("--routes", type=int, default=3)
  args = parser.parse_args(argv)
  if args.routes < 1:
    parser.error(f"--routes must be a positive number of held-out routes, got {args.routes}")
  if min(args.steps) < 0:
    parser.error(f"--steps must be control steps >= 0, got {args.steps}")
  path = os.path.join(args.out, f"camera_{args.size}px.png")
  if problem := output_problem(path):
    parser.error(f"--out {args.out}: {problem}")
  try:
    env = envs.load(
      args.env,
      config_overrides={
        "obs": "fusion",
        "image_height": args.size,
        "image_width": args.size,
        "layouts": "eval",
      },
    )
  except ValueError as e:  # an unknown env or a bad image size, with the valid ones
    parser.error(f"--env {args.env} --size {args.size}: {e}")
  if args.routes > env.config.num_eval_layouts:
    parser.error(f"--routes must be at most {env.config.num_eval_layouts} (the held-out layouts)")
  plt = pyplot()
  reset = jax.jit(env.reset_to)
  step = jax.jit(env.step)
  # the pure-pursuit reference driver (any sensor variant)
  os.makedirs(args.out, exist_ok=True)
  rows = []
  for route in range(args.routes):
    state = reset(jax.random.PRNGKey(route), jnp.int32(route))
    row, seen_obstacle = [], False
    for t in range(max(args.steps) + 1):
      # Also keep the first frame with an obstacle 6-15 m ahead, if the route has one.
      near = False
      if env.config.num_obstacles and not seen_obstacle:
        gap = np.linalg.norm(
          np.asarray(state.info["obstacles"]) - np.asarray(state.pipeline_state.qpos[:2]), axis=-1
        )
        near = bool(np.any((gap > 6.0) & (gap < 15.0)))
      if t in args.steps or near:
        seen_obstacle |= near
        img = np.asarray(state.obs["image"])
        depth = np.repeat(img[..., 3:4], 3, axis=-1)
        row.append(np.concatenate([img[..., :3], depth], axis=1))
      state = step(state, env.reference_action(state))
    row += [np.zeros_like(row[0])] * (len(args.steps) + 1 - len(row))
    rows.append(np.concatenate(row, axis=1))
  sheet = upscale(np.concatenate(rows, axis=0), 4)
  plt.imsave(path, sheet)
  print(
    f"wrote {path} ({sheet.shape[1]}x{sheet.shape[0]}): rows = routes, "
    f"columns = (RGB, depth) at steps {args.steps}, plus the first frame with an obstacle "
    "6-15 m ahead (in step order)"
  )


if __name__ == "__main__":
  main()
