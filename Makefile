# thermodepth: `make repro` runs the pipeline, `make test` runs the test suite.
# Both bootstrap .venv from the pinned requirements.lock first (idempotent: reinstalls only when
# requirements.lock or pyproject.toml changed).
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The interpreter the project supports (pyproject.toml: requires-python >=3.11,<3.12).
PYTHON_VERSION := 3.11
# Where pip finds torch's CPU build (requirements.lock pins torch==2.13.0+cpu: PyPI serves no
# "+cpu" version, and its plain 2.13.0 Linux wheel pulls GBs of CUDA packages). Empty it
# (`make TORCH_INDEX=`) where pip's own configuration already provides the wheel. Only the torch
# install sees this index: every other pin comes from the default index (PyPI), so an unreachable
# PyTorch host costs one lookup of one project (pip's 5 retries, ~9 s), not one per pin.
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
TORCH_PIN := $(shell grep -m1 '^torch==' requirements.lock)
PIP := $(BIN)/python -m pip install --quiet --disable-pip-version-check

# dvc.yaml commands call `python`: make it the venv's.
export PATH := $(CURDIR)/$(BIN):$(PATH)
export MLFLOW_DISABLE_TELEMETRY := true
export DVC_NO_ANALYTICS := 1
export DO_NOT_TRACK := 1
export PYTHONDONTWRITEBYTECODE := 1
# Idle OpenMP threads sleep instead of spinning: spinning threads made PyTorch's default 2 threads
# 5-7x slower than 1 thread on a shared 2-core machine (benchmarks/bench_threads.py). No effect on
# results (training's thread count is train.threads in params.yaml).
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: venv repro test test-fast lint format bench docker-smoke clean-venv mlflow-ui

venv: $(STAMP)

$(STAMP): requirements.lock pyproject.toml
	@# first, before anything is installed: the interpreter (of an existing venv, else $(PYTHON))
	@py=$(BIN)/python; test -x "$$py" || py="$(PYTHON)"; \
	command -v "$$py" >/dev/null || { echo "error: thermodepth needs Python $(PYTHON_VERSION); $$py not found (use make PYTHON=python$(PYTHON_VERSION))" >&2; exit 1; }; \
	"$$py" -c 'import sys; v = "%d.%d" % sys.version_info[:2]; sys.exit(0 if v == "$(PYTHON_VERSION)" else f"error: thermodepth needs Python $(PYTHON_VERSION); {sys.executable} is {v} (use make PYTHON=python$(PYTHON_VERSION), or make clean-venv first)")'
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP) pip==26.3
	$(PIP) --no-deps $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX)) '$(TORCH_PIN)'
	$(PIP) -r requirements.lock
	$(PIP) --no-deps --no-build-isolation -e .
	@touch $@

# params.yaml is checked by our bounded loader first (one error line): DVC's own YAML parser has
# no bound on alias expansion, so an alias bomb in params.yaml would hang `dvc` itself.
repro: $(STAMP)
	@$(BIN)/python -c 'from thermodepth.params import load_params; from thermodepth.stage import run_stage; run_stage(lambda: load_params("params.yaml"))'
	$(BIN)/dvc repro

# The test files run on TEST_WORKERS pytest-xdist processes, each file whole on one worker (its
# module fixtures built once), the longest files first (tests/conftest.py LONGEST_FILES_FIRST).
# Measured on 2 cores: 15 min 22 s against 26 min 31 s in one process. TEST_WORKERS=0: one process.
TEST_WORKERS ?= 2
PYTEST_WORKERS := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q $(PYTEST_WORKERS)

# The edit-test loop: the unit tests, without the tests marked slow (pyproject.toml: end-to-end
# runs, training loops, real MLflow stores). `make test` (what CI runs) stays complete.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" $(PYTEST_WORKERS)

# mypy's files and settings: pyproject.toml [tool.mypy]
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

docker-smoke: $(STAMP)
	bash docker/smoke.sh

mlflow-ui: $(STAMP)
	$(BIN)/mlflow ui --backend-store-uri sqlite:///$(CURDIR)/mlflow.db

clean-venv:
	rm -rf $(VENV)
