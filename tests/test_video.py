"""eval/video.py: frames of an episode trace, written as a GIF and an MP4 and read back."""

import numpy as np
import pytest

from eval import video


def fake_trace(steps: int = 5, side: int = 8) -> dict:
  """An episode trace of ``steps`` steps on a circle of radius 30 m (no env)."""
  angle = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
  centre = 30.0 * np.stack([np.cos(angle), np.sin(angle)], -1)
  tangents = np.stack([-np.sin(angle), np.cos(angle)], -1)
  rng = np.random.default_rng(0)
  return {
    "image": rng.integers(0, 255, (steps, side, side, 3), dtype=np.uint8),
    "position": centre[:steps] + 0.3,
    "yaw": angle[:steps] + np.pi / 2,
    "speed": np.full(steps, 5.0),
    "lateral": np.full(steps, 0.3),
    "reward": np.arange(steps, dtype=np.float64),
    "centre": centre,
    "tangents": tangents,
    "lane_width": 4.0,
    "route_xy": centre[:20],
    "route": 0,
  }


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_render_and_write_read_back(tmp_path, suffix):
  import imageio.v3 as iio

  frames = video.render(fake_trace(steps=5), every=2)
  assert len(frames) == 3  # steps 0, 2, 4 (the last step always)
  width, height = video.SIZE
  assert all(f.shape == (height, width, 3) and f.dtype == np.uint8 for f in frames)
  assert not np.array_equal(frames[0], frames[-1])  # the car, the trail and the text move
  path = video.write(frames, tmp_path / f"drive{suffix}")
  back = iio.imread(path, index=None)
  assert back.shape[0] == len(frames) and back.shape[1:3] == (height, width)


def test_write_refuses_other_suffixes(tmp_path):
  with pytest.raises(ValueError, match=".gif or .mp4"):
    video.write([np.zeros((16, 16, 3), np.uint8)], tmp_path / "x.png")


@pytest.mark.slow
def test_episode_of_a_policy_on_a_held_out_route(tmp_path):
  """A few steps of a fixed policy on held-out route 1, camera rendered for the picture."""
  import jax.numpy as jnp

  from rsdrl.config import Config

  def make_policy(params, deterministic=True):
    return lambda obs, key: jnp.array([0.2, 0.0]) + 0 * obs[:2]

  make_policy.config = Config(obs="sensor", env_overrides=(("episode_length", 40),))
  trace = video.episode(make_policy, None, route=1, max_steps=4, image_size=16)
  assert trace["image"].shape == (4, 16, 16, 3) and trace["position"].shape == (4, 2)
  assert np.all(np.isfinite(trace["lateral"])) and trace["reward"][0] == 0.0
  path = video.write(video.render(trace, every=1), tmp_path / "route1.gif")
  assert path.stat().st_size > 0


@pytest.mark.parametrize(
  "argv, message",
  [
    (["--route", "25"], "--route must be a held-out route index in 0..24"),
    (["--every", "0"], "--every must be a positive"),
    (["--image-size", "0"], "--image-size must be in 1..256"),
    (["--seed-index", "-1"], "--seed-index must be >= 0"),
    ([], "no checkpoint under"),  # the run folder holds no checkpoint
  ],
)
def test_cli_refuses_bad_arguments_before_reading_a_run(tmp_path, capsys, argv, message):
  with pytest.raises(SystemExit) as exit_info:
    video.main(["--run", str(tmp_path / "run"), "--out", str(tmp_path / "v.gif"), *argv])
  assert exit_info.value.code == 2 and message in capsys.readouterr().err
  assert not (tmp_path / "v.gif").exists()
