"""Tracks: determinism, disjoint splits, curvature, routes on the road, road_field."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import track as track_lib
from tests.env_helpers import _on_route, _with_pose, _yaw  # noqa: F401


# ---- tracks ---------------------------------------------------------------------------------
def test_same_seed_same_layout_and_splits_are_disjoint():
  a, b = track_lib.generate(5), track_lib.generate(5)
  np.testing.assert_array_equal(a.points, b.points)
  train = track_lib.layout_seeds("train", 64)
  held_out = track_lib.layout_seeds("eval", 25)
  val = track_lib.layout_seeds("val", 25)
  assert not set(train.tolist()) & set(held_out.tolist())
  assert not (set(train.tolist()) | set(held_out.tolist())) & set(val.tolist())
  bank_train = track_lib.bank(train)
  bank_other = track_lib.bank(np.concatenate([held_out, val]))
  # No held-out or validation layout equals a training layout, nor one another.
  train_pts, other_pts = np.asarray(bank_train.points), np.asarray(bank_other.points)
  diff = np.abs(train_pts[:, None] - other_pts[None]).max((-1, -2))
  assert diff.min() > 1.0
  cross = np.abs(other_pts[:25, None] - other_pts[None, 25:]).max((-1, -2))
  assert cross.min() > 1.0
  with pytest.raises(ValueError, match="train.*eval.*val"):
    track_lib.layout_seeds("test", 3)


def test_layouts_curve_both_ways_and_are_drivable():
  for split, count in (("train", 64), ("eval", 25)):
    kappa = np.asarray(
      jax.vmap(track_lib.curvature)(track_lib.bank(track_lib.layout_seeds(split, count)))
    )
    assert np.all(kappa.max(1) > 0.005) and np.all(kappa.min(1) < -0.005)  # left and right
    assert 1 / np.abs(kappa).max() > 15.0  # tightest radius [m]


def test_routes_and_obstacles_lie_on_the_road(sensor_env):
  env, reset, step = sensor_env
  states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(9), 32))
  sensor = np.asarray(states.obs)
  np.testing.assert_allclose(sensor[:, 3], 0.0, atol=0.05)  # start on the centreline
  np.testing.assert_allclose(sensor[:, 4], 0.0, atol=0.05)  # aligned with the lane
  route = np.asarray(states.info["route_length"])
  assert np.all((route >= env.config.route_min) & (route <= env.config.route_max))

  def obstacle_offsets(track, obstacles):
    hint = jax.vmap(lambda p: track_lib.nearest_index(track, p))(obstacles)
    return jax.vmap(lambda p, h: track_lib.project(track, p, h).lateral)(obstacles, hint)

  offsets = jax.jit(jax.vmap(obstacle_offsets))  # one compile, not one per op
  lateral = np.abs(np.asarray(offsets(states.info["track"], states.info["obstacles"])))
  assert np.all(lateral < env.config.lane_width / 2 + 0.2) and np.all(lateral > 1.0)


def test_road_field_matches_brute_force():
  track = track_lib.generate(11)
  key = jax.random.PRNGKey(0)
  index = jnp.int32(40)
  centre = track.points[index + 10]
  points = centre + 15.0 * jax.random.normal(key, (500, 2))
  lateral, arc = track_lib.road_field(track, points, index, window=40, behind=4)
  # Brute force over all segments.
  a = np.asarray(track.points)
  b = np.roll(a, -1, axis=0)
  p = np.asarray(points)[:, None]
  seg = b - a
  frac = np.clip(((p - a) * seg).sum(-1) / (seg * seg).sum(-1), 0, 1)
  dist = np.linalg.norm(p - (a + frac[..., None] * seg), axis=-1)
  # Exact wherever the colour depends on it: points within 6 m of the centreline whose
  # nearest segment is inside the searched window (beyond, only "off-road" matters).
  nearest = dist.argmin(1)
  in_window = (nearest >= 40 - 4 + 1) & (nearest < 40 - 4 + 40 - 2)
  near = in_window & (dist.min(1) < 6.0)
  assert near.sum() > 50
  np.testing.assert_allclose(np.abs(np.asarray(lateral))[near], dist.min(1)[near], atol=1e-3)
  assert np.all(np.abs(np.asarray(lateral)) >= dist.min(1) - 1e-3)  # never closer than truth


def test_padded_road_map_reads_as_the_original():
  # Two banks of different extents stack only once the smaller map is grown; the camera must
  # see the same road on it: the same lookups on the map, off-road beyond it.
  bank = track_lib.bank([3, 5])
  road = track_lib.build_road_map(bank, resolution=2.0)
  size = road.field.shape[1]
  padded = road._replace(field=track_lib.pad_road_field(road.field, size + 7))
  lo = road.origin[1] - 30.0
  span = (size + 30) * road.resolution
  points = lo + span * jax.random.uniform(jax.random.PRNGKey(3), (4000, 2))
  lat, dash = track_lib.sample_road_map(road, 1, points)
  lat_p, dash_p = track_lib.sample_road_map(padded, 1, points)
  uv = (points - road.origin[1]) / road.resolution
  on_map = np.asarray(jnp.all((uv >= 0) & (uv <= size - 1.001), -1))
  assert 500 < on_map.sum() < 3500
  np.testing.assert_array_equal(np.asarray(lat_p)[on_map], np.asarray(lat)[on_map])
  np.testing.assert_array_equal(np.asarray(dash_p)[on_map], np.asarray(dash)[on_map])
  off_road = lambda x: np.abs(np.asarray(x)) >= 6.0  # noqa: E731  (the map's clip: grass)
  np.testing.assert_array_equal(off_road(lat_p)[~on_map], True)
  np.testing.assert_array_equal(off_road(lat)[~on_map], True)
  with pytest.raises(ValueError, match="cannot shrink"):
    track_lib.pad_road_field(road.field, size - 1)
