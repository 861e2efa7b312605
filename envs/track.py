"""Procedural closed tracks, routes along them, and the geometry that relates a point to a road.

A track is data, not MJCF: a closed centreline sampled at `num_waypoints` points spaced evenly
by arc length, with tangents and cumulative arc length. Every env of a batch can therefore drive
a different layout. Layouts are deterministic functions of an integer seed and are written in
`jax.numpy`, so they run inside jit (a fresh layout per episode) or once, to build a bank of
named layouts that is put on the device.

Shape: a star-shaped loop r(theta) = R0 (1 + sum_k a_k cos(k theta + p_k)), k = 2, 3, 4. The
third harmonic is strong enough that the curvature changes sign, so every layout has curves
in both directions. Amplitudes are bounded so that the tightest curve keeps a radius of about
15 m or more at the default size (tested over the named sets).

The lane: one lane of `lane_width` metres (default 4 m) centred on the centreline, with white
edge lines and a dashed yellow centre line; the route to follow is the centreline itself.
Lateral offsets are signed, positive to the left of the driving direction.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# Seeds of the named layout sets. Training layouts are seeds [0, n); held-out evaluation
# layouts are EVAL_SEED_OFFSET + [0, n); validation layouts (which choose a checkpoint, never the
# held-out ones) are VAL_SEED_OFFSET + [0, n): disjoint by construction for any n < 500,000.
EVAL_SEED_OFFSET = 1_000_000
VAL_SEED_OFFSET = EVAL_SEED_OFFSET + EVAL_SEED_OFFSET // 2
_RAW_SAMPLES = 1024


class Track(NamedTuple):
  """One closed track layout (a pytree; batched tracks carry a leading batch axis)."""

  points: jax.Array  # (N, 2) float32 centreline waypoints [m], evenly spaced by arc length
  tangents: jax.Array  # (N, 2) float32 unit driving direction at each waypoint
  arc: jax.Array  # (N,) float32 arc length of each waypoint from waypoint 0 [m]
  length: jax.Array  # () float32 total length of the loop [m]
  lane_width: jax.Array  # () float32 lane width [m]


class Projection(NamedTuple):
  """Where a point lies relative to a track."""

  index: jax.Array  # () int32 start waypoint of the nearest segment
  lateral: jax.Array  # () float32 signed offset from the centreline [m], + is left
  arc: jax.Array  # () float32 arc length of the nearest centreline point [m]
  heading: jax.Array  # () float32 road direction at that point [rad]


def generate(
  seed: jax.Array | int, num_waypoints: int = 256, radius: float = 55.0, lane_width: float = 4.0
) -> Track:
  """The layout of `seed`: deterministic, jittable (seed may be a traced int)."""
  key = jax.random.fold_in(jax.random.PRNGKey(7), jnp.asarray(seed, jnp.uint32))
  k_amp, k_phase, k_scale = jax.random.split(key, 3)
  lo = jnp.array([0.04, 0.11, 0.02])
  hi = jnp.array([0.12, 0.15, 0.04])
  amps = lo + (hi - lo) * jax.random.uniform(k_amp, (3,))
  phases = jax.random.uniform(k_phase, (3,), maxval=2 * jnp.pi)
  r0 = radius * jax.random.uniform(k_scale, (), minval=0.9, maxval=1.15)
  theta = jnp.linspace(0.0, 2 * jnp.pi, _RAW_SAMPLES, endpoint=False)
  harmonics = jnp.arange(2, 5)[:, None]
  r = r0 * (1.0 + jnp.sum(amps[:, None] * jnp.cos(harmonics * theta + phases[:, None]), axis=0))
  raw = jnp.stack([r * jnp.cos(theta), r * jnp.sin(theta)], axis=-1)
  # Resample evenly by arc length (the loop closes back on raw[0]).
  closed = jnp.concatenate([raw, raw[:1]], axis=0)
  seg = jnp.linalg.norm(jnp.diff(closed, axis=0), axis=-1)
  cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])
  length = cum[-1]
  arc = jnp.linspace(0.0, length, num_waypoints, endpoint=False)
  points = jnp.stack([jnp.interp(arc, cum, closed[:, 0]), jnp.interp(arc, cum, closed[:, 1])], -1)
  nxt = jnp.roll(points, -1, axis=0)
  prv = jnp.roll(points, 1, axis=0)
  tangents = nxt - prv
  tangents = tangents / jnp.linalg.norm(tangents, axis=-1, keepdims=True)
  return Track(
    points.astype(jnp.float32),
    tangents.astype(jnp.float32),
    arc.astype(jnp.float32),
    length.astype(jnp.float32),
    jnp.float32(lane_width),
  )


def layout_seeds(split: str, count: int) -> np.ndarray:
  """Seeds of the named layout sets: 'train', 'eval' (held out) or 'val' (validation); the
  three are disjoint."""
  offsets = {"train": 0, "eval": EVAL_SEED_OFFSET, "val": VAL_SEED_OFFSET}
  if split not in offsets:
    raise ValueError(f"unknown layout split {split!r}; expected one of 'train', 'eval', 'val'")
  return offsets[split] + np.arange(count, dtype=np.int32)


def bank(seeds, **kwargs) -> Track:
  """A batch of layouts (leading axis = layout), computed once and put on the device."""
  return _bank(jnp.asarray(seeds, jnp.int32), tuple(sorted(kwargs.items())))


# One jitted program per bank size and layout settings for the whole process: an env builds
# its bank twice (its layouts and its road maps), and a run builds several envs.
@functools.partial(jax.jit, static_argnums=1)
def _bank(seeds: jax.Array, kwargs: tuple) -> Track:
  return jax.vmap(lambda s: generate(s, **dict(kwargs)))(seeds)


def take(tracks: Track, index: jax.Array) -> Track:
  """Layout `index` of a bank."""
  return jax.tree.map(lambda x: x[index], tracks)


def curvature(track: Track) -> jax.Array:
  """Signed curvature at each waypoint [1/m], + for left turns."""
  nxt = jnp.roll(track.tangents, -1, axis=0)
  cross = track.tangents[:, 0] * nxt[:, 1] - track.tangents[:, 1] * nxt[:, 0]
  spacing = track.length / track.points.shape[0]
  return jnp.arcsin(jnp.clip(cross, -1, 1)) / spacing


def _segments(track: Track, index: jax.Array, window: int, behind: int):
  n = track.points.shape[0]
  idx = (index - behind + jnp.arange(window)) % n
  start = track.points[idx]
  end = track.points[(idx + 1) % n]
  return idx, start, end


def _nearest_on_segments(points: jax.Array, start: jax.Array, end: jax.Array):
  """For points (..., 2) and segments (K, 2): nearest segment, signed offset and fraction."""
  seg = end - start  # (K, 2)
  seg_len2 = jnp.sum(seg * seg, -1)
  rel = points[..., None, :] - start  # (..., K, 2)
  frac = jnp.clip(jnp.sum(rel * seg, -1) / seg_len2, 0.0, 1.0)
  closest = start + frac[..., None] * seg
  d2 = jnp.sum((points[..., None, :] - closest) ** 2, -1)
  best = jnp.argmin(d2, axis=-1)
  pick = lambda x: jnp.take_along_axis(x, best[..., None], axis=-1)[..., 0]
  cross = seg[..., 0] * rel[..., 1] - seg[..., 1] * rel[..., 0]
  sign = jnp.where(pick(cross) >= 0, 1.0, -1.0)
  return best, sign * jnp.sqrt(pick(d2)), pick(frac)


def project(
  track: Track, position: jax.Array, index_hint: jax.Array, window: int = 12, behind: int = 3
) -> Projection:
  """Projects a 2-D position onto the centreline, searching segments near `index_hint`.

  A local search keeps this O(window) instead of O(N); the hint is the previous step's index,
  and the car moves far less than `window - behind` waypoints per control step.
  """
  idx, start, end = _segments(track, index_hint, window, behind)
  best, lateral, frac = _nearest_on_segments(position, start, end)
  n = track.points.shape[0]
  index = idx[best]
  spacing = track.length / n
  arc = track.arc[index] + frac * spacing
  t0, t1 = track.tangents[index], track.tangents[(index + 1) % n]
  tangent = t0 + frac * (t1 - t0)
  heading = jnp.arctan2(tangent[1], tangent[0])
  return Projection(index.astype(jnp.int32), lateral, arc, heading)


def nearest_index(track: Track, position: jax.Array) -> jax.Array:
  """Global nearest waypoint (O(N)); used once at reset, not per step."""
  d2 = jnp.sum((track.points - position) ** 2, -1)
  return jnp.argmin(d2).astype(jnp.int32)


def road_field(track: Track, points: jax.Array, index: jax.Array, window: int, behind: int):
  """Signed lateral offset and arc length for many ground points (the camera's road lookup).

  Only `window` waypoints around the car are searched: the camera's range is bounded, so
  pixels farther along the track than the window reaches are beyond the far plane anyway.
  Coarse to fine: the nearest of every second waypoint in the window, then the four
  segments around it are tested exactly. The coarse search is a `min` over packed integers
  (squared distance in the high bits, the slot in the low 7) because a plain argmin is a
  variadic reduce that XLA does not vectorise on CPU (measured 8x slower); the packing
  costs 2^-16 relative precision in the comparison, far below a pixel.
  """
  n = track.points.shape[0]
  coarse = (window + 1) // 2
  if coarse > 128:
    raise ValueError(f"road_field window must be <= 256 waypoints, got {window}")
  first = index - behind
  idx = (first + 2 * jnp.arange(coarse)) % n
  way = track.points[idx]  # (K, 2)
  d2 = (points[:, None, 0] - way[None, :, 0]) ** 2 + (
    points[:, None, 1] - way[None, :, 1]
  ) ** 2  # (P, K)
  packed = (jax.lax.bitcast_convert_type(d2.astype(jnp.float32), jnp.int32) & ~127) | jnp.arange(
    coarse
  )
  nearest = first + 2 * (jnp.min(packed, axis=-1) & 127)  # (P,) unwrapped waypoint index
  spacing = track.length / n

  def on_segment(start):
    start = start % n
    a = track.points[start]
    seg = track.points[(start + 1) % n] - a
    rel = points - a
    frac = jnp.clip(jnp.sum(rel * seg, -1) / jnp.sum(seg * seg, -1), 0.0, 1.0)
    off = rel - frac[:, None] * seg
    cross = seg[:, 0] * rel[:, 1] - seg[:, 1] * rel[:, 0]
    lateral = jnp.where(cross >= 0, 1.0, -1.0) * jnp.sqrt(jnp.sum(off * off, -1))
    return lateral, track.arc[start] + frac * spacing

  best_lat, best_arc = on_segment(nearest - 2)
  for shift in (-1, 0, 1):
    lat, arc = on_segment(nearest + shift)
    better = jnp.abs(lat) < jnp.abs(best_lat)
    best_lat, best_arc = jnp.where(better, lat, best_lat), jnp.where(better, arc, best_arc)
  return best_lat, best_arc


def point_at(track: Track, arc: jax.Array, lateral: jax.Array | float = 0.0):
  """Position [m] and heading [rad] of the point at arc length `arc` and lateral offset."""
  n = track.points.shape[0]
  spacing = track.length / n
  u = jnp.mod(arc, track.length) / spacing
  i0 = jnp.floor(u).astype(jnp.int32) % n
  i1 = (i0 + 1) % n
  frac = u - jnp.floor(u)
  p = track.points[i0] + frac * (track.points[i1] - track.points[i0])
  t = track.tangents[i0] + frac * (track.tangents[i1] - track.tangents[i0])
  t = t / jnp.linalg.norm(t)
  normal = jnp.stack([-t[1], t[0]])
  return p + lateral * normal, jnp.arctan2(t[1], t[0])


def dash_phase(track: Track, arc: jax.Array, period: float = 6.0) -> jax.Array:
  """sin of the centre line's dash phase: > 0 on a dash. The period is stretched so that a
  whole number of dash cycles fits the loop, which keeps the pattern seamless at arc 0."""
  cycles = jnp.maximum(jnp.round(track.length / period), 1.0)
  return jnp.sin(2 * jnp.pi * arc * cycles / track.length)


class RoadMap(NamedTuple):
  """Precomputed top-down road maps of a bank of layouts, for the camera's ground lookup.

  Each layout gets a square grid over its bounding box holding, per cell centre, the signed
  lateral offset from the centreline (clipped to +-`clip` m) and the dash phase of the centre
  line. Both are smooth near the road, so bilinear interpolation reproduces them to well
  under a centimetre there (tested against `road_field`), and one lookup is four gathers per
  pixel instead of a nearest-segment search.
  """

  field: jax.Array  # (L, G, G, 2) float32: lateral [m], dash phase
  origin: jax.Array  # (L, 2) float32 world position of cell (0, 0) [m]
  resolution: float  # cell size [m]


def build_road_map(
  tracks: Track, resolution: float = 0.5, clip: float = 6.0, margin: float = 10.0
) -> RoadMap:
  """Road maps for a bank of layouts (leading axis = layout)."""
  lo = jnp.min(tracks.points, axis=1) - margin  # (L, 2)
  hi = jnp.max(tracks.points, axis=1) + margin
  size = int(np.ceil(float(jnp.max(hi - lo)) / resolution)) + 1
  offsets = jnp.arange(size, dtype=jnp.float32) * resolution
  field = _road_fields(tracks, lo, offsets, float(clip))
  return RoadMap(field, lo.astype(jnp.float32), float(resolution))


# One jitted program per bank and map size for the whole process (see `_bank`).
@functools.partial(jax.jit, static_argnums=3)
def _road_fields(tracks: Track, lo: jax.Array, offsets: jax.Array, clip: float):
  size, n = offsets.shape[0], tracks.points.shape[1]

  def one(track, origin):
    def row(y):
      pts = jnp.stack([origin[0] + offsets, jnp.full((size,), origin[1] + y)], -1)
      lateral, arc = road_field(track, pts, jnp.int32(0), window=n, behind=0)
      return jnp.stack([jnp.clip(lateral, -clip, clip), dash_phase(track, arc)], -1)

    return jax.lax.map(row, offsets)  # (G rows = y, G cols = x, 2)

  return jax.vmap(one)(tracks, lo)


def pad_road_field(field: jax.Array, size: int) -> jax.Array:
  """A road map's field (L, G, G, 2) grown to (L, size, size, 2) by repeating its last row and
  column, so that maps of different banks stack. Its border cells lie a margin away from the
  road (clipped off-road values), so the added cells read off-road, as points off the map do."""
  grow = size - field.shape[1]
  if grow < 0:
    raise ValueError(f"a road field of {field.shape[1]} cells cannot shrink to {size}")
  return jnp.pad(field, ((0, 0), (0, grow), (0, grow), (0, 0)), mode="edge")


def common_road_maps(datas: dict) -> dict:
  """Route sets of ``CarTrack.route_data`` ({name: data}) with their road maps grown to the
  largest (``pad_road_field``), so that one compiled rollout drives them all."""
  fields = [d[1][0] for d in datas.values() if d is not None and d[1] is not None]
  if not fields:
    return datas
  size = max(f.shape[1] for f in fields)
  grow = lambda d: (d[0], (pad_road_field(d[1][0], size), d[1][1]))  # noqa: E731
  return {n: d if d is None or d[1] is None else grow(d) for n, d in datas.items()}


def stack_route_data(datas: list) -> tuple:
  """Route sets of ``CarTrack.route_data`` with as many routes each, their road maps grown to
  one size, stacked along a new leading axis (to ``jax.vmap`` an env over them)."""
  grown = common_road_maps(dict(enumerate(datas)))
  return jax.tree.map(lambda *xs: jnp.stack(xs), *grown.values())


def sample_road_map(road_map: RoadMap, layout: jax.Array, points: jax.Array):
  """Bilinear lookup of (lateral [m], dash phase) at world points (P, 2) on one layout.
  Points off the map read as far off-road."""
  field = road_map.field[layout]  # (G, G, 2)
  size = field.shape[0]
  uv = (points - road_map.origin[layout]) / road_map.resolution
  inside = jnp.all((uv >= 0) & (uv <= size - 1), axis=-1)
  uv = jnp.clip(uv, 0, size - 1.001)
  ij = jnp.floor(uv).astype(jnp.int32)
  f = uv - ij
  x0, y0 = ij[:, 0], ij[:, 1]
  c00, c01 = field[y0, x0], field[y0, x0 + 1]
  c10, c11 = field[y0 + 1, x0], field[y0 + 1, x0 + 1]
  fx, fy = f[:, :1], f[:, 1:]
  value = (c00 * (1 - fx) + c01 * fx) * (1 - fy) + (c10 * (1 - fx) + c11 * fx) * fy
  lateral = jnp.where(inside, value[:, 0], 1e3)
  return lateral, value[:, 1]
