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

.PHONY: install demo test bench lock clean

install: $(STAMP)

$(STAMP): constraints.txt pyproject.toml proto/pyproject.toml services/*/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt $(PACKAGES)
	touch $(STAMP)

demo: install
	$(BIN)/mindcavs run --scenario $(SCENARIO) --mode $(MODE) --runs $(RUNS) --seed $(SEED) --out $(OUT)

test: install
	$(BIN)/python -m pytest

bench: install
	$(BIN)/python benchmarks/bench_run.py

# Re-pin every third-party version from what is installed now.
lock:
	$(BIN)/pip freeze --exclude-editable | grep -v '^-e' > constraints.txt

clean:
	rm -rf $(VENV) runs .pytest_cache
