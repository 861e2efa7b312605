"""Table I's protocol: the rows (algo x obs, and extra rows), their parts (groups of seeds), each
part's training config, and the guard that refuses to mix parts run under other settings."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import envs  # first: its quiet mjx import (envs/brax_compat.py)
from eval import provenance
from rsdrl import presets
from rsdrl.config import ALGOS, FIELDS, Config

RESULTS = provenance.RESULTS / "table1"

# The protocol every Table I row uses. `config`: rsdrl Config keys (the same for all rows);
# `env`: env config keys (training; evaluation adds the held-out layouts and default weather).
PAPER_PROTOCOL = {
  "name": "paper",
  "env_name": "CarTrack",
  # Budget: finished episodes per seed, counted over all of that seed's envs (the paper's 5000).
  "episodes": 5000,
  # The step cap is 10 x episodes x this, far above the expected length, so that the episode
  # budget stops the run (learned agents drive 350-550 steps per episode).
  "steps_per_episode": 400,
  "seeds": (0, 1, 2),
  # Seeds trained side by side (vmapped) in one part, per obs: one program, one env loop and
  # one scoring for the three (docs/perf_notes.md, "The main table's rows as 3-seed parts").
  # `--seeds-per-part 1` trains the image and fusion rows one seed per part, with a third of
  # the replay memory.
  "seeds_per_part": {"sensor": 3, "image": 3, "fusion": 3},
  # A part starts only with at least this many seconds of `--time-limit` left: one started with
  # less only ends incomplete (a part cannot resume).
  "min_part_s": 420,
  # The protocol's training and env keys live in rsdrl/presets.py (`--protocol paper`).
  "config": {
    **presets.PROTOCOLS["paper"]["config"],
    # A diagnostic curve only, never a checkpoint choice (the final agent is scored): the
    # deterministic policy on 32 new episodes of the 25 held-out layouts every 20 epochs, logged
    # as eval/lateral_rmse. Its own key stream: training is the same without it.
    "eval_every": 20,
    "eval_envs": 32,
    # An extra reading, not the protocol's score: every 20 epochs and at the end of a run that
    # reaches its budget (not at a time-limit stop) the deterministic policy drives 32 fixed
    # episodes of the 25 validation layouts (disjoint from training and held-out), and each seed
    # keeps the agent of its lowest validation RMSE among the validations where every episode
    # reached its goal. The part also scores that agent (`val_best` in the part's JSON).
    "val_every": 20,
    "val_envs": 32,
    "checkpoint_every": 0,
    "progress": False,
  },
  # The protocol's env keys (32x32 RGB, the route sensor, ...) and per-obs keys live there too.
  "env": dict(presets.PROTOCOLS["paper"]["env"]),
  # Per obs, plus the convs of the image rows as matrix products (``conv_impl="rows"``): the
  # same convolution as lax's, faster on a GPU at these sizes, at one seed and vmapped over
  # seeds (docs/perf_notes.md, "Rows convs").
  "obs_config": {
    obs: {**keys, "conv_impl": "rows"}
    for obs, keys in presets.PROTOCOLS["paper"]["obs_config"].items()
  },
  "eval": {"routes": 25, "max_steps": None},
}

# The tiny CPU variant (tests, `make table SMALL=1`): probe-size budget, 16x16 images.
SMALL_PROTOCOL = {
  **PAPER_PROTOCOL,
  "name": "small",
  "min_part_s": 60,
  "episodes": 2,
  "steps_per_episode": 25,
  "seeds": (0, 1),
  "seeds_per_part": {"sensor": 2, "image": 2, "fusion": 2},
  "config": {
    **PAPER_PROTOCOL["config"],
    "num_envs": 2,
    "total_steps": 100,
    "updates_per_step": 1,
    "batch_size": 16,
    "steps_per_epoch": 25,
    "learning_starts": 20,
    "replay_capacity": 400,
    "hidden_sizes": (16, 16),
    "block_channels": (4,),
    "block_strides": (2,),
    "image_features": 8,
    # The held-out curve and the validations of the paper protocol, small: every epoch, 2
    # episodes per seed each, in one rollout as there (``rsdrl.evaluations``).
    "eval_every": 1,
    "eval_envs": 2,
    "eval_steps": 50,
    "val_every": 1,
    "val_envs": 2,
  },
  "env": {**PAPER_PROTOCOL["env"], "image_height": 16, "image_width": 16, "episode_length": 50},
  "eval": {"routes": 4, "max_steps": 40},
}

PROTOCOLS = {"paper": PAPER_PROTOCOL, "small": SMALL_PROTOCOL}

# The paper's Table I: mean, min, max, std [m].
PAPER_TABLE = {
  "sac-fusion": (0.039, 0.006, 0.079, 0.011),
  "sac-image": (0.591, 0.189, 1.073, 0.141),
  "sac-sensor": (0.526, 0.175, 0.919, 0.12),
  "ddpg-fusion": (0.119, 0.08, 0.158, 0.012),
  "ddpg-image": (0.752, 0.24, 1.379, 0.173),
  "ddpg-sensor": (0.678, 0.318, 1.055, 0.135),
}


@dataclasses.dataclass(frozen=True)
class Row:
  """One line of the table: an algo, an obs and env keys on top of the protocol's."""

  algo: str
  obs: str
  env: tuple = ()  # extra env (key, value) pairs
  note: str = ""
  config: tuple = ()  # extra training-config (key, value) pairs (diagnostic rows)

  @property
  def name(self) -> str:
    extra = "".join(f"-{v}" if k == "sensor" else f"-{k}{v}" for k, v in self.env)
    extra += "".join(f"-{k}{v}" for k, v in self.config)
    return f"{self.algo}-{self.obs}{extra}".replace("camera_depthTrue", "rgbd")

  @property
  def label(self) -> str:
    kind = {"fusion": "Fusion-based", "image": "Image-based", "sensor": "Sensor-based"}[self.obs]
    return f"{self.algo.upper()} {kind}" + (f" ({self.note})" if self.note else "")


