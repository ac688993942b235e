#!/usr/bin/env bash
# `make compose-test`: start a container engine if none answers, make the offline images' inputs, run
# tests/compose against compose.yaml + deploy/offline/compose.override.yaml, and stop the engine again if this
# script started it. The tests take the stack down themselves (containers, networks, volumes); images stay cached.
set -euo pipefail
cd "$(dirname "$0")/../.."
PYTHON=${PYTHON:-.venv/bin/python}
started=$(date +%s)
deploy/offline/engine.sh start
trap 'deploy/offline/engine.sh stop' EXIT
# Captured first: a failure inside eval "$(…)" would be lost, and the tests would then build with stale inputs.
offline_vars=$(PYTHON=$PYTHON deploy/offline/prepare.sh)
eval "$offline_vars"
echo "compose-test: engine and image inputs ready after $(($(date +%s) - started)) s" >&2
MINDCAVS_COMPOSE_FILES=compose.yaml:deploy/offline/compose.override.yaml \
MINDCAVS_COMPOSE_REGION_FILES=compose.regions.yaml:deploy/offline/compose.regions.override.yaml \
  "$PYTHON" -m pytest -p no:cacheprovider -v tests/compose
echo "compose-test: done in $(($(date +%s) - started)) s" >&2
