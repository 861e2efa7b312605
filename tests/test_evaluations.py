"""The periodic evaluation and validation in one rollout (``rsdrl.evaluations``): the same
values as each in its own program, when they share one, and the loop's use of it."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Wrapper

from rsdrl import evaluations as evaluations_lib
from rsdrl import loop
from rsdrl.config import Config
from rsdrl.evaluations import share_one_rollout
from rsdrl.trainer import make_train
from rsdrl.val_best import read_val_best
from tests import probe_env


@dataclasses.dataclass(frozen=True)
class BankConfig:
  layouts: str
  episode_length: int = 10


class BankedProbe(probe_env.ProbeEnv):
  """The probe whose targets come from a bank of ``layouts``, one drawn per reset; like
  ``CarTrack``, ``on_routes(data)`` drives it on the bank ``data`` and ``banks_data`` stacks
  banks."""

  def __init__(self, layouts: str, size: int = 5, auto_reset: bool = True):
    super().__init__("sensor", auto_reset=auto_reset)
    self.config = BankConfig(layouts)
    offset = {"train": 0, "eval": 1, "val": 2}[layouts]
    self.bank = jax.random.uniform(jax.random.PRNGKey(offset), (size, 2), minval=-0.9, maxval=0.9)

  @property
  def num_layouts(self) -> int:
    return self.bank.shape[0]

  def _fresh(self, key):
    kp, kg = jax.random.split(key)
    point = jax.random.uniform(kp, (2,), minval=-0.9, maxval=0.9)
    return point, self.bank[jax.random.randint(kg, (), 0, self.num_layouts)]

  def on_routes(self, data):
    env = BankedProbe.__new__(BankedProbe)
    env.__dict__.update(self.__dict__, bank=data)
    return env

  def banks_data(self, *others):
    return jnp.stack([e.bank for e in (self, *others)])


class Passthrough(Wrapper):
  """A wrapper that changes nothing: the rollout must keep it around the banks' env."""


SPLITS = ("eval/", "val/", "seeds/eval/", "seeds/val/")  # the records' evaluation keys
CONFIG = Config(
  env="tests.probe_env:Probe",
  obs="sensor",
  num_seeds=2,
  num_envs=4,
  steps_per_epoch=10,
  chunk_steps=5,
  learning_starts=20,
  batch_size=8,
  replay_capacity=200,
  hidden_sizes=(8,),
  total_steps=120,
  eval_every=1,
  val_every=1,
  eval_envs=6,
  val_envs=6,
  eval_steps=12,
  checkpoint_every=0,
  progress=False,
)


def test_one_rollout_gives_each_programs_values():
  train, held_out, val = (Passthrough(BankedProbe(s)) for s in ("train", "eval", "val"))
  trainer = make_train(CONFIG, train, held_out, val_env=val)
  assert trainer.evaluations is not None
  state = trainer.init(jax.random.PRNGKey(0))
  key = jax.random.PRNGKey(7)
  evaluated, validated = jax.device_get(trainer.evaluations(state, key))
  for got, want in [
    (evaluated, trainer.evaluate(state, key)),
    (validated, trainer.validate(state)),
  ]:
    assert sorted(got) == sorted(want)
    for k in want:
      assert np.shape(got[k]) == (CONFIG.num_seeds,), k
      np.testing.assert_allclose(got[k], jax.device_get(want[k]), rtol=1e-6, atol=1e-7, err_msg=k)
  # Seeds and banks drive episodes of their own: the halves and the seeds differ.
  assert evaluated["eval/episode_return"][0] != validated["val/episode_return"][0]
  assert evaluated["eval/episode_return"][0] != evaluated["eval/episode_return"][1]


