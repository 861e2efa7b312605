"""eval/frames.py: bad arguments refused before any env step is compiled or a folder made."""

import pytest

from eval import frames


@pytest.mark.parametrize(
  "argv, message",
  [
    (["--routes", "0"], "--routes must be a positive number"),
    (["--routes", "26"], "--routes must be at most 25"),
    (["--steps", "-1"], "--steps must be control steps >= 0"),
    (["--size", "0"], "image_height must be a positive integer"),
    (["--env", "Bogus"], "valid names: CarTrack, CarTrackObstacles"),
  ],
)
def test_cli_refuses_bad_arguments_before_writing(tmp_path, capsys, argv, message):
  out = tmp_path / "frames"
  with pytest.raises(SystemExit) as exit_info:
    frames.main(["--out", str(out), *argv])
  assert exit_info.value.code == 2 and message in capsys.readouterr().err
  assert not out.exists()
