#!/usr/bin/env bash
# `make test-floors`: the fast tier (serially) in a second venv with the lowest declared
# version of each pure dependency of pyproject.toml (dependencies, the test extra and
# matplotlib of the demo extra), on the lowest supported Python (3.12).
# A floor ">=X.Y" is installed as "==X.Y.*" (its latest patch release). dolfinx-solver-real
# (the `wheel` extra, compiled) is the newest in its range.
# Usage: scripts/test-floors.sh [VENV]    (default: build/floors-venv; PYTHON=/path/python3.12)
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="${1:-build/floors-venv}"
step() { echo "[floors] $*"; }
die() { echo "[floors] error: $*" >&2; exit 1; }

PY=""
for c in "${PYTHON:-}" python3.12 "$(pyenv root 2>/dev/null)"/versions/3.12.*/bin/python3; do
    if [[ -n "$c" ]] && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then
        PY="$c"
        break
    fi
done
[[ -n "$PY" ]] || die "no Python 3.12 found (the lowest supported); set PYTHON=/path/to/python3.12"

mkdir -p build
# the floors: every ">=" lower bound of the pure dependencies, pinned to its release series
"$PY" - pyproject.toml > build/floors.txt <<'PY'
import re, sys, tomllib
project = tomllib.load(open(sys.argv[1], "rb"))["project"]
extras = project["optional-dependencies"]
reqs = project["dependencies"] + extras["test"] + [r for r in extras["demo"] if r.startswith("matplotlib")]
for req in reqs:
    match = re.match(r"^([A-Za-z0-9_.-]+)\s*>=\s*([0-9][0-9.]*)", req)
    if match is None:
        sys.exit(f"{req!r} has no '>=' floor")
    print(f"{match[1]}=={match[2]}.*")
PY
step "floors: $(tr '\n' ' ' < build/floors.txt)"

rm -rf "$VENV"
step "venv $VENV with $PY ($("$PY" --version 2>&1))"
"$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
step "pip install dolfinx-solver-real, -e .[test] and matplotlib under the floors"
"$VENV/bin/python" -m pip install -q -c build/floors.txt \
    "$("$PY" -c 'import tomllib; print(tomllib.load(open("pyproject.toml","rb"))["project"]["optional-dependencies"]["wheel"][0])')" \
    -e ".[test]" matplotlib
# every floor must be what is installed
"$VENV/bin/python" - build/floors.txt <<'PY'
import importlib.metadata as md, sys
bad = []
for line in open(sys.argv[1]):
    name, series = line.strip().split("==")
    version = md.version(name)
    ok = version == series[:-2] or version.startswith(series[:-1])
    print(f"[floors]   {name:14s} {version:10s} {'ok' if ok else 'NOT THE FLOOR ' + series}")
    bad += [] if ok else [name]
sys.exit(f"[floors] error: not at the floor: {bad}" if bad else 0)
PY
step "fast tier, serially"
OMP_NUM_THREADS=1 "$VENV/bin/python" -m pytest -q -m "not slow"