MAIN_ROWS = tuple(Row(a, o) for a in ALGOS for o in envs.OBS_MODES)
EXTRA_ROWS = (
  Row("sac", "sensor", (("sensor", "world"),), "world-frame sensor"),
  Row("ddpg", "sensor", (("sensor", "world"),), "world-frame sensor"),
  Row("sac", "sensor", (("sensor", "lookahead"),), "look-ahead sensor"),
  Row("sac", "fusion", (("camera_depth", True),), "RGB-D camera"),
  # Diagnostic rows: a new procedural layout every training episode instead of the 64 training
  # layouts (the held-out scoring is the same), to tell whether a row's held-out error comes
  # from fitting the training layouts.
  Row("sac", "fusion", (("layouts", "random"),), "a new training layout every episode"),
  Row("sac", "sensor", (("layouts", "random"),), "a new training layout every episode"),
  # Diagnostic row: the discount's horizon against the reward's pay for speed
  # (eval/table/speed_trade.py): does a longer horizon train a slower, more accurate agent?
  Row("sac", "sensor", note="discount 0.999", config=(("discount", 0.999),)),
  Row("sac", "fusion", note="discount 0.999", config=(("discount", 0.999),)),
  # Obstacles on every route, in training and scoring: the reward has a collision term, and
  # only the camera sees an obstacle.
  Row("sac", "sensor", (("num_obstacles", 3),), "3 obstacles per route"),
  Row("sac", "fusion", (("num_obstacles", 3),), "3 obstacles per route"),
)


@dataclasses.dataclass(frozen=True)
class Part:
  row: Row
  seeds: tuple

  @property
  def name(self) -> str:
    s = self.seeds
    return f"{self.row.name}.s{s[0]}" + (f"-{s[-1]}" if len(s) > 1 else "")


def parts(protocol: dict, extra: bool = True) -> list[Part]:
  """Every part of the protocol, main rows first."""
  out = []
  for row in MAIN_ROWS + (EXTRA_ROWS if extra else ()):
    k = protocol["seeds_per_part"][row.obs]
    seeds = tuple(protocol["seeds"])
    out += [Part(row, seeds[i : i + k]) for i in range(0, len(seeds), k)]
  return out


def with_seeds_per_part(protocol: dict, n: int) -> dict:
  """The protocol with ``n`` seeds trained side by side (vmapped) in each image and fusion part,
  each seed's training as before; such a part is named by its seeds (``sac-fusion.s0-2``)."""
  seeds = len(protocol["seeds"])
  if not 1 <= n <= seeds:
    raise ValueError(f"seeds per part must be 1 to {seeds} (the protocol's seeds), got {n}")
  per_part = {**protocol["seeds_per_part"], "image": n, "fusion": n}
  return {**protocol, "seeds_per_part": per_part}


def part_named(protocol: dict, name: str) -> Part | None:
  """The part ``name`` names, of any run of the protocol's seeds (parts run with another number
  of seeds per part count as well); None if it names none."""
  row_name, _, seeds = name.rpartition(".s")
  rows = {r.name: r for r in MAIN_ROWS + EXTRA_ROWS}
  first, _, last = seeds.partition("-")
  if row_name not in rows or not first.isdigit() or not (last or first).isdigit():
    return None
  seeds = tuple(range(int(first), int(last or first) + 1))
  if not seeds:
    return None
  part = Part(rows[row_name], seeds)
  if part.name != name or not set(part.seeds) <= set(protocol["seeds"]):
    return None
  return part


