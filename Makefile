# jaxrace — every target builds .venv from pyproject.toml first if it is missing or stale.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PRESET ?= paper
ARGS ?=
# Test worker processes (pytest-xdist; one test file per worker at a time). 1 runs in this process.
TEST_WORKERS ?= 2
ifeq ($(TEST_WORKERS),1)
XDIST :=
else
XDIST := -n $(TEST_WORKERS) --dist loadfile
endif

.PHONY: help venv test test-slow lint format train eval bench tracks clean

help:
	@echo "make test       default test tier (minutes on 2 cores)"
	@echo "make test-slow  the slow tier (long closed loops, big generator sweeps)"
	@echo "make lint       ruff check + format check"
	@echo "make eval       closed-loop MPC duel benchmark on Thunderhill West -> results/eval/"
	@echo "make train      batched SAC training (PRESET=paper|quick) -> results/train/"
	@echo "make bench      speed and fidelity benchmarks -> results/bench/"
	@echo "make tracks     rebuild tracks/*.csv from ../shared/data (needs the raw data)"

# uv (pinned, from PyPI like everything else) installs what pyproject.toml lists: 21 s against pip's 97 s for
# a fresh .venv here, most of the difference pip's resolver and its byte-compiling of every installed module.
UV_VERSION := 0.13.15

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check uv==$(UV_VERSION)
	$(VENV)/bin/uv pip install --quiet --python $(PY) -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

# --durations: the slowest tests of each run, to keep the default tier inside its ~10 min on 2 cores.
test: $(STAMP)
	$(PY) -m pytest -q --durations=20 $(XDIST) $(ARGS)

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow --durations=20 $(XDIST) $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

train: $(STAMP)
	$(PY) -m train --preset $(PRESET) $(ARGS)

eval: $(STAMP)
	$(PY) -m eval $(ARGS)

bench: $(STAMP)
	$(PY) -m benchmarks $(ARGS)

tracks: $(STAMP)
	$(PY) -m tracks.convert_thunderhill
	$(PY) -m tracks.convert_tumftm

clean:
	rm -rf $(VENV) results build *.egg-info
