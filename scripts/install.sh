#!/usr/bin/env bash
# Install dolfinx_st and its environment.
# Usage: scripts/install.sh [VENV_DIR]        (default: .venv)
# With DOLFINX_ST_SYSTEM_DOLFINX=1 (Docker image) the system python3 that already has
# dolfinx is used, and VENV_DIR is ignored.
set -euo pipefail

VENV="${1:-.venv}"
case "$VENV" in
    /*) ;;
    *) VENV="$PWD/$VENV" ;;
esac
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

step() { echo "[install] $*"; }
die() { echo "[install] error: $*" >&2; exit 1; }

if [[ "${DOLFINX_ST_SYSTEM_DOLFINX:-0}" == 1 ]]; then
    export PIP_BREAK_SYSTEM_PACKAGES=1
    step "system mode: $(python3 --version)"
    python3 -c "from mpi4py import MPI; import dolfinx" \
        || die "DOLFINX_ST_SYSTEM_DOLFINX=1 but python3 cannot import dolfinx"
    step "pip install setuptools>=77"
    python3 -m pip install -q "setuptools>=77"
    step "pip install --no-build-isolation -e .[test,demo]"
    python3 -m pip install -q --no-build-isolation -e ".[test,demo]"
    step "done"
    exit 0
fi

STAMP="$VENV/.dolfinx_st_stamp"
HASH="$(cat pyproject.toml scripts/install.sh | sha256sum | cut -d' ' -f1)"

if [[ -f "$STAMP" && "$(cat "$STAMP")" == "$HASH" ]] \
    && "$VENV/bin/python" -c "from mpi4py import MPI; import dolfinx, dolfinx_st" 2>/dev/null; then
    touch "$STAMP"
    step "up to date: $VENV"
    exit 0
fi

is_py312() { "$1" -c 'import sys; sys.exit(sys.version_info < (3,12))' >/dev/null 2>&1; }

find_python() {
    local candidates=()
    [[ -n "${PYTHON:-}" ]] && candidates+=("$PYTHON")
    candidates+=(python3.13 python3.12)
    if command -v pyenv >/dev/null 2>&1; then
        local p
        for p in "$(pyenv root)"/versions/3.12.*/bin/python3; do
            [[ -x "$p" ]] && candidates+=("$p")
        done
    fi
    candidates+=(python3)
    local c
    for c in "${candidates[@]}"; do
        if is_py312 "$c"; then
            echo "$c"
            return 0
        fi
    done
    return 1
}

if [[ ! -x "$VENV/bin/python" ]]; then
    PY="$(find_python)" || die "no Python >= 3.12 found (tried \$PYTHON, python3.13, python3.12, pyenv 3.12.*, python3); set PYTHON=/path/to/python3.12"
    step "create venv $VENV with $PY ($("$PY" --version 2>&1))"
    "$PY" -m venv "$VENV"
else
    step "reuse venv $VENV ($("$VENV/bin/python" --version 2>&1))"
fi
is_py312 "$VENV/bin/python" || die "$VENV uses Python < 3.12; remove it and rerun"

step "pip install --upgrade pip"
"$VENV/bin/python" -m pip install -q --upgrade pip
step "pip install dolfinx-solver-real"
"$VENV/bin/python" -m pip install -q dolfinx-solver-real
step "pip install -e .[test,demo,lint]"
"$VENV/bin/python" -m pip install -q -e ".[test,demo,lint]"

"$VENV/bin/python" -c "from mpi4py import MPI; import dolfinx, dolfinx_st" \
    || die "import check failed in $VENV"
echo "$HASH" > "$STAMP"
step "done: $VENV"
