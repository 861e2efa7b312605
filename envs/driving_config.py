"""CarTrack's settings (`Config`) and the names of its observation modes, sensor variants and
layout sets; `envs.load(name, config_overrides={...})` changes the settings by name."""

from __future__ import annotations

import dataclasses

import numpy as np

from envs import track as track_lib

SENSOR_SIZE = 16
OBS_MODES = ("fusion", "image", "sensor")
SENSOR_VARIANTS = ("lookahead", "route", "world")
LAYOUT_MODES = ("train", "eval", "val", "random")
MAX_IMAGE_SIDE = 256
MAX_TIMESTEP = 0.05  # [s] the largest physics step accepted: the car's contacts need small steps
_LOOKAHEAD = (5.0, 10.0, 15.0, 20.0)
# Seeds of "random" layouts start past the named sets.
_RANDOM_SEED_OFFSET = 2 * track_lib.EVAL_SEED_OFFSET


@dataclasses.dataclass(frozen=True)
class Config:
  """CarTrack settings; `envs.load(name, config_overrides={...})` changes them by name."""

  obs: str = "fusion"  # one of OBS_MODES
  sensor: str = "lookahead"  # one of SENSOR_VARIANTS (the module docstring lists their values)
  # Camera.
  image_height: int = 64
  image_width: int = 64
  fov_deg: float = 90.0  # horizontal
  camera_mount: tuple = (0.8, 0.0, 0.9)  # chassis frame [m]; the chassis origin is 0.45 m up
  camera_pitch_deg: float = 12.0
  max_depth: float = 50.0
  camera_depth: bool = True  # False: RGB only, (H, W, 3)
  camera_ground_with_mjx_ray: bool = (
    False  # cast the ground plane with mjx.ray (slower, same image)
  )
  camera_obstacles_with_mjx_ray: bool = False  # cast obstacles with mjx.ray (slower, same image)
  # Physics.
  timestep: float = 0.01  # physics step [s]
  substeps: int = 4  # physics steps per control step (control period 0.04 s)
  max_wheel_torque: float = 700.0  # per driven rear wheel [N m]
  aero_drag: float = 0.4  # F = -aero_drag |v| v [N s^2 / m^2]
  # Tracks and routes.
  layouts: str = "train"  # one of LAYOUT_MODES
  num_train_layouts: int = 64
  num_eval_layouts: int = 25  # held-out layouts; also the count of validation layouts ("val")
  num_waypoints: int = 256
  track_radius: float = 55.0  # mean radius of a loop [m]
  lane_width: float = 4.0  # [m]
  route_min: float = 80.0  # route length bounds [m]
  route_max: float = 150.0
  start_speed: float = 3.0  # [m/s], aligned with the lane
  num_obstacles: int = 0
  obstacle_size: float = 0.4  # half-size of an obstacle box [m]
  # Episode.
  episode_length: int = 1000  # control steps before truncation
  crash_reward: float = -200.0
  goal_reward: float = 100.0
  randomize_weather: bool = False

  def __post_init__(self):
    self.validate()  # an invalid config cannot exist

  def validate(self) -> None:
    for f in dataclasses.fields(self):  # NaN and inf pass range checks (nan <= 0 is False)
      value = getattr(self, f.name)
      values = value if isinstance(value, tuple) else (value,)
      if any(isinstance(v, str) for v in values) and f.type not in ("str", str):
        raise ValueError(
          f"{f.name} must be a {f.type}, got the string {value!r} (parse CLI strings first)"
        )
      if any(isinstance(v, float) and not np.isfinite(v) for v in values):
        raise ValueError(f"{f.name} must be a finite number, got {value!r}")
    if self.obs not in OBS_MODES:
      raise ValueError(f"obs={self.obs!r} is not valid; expected one of {OBS_MODES}")
    if self.sensor not in SENSOR_VARIANTS:
      raise ValueError(f"sensor={self.sensor!r} is not valid; expected one of {SENSOR_VARIANTS}")
    if not isinstance(self.camera_depth, bool):
      raise ValueError(f"camera_depth must be True or False, got {self.camera_depth!r}")
    if self.layouts not in LAYOUT_MODES:
      raise ValueError(f"layouts={self.layouts!r} is not valid; expected one of {LAYOUT_MODES}")
    positive_ints = (
      "image_height",
      "image_width",
      "substeps",
      "num_train_layouts",
      "num_eval_layouts",
      "num_waypoints",
      "episode_length",
    )
    for name in positive_ints:
      value = getattr(self, name)
      if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    positive = (
      "fov_deg",
      "max_depth",
      "timestep",
      "max_wheel_torque",
      "track_radius",
      "lane_width",
      "route_min",
      "route_max",
      "obstacle_size",
    )
    for name in positive:
      value = getattr(self, name)
      if not isinstance(value, (int, float)) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    if not isinstance(self.num_obstacles, int) or self.num_obstacles < 0:
      raise ValueError(f"num_obstacles must be an integer >= 0, got {self.num_obstacles!r}")
    if self.aero_drag < 0 or self.start_speed < 0:
      raise ValueError("aero_drag and start_speed must be >= 0")
    if self.timestep > MAX_TIMESTEP:
      raise ValueError(
        f"timestep={self.timestep} is too large: the physics step must be <= {MAX_TIMESTEP} s "
        "(larger steps make the car's contact dynamics unstable; the default is 0.01 s, and "
        "substeps sets the control period)"
      )
    if max(self.image_height, self.image_width) > MAX_IMAGE_SIDE:
      raise ValueError(
        f"image {self.image_height}x{self.image_width} is too large: each side must be "
        f"<= {MAX_IMAGE_SIDE} (every env casts H*W rays per step on the device; "
        "the default is 64x64)"
      )
    if self.route_min > self.route_max:
      raise ValueError(f"route_min ({self.route_min}) must be <= route_max ({self.route_max})")
    # The shortest loop at a radius R is about 5.3 R long; a route must stay well inside
    # one lap (progress is integrated step by step, so it is unambiguous below a lap).
    if self.route_max > 4.0 * self.track_radius:
      raise ValueError(
        f"route_max={self.route_max} m is too long for track_radius="
        f"{self.track_radius} m; keep it <= 4 x track_radius"
      )
    if not 0 < self.fov_deg < 170:
      raise ValueError(f"fov_deg must be in (0, 170), got {self.fov_deg}")
    if len(tuple(self.camera_mount)) != 3:
      raise ValueError(f"camera_mount must be 3 numbers (x, y, z), got {self.camera_mount!r}")
