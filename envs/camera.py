"""A pinhole RGB-D raycast camera on the car, built on `mujoco.mjx.ray`.

Design (why it is fast): the scene's geoms are few, because the road is not made of geoms.
Every pixel casts one ray with `mjx.ray` against the scene group only (the ground plane and the
obstacle boxes; the car's own geoms are filtered out statically, so they cost nothing). Where a
ray hits the ground plane, its colour comes from the track *data*: the hit point's signed
lateral offset and arc length relative to the centreline, looked up against a short window of
centreline segments around the car (`track.road_field`), give road, edge lines, the dashed
centre line, shoulder or grass. A road built from one box geom per segment would make every
ray test every segment; here the cost per ray is a handful of geoms plus a small window of
segment distances, independent of the track's length.

Conventions: pixel rows go top to bottom, columns left to right. Depth is the distance along
the ray from the camera [m], clipped to `max_depth`; rays that hit nothing (sky) read
`max_depth`. The uint8 depth channel is round(255 * depth / max_depth).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs import track as track_lib
from envs.weather import Weather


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


class RayCamera:
    """Renders (H, W, 3) RGB in [0, 1] and (H, W) depth [m] for one env (vmap for a batch)."""

    def __init__(self, spec: CameraSpec, mjx_model: mjx.Model, ground_geom: int,
                 scene_group: int, window: int = 40, behind: int = 4):
        self.spec = spec
        self._model = mjx_model
        self._dirs = jnp.asarray(ray_directions(spec))
        self._ground = ground_geom
        self._geomgroup = tuple(int(g == scene_group) for g in range(6))
        self._rgba = jnp.asarray(np.asarray(mjx_model.geom_rgba))
        self._window = window
        self._behind = behind

    def depth_and_geom(self, data: mjx.Data, origin: jax.Array, rotation: jax.Array):
        """Raw ray casts: distance (-1 for no hit) and geom id for every pixel."""
        world_dirs = self._dirs @ rotation.T
        cast = lambda v: mjx.ray(self._model, data, origin, v, geomgroup=self._geomgroup)
        return jax.vmap(cast)(world_dirs)

    def render(self, data: mjx.Data, origin: jax.Array, rotation: jax.Array,
               track: track_lib.Track, track_index: jax.Array, weather: Weather,
               noise_key: jax.Array):
        """RGB (H, W, 3) float32 in [0, 1] and depth (H, W) float32 [m]."""
        spec = self.spec
        dist, geom = self.depth_and_geom(data, origin, rotation)
        world_dirs = self._dirs @ rotation.T
        hit = dist >= 0
        depth = jnp.where(hit, jnp.minimum(dist, spec.max_depth), spec.max_depth)

        # Ground: classify the hit point against the lane.
        ground_pts = origin[:2] + dist[:, None] * world_dirs[:, :2]
        lateral, arc = track_lib.road_field(track, ground_pts, track_index, self._window,
                                            self._behind)
        half = track.lane_width / 2
        abs_lat = jnp.abs(lateral)
        on_road = abs_lat < half + 0.5
        edge_line = (abs_lat > half - 0.15) & (abs_lat < half)
        centre_line = (abs_lat < 0.08) & (jnp.mod(arc, 6.0) < 3.0)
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
        rgb = rgb + weather.noise * jax.random.normal(noise_key, rgb.shape)
        rgb = jnp.clip(rgb, 0.0, 1.0)
        return rgb.reshape(spec.height, spec.width, 3), depth.reshape(spec.height, spec.width)

    def to_uint8(self, rgb: jax.Array, depth: jax.Array) -> jax.Array:
        """Packs RGB [0, 1] and depth [m] into one (H, W, 4) uint8 image."""
        d = depth / self.spec.max_depth
        img = jnp.concatenate([rgb, d[..., None]], axis=-1)
        return jnp.round(img * 255.0).astype(jnp.uint8)
