#!/usr/bin/env bash
# Wheels of every third-party dependency the image installs, pinned by constraints.txt, made on the host (with the
# host's pip configuration: its index, its CA and its local wheel folder, where the CPU torch wheel comes from).
# The Dockerfile installs from this folder with --no-index, so the image build needs no network.
# Usage: wheelhouse.sh [PYTHON] ; fills deploy/offline/wheelhouse/ and skips the work when constraints.txt has not changed.
set -euo pipefail
cd "$(dirname "$0")/../.."
PYTHON=${1:-.venv/bin/python}
[[ $PYTHON == /* ]] || PYTHON=$PWD/$PYTHON  # it runs from a copy of the tree below
OUT=deploy/offline/wheelhouse
PROJECTS=(./proto ./services/*/ .)  # every service folder: a new service cannot be forgotten here
STAMP_TEXT=$( (cat constraints.txt "$0" proto/pyproject.toml services/*/pyproject.toml pyproject.toml) | sha256sum)

if [[ -f $OUT/.stamp && $(cat "$OUT/.stamp") == "$STAMP_TEXT" ]]; then
  echo "wheelhouse.sh: $OUT is current" >&2
  exit 0
fi
find "$OUT" -maxdepth 1 -name "*.whl" -delete
mkdir -p "$OUT"
# The projects' own wheels are built too (that resolves exactly their dependencies), then dropped: the image
# installs the projects from source. setuptools is what building them from source needs. They are built from a
# copy, as setuptools leaves build/ folders behind in the tree it builds from.
copy=$(mktemp -d)
trap 'rm -rf "$copy"' EXIT
cp -r constraints.txt pyproject.toml proto services src "$copy"/
wheels=$(realpath "$OUT")
(cd "$copy" && "$PYTHON" -m pip wheel --quiet --wheel-dir "$wheels" -c constraints.txt "${PROJECTS[@]}" \
  setuptools)
rm -f "$OUT"/mindcavs*.whl
echo "$STAMP_TEXT" > "$OUT/.stamp"
du -sh "$OUT" >&2