def overlapping(protocol: dict, done: dict[str, dict], part: Part) -> list[str]:
  """The done parts of ``part``'s row that share a seed with it (other than itself)."""
  out = []
  for name in done:
    other = part_named(protocol, name)
    if other and name != part.name and other.row == part.row and set(other.seeds) & set(part.seeds):
      out.append(name)
  return out


def make_config(protocol: dict, part: Part) -> Config:
  """The part's resolved training config; its budget is the protocol's episodes per seed."""
  env = {**protocol["env"], **dict(part.row.env)}
  keys = {
    **protocol["config"],
    **protocol.get("obs_config", {}).get(part.row.obs, {}),
    **dict(part.row.config),
    "total_episodes": protocol["episodes"],
    # A cap far above the expected length, so the episode budget is what stops the run.
    "total_steps": 10 * protocol["episodes"] * protocol["steps_per_episode"],
  }
  config = Config(
    algo=part.row.algo,
    obs=part.row.obs,
    env=protocol["env_name"],
    seed=part.seeds[0],
    num_seeds=len(part.seeds),
    env_overrides=tuple(sorted(env.items())),
    **{k: v for k, v in keys.items() if k in FIELDS},
  )
  return presets.resolve(config)


def load_parts(out: Path) -> dict[str, dict]:
  """{part name: payload} of the done parts under ``out/parts``; ValueError on a foreign file."""
  folder = out / "parts"
  if not folder.is_dir():
    return {}
  done = {}
  for p in sorted(folder.glob("*.json")):
    try:
      payload = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as e:
      raise ValueError(f"{p}: not a part JSON ({e}); move it out of {folder}") from None
    keys = set(payload) if isinstance(payload, dict) else set()
    missing = sorted({"part", "row", "config", "complete"} - keys)
    if missing:
      raise ValueError(
        f"{p}: not a part JSON (lacks {', '.join(missing)}); move it out of {folder}"
      )
    done[p.stem] = payload
  return done


# Config keys that say how a part was run or logged, not what it trained (``conv_impl``: the
# same convolution computed another way).
RUNTIME_KEYS = frozenset(
  {"progress", "log_every", "checkpoint_every", "checkpoint_buffer", "eval_every", "devices"}
  | {"conv_impl"}
  | {"eval_envs", "eval_steps", "val_every", "val_envs"}
)


def stale_keys(protocol: dict, payload: dict) -> dict[str, tuple]:
  """{key: (stored, now)} for each training setting where a done part differs from what the
  protocol would run today (a protocol change since the part ran). Keys only one side has are
  not compared (a field added to Config since)."""
  part = part_named(protocol, payload["part"])
  if part is None:
    return {"part": (payload["part"], None)}
  config = make_config(protocol, part)
  now = json.loads(json.dumps(config.to_dict()))
  then = payload["config"]
  return {
    k: (then[k], now[k])
    for k in sorted(now.keys() & then.keys())
    if k not in RUNTIME_KEYS and then[k] != now[k]
  }


def check_not_stale(protocol: dict, out: Path, done: dict[str, dict]) -> None:
  """Refuses a table that would mix protocols or count a seed twice: raises, naming each part
  run under other settings (or sharing a seed with another), before anything is trained or
  written."""
  stale = {name: stale_keys(protocol, p) for name, p in done.items()}
  stale = {name: keys for name, keys in stale.items() if keys}
  if stale:
    lines = [
      f"  {out / 'parts' / name}.json: "
      + ", ".join(f"{k} {a!r} (protocol now {b!r})" for k, (a, b) in keys.items())
      for name, keys in stale.items()
    ]
    raise ValueError(
      f"{len(stale)} done part(s) ran under other settings than the {protocol['name']!r} "
      "protocol has now, and the table would mix them:\n"
      + "\n".join(lines)
      + f"\nMove them out of {out}/parts (e.g. to a folder of their own, as "
      "docs/results/table1_u8/), or pass --out to build the table elsewhere."
    )
  twice = {n: overlapping(protocol, done, part_named(protocol, n)) for n in sorted(done)}
  twice = {n: others for n, others in twice.items() if others}
  if twice:
    raise ValueError(
      "done parts share seeds, and the table would count them twice: "
      + "; ".join(f"{n} and {', '.join(o)}" for n, o in twice.items())
      + f". Move one of each pair out of {out}/parts."
    )