def test_which_evaluations_share_a_rollout():
  held_out, val = BankedProbe("eval"), BankedProbe("val")
  assert share_one_rollout(CONFIG, held_out, val)
  assert share_one_rollout(CONFIG, Passthrough(held_out), Passthrough(val))
  for config, a, b in [
    (CONFIG, held_out, None),  # no validation
    (CONFIG.replace(val_every=2), held_out, val),  # due at other epochs
    (CONFIG.replace(val_envs=4), held_out, val),  # other episode counts
    (CONFIG, Passthrough(held_out), val),  # other wrappers
    (CONFIG, held_out, BankedProbe("val", size=4)),  # banks of other sizes
    (CONFIG, probe_env.ProbeEnv("sensor"), probe_env.ProbeEnv("sensor")),  # no banks
  ]:
    assert not share_one_rollout(config, a, b)
  other = BankedProbe("val")
  other.config = BankConfig("val", episode_length=20)  # another env, not only other layouts
  assert not share_one_rollout(CONFIG, held_out, other)
  wrapped = Passthrough(val)
  wrapped.action_repeat = 2  # a wrapper's own setting differs
  assert not share_one_rollout(CONFIG, Passthrough(held_out), wrapped)


def test_loop_runs_both_in_one_program_with_the_same_records(tmp_path, monkeypatch):
  """Three epochs, both due every second: epoch 2 reads both halves of the shared program,
  epoch 3 (the last, which always validates) its validation alone; the records and the
  validation-best choice are those of the two programs apart."""
  config = CONFIG.replace(val_every=2, eval_every=2)

  def run(name):
    train, held_out, val = (BankedProbe(s) for s in ("train", "eval", "val"))
    run_dir = tmp_path / name
    loop.run(config, train, run_dir, eval_env=held_out, val_env=val, compile_ahead=True, log=str)
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    records = [{k: v for k, v in json.loads(x).items() if k.startswith(SPLITS)} for x in lines]
    return records, json.loads((run_dir / "perf.json").read_text()), read_val_best(run_dir)[0]

  shared, perf, chosen = run("shared")
  assert [("eval/episode_return" in r, "val/episode_return" in r) for r in shared] == [
    (False, False),
    (True, True),
    (False, True),
  ]
  assert set(perf["compiled_ahead"]["seconds"]) == {"evaluations"}
  between = perf["between_chunks_s"]
  assert {"evaluate_and_validate", "val_best"} <= set(between)
  assert not {"evaluate", "validate"} & set(between)
  # One call in each of the epochs where one fell due, none in the first.
  assert perf["between_chunks_calls"]["evaluate_and_validate"] == 2
  monkeypatch.setattr(evaluations_lib, "share_one_rollout", lambda *args: False)
  apart, perf, chosen_apart = run("apart")
  assert set(perf["compiled_ahead"]["seconds"]) == {"evaluate", "validate"}
  assert perf["between_chunks_calls"]["evaluate"] == 1
  assert perf["between_chunks_calls"]["validate"] == 2
  assert len(apart) == len(shared)
  for got, want in zip(shared, apart):
    assert sorted(got) == sorted(want)
    for k in want:
      np.testing.assert_allclose(got[k], want[k], rtol=1e-6, atol=1e-7, err_msg=k)
  assert chosen["chosen_at_env_steps"] == chosen_apart["chosen_at_env_steps"]
  for got, want in zip(chosen["val_lateral_rmse"], chosen_apart["val_lateral_rmse"]):
    assert got == want or abs(got - want) <= 1e-6 * abs(want)  # None where none was chosen


def test_cartrack_banks_as_data_reset_as_each_env():
  """``CarTrack.banks_data``: each bank as data (the held-out one with its road map grown to the
  validation one's size) resets to the same layouts, images and sensors as its own env."""
  import envs

  overrides = {"obs": "fusion", "image_height": 16, "image_width": 16}
  held_out = envs.make("CarTrack", overrides, held_out=True, wrap=False)
  val = envs.make("CarTrack", overrides, validation=True, wrap=False)
  banks = held_out.banks_data(val)
  assert banks[1][0].shape[:2] == (2, held_out.num_layouts)  # road fields of one size
  keys = jax.random.split(jax.random.PRNGKey(3), 4)

  @jax.jit
  def resets(banks):
    out = []
    for i, env in enumerate((held_out, val)):
      bank = held_out.on_routes(jax.tree.map(lambda x, i=i: x[i], banks))
      out.append((jax.vmap(env.reset)(keys), jax.vmap(bank.reset)(keys)))
    return out

  for own, as_data in jax.device_get(resets(banks)):
    np.testing.assert_array_equal(as_data.info["layout"], own.info["layout"])
    np.testing.assert_array_equal(as_data.obs["image"], own.obs["image"])
    np.testing.assert_array_equal(as_data.obs["sensor"], own.obs["sensor"])
