#!/usr/bin/env bash
# Download, on the host, every wheel the wheel-route image installs, for the image's Python
# and platform, so that the build installs with `pip --no-index --find-links` and needs no
# index (offline builds, HPC sites).
#
# Usage: docker/wheelhouse.sh [DEST]          (default: docker/wheelhouse, ignored by git)
# Environment:
#   DOLFINX_ST_PY          the image's Python, major.minor (default 3.13: Debian trixie)
#   DOLFINX_ST_WHEEL_CACHE download into this folder instead, reuse it while its stamp
#                          matches, and hard-link (else copy) the wheels into DEST
#   PYTHON                 the host interpreter that runs pip (default python3)
# pip runs with the host's own configuration (index, proxy, certificates); none of it is
# written into DEST, which holds wheels only.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEST="${1:-$ROOT/docker/wheelhouse}"
PYV="${DOLFINX_ST_PY:-3.13}"
HOSTPY="${PYTHON:-python3}"
CACHE="${DOLFINX_ST_WHEEL_CACHE:-$DEST}"
step() { echo "[wheelhouse] $*"; }
die() { echo "[wheelhouse] error: $*" >&2; exit 1; }

"$HOSTPY" -m pip --version >/dev/null 2>&1 || die "$HOSTPY has no pip; set PYTHON=/path/to/python3"

# the requirements: the package's dependencies and its extras (test, demo, lint, wheel:
# dolfinx-solver-real), and the build backend of `pip install -e .`
REQS="$("$HOSTPY" - "$ROOT/pyproject.toml" <<'PY'
import sys, tomllib
with open(sys.argv[1], "rb") as f:
    project = tomllib.load(f)["project"]
reqs = list(project["dependencies"])
for extra in ("wheel", "test", "demo", "lint"):
    reqs += project["optional-dependencies"][extra]
reqs += ["setuptools>=77", "pip"]
print("\n".join(reqs))
PY
)"
# Debian trixie has glibc 2.41: accept every manylinux tag up to it
PLATFORMS=(--platform manylinux2014_x86_64 --platform manylinux1_x86_64 --platform manylinux2010_x86_64)
for minor in $(seq 5 41); do PLATFORMS+=(--platform "manylinux_2_${minor}_x86_64"); done
ABI="cp${PYV/./}"
STAMP_VALUE="$(printf '%s\n' "$REQS" "$PYV" "${PLATFORMS[*]}" | sha256sum | cut -c1-16)"

mkdir -p "$CACHE"
if [[ -f "$CACHE/.stamp" && "$(cat "$CACHE/.stamp")" == "$STAMP_VALUE" ]] \
    && compgen -G "$CACHE/dolfinx_solver_real-*.whl" >/dev/null; then
    step "reuse $CACHE ($(ls "$CACHE"/*.whl | wc -l) wheels)"
else
    step "pip download for Python $PYV ($ABI, manylinux x86_64) into $CACHE"
    rm -f "$CACHE/.stamp"
    printf '%s\n' "$REQS" > "$CACHE/requirements.txt"
    "$HOSTPY" -m pip download -q --dest "$CACHE" --only-binary=:all: \
        --python-version "$PYV" --implementation cp --abi "$ABI" --abi abi3 --abi none \
        "${PLATFORMS[@]}" -r "$CACHE/requirements.txt" 2> >(grep -v "is ignored: it is neither" >&2) \
        || die "pip download failed (is the index reachable from the host?)"
    echo "$STAMP_VALUE" > "$CACHE/.stamp"
    step "$(ls "$CACHE"/*.whl | wc -l) wheels, $(du -sh "$CACHE" | cut -f1)"
fi

if [[ "$(realpath "$CACHE")" != "$(realpath -m "$DEST")" ]]; then
    rm -rf "$DEST"
    mkdir -p "$DEST"
    cp -l "$CACHE"/*.whl "$CACHE/requirements.txt" "$CACHE/.stamp" "$DEST"/ 2>/dev/null \
        || cp "$CACHE"/*.whl "$CACHE/requirements.txt" "$CACHE/.stamp" "$DEST"/
    step "linked into $DEST"
fi
