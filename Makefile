# MIND-CAVs: `make demo` installs everything into .venv and runs a scenario; `make test` runs the tests.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PACKAGES := -e ./proto -e ./services/sim-conductor -e ./services/vehicle-agent -e ./services/mec-arbiter -e ./services/cloud-audit -e ./services/rerun-bridge -e '.[test]'

SCENARIO ?= S2
MODE ?= mind
RUNS ?= 1
SEED ?= 0
OUT ?= runs/demo

.PHONY: install demo test compose-test bench lock clean

install: $(STAMP)

$(STAMP): constraints.txt pyproject.toml proto/pyproject.toml services/*/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt $(PACKAGES)
	touch $(STAMP)

demo: install
	$(BIN)/mindcavs run --scenario $(SCENARIO) --mode $(MODE) --runs $(RUNS) --seed $(SEED) --out $(OUT)

# COMPOSE_TEST=auto runs compose-test after the suite when an engine answers or can be started (root), =always
# runs it regardless (CI), =never skips it.
COMPOSE_TEST ?= auto

test: install
	$(BIN)/python -m pytest
	@if [ "$(COMPOSE_TEST)" = always ] || { [ "$(COMPOSE_TEST)" = auto ] && deploy/offline/engine.sh can-start; }; \
	then $(MAKE) compose-test; else echo "compose-test skipped: no container engine (COMPOSE_TEST=$(COMPOSE_TEST))"; fi

# `docker compose up` on a real engine, offline images (deploy/offline); starts and stops dockerd if needed.
compose-test: install
	PYTHON=$(BIN)/python deploy/offline/compose-test.sh

bench: install
	$(BIN)/python benchmarks/bench_run.py

# Re-pin every third-party version from what is installed now.
lock:
	$(BIN)/pip freeze --exclude-editable | grep -v '^-e' > constraints.txt

clean:
	rm -rf $(VENV) runs .pytest_cache
