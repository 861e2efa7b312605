"""The env registry, config errors and envs.make (brax wrappers: the PPO test; CarTrack under jit
and vmap: test_env_dynamics.py, which compiles the same batched step)."""

import pytest

import envs
import dataclasses

from tests.env_helpers import _on_route, _with_pose, _yaw  # noqa: F401


# ---- registry and errors --------------------------------------------------------------------
def test_registry_and_default_configs():
  assert set(envs.names()) == {"CarTrack", "CarTrackObstacles"}
  assert envs.default_config("CarTrack").num_obstacles == 0
  assert envs.default_config("CarTrackObstacles").num_obstacles > 0
  assert dataclasses.asdict(envs.default_config())["image_height"] == 64


@pytest.mark.parametrize(
  "name,overrides,match",
  [
    ("NoSuchEnv", {}, "valid names: CarTrack, CarTrackObstacles"),
    ("CarTrack", {"bogus_key": 1}, "unknown env config key.*valid keys"),
    ("CarTrack", {"obs": "lidar"}, "expected one of \\('fusion', 'image', 'sensor'\\)"),
    ("CarTrack", {"image_height": 0}, "image_height must be a positive integer"),
    ("CarTrack", {"image_width": -4}, "image_width must be a positive integer"),
    ("CarTrack", {"image_height": 4096}, "too large"),
    ("CarTrack", {"layouts": "test"}, "expected one of \\('train', 'eval', 'val', 'random'\\)"),
    ("CarTrack", {"lane_width": 0.0}, "lane_width must be a positive number"),
    ("CarTrack", {"timestep": 0.5}, "timestep=0.5 is too large"),
    ("CarTrack", {"episode_length": "ten"}, "episode_length must be a int, got the string 'ten'"),
    ("CarTrack", {"lane_width": float("nan")}, "lane_width must be a finite number"),
  ],
)
def test_bad_names_and_values_fail_fast_with_valid_choices(name, overrides, match):
  with pytest.raises(ValueError, match=match):
    envs.load(name, config_overrides=overrides)


def test_make_builds_training_and_held_out_variants_of_any_spec():
  held_out = envs.make("CarTrack", {"obs": "sensor", "num_obstacles": 2}, held_out=True)
  assert (
    held_out.unwrapped.config.layouts == "eval" and not held_out.unwrapped.config.randomize_weather
  )
  assert held_out.unwrapped.config.num_obstacles == 2  # the run's own env settings are kept
  val = envs.make("CarTrack", {"obs": "sensor", "randomize_weather": True}, validation=True)
  assert val.unwrapped.config.layouts == "val" and not val.unwrapped.config.randomize_weather
  with pytest.raises(ValueError, match="either the held-out variant or the validation one"):
    envs.make("CarTrack", {"obs": "sensor"}, held_out=True, validation=True)
  assert envs.make("CarTrack", {"obs": "sensor"}).unwrapped.config.layouts == "train"
  assert type(envs.make("CarTrack", {"obs": "sensor"}, wrap=False)) is envs.CarTrack
  probe = envs.make("tests.probe_env:Probe", {"obs": "sensor"}, held_out=True)  # no such variant
  assert probe.unwrapped.obs_mode == "sensor"
  with pytest.raises(ValueError, match="cannot import env module 'no_such_module'"):
    envs.make("no_such_module:X")
  with pytest.raises(ValueError, match="unknown env 'Nope'; valid names: CarTrack"):
    envs.make("Nope")
