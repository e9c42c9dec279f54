# Two entry points: `make demo` runs the main job, `make test` the checks. Both create .venv/ when missing.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Line coverage of simulator, cpo_agent, services and dso_feed (service processes included) measured by
# `make test` when the floor was set; raise it when coverage rises.
COVERAGE_FLOOR := 90

.PHONY: demo test test-fast lint bench system-packages docs

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	@touch $(STAMP)

# Options for the launcher: make demo ARGS="--http-port 8001 --insecure" (python -m stack.launch --help).
demo: $(STAMP)
	$(BIN)/python -m stack.launch $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports

# Programs the suite runs beyond Python, as PROGRAM=DEBIAN_PACKAGE: chromium for the dashboard's browser test,
# node and npm for the OCPP interop test against ocpp-rpc (tests/stack/interop, installed by the test with npm ci),
# postgresql for the records tests on a real server (a throwaway cluster per test session, benchmarks/postgres.py).
DEBIAN_PACKAGES := chromium=chromium node=nodejs npm=npm pg_ctlcluster=postgresql

system-packages:
	@bash scripts/debian-packages.sh $(DEBIAN_PACKAGES)

# Every test (unit and process-level stack tests) under coverage, then the floor; three pytest-xdist workers on
# the development machine's two cores: a stack test spends most of its time waiting on a paced day or a restart,
# so a third worker fills the idle core time (each stack test starts its own router and services on free ports;
# the whole suite also passes on one core, `taskset -c 0`).
# The docs site into site/: the reference pages generated from the code (docs/reference/, not committed), then
# MkDocs in strict mode (a broken link, a missing page or a failed generator stops it).
docs: $(STAMP)
	$(BIN)/python -m stack.reference --out docs/reference
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet

test: system-packages lint docs
	$(BIN)/coverage erase
	$(BIN)/coverage run -m pytest -n 3 --durations=30
	$(BIN)/coverage combine --quiet
	@$(BIN)/coverage report > .coverage-report.txt
	@echo "coverage $$($(BIN)/coverage report --format=total)% (floor $(COVERAGE_FLOOR)%); per file: .coverage-report.txt"
	@$(BIN)/coverage report --format=total --fail-under=$(COVERAGE_FLOOR) > /dev/null

# The inner loop: unit tests only, no coverage, no processes, no training or oracle runs (under 90 s here).
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not stack and not slow"

bench: $(STAMP)
	$(BIN)/python -m benchmarks.power_flow --json docs/benchmarks/power_flow.json
	$(BIN)/python -m benchmarks.power_flow_fixed_iterations --json docs/benchmarks/power_flow_fixed_iterations.json
	$(BIN)/python -m benchmarks.env_step --batches 1 64 256 1024 --json docs/benchmarks/env_step.json
	$(BIN)/python -m benchmarks.stack_latency --json docs/benchmarks/stack_latency.json
	$(BIN)/python -m benchmarks.ocpp --json docs/benchmarks/ocpp.json
	$(BIN)/python -m benchmarks.records --json docs/benchmarks/records.json
	$(BIN)/python -m benchmarks.soak --days 7 --json docs/benchmarks/soak.json
	$(BIN)/python -m benchmarks.shield --json docs/benchmarks/shield.json
	$(BIN)/python -m benchmarks.sites --sites 1 5 20 50 --steps 64 --json docs/benchmarks/sites.json
	$(BIN)/python -m benchmarks.mesh --json docs/benchmarks/mesh.json
	$(BIN)/python -m benchmarks.openadr --json docs/benchmarks/openadr.json
