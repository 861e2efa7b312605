"""A trained agent driving a held-out route, as an animated GIF and an MP4 (imageio).

    python -m eval.video --run runs/CarTrack-sac-sensor-...            # docs/video/<name>.gif, .mp4
    python -m eval.video --run RUN --agent val_best --route 3 --out docs/video/x.gif

Each frame: a top-down view of the route (lane edges, the ideal route, the car and its trail)
beside the camera view at that step, with the speed, the lateral error and the step's reward.
The route is held-out route ``--route`` of eval/evaluate.py (the same start, layout and weather
as its score), driven as a batch of one: float differences between batched programs can take
the car on a slightly other path than in the 25-route score. An agent without a camera is driven on the same env with the camera rendered for
the picture only (``--image-size``); an agent with one sees the size it was trained on.
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from eval.provenance import output_problem

FPS = 12.5  # every 2nd control step of 0.04 s: real time
SIZE = (640, 320)  # pixels, both divisible by 16 (the MP4 encoder's macro blocks)


def episode(make_policy, params, route: int = 0, max_steps: int | None = None, image_size=64):
  """Per step of held-out route ``route`` (deterministic policy): camera RGB (T, H, W, 3) uint8,
  position (T, 2) and yaw (T,) of the car, speed (T,) [m/s], lateral error (T,) [m], reward (T,)
  (0 at the start); and the lane (centre, tangents, width) and the ideal route (P, 2)."""
  from envs import track as track_lib
  from eval import evaluate

  config = make_policy.config
  overrides = dict(config.env_overrides)
  if config.obs == "sensor":
    overrides.update(image_height=image_size, image_width=image_size)
  env = evaluate.held_out_env(config.replace(obs="fusion", env_overrides=tuple(overrides.items())))
  evaluate.check_routes(env)
  key = evaluate.route_keys(route + 1)[route]
  state = jax.jit(env.reset_to)(key, jnp.int32(route % env.config.num_eval_layouts))
  step = jax.jit(env.step)
  policy = jax.jit(make_policy(params, deterministic=True))
  pick = {"fusion": lambda o: o, "image": lambda o: o["image"], "sensor": lambda o: o["sensor"]}
  measure = jax.jit(functools.partial(_measure, env))
  rows = []
  for t in range(max_steps or env.config.episode_length):
    rows.append(jax.device_get(measure(state)))
    if t and float(state.done):
      break
    state = step(state, policy(pick[config.obs](state.obs), jax.random.PRNGKey(0)))
  track, info = state.info["track"], state.info
  fractions = np.linspace(0.0, 1.0, 128)
  ideal = jax.vmap(
    lambda f: track_lib.point_at(track, info["start_arc"] + f * info["route_length"])[0]
  )
  out = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
  out.update(
    centre=np.asarray(track.points),
    tangents=np.asarray(track.tangents),
    lane_width=float(track.lane_width),
    route_xy=np.asarray(ideal(jnp.asarray(fractions))),
    route=route,
  )
  return out


def _measure(env, state) -> dict:
  """One step's picture and numbers (jitted in ``episode``)."""
  w, x, y, z = state.pipeline_state.qpos[3:7]
  return {
    "image": state.obs["image"][..., :3],
    "position": env.position(state),
    "yaw": jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)),
    "speed": jnp.linalg.norm(state.pipeline_state.qvel[0:2]),
    "lateral": env.lateral_offset(state),
    "reward": state.reward,
  }


