# Two entry points: `make demo` runs the main job, `make test` the checks. Both create .venv/ when missing.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m services.launch

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python -m benchmarks.power_flow --json docs/benchmarks/power_flow.json
	$(BIN)/python -m benchmarks.power_flow_fixed_iterations --json docs/benchmarks/power_flow_fixed_iterations.json
	$(BIN)/python -m benchmarks.env_step --batches 1 64 256 1024 --json docs/benchmarks/env_step.json
