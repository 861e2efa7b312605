"""Fixed-seed runs give the same metrics.jsonl as the committed reference (``tests/golden.py``)."""

import json

import numpy as np
import pytest

from tests import golden


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(golden.CASES))
def test_run_matches_golden(name, tmp_path):
  expected = [
    json.loads(line) for line in (golden.GOLDEN / f"{name}.jsonl").read_text().splitlines()
  ]
  got = golden.run_case(name, tmp_path)
  # The run's other outputs: its final checkpoint (at the last env step) and its perf record.
  run = tmp_path / name
  assert (run / "checkpoints" / str(expected[-1]["env_steps"])).is_dir()
  assert (run / "perf.json").is_file() and (run / "config.json").is_file()
  assert [r["env_steps"] for r in got] == [r["env_steps"] for r in expected]
  for g, e in zip(got, expected):
    assert sorted(g) == sorted(e), set(g) ^ set(e)
    for key, value in e.items():
      # Float32 sums of per-step increments may differ from running values in the last bits.
      np.testing.assert_allclose(g[key], value, rtol=2e-4, atol=1e-5, err_msg=f"{name}: {key}")
