"""Run every ``demo_*.py`` serially and on 2 ranks at a reduced size."""

import json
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


def _run(cmd: list[str], tmp_path: Path, **env_overrides: str) -> None:
    env = {**os.environ, **SMALL, **env_overrides}
    timeout = 3600 if env_overrides else 900
    result = subprocess.run(
        cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    check = CHECKS.get(Path(cmd[-1]).name)
    if check is not None:
        check(result.stdout)
    _check_rates(Path(cmd[-1]).name, tmp_path)


def _check_rates(demo: str, tmp_path: Path) -> None:
    """The Nitsche demo's rates: e_T at >= k + 0.8, e_H1 at >= k - 0.2 (fitted over the
    levels); FE blending with the transfer within 0.5 of smooth blending's rate (measured,
    levels 1-4: k = 1 2.31 / 2.31, k = 2 3.57 / 3.43, k = 3 4.70 / 5.07)."""
    if demo != "demo_nitsche_moving_boundary.py":
        return
    rates = json.loads((tmp_path / "nitsche_rates.json").read_text())
    assert rates
    for key, r in rates.items():
        k = int(key.split(",")[0])
        assert r["fitted_T"] >= k + 0.8, (key, r)
        assert r["fitted_H1"] >= k - 0.2, (key, r)
        smooth = rates.get(f"{k},smooth")
        if key.endswith(",fe") and smooth is not None:
            assert abs(r["fitted_T"] - smooth["fitted_T"]) <= 0.5, (key, r, smooth)


def _mpiexec() -> str:
    local = Path(sys.executable).parent / "mpiexec"
    mpiexec = str(local) if local.exists() else shutil.which("mpiexec")
    assert mpiexec is not None, "mpiexec not found"
    return mpiexec


@pytest.mark.skip_in_parallel
@pytest.mark.parametrize("demo", DEMOS, ids=[d.name for d in DEMOS])
def test_demo_serial(demo: Path, tmp_path: Path) -> None:
    _run([sys.executable, str(demo)], tmp_path)


@pytest.mark.skip_in_parallel
@pytest.mark.parametrize("demo", DEMOS, ids=[d.name for d in DEMOS])
def test_demo_mpi(demo: Path, tmp_path: Path) -> None:
    _run([_mpiexec(), "-n", "2", sys.executable, str(demo)], tmp_path)


@pytest.mark.slow
@pytest.mark.skip_in_parallel
def test_nitsche_demo_rates_full(tmp_path: Path) -> None:
    """k = 1, 2, 3 over levels 1-4, FE and smooth blending (5 min 16 s on 2 ranks here)."""
    demo = DEMO_DIR / "demo_nitsche_moving_boundary.py"
    _run(
        [_mpiexec(), "-n", "2", sys.executable, str(demo)],
        tmp_path,
        DOLFINX_ST_DEMO_SMALL="0",
        DOLFINX_ST_DEMO_LEVELS="4",
        DOLFINX_ST_DEMO_ORDERS="1,2,3",
        DOLFINX_ST_DEMO_BLENDING="fe,smooth",
    )
