"""The ``dolfinx-st`` console script ends its process without the interpreter's teardown.

:func:`dolfinx_st.app.cli.end_process` must keep what a normal exit does: the status, the
flushed output, the ``atexit`` handlers (before MPI is finalised), ``PetscFinalize`` (its
``-log_view`` summary) and ``MPI_Finalize`` (issue 22: the teardown it skips costs 0.3-0.5
CPU seconds per process).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _python(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    environ = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), **env}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=120,
        env=environ,
        cwd=ROOT,
    )


@pytest.mark.skip_in_parallel
def test_end_process_keeps_status_output_handlers_and_finalisation() -> None:
    """Status 3 comes back; the unflushed print and the atexit handler's line are there,
    the handler ran while MPI was still up, and MPI and PETSc were finalised after it
    (PETSc's -log_view summary is printed by PetscFinalize)."""
    done = _python(
        """
        import atexit, sys
        from mpi4py import MPI
        from petsc4py import PETSc
        from dolfinx_st.app.cli import end_process

        atexit.register(lambda: print("handler: MPI finalised", MPI.Is_finalized()))
        print("unflushed", end="")
        end_process(3)
        print("not reached")
        """,
        PETSC_OPTIONS="-log_view",
    )
    assert done.returncode == 3, done.stderr
    assert done.stdout.startswith("unflushed")
    assert "handler: MPI finalised False" in done.stdout
    assert "not reached" not in done.stdout
    assert "PETSc Performance Summary" in done.stdout  # PetscFinalize ran


@pytest.mark.skip_in_parallel
def test_console_script_writes_everything_and_returns_the_status(tmp_path) -> None:
    """``python -m dolfinx_st.app.cli`` (what the console script runs) prints the table,
    writes the JSON and exits 0; a bad argument still exits 1 the ordinary way."""
    path = tmp_path / "geometry.json"
    args = ["geometry", "--case", "kite", "--k", "1", "--levels", "0", "--quiet"]
    environ = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "dolfinx_st.app.cli", *args, "--json", str(path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=environ)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-1].strip().startswith("i=0:")  # the last line, the stages
    assert [r["level"] for r in json.loads(path.read_text())["levels"]] == [0]
    bad = [sys.executable, "-m", "dolfinx_st.app.cli", *args[:4], "0", *args[5:]]
    failed = subprocess.run(bad, capture_output=True, text=True, timeout=120, env=environ)
    assert failed.returncode == 1 and "--k must be >= 1" in failed.stderr
