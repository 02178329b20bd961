# Everything runs inside a local virtual environment made on first use, so a fresh
# machine needs nothing beforehand.  PRESET=cpu (default, minutes on a laptop-class
# CPU) or PRESET=gpu (the real-training sizes).  ARGS passes extra --field=value
# overrides to the command behind a target.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PRESET ?= cpu
RUN    ?= runs
ARGS   ?=
export MUJOCO_GL ?= egl
export XLA_PYTHON_CLIENT_PREALLOCATE ?= false

.PHONY: help install test lint video videos train-baseline train-rlhf collect label-sim label evaluate paper bench clean

help:
	@echo "make train-baseline   SAC on the hand-coded reward   (PRESET=cpu|gpu)"
	@echo "make train-rlhf       dataset -> labels -> reward model -> SAC -> eval"
	@echo "make paper            the whole study and its report"
	@echo "make test             the test suite (what CI runs)"
	@echo "make collect label-sim   the paper's two preference datasets (simulated raters)"
	@echo "make label ARGS=--dataset=datasets/pref50   the labelling page for people"
	@echo "make video | videos | evaluate ARGS=--run_dir=... | bench | lint"

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e ".[dev,web]"
	touch $@

install: $(VENV)/.installed

# Tests compile the same env programs many times over (and the study twice): the
# commands' compilation cache (tests/conftest.py; README, "The compilation cache")
# compiles each once, and a later run, in this checkout or another, skips them.
# Compilation is mostly single-threaded, so TEST_WORKERS processes (pytest-xdist, one
# test file each at a time, module fixtures shared within a file) keep the cores busy.
TEST_WORKERS ?= 2
test: $(VENV)/.installed
	bash tests/browser_deps.sh
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q --durations=15 -n $(TEST_WORKERS) --dist loadfile tests

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .

video: $(VENV)/.installed
	$(PY) -m mjx_stretch.video --out=$(RUN)/videos/scripted.mp4 $(ARGS)

train-baseline: $(VENV)/.installed
	$(PY) -m study.baseline --preset=$(PRESET) --run_root=$(RUN) $(ARGS)

# The paper's two dataset sizes: 100 trajectories / 50 pairs (100 preferences) and
# 1000 trajectories / 500 pairs (1000 preferences).
collect: $(VENV)/.installed
	$(PY) -m train.collect --preset=$(PRESET) --out=datasets/pref50 --n_trajectories=100 --seed=1 --skip_existing=true $(ARGS)
	$(PY) -m train.collect --preset=$(PRESET) --out=datasets/pref500 --n_trajectories=1000 --seed=0 --skip_existing=true $(ARGS)

label-sim: collect
	$(PY) -m train.label_sim --preset=$(PRESET) --dataset=datasets/pref50 --n_pairs=50 --skip_existing=true $(ARGS)
	$(PY) -m train.label_sim --preset=$(PRESET) --dataset=datasets/pref500 --n_pairs=500 --skip_existing=true $(ARGS)

videos: $(VENV)/.installed
	$(PY) -m train.videos --preset=$(PRESET) --dataset=datasets/pref50 $(ARGS)

label: $(VENV)/.installed
	$(PY) -m train.labelling $(ARGS)

train-rlhf: $(VENV)/.installed
	$(PY) -m study.rlhf --preset=$(PRESET) --run_root=$(RUN) $(ARGS)

evaluate: $(VENV)/.installed
	$(PY) -m eval.evaluate $(ARGS)

paper: $(VENV)/.installed
	$(PY) -m study.paper --preset=$(PRESET) --run_root=$(RUN) $(ARGS)

bench: $(VENV)/.installed
	$(PY) -m bench.env_throughput $(ARGS)

clean:
	rm -rf $(RUN) .pytest_cache .ruff_cache
