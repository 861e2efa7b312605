"""The Python API: README.md's snippet (``rsdrl.train`` then ``evaluate.heldout``) as it stands.

The snippet runs unchanged in a subprocess, except that ``rsdrl.train`` is given tiny sizes on
top of the keys the snippet passes, and the tracking sensor instead of the camera (the same code
path without the convs' compile, which is most of a fusion run's time on a CPU). The subprocess
inherits the suite's XLA flags (tests/conftest.py).
"""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from rsdrl import api
from rsdrl.config import Config

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
TINY = {
  "obs": "sensor",
  "num_envs": 2,
  "total_steps": 50,
  "steps_per_epoch": 25,
  "updates_per_step": 1,
  "batch_size": 16,
  "learning_starts": 20,
  "replay_capacity": 400,
  "hidden_sizes": [16, 16],
  "eval_every": 0,
  "checkpoint_every": 0,
  "progress": False,
  "env_overrides": {"episode_length": 40},
}
# Runs the snippet (stdin) with rsdrl.train given TINY (argv[1]); prints what the test checks.
RUNNER = """
import json, sys
import jax, numpy as np
import rsdrl
from rsdrl import api

tiny, records = json.loads(sys.argv[1]), []
rsdrl.train = lambda *args, **keys: api.train(
  *args, **{**keys, **tiny}, progress_fn=lambda steps, metrics: records.append(steps)
)
scope = {"__name__": "readme"}
exec(compile(sys.stdin.read(), "README.md", "exec"), scope)
policy = scope["make_policy"](scope["params"])
obs = np.zeros((16,), np.float32)
one, batch = policy(obs, jax.random.PRNGKey(0)), policy(obs[None].repeat(3, 0), jax.random.PRNGKey(0))
result = {
  "metrics": {k: v for k, v in scope["metrics"].items() if isinstance(v, (int, float))},
  "summary": {k: v for k, v in scope["summary"].items() if isinstance(v, (int, float))},
  "records": records,
  "shapes": [list(one.shape), list(batch.shape)],
  "same": bool(np.allclose(one, batch[0], atol=1e-6)),
}
print("RESULT " + json.dumps(result))
"""


def readme_snippet() -> str:
  """The README's one Python block that calls ``rsdrl.train``."""
  blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)
  found = [b for b in blocks if "rsdrl.train(" in b]
  assert len(found) == 1, f"expected one README block calling rsdrl.train, found {len(found)}"
  return found[0]


def test_readme_snippet_trains_and_scores():
  code = readme_snippet()
  assert len(code.strip().splitlines()) <= 10
  env = dict(os.environ)
  env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
  proc = subprocess.run(
    [sys.executable, "-c", RUNNER, json.dumps(TINY)],
    input=code,
    cwd=ROOT,
    env=env,
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "held-out RMSE" in proc.stdout  # the snippet's own print
  line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
  result = json.loads(line[len("RESULT ") :])
  metrics, summary = result["metrics"], result["summary"]
  assert metrics["env_steps"] == TINY["total_steps"] and result["records"][-1] == 50
  assert "loss/critic" in metrics and all(math.isfinite(v) for v in metrics.values()), metrics
  routes = int(re.search(r"routes=(\d+)", code).group(1))
  assert summary["routes"] == routes and summary["steps"] > 0
  assert math.isfinite(summary["rmse_mean"]) and summary["rmse_mean"] >= 0
  # The policy takes one observation or a batch, as make_policy's docstring says.
  assert result["shapes"] == [[2], [3, 2]] and result["same"]


def test_make_config_applies_protocol_keys_and_preset():
  config = api.make_config(protocol="paper", obs="sensor", seed=2, env_overrides={"x": 1})
  assert config.resolved and config.seed == 2 and config.learning_rate == 1e-4
  assert dict(config.env_overrides)["x"] == 1 and dict(config.env_overrides)["sensor"] == "route"
  assert api.make_config(Config(obs="image"), num_envs=8).num_envs == 8
  with pytest.raises(ValueError, match="unknown config key"):
    api.make_config(batchsize=3)
  with pytest.raises(ValueError, match="not both"):
    api.make_config(Config(), protocol="paper")


def test_train_refuses_an_env_of_another_obs_before_compiling():
  import envs

  env = envs.load("CarTrack", config_overrides={"obs": "sensor"})
  with pytest.raises(ValueError, match="the env given has obs='sensor'"):
    api.train(env=env, obs="fusion")