def render(trace: dict, every: int = 2, title: str = "") -> list[np.ndarray]:
  """RGB frames (H, W, 3) uint8 of ``SIZE`` from an ``episode`` trace, one per ``every`` steps
  (the last step always)."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from matplotlib.patches import Polygon

  dpi = 64
  fig, (top, cam) = plt.subplots(1, 2, figsize=(SIZE[0] / dpi, SIZE[1] / dpi), dpi=dpi)
  fig.subplots_adjust(left=0.01, right=0.99, bottom=0.02, top=0.86, wspace=0.04)
  _draw_lane(top, trace)
  (trail,) = top.plot([], [], color="tab:blue", lw=1.5, label="driven")
  car = top.add_patch(Polygon(_car(np.zeros(2), 0.0), color="tab:red", zorder=5))
  top.legend(loc="lower left", fontsize=8, framealpha=0.8)
  image = cam.imshow(trace["image"][0], interpolation="nearest")
  cam.set_axis_off()
  cam.set_title("camera", fontsize=9)
  text = fig.suptitle("", fontsize=10, family="monospace")
  frames = []
  steps = list(range(0, len(trace["speed"]), every))
  if steps[-1] != len(trace["speed"]) - 1:
    steps.append(len(trace["speed"]) - 1)
  for t in steps:
    trail.set_data(trace["position"][: t + 1, 0], trace["position"][: t + 1, 1])
    car.set_xy(_car(trace["position"][t], trace["yaw"][t]))
    image.set_data(trace["image"][t])
    text.set_text(
      f"{title}step {t:3d}  speed {trace['speed'][t]:4.1f} m/s  "
      f"lateral error {trace['lateral'][t]:+.2f} m  reward {trace['reward'][t]:+.2f}"
    )
    fig.canvas.draw()
    frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
  plt.close(fig)
  return frames


def _car(position, yaw: float) -> np.ndarray:
  """A triangle at ``position`` pointing along ``yaw``, 7 m by 4 m (the car, enlarged)."""
  c, s = np.cos(yaw), np.sin(yaw)
  local = np.array([[4.0, 0.0], [-3.0, 2.0], [-3.0, -2.0]])
  return position + local @ np.array([[c, s], [-s, c]])


def _draw_lane(ax, trace: dict) -> None:
  centre, tangents, half = trace["centre"], trace["tangents"], trace["lane_width"] / 2
  normal = np.stack([-tangents[:, 1], tangents[:, 0]], -1)
  loop = lambda a: np.concatenate([a, a[:1]])
  for side in (-1, 1):
    edge = loop(centre + side * half * normal)
    ax.plot(edge[:, 0], edge[:, 1], color="0.55", lw=1)
  ax.plot(*loop(centre).T, color="goldenrod", lw=0.6, ls=(0, (4, 4)))
  route = trace["route_xy"]
  ax.plot(route[:, 0], route[:, 1], color="tab:green", lw=2.5, alpha=0.5, label="route")
  ax.plot(*route[0], "o", color="tab:green", ms=6)
  lo, hi = route.min(0) - 12, route.max(0) + 12
  mid, span = (lo + hi) / 2, max(hi - lo) / 2
  ax.set_xlim(mid[0] - span * 1.25, mid[0] + span * 1.25)  # the panel is 1.25 x wider than tall
  ax.set_ylim(mid[1] - span, mid[1] + span)
  ax.set_aspect("equal", adjustable="box")
  ax.set_xticks([])
  ax.set_yticks([])
  ax.set_title(f"held-out route {trace['route']}, top-down", fontsize=9)


def write(frames: list[np.ndarray], path: Path, fps: float = FPS) -> Path:
  """An animated GIF (looping) or an MP4 (H.264, through imageio-ffmpeg), by the suffix."""
  import imageio.v2 as imageio

  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  if path.suffix == ".gif":
    imageio.mimwrite(path, frames, duration=1000.0 / fps, loop=0)
  elif path.suffix == ".mp4":
    imageio.mimwrite(path, frames, fps=fps, codec="libx264", macro_block_size=16)
  else:
    raise ValueError(f"{path}: expected a .gif or .mp4 name")
  return path


def _check_args(parser, args) -> None:
  """Refuses bad numbers before any checkpoint is read or anything compiled."""
  from envs.driving_config import MAX_IMAGE_SIDE
  from eval.evaluate import NUM_ROUTES

  if not 0 <= args.route < NUM_ROUTES:
    parser.error(f"--route must be a held-out route index in 0..{NUM_ROUTES - 1}, got {args.route}")
  if args.every < 1:
    parser.error(f"--every must be a positive number of control steps, got {args.every}")
  if not 1 <= args.image_size <= MAX_IMAGE_SIDE:
    parser.error(f"--image-size must be in 1..{MAX_IMAGE_SIDE} pixels, got {args.image_size}")
  if args.seed_index < 0:
    parser.error(f"--seed-index must be >= 0, got {args.seed_index}")


def main(argv=None):
  parser = argparse.ArgumentParser(
    prog="python -m eval.video",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  parser.add_argument("--run", required=True, help="run folder (written by make train)")
  parser.add_argument("--agent", choices=("final", "val_best"), default="final")
  parser.add_argument("--seed-index", type=int, default=0, help="the seed of a vmapped run")
  parser.add_argument("--route", type=int, default=0, help="held-out route index")
  parser.add_argument("--every", type=int, default=2, help="a frame every N control steps")
  parser.add_argument("--image-size", type=int, default=64, help="camera side for sensor agents")
  parser.add_argument("--out", help="the .gif (an .mp4 beside it); default docs/video/<name>.gif")
  parser.add_argument("--no-mp4", action="store_true", help="write the GIF only")
  args = parser.parse_args(argv)
  _check_args(parser, args)
  import rsdrl
  from rsdrl import checkpoint

  try:
    make_policy, params = rsdrl.load_policy(args.run, args.agent, args.seed_index)
  except (checkpoint.RunError, FileNotFoundError, ValueError) as e:
    parser.error(f"--run {args.run}: {e}")
  config = make_policy.config
  name = f"{config.algo}_{config.obs}_route{args.route}"
  gif = Path(args.out or f"docs/video/{name}.gif").with_suffix(".gif")
  if problem := output_problem(gif):
    parser.error(f"--out {gif}: {problem}")
  trace = episode(make_policy, params, args.route, image_size=args.image_size)
  frames = render(trace, args.every, title=f"{config.algo.upper()} {config.obs}  ")
  outs = [write(frames, gif)] + ([] if args.no_mp4 else [write(frames, gif.with_suffix(".mp4"))])
  lateral = trace["lateral"][1:]  # the steps after each action, as the score counts them
  print(
    f"{len(lateral)} steps, lateral RMSE {np.sqrt(np.mean(lateral**2)):.3f} m; wrote "
    + ", ".join(f"{p} ({p.stat().st_size / 1e6:.2f} MB, {len(frames)} frames)" for p in outs)
  )


if __name__ == "__main__":
  main()
