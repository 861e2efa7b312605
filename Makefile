# rsdrl: `make train` and `make test` install everything they need into .venv first.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
PYTHON ?= python3

ALGO ?= sac
# The paper's fusion agent where a GPU is present; the tracking sensor alone on a CPU, where
# conv updates are slow (OBS=fusion still works there).
HAS_GPU := $(shell nvidia-smi -L >/dev/null 2>&1 && echo 1)
OBS ?= $(if $(HAS_GPU),fusion,sensor)
ENV ?= CarTrack
SEED ?= 0
STEPS ?=
NUM_ENVS ?=
# Devices of the data mesh: all (every device of every host) or a count N (the first N).
DEVICES ?= all
RUN ?=
RESUME ?= 0
PROTOCOL ?=
OVERRIDES ?=
# Extra pip extras, e.g. EXTRAS=cuda on a GPU machine.
EXTRAS ?= $(if $(HAS_GPU),cuda)

.PHONY: help install train test test-fast format format-check eval video table bench-env bench bench-gpu bench-plots frames clean

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed 's/:.*## /\t/' | column -t -s $$'\t'

# uv resolves and installs in seconds where pip takes minutes; pip is the fallback.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q uv && VIRTUAL_ENV=$(abspath $(VENV)) $(VENV)/bin/uv pip install -q -e '$(SPEC)' \
	  || $(PY) -m pip install -q -e '$(SPEC)'
	touch $(STAMP)
comma := ,
SPEC = .[dev$(if $(EXTRAS),$(comma)$(EXTRAS))]

install: $(STAMP)  ## create .venv and install the project (EXTRAS=cuda for a GPU)

# `$(call option,VAR,--option,key)`: the option, except where VAR has its default here and
# OVERRIDES sets the same key (OVERRIDES="seed=1" is SEED=1). `given` also leaves it out on
# RESUME=1 (a resumed run keeps the algo, obs, env and seed of its checkpoint unless given).
default = $(filter file,$(origin $(1)))
option = $(if $(and $(call default,$(1)),$(filter $(3)=%,$(OVERRIDES))),,$(2) $($(1)))
given = $(if $(and $(call default,$(1)),$(filter 1,$(RESUME))),,$(call option,$(1),$(2),$(3)))
train: $(STAMP)  ## train an agent: ALGO=sac|ddpg OBS=fusion|image|sensor SEED STEPS NUM_ENVS DEVICES=all|N RUN RESUME=1 PROTOCOL=paper|cpu-quick ENV OVERRIDES="key=value ..."
	$(PY) -m train $(call given,ALGO,--algo,algo) $(call given,OBS,--obs,obs) \
	  $(call given,ENV,--env,env) $(call given,SEED,--seed,seed) $(call option,DEVICES,--devices,devices) \
	  $(if $(STEPS),--steps $(STEPS)) $(if $(NUM_ENVS),--num-envs $(NUM_ENVS)) \
	  $(if $(RUN),--run $(RUN)) $(if $(filter 1,$(RESUME)),--resume) $(if $(PROTOCOL),--protocol $(PROTOCOL)) \
	  $(foreach o,$(OVERRIDES),--set $(o))

test: $(STAMP) format-check  ## the whole test suite (slow cases included), as CI runs it
	$(PY) -m pytest -n 2 --dist loadfile -q tests

test-fast: $(STAMP)  ## the test suite without the slow cases
	$(PY) -m pytest -n 2 --dist loadfile -q -m "not slow" tests

format: $(STAMP)  ## apply the formatter (ruff format, settings in pyproject.toml)
	$(VENV)/bin/ruff format .

format-check: $(STAMP)  ## fail if any file is not formatted (CI runs this first)
	$(VENV)/bin/ruff format --check .

# Checked when make reads this file: before the install that the target depends on.
AGENTS ?=
ifneq ($(filter eval,$(MAKECMDGOALS)),)
ifeq ($(RUN)$(AGENTS),)
$(error make eval needs RUN=<run folder> or AGENTS=<kept-agents file>, e.g. RUN=runs/cpu-sac-sensor or AGENTS=docs/results/table1/agents/sac-fusion.s2.msgpack)
endif
endif
ifneq ($(filter video,$(MAKECMDGOALS)),)
ifeq ($(RUN),)
$(error make video needs RUN=<run folder>, e.g. RUN=runs/cpu-sac-sensor)
endif
endif
eval: $(STAMP)  ## evaluate on the held-out routes: RUN=runs/... or AGENTS=docs/results/table1/agents/<part>.msgpack
	$(PY) -m eval $(if $(RUN),--run $(RUN)) $(if $(AGENTS),--agents $(AGENTS))

AGENT ?= final
ROUTE ?= 0
video: $(STAMP)  ## a GIF and an MP4 of a run driving a held-out route -> docs/video/: RUN=runs/... AGENT=final|val_best ROUTE=0
	$(PY) -m eval.video --run $(RUN) --agent $(AGENT) --route $(ROUTE)

# make table: the parts of Table I still to do (a part whose JSON exists is skipped), then the
# report. PART=name (repeatable via spaces) picks parts or rows; TIME_LIMIT=seconds bounds the
# command, SCORE_RESERVE=seconds of it left to each part's scoring; SMALL=1 is the tiny CPU
# protocol, written to a temp dir (or TABLE_OUT);
# SEEDS_PER_PART=1 trains an image or fusion row one seed per part (default: its three seeds
# side by side in one part); NO_EXTRA=1 runs the six main rows only.
PART ?=
TIME_LIMIT ?=
SCORE_RESERVE ?=
SEEDS_PER_PART ?=
SMALL ?= 0
NO_EXTRA ?= 0
TABLE_OUT ?=
table: $(STAMP)  ## Table I under the paper protocol, in parts -> docs/results/table1/: PART=... TIME_LIMIT=s SCORE_RESERVE=s SEEDS_PER_PART=n NO_EXTRA=1 SMALL=1 TABLE_OUT=dir
	$(PY) -m eval.table $(if $(filter 1,$(SMALL)),--small) $(if $(TABLE_OUT),--out $(TABLE_OUT)) \
	  $(foreach p,$(PART),--part $(p)) $(if $(TIME_LIMIT),--time-limit $(TIME_LIMIT)) \
	  $(if $(SCORE_RESERVE),--score-reserve $(SCORE_RESERVE)) \
	  $(if $(SEEDS_PER_PART),--seeds-per-part $(SEEDS_PER_PART)) $(if $(filter 1,$(NO_EXTRA)),--no-extra)

bench-env: $(STAMP)  ## env steps/s (physics, sensor, fusion) at several batch sizes -> docs/results/bench_env_<backend>.json
	$(PY) -m eval.bench.env

bench: $(STAMP)  ## learner grad steps/s per variant and batch, full loop, memory -> docs/results/bench_<backend>.json (BENCH_ARGS="--tiny ...")
	$(PY) -m eval.bench $(BENCH_ARGS)

bench-gpu: $(STAMP)  ## the pending GPU parts of the learner / env measurements, each one JSON -> docs/results/ (PART=name TIME_LIMIT=s)
	$(PY) -m eval.bench.plan $(if $(TIME_LIMIT),--time-limit $(TIME_LIMIT)) $(foreach p,$(PART),--part $(p))

bench-plots: $(STAMP)  ## throughput against envs and batch size, from the committed bench JSONs -> docs/results/bench_*_scaling.png
	$(PY) -m eval.bench.plots

frames: $(STAMP)  ## write camera frames to docs/frames/*.png
	$(PY) -m eval.frames

clean:  ## remove the virtual environment
	rm -rf $(VENV)
