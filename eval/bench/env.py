"""Env throughput benchmark: env steps per second of the car's physics alone and of full env
steps (sensor, fusion, obstacles, the camera and its parts), at several batch sizes.

    python -m eval.bench.env [--batch 64 256] [--steps 20] [--cases fusion fusion_obstacles ...]
                             [--profile N] [--out docs/results | --out docs/results/NAME.json]

Each case (`_CASES`) jits a `lax.scan` of `--steps` vectorised env steps (auto-reset on, as in
training) and times it after a warm-up call; its cost relative to "physics" at the same batch is
stored as `x_physics`. Writes bench_env_<backend>.json in the --out folder (or --out itself if it
ends in .json), naming the machine, the device and the commit.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp

import envs
from eval import provenance
from eval.bench.common import machine_info
from eval.bench.profile import keep_command_buffers, profile_calls
from rsdrl import cpu


def _time(fn, *args, repeats: int = 3) -> float:
  jax.block_until_ready(fn(*args))  # compile and warm up
  best = float("inf")
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - start)
  return best


# case: (env name, obs, extra overrides). "physics": the car's MJX step alone (the control
# period's physics substeps: no track logic, no observation), "physics_obstacles" the same on
# CarTrackObstacles (the car and three obstacle boxes). "sensor", "fusion": full env steps
# (physics, track projection, reward, termination, auto-reset and the observation; fusion with
# the 64x64 RGB-D camera). "fusion_obstacles": on CarTrackObstacles, three boxes met in closed
# form, randomised weather with pixel noise; "*_mjx_ray": the boxes cast by mjx.ray instead.
# "camera": the render alone; "camera_cast": its ray casts alone; "camera_mjx_ground": the
# ground cast with mjx.ray instead of in closed form; "camera_obstacles*", "camera_cast_obstacles*":
# the same with the three boxes and noise.
_CASES = {
  "physics": ("CarTrack", "sensor", {}),
  "physics_obstacles": ("CarTrackObstacles", "sensor", {}),
  "sensor": ("CarTrack", "sensor", {}),
  "fusion": ("CarTrack", "fusion", {}),
  "fusion_obstacles": ("CarTrackObstacles", "fusion", {}),
  "camera": ("CarTrack", "fusion", {}),
  "camera_cast": ("CarTrack", "fusion", {}),
  "camera_mjx_ground": ("CarTrack", "fusion", {"camera_ground_with_mjx_ray": True}),
  "fusion_obstacles_mjx_ray": (
    "CarTrackObstacles",
    "fusion",
    {"camera_obstacles_with_mjx_ray": True},
  ),
  "camera_obstacles": ("CarTrackObstacles", "fusion", {}),
  "camera_obstacles_mjx_ray": (
    "CarTrackObstacles",
    "fusion",
    {"camera_obstacles_with_mjx_ray": True},
  ),
  "camera_cast_obstacles": ("CarTrackObstacles", "fusion", {}),
  "camera_cast_obstacles_mjx_ray": (
    "CarTrackObstacles",
    "fusion",
    {"camera_obstacles_with_mjx_ray": True},
  ),
}


def bench_case(case: str, batch: int, steps: int, size: int, profile: int = 0) -> dict:
  name, obs, extra = _CASES[case]
  env = envs.make(name, {"obs": obs, "image_height": size, "image_width": size, **extra})
  bare = env.unwrapped
  # On a CPU, batches above jaxlib's parallel Cholesky split run in chunks, as the trainer does
  # (rsdrl.cpu.cpu_step_chunk: unchunked they can deadlock a 2-core machine).
  chunk = cpu.cpu_step_chunk(bare.nv, batch, 1) if jax.default_backend() == "cpu" else None
  vmap = lambda fn: cpu.batched(fn, chunk)  # noqa: E731
  state = jax.jit(vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
  action = jnp.tile(jnp.array([[0.2, 0.05]]), (batch, 1))

  if case.startswith("physics"):

    def physics(d):
      return bare.physics_step(d, jnp.array([0.05, 0.05, 0.6, 0.6]))

    @jax.jit
    def run(d):
      return jax.lax.scan(lambda d, _: (vmap(physics)(d), None), d, None, length=steps)[0]

    seconds = _time(run, state.pipeline_state)
    arg = state.pipeline_state
  elif case.startswith("camera"):
    if case.startswith("camera_cast"):

      def image(s):
        d = s.pipeline_state
        origin, rot = bare.camera_pose(d)
        dist, geom = bare.camera.depth_and_geom(d, origin, rot)
        return dist + geom
    else:

      def image(s):
        rgb, depth = bare.render(s)
        return rgb.sum(-1) + depth

    @jax.jit
    def run(s):
      def body(acc, i):
        # Move the cars a little each step so that XLA cannot hoist the render, and
        # reduce every pixel so that none of it is dead code.
        d = s.pipeline_state
        moved = s.replace(pipeline_state=d.replace(qpos=d.qpos.at[:, 0].add(0.01 * i)))
        return acc + jax.vmap(image)(moved).sum(), None

      return jax.lax.scan(body, jnp.float32(0), jnp.arange(steps, dtype=jnp.float32))[0]

    seconds = _time(run, state)
    arg = state
  else:

    @jax.jit
    def run(s):
      return jax.lax.scan(lambda s, _: (vmap(env.step)(s, action), None), s, None, length=steps)[0]

    seconds = _time(run, state)
    arg = state
  prof = None
  if profile:
    # Per env step of the scan: `calls` units are calls x steps vectorised steps of `batch` envs.
    prof = profile_calls(lambda: run(arg), profile, units_per_call=steps, unit="env step")
  return {
    "case": case,
    "env": name,
    "batch": batch,
    "env_chunk": chunk,
    "steps": steps,
    "image": size if obs == "fusion" else None,
    "overrides": extra,
    "seconds": seconds,
    "env_steps_per_s": batch * steps / seconds,
    "ms_per_step": seconds * 1e3 / steps,
    "profile": prof,
  }


def _parse_args(argv):
  parser = argparse.ArgumentParser(
    prog="python -m eval.bench.env",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  gpu = jax.default_backend() == "gpu"
  parser.add_argument(
    "--batch", type=int, nargs="+", default=[1024, 4096, 16384, 32768] if gpu else [16, 64, 256]
  )
  parser.add_argument("--steps", type=int, default=50 if gpu else 20)
  parser.add_argument("--size", type=int, default=64)
  parser.add_argument(
    "--cases",
    nargs="+",
    choices=sorted(_CASES),
    default=[
      "physics",
      "physics_obstacles",
      "sensor",
      "camera",
      "fusion",
      "fusion_obstacles",
      "fusion_obstacles_mjx_ray",
    ],
  )
  parser.add_argument(
    "--profile",
    type=int,
    default=0,
    metavar="N",
    help="also trace N calls of each case with jax.profiler (figures per vectorised step)",
  )
  parser.add_argument(
    "--out",
    default=str(provenance.RESULTS),
    help="folder for bench_env_<backend>.json, or a .json path",
  )
  args = parser.parse_args(argv)
  for name in ("batch", "steps", "size"):
    values = getattr(args, name)
    if any(v <= 0 for v in (values if isinstance(values, list) else [values])):
      parser.error(f"--{name} must be positive, got {values}")
  if args.profile < 0:
    parser.error(f"--profile must be 0 (off) or a number of calls, got {args.profile}")
  # A folder's check is that of a file in it (an existing file as the folder is refused there).
  target = args.out if args.out.endswith(".json") else os.path.join(args.out, "bench_env.json")
  if problem := provenance.output_problem(target):
    parser.error(f"--out {args.out}: {problem}")
  return args


def _relative_to_physics(results: list[dict], device: str) -> None:
  """Each case's cost against "physics" at the same batch (``x_physics``), the obstacle cases
  also against their own env's physics (three more boxes in contact), so that the camera's
  share of their cost can be told from the physics'; printed when "physics" ran."""
  physics = {r["batch"]: r["seconds"] for r in results if r["case"] == "physics"}
  own = {r["batch"]: r["seconds"] for r in results if r["case"] == "physics_obstacles"}
  for r in results:
    r["x_physics"] = r["seconds"] / physics[r["batch"]] if r["batch"] in physics else None
    if _CASES[r["case"]][0] == "CarTrackObstacles" and r["batch"] in own:
      r["x_physics_obstacles"] = r["seconds"] / own[r["batch"]]
  if physics:
    print(f"\ncost relative to physics at the same batch [{device}]")
    for r in results:
      also = r.get("x_physics_obstacles")
      own_text = f"  ({also:.2f}x CarTrackObstacles' physics)" if also else ""
      print(f"{r['case']:24s} batch {r['batch']:6d}: {r['x_physics']:6.2f}x{own_text}")


def main(argv=None):
  keep_command_buffers(sys.argv[1:] if argv is None else argv)  # before jax's backend is up
  args = _parse_args(argv)
  info = machine_info()
  results = []
  for batch in args.batch:
    for case in args.cases:
      r = bench_case(case, batch, args.steps, args.size, args.profile)
      results.append(r)
      print(
        f"{case:24s} batch {batch:6d}: {r['env_steps_per_s']:12,.0f} env steps/s "
        f"({r['seconds'] * 1e3 / args.steps:.2f} ms per step)",
        flush=True,
      )
  _relative_to_physics(results, info["device"])
  if args.out.endswith(".json"):
    path = args.out
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  else:
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"bench_env_{info['backend']}.json")
  payload = {"machine": info, "settings": vars(args), "results": results}
  provenance.write_atomic(path, json.dumps(payload, indent=2))
  print(f"wrote {path}")


if __name__ == "__main__":
  main()
