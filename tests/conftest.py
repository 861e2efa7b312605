"""Shared fixtures: tiny configs and the probe env (tests/probe_env.py)."""

import importlib.metadata
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# Many tests compile the same functions again (a run, its resume, the same env in another
# test): jax's persistent compilation cache, shared by the xdist workers and the subprocesses,
# compiles each once per CI run. Keyed by the computation and the jax version, so never stale.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", "/tmp/rsdrl-test-jax-cache")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# The suite's programs run a few steps each, so their compile time dominates: XLA compiles them
# without LLVM's optimisations and, where jaxlib still has the flag (XLA aborts on an unknown
# one, and later versions drop it), with its older CPU fusion code instead of the MLIR fusion
# emitters, which compile an MJX step faster (docs/perf_notes.md, "The test suite"). Both hold
# in every worker and subprocess, with the same results within the golden runs' tolerance; a
# user's XLA_FLAGS that set either win.
_SUITE_XLA_FLAGS = {"xla_backend_optimization_level": "0"}
if importlib.metadata.version("jaxlib").split(".")[:2] == ["0", "10"]:
  _SUITE_XLA_FLAGS["xla_cpu_use_fusion_emitters"] = "false"
for _name, _value in _SUITE_XLA_FLAGS.items():
  if _name not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{_name}={_value}".strip()

import jax  # noqa: E402  (after the cache settings, which jax reads on import)

import envs  # noqa: E402,F401  (first: its quiet mjx import, see envs/brax_compat.py)
from rsdrl.config import Config  # noqa: E402
from tests import probe_env  # noqa: E402

# Small but learnable settings for the probe env on 2 CPU cores.
TINY = dict(
  env="tests.probe_env:Probe",
  obs="sensor",
  total_steps=3200,
  num_envs=16,
  steps_per_epoch=50,
  updates_per_step=2,
  learning_starts=320,
  batch_size=64,
  replay_capacity=4000,
  hidden_sizes=(32, 32),
  block_channels=(4,),
  block_strides=(2,),
  learning_rate=1e-3,
  eval_every=0,
  eval_envs=8,
  eval_steps=12,
  progress=False,
  init_alpha=0.1,
)


@pytest.fixture
def tiny_config():
  """``tiny_config(**overrides) -> Config`` for the probe env."""
  return lambda **kw: Config(**{**TINY, **kw})


@pytest.fixture
def no_compile(monkeypatch):
  """Fails the test if anything reaches make_train (i.e. tracing / compiling)."""
  import rsdrl.loop

  def boom(*a, **k):
    raise AssertionError("make_train was reached")

  monkeypatch.setattr(rsdrl.loop, "make_train", boom)


@pytest.fixture
def probe():
  """``probe(obs) -> training-wrapped probe env``."""
  return lambda obs="sensor", **kw: probe_env.wrap_for_training(
    probe_env.load("Probe", {"obs": obs, **kw})
  )


# ---- CarTrack, compiled once per xdist worker (tests/test_env_*.py) ---------------------------
@pytest.fixture(scope="session")
def sensor_env():
  env = envs.load(
    "CarTrackObstacles", config_overrides={"obs": "sensor", "randomize_weather": False}
  )
  return env, jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="session")
def training_sensor_env():
  """The training-wrapped sensor env over a batch of 32: (env, reset(keys), step(state, a))."""
  env = envs.wrap_for_training(envs.load("CarTrackObstacles", config_overrides={"obs": "sensor"}))
  return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


@pytest.fixture(scope="session")
def fusion_env():
  env = envs.load(
    "CarTrackObstacles",
    config_overrides={
      "obs": "fusion",
      "image_height": 24,
      "image_width": 32,
      "randomize_weather": False,
    },
  )
  return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step)), jax.jit(env.render)


# ---- where the suite's time goes: RSDRL_COMPILE_LOG=DIR make test ---------------------------
# Each worker appends "test, event, function, seconds" for every trace, lowering and XLA
# compile of over 0.5 s to DIR/<pid>.tsv (jax.monitoring's duration events; a module or
# session fixture's compiles are named after the test that first needs it, or the one before).
if os.environ.get("RSDRL_COMPILE_LOG"):
  import jax.monitoring

  _compile_test = {"name": "(collection)"}
  os.makedirs(os.environ["RSDRL_COMPILE_LOG"], exist_ok=True)
  _compile_log = open(  # noqa: SIM115  (open for the whole session, line-buffered)
    os.path.join(os.environ["RSDRL_COMPILE_LOG"], f"{os.getpid()}.tsv"), "a", buffering=1
  )

  def _log_compile(event, seconds, **kw):
    if seconds > 0.5 and event.startswith("/jax/core/compile/"):
      name = event.rsplit("/", 1)[-1]
      _compile_log.write(f"{_compile_test['name']}\t{name}\t{kw.get('fun_name')}\t{seconds:.3f}\n")

  jax.monitoring.register_event_duration_secs_listener(_log_compile)

  @pytest.fixture(autouse=True)
  def _name_compiles(request):
    _compile_test["name"] = request.node.nodeid
    yield


# ---- scheduling over the xdist workers (`make test`: -n 2 --dist loadfile) --------------------
# Each file runs on one worker, so a module's or session's fixtures (an env compiled once, a
# rollout) are built once per file that needs them: tests that share a compiled program live in
# one file. Files go out longest first (their times in a cold-cache run, `--durations`), so
# that no long file is left to run alone at the end while the other worker idles.
LONGEST_FIRST = (
  "test_table.py",
  "test_brax.py",
  "test_golden.py",
  "test_train_cli.py",
  "test_learning.py",
  "test_api.py",
  "test_sharding.py",
  "test_bench.py",
  "test_env_camera.py",
  "test_env_dynamics.py",
  "test_networks.py",
  "test_agents.py",
  "test_video.py",
  "test_run_folder.py",
  "test_env_tracks.py",
  "test_camera.py",
  "test_replay.py",
)


def pytest_collection_modifyitems(config, items):
  rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
  items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file
