"""A pinhole RGB-D raycast camera on the car: closed-form ray casts, `mujoco.mjx.ray` optional.

Design (why it is fast): the scene's geoms are few, because the road is not made of geoms.
Every pixel meets the obstacle boxes in closed form (the slab method, `ray_boxes`: the ray in
each box's frame, three slabs per box, vectorised over pixels and boxes) and the ground plane
z = 0 in closed form too; both give the distance and geom id that `mjx.ray` gives on those
geoms (tested in tests/test_camera.py). `obstacles_with_mjx_ray=True` casts the obstacles with
`mjx.ray` instead (any geom type; with three boxes that made the fusion step cost about 3.2x
the physics step on a GPU), `ground_with_mjx_ray=True` the ground plane. The car's own geoms
are never cast, and with neither option set nothing goes through `mjx.ray` at all. Where a
ray hits the ground, its colour comes from the track *data*: the hit point's signed lateral
offset and the centre line's dash phase give road, edge lines, the dashed centre line or grass.
For the named layout banks they come from a precomputed top-down road map (`track.RoadMap`,
four gathers per pixel); for fresh random layouts, from a search over a short window of
centreline segments around the car (`track.road_field`), which is several times slower.
A road built from one box geom per segment would make every ray test every segment; here the
cost per ray is independent of the track's length.

Conventions: pixel rows go top to bottom, columns left to right. Depth is the distance along
the ray from the camera [m], clipped to `max_depth`; rays that hit nothing (sky) read
`max_depth`. The uint8 depth channel is round(255 * depth / max_depth).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.weather import Weather

_MINVAL = mujoco.mjMINVAL  # mjx's safe division: a zero direction component reads as this


def _hash_noise(key: jax.Array, shape) -> jax.Array:
  """Zero-mean, unit-variance uniform pixel noise from an integer hash of the pixel index.

  One threefry draw per image seeds it; per pixel it costs a few integer ops instead of a
  threefry block per number (which dominated the render on a GPU).
  """
  seed = jax.random.bits(key, (), jnp.uint32)
  x = jnp.arange(int(np.prod(shape)), dtype=jnp.uint32) * jnp.uint32(0x9E3779B1) + seed
  x = (x ^ (x >> 16)) * jnp.uint32(0x85EBCA6B)
  x = (x ^ (x >> 13)) * jnp.uint32(0xC2B2AE35)
  x = x ^ (x >> 16)
  u = x.astype(jnp.float32) * (1.0 / 4294967296.0)  # [0, 1)
  return ((u - 0.5) * np.sqrt(12.0)).reshape(shape)


class CameraSpec(NamedTuple):
  height: int
  width: int
  fov_deg: float  # horizontal field of view
  mount: tuple[float, float, float]  # camera position in the chassis frame [m]
  pitch_deg: float  # downward tilt
  max_depth: float  # far plane [m]


def ray_directions(spec: CameraSpec) -> np.ndarray:
  """Unit ray directions in the chassis frame (x forward, y left, z up), (H*W, 3)."""
  tan_x = np.tan(np.radians(spec.fov_deg) / 2)
  tan_y = tan_x * spec.height / spec.width
  cols = (np.arange(spec.width) + 0.5) / spec.width * 2 - 1
  rows = (np.arange(spec.height) + 0.5) / spec.height * 2 - 1
  v, u = np.meshgrid(rows, cols, indexing="ij")
  dirs = np.stack([np.ones_like(u), -u * tan_x, -v * tan_y], -1).reshape(-1, 3)
  pitch = np.radians(spec.pitch_deg)
  c, s = np.cos(pitch), np.sin(pitch)
  rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # tilts forward rays downwards
  dirs = dirs @ rot.T
  return (dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)).astype(np.float32)


def ray_boxes(
  origin: jax.Array,
  world_dirs: jax.Array,
  centres: jax.Array,
  rotations: jax.Array,
  half_sizes: jax.Array,
) -> jax.Array:
  """Distance along each ray to each box, (P, N), inf where the ray misses (the slab method).

  origin (3,) and world_dirs (P, 3) in the world frame; box n has its centre `centres[n]`,
  its frame `rotations[n]` (3, 3; box axes as columns, MuJoCo's geom_xmat) and half-sizes
  `half_sizes[n]` (3,). Each ray is taken into each box's frame, where the box is the
  intersection of three slabs |x_k| <= s_k: the ray is inside slab k for t between
  (-s_k - p_k) / v_k and (s_k - p_k) / v_k, and inside the box from the largest entry to the
  smallest exit. A ray that starts inside a box meets it at its exit (as `mjx.ray` does).
  A zero direction component is divided as `mjx.ray` divides it (by mjMINVAL), so parallel
  rays outside a slab miss and inside it never bound it.
  """
  # R^T x as three multiply-adds, not a dot: XLA then fuses the whole test into one loop over
  # pixels instead of writing a (P, N, 3) product to memory (a K = 3 matmul on a GPU).
  rotate = lambda x, r: sum(x[..., k, None] * r[..., k, :] for k in range(3))
  local_origin = rotate(origin - centres, rotations)  # (N, 3)
  local_dirs = rotate(world_dirs[:, None, :], rotations[None])  # (P, N, 3)
  inv = 1.0 / (local_dirs + _MINVAL * (local_dirs == 0))
  lo = (-half_sizes - local_origin) * inv
  hi = (half_sizes - local_origin) * inv
  t_near = jnp.max(jnp.minimum(lo, hi), axis=-1)
  t_far = jnp.min(jnp.maximum(lo, hi), axis=-1)
  hit = (t_near <= t_far) & (t_far >= 0)
  return jnp.where(hit, jnp.where(t_near >= 0, t_near, t_far), jnp.inf)


class RayCamera:
  """Renders (H, W, 3) RGB in [0, 1] and (H, W) depth [m] for one env (vmap for a batch)."""

  def __init__(
    self,
    spec: CameraSpec,
    mjx_model: mjx.Model,
    ground_geom: int,
    scene_group: int,
    obstacle_group: int,
    ground_with_mjx_ray: bool = False,
    noise: bool = True,
    obstacles_with_mjx_ray: bool = False,
  ):
    self.spec = spec
    self._model = mjx_model
    self._dirs = jnp.asarray(ray_directions(spec))
    self._ground = ground_geom
    # The ground plane z = 0 and the obstacle boxes are intersected in closed form (the same
    # values mjx.ray gives, tested) unless the `*_with_mjx_ray` options send them to mjx.ray.
    geom_group = np.asarray(mjx_model.geom_group)
    groups = (scene_group,) if ground_with_mjx_ray else ()
    groups += (obstacle_group,) if obstacles_with_mjx_ray else ()
    self._geomgroup = tuple(int(g in groups) for g in range(6))
    self._ground_with_mjx_ray = ground_with_mjx_ray
    self._cast_geoms = int(np.sum(np.isin(geom_group, groups)))
    self._boxes = None
    if not obstacles_with_mjx_ray:
      boxes = np.flatnonzero(geom_group == obstacle_group)
      types = np.asarray(mjx_model.geom_type)[boxes]
      if np.any(types != int(mujoco.mjtGeom.mjGEOM_BOX)):
        raise ValueError(
          "the closed-form camera casts obstacle boxes only; this model's obstacle group has "
          f"geom types {sorted(set(types.tolist()))}: set obstacles_with_mjx_ray=True"
        )
      if boxes.size:
        self._boxes = (boxes.astype(np.int32), jnp.asarray(np.asarray(mjx_model.geom_size)[boxes]))
    # A geom's colour is its material's where it has one (MuJoCo's own rule).
    matid = np.asarray(mjx_model.geom_matid)
    rgba = np.where(
      (matid >= 0)[:, None],
      np.asarray(mjx_model.mat_rgba)[np.maximum(matid, 0)],
      np.asarray(mjx_model.geom_rgba),
    )
    self._rgba = jnp.asarray(rgba)
    self._noise = noise

  def depth_and_geom(self, data: mjx.Data, origin: jax.Array, rotation: jax.Array):
    """Ray casts: distance (-1 for no hit) and geom id (-1 for none) for every pixel."""
    return self._cast(data, origin, self._dirs @ rotation.T)

  def _cast(self, data: mjx.Data, origin: jax.Array, world_dirs: jax.Array):
    if self._cast_geoms:
      cast = lambda v: mjx.ray(self._model, data, origin, v, geomgroup=self._geomgroup)
      dist, geom = jax.vmap(cast)(world_dirs)
    else:
      dist = jnp.full(world_dirs.shape[:1], -1.0)
      geom = jnp.full(world_dirs.shape[:1], -1, jnp.int32)
    if self._boxes is not None:
      ids, half_sizes = self._boxes
      t = ray_boxes(origin, world_dirs, data.geom_xpos[ids], data.geom_xmat[ids], half_sizes)
      nearest = jnp.argmin(t, axis=-1)  # the first of equals, as mjx.ray's argmin
      t_box = jnp.min(t, axis=-1)
      box_first = jnp.isfinite(t_box) & ((dist < 0) | (t_box < dist))
      dist = jnp.where(box_first, t_box, dist)
      geom = jnp.where(box_first, jnp.asarray(ids)[nearest], geom)
    if not self._ground_with_mjx_ray:
      down = world_dirs[:, 2] < -1e-6
      t_ground = jnp.where(down, -origin[2] / jnp.where(down, world_dirs[:, 2], -1.0), -1.0)
      ground_first = (t_ground > 0) & ((dist < 0) | (t_ground < dist))
      dist = jnp.where(ground_first, t_ground, dist)
      geom = jnp.where(ground_first, self._ground, geom)
    return dist, geom

  def render(
    self,
    data: mjx.Data,
    origin: jax.Array,
    rotation: jax.Array,
    road_lookup: Callable[[jax.Array], tuple[jax.Array, jax.Array]],
    lane_width: jax.Array,
    weather: Weather,
    noise_key: jax.Array,
  ):
    """RGB (H, W, 3) float32 in [0, 1] and depth (H, W) float32 [m].

    `road_lookup(points (P, 2)) -> (lateral (P,), dash (P,))` gives the signed lateral
    offset [m] and the centre line's dash phase (> 0 on a dash) of ground points.
    """
    spec = self.spec
    world_dirs = self._dirs @ rotation.T
    dist, geom = self._cast(data, origin, world_dirs)
    hit = dist >= 0
    depth = jnp.where(hit, jnp.minimum(dist, spec.max_depth), spec.max_depth)

    # Ground: classify the hit point against the lane.
    ground_pts = origin[:2] + dist[:, None] * world_dirs[:, :2]
    lateral, dash = road_lookup(ground_pts)
    half = lane_width / 2
    abs_lat = jnp.abs(lateral)
    on_road = abs_lat < half + 0.5
    edge_line = (abs_lat > half - 0.15) & (abs_lat < half)
    centre_line = (abs_lat < 0.08) & (dash > 0)
    asphalt = jnp.broadcast_to(weather.road, (3,))
    ground = jnp.where(on_road[:, None], asphalt, weather.ground)
    ground = jnp.where(edge_line[:, None], jnp.array([0.95, 0.95, 0.95]), ground)
    ground = jnp.where(centre_line[:, None], jnp.array([0.95, 0.8, 0.1]), ground)

    # Obstacles keep their material colour, a little darker with distance.
    shade = 1.0 - 0.35 * depth / spec.max_depth
    obstacle = self._rgba[jnp.maximum(geom, 0), :3] * shade[:, None]
    # Sky: a vertical gradient towards the horizon.
    up = jnp.clip(world_dirs[:, 2], 0.0, 1.0)
    sky = weather.sky * (0.85 + 0.15 * up[:, None])

    rgb = jnp.where((geom == self._ground)[:, None], ground, obstacle)
    rgb = jnp.where(hit[:, None], rgb, sky)
    # Fog over depth, brightness, sensor noise.
    fog = 1.0 - jnp.exp(-weather.fog * depth)
    rgb = rgb + fog[:, None] * (weather.fog_colour - rgb)
    rgb = rgb * weather.brightness
    if self._noise:
      rgb = rgb + weather.noise * _hash_noise(noise_key, rgb.shape)
    rgb = jnp.clip(rgb, 0.0, 1.0)
    return rgb.reshape(spec.height, spec.width, 3), depth.reshape(spec.height, spec.width)

  def to_uint8(self, rgb: jax.Array, depth: jax.Array) -> jax.Array:
    """Packs RGB [0, 1] and depth [m] into one (H, W, 4) uint8 image."""
    d = depth / self.spec.max_depth
    img = jnp.concatenate([rgb, d[..., None]], axis=-1)
    return jnp.round(img * 255.0).astype(jnp.uint8)
