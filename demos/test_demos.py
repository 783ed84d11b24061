"""Run every ``demo_*.py`` serially and on 2 ranks at a reduced size."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

DEMO_DIR = Path(__file__).parent
DEMOS = sorted(DEMO_DIR.glob("demo_*.py"))
SMALL = {
    "DOLFINX_ST_DEMO_LEVELS": "3",
    "DOLFINX_ST_DEMO_ORDERS": "2",
    "DOLFINX_ST_DEMO_SMALL": "1",
    # the demos run in a temporary directory: name the paper's table, plot without a display
    "DOLFINX_ST_PAPER_RESULTS": str(DEMO_DIR.parent / "tests" / "data" / "paper_results.json"),
    "MPLBACKEND": "Agg",
}


def _nonlinear_rate(output: str) -> None:
    """demo_nonlinear_reaction (k = 2, levels 1-2): e_T converges like h^{k+1} (2.90)."""
    line = next(line for line in output.splitlines() if line.startswith("k = 2: EOC (last)"))
    assert float(line.split()[-1]) >= 2.7, output


# mathematical facts checked in a demo's output, beyond its exit code
CHECKS = {"demo_nonlinear_reaction.py": _nonlinear_rate}


def _run(cmd: list[str], tmp_path: Path) -> None:
    env = {**os.environ, **SMALL}
    result = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    check = CHECKS.get(Path(cmd[-1]).name)
    if check is not None:
        check(result.stdout)


@pytest.mark.skip_in_parallel
@pytest.mark.parametrize("demo", DEMOS, ids=[d.name for d in DEMOS])
def test_demo_serial(demo: Path, tmp_path: Path) -> None:
    _run([sys.executable, str(demo)], tmp_path)


@pytest.mark.skip_in_parallel
@pytest.mark.parametrize("demo", DEMOS, ids=[d.name for d in DEMOS])
def test_demo_mpi(demo: Path, tmp_path: Path) -> None:
    local = Path(sys.executable).parent / "mpiexec"
    mpiexec = str(local) if local.exists() else shutil.which("mpiexec")
    assert mpiexec is not None, "mpiexec not found"
    _run([mpiexec, "-n", "2", sys.executable, str(demo)], tmp_path)
