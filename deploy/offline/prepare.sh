#!/usr/bin/env bash
# What the offline override needs from the host: the two base images (reused while their inputs are unchanged)
# and the wheelhouse. Prints the variables compose.override.yaml reads, for `eval "$(deploy/offline/prepare.sh)"`.
set -euo pipefail
here=$(dirname "$0")
python_base=$("$here/base-image.sh" python)
postgres_base=$("$here/base-image.sh" postgres)
"$here/wheelhouse.sh" "${PYTHON:-.venv/bin/python}" >&2
echo "export OFFLINE_PYTHON_BASE=$python_base OFFLINE_POSTGRES_BASE=$postgres_base"
