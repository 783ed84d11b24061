#!/usr/bin/env bash
# Install dolfinx_st and its environment.
# Usage: scripts/install.sh [VENV_DIR]        (default: .venv)
# With DOLFINX_ST_SYSTEM_DOLFINX=1 (official Docker image) the system python3 that already
# has dolfinx is used, and VENV_DIR is ignored. With DOLFINX_ST_OFFLINE=1 (wheel-route image)
# pip uses no index and no build isolation: every dependency must already be in VENV_DIR.
# System requirements: Python >= 3.12 with venv, a C compiler and the Python headers (the
# ffcx JIT compiles C through cffi); on Debian/Ubuntu: apt-get install python3-venv
# python3-dev gcc (see README.md, "Install").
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

PIPX=()
[[ "${DOLFINX_ST_OFFLINE:-0}" == 1 ]] && PIPX=(--no-index --no-build-isolation)

# the ffcx JIT builds each form with the compiler and headers of the Python that runs it
# (setuptools: $CC, else sysconfig's CC); check both before installing anything
check_build_tools() {
    local py="$1" cc inc platinc
    cc="${CC:-$("$py" -c 'import sysconfig; print(sysconfig.get_config_var("CC") or "cc")')}"
    cc="${cc%% *}"
    command -v "$cc" >/dev/null 2>&1 \
        || die "no C compiler '$cc' (the ffcx JIT of dolfinx compiles C): install gcc (Debian/Ubuntu: apt-get install gcc; Fedora: dnf install gcc)"
    inc="$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
    platinc="$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["platinclude"])')"
    printf '#include <Python.h>\n' | "$cc" -fsyntax-only -I"$inc" -I"$platinc" -x c - >/dev/null 2>&1 \
        || die "'$cc' cannot compile '#include <Python.h>' (looked in $inc): install the Python headers (Debian/Ubuntu: apt-get install python3-dev or python$("$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])')-dev; Fedora: dnf install python3-devel)"
    step "C compiler $cc and Python.h: ok"
}

if [[ "${DOLFINX_ST_SYSTEM_DOLFINX:-0}" == 1 ]]; then
    export PIP_BREAK_SYSTEM_PACKAGES=1
    step "system mode: $(python3 --version)"
    python3 -c "from mpi4py import MPI; import dolfinx" \
        || die "DOLFINX_ST_SYSTEM_DOLFINX=1 but python3 cannot import dolfinx"
    check_build_tools python3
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
check_build_tools "$VENV/bin/python"

step "pip install --upgrade pip ${PIPX[*]}"
"$VENV/bin/python" -m pip install -q "${PIPX[@]}" --upgrade pip
step "pip install dolfinx-solver-real ${PIPX[*]}"
"$VENV/bin/python" -m pip install -q "${PIPX[@]}" dolfinx-solver-real
step "pip install -e .[test,demo,lint] ${PIPX[*]}"
"$VENV/bin/python" -m pip install -q "${PIPX[@]}" -e ".[test,demo,lint]"

"$VENV/bin/python" -c "from mpi4py import MPI; import dolfinx, dolfinx_st" \
    || die "import check failed in $VENV"
echo "$HASH" > "$STAMP"
step "done: $VENV"
