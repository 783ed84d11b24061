"""3 and 4 ranks (oversubscribed) and a rank without active cells give the serial answer.

Each run is a subprocess under ``mpiexec -n R`` that runs the geometry study (paper:
``fig:geom_approx_conv``: max_t dist*, |Q_h|) and the projection study (table
``num_res2``: err L²(Q_h), err L²(Ω_h(T))) and writes their JSON; the test compares the
numbers with the serial run to rounding.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from mpi4py import MPI

import pytest

ROOT = Path(__file__).resolve().parents[1]
MPIEXEC = Path(sys.executable).parent / "mpiexec"
RTOL = 1e-10
KEYS = {
    "geometry": ("geometry_error", "spacetime_volume", "final_area"),
    "project": ("err_Q", "err_T"),
}

# one process per rank count: both studies, JSON on rank 0
_DRIVER = """
import json, sys
from mpi4py import MPI
from dolfinx_st.app.cases import load_case
from dolfinx_st.app.levels import make_blending
from dolfinx_st.app.studies import geometry_study, projection_study
case, k, levels, out = load_case(sys.argv[1]), int(sys.argv[2]), [int(sys.argv[3])], sys.argv[4]
comm = MPI.COMM_WORLD
kw = dict(comm=comm, blending=make_blending("fe"), mesh_kind=sys.argv[5])
rebalance = sys.argv[6] == "balanced"
info = {"geometry": geometry_study(case, k, levels, **kw),
        "project": projection_study(case, k, levels, rebalance=rebalance, **kw)}
if comm.rank == 0:
    with open(out, "w") as f:
        json.dump(info, f)
"""

# a small circle in the corner of the unit square: most of the box is outside the
# domain, so with 3 ranks one rank owns no active cell
_CORNER = """
import numpy as np
GDIM = 2
BOX = ((0.0, 0.0), (1.0, 1.0))
T_END = 0.25
H0 = 0.125
DT0 = 0.125

def phi(x, t):
    return np.sqrt((x[0] - 0.2 - 0.1 * t) ** 2 + (x[1] - 0.2) ** 2) - 0.12

def u(x, t):
    return np.cos(2 * x[0]) * np.exp(x[1] * t)
"""


def _run(
    ranks: int, case: str, k: int, level: int, mesh: str, out: Path, partition: str = "balanced"
) -> dict:
    cmd = [sys.executable, "-c", _DRIVER, case, str(k), str(level), str(out), mesh, partition]
    if ranks > 1:  # MPICH's hydra oversubscribes without an option
        cmd = [str(MPIEXEC), "-n", str(ranks), *cmd]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(out.read_text())


def _compare(serial: dict, parallel: dict) -> None:
    for study, keys in KEYS.items():
        for a, b in zip(serial[study]["levels"], parallel[study]["levels"], strict=True):
            for key in keys:
                assert b[key] == pytest.approx(a[key], rel=RTOL, abs=0.0), (study, key)
            assert b["n_cells"] == a["n_cells"]


pytestmark = pytest.mark.skipif(
    MPI.COMM_WORLD.size > 1 or not MPIEXEC.exists(),
    reason="launches its own mpiexec runs (serial pytest only, mpiexec next to python)",
)


def test_three_and_four_ranks_give_the_serial_answer(tmp_path) -> None:
    """Kite, k = 2, level 1 (8 slabs), unstructured gmsh mesh: dist*, |Q_h|, |Omega_h(T)|
    and the projection errors on 3 and 4 ranks equal the serial ones to rounding."""
    serial = _run(1, "kite", 2, 1, "unstructured", tmp_path / "r1.json")
    for ranks in (3, 4):
        parallel = _run(ranks, "kite", 2, 1, "unstructured", tmp_path / f"r{ranks}.json")
        assert parallel["geometry"]["levels"][0]["ranks"] == ranks
        _compare(serial, parallel)


def test_rank_without_active_cells_gives_the_serial_answer(tmp_path) -> None:
    """A small domain in a corner of the box: on 3 ranks some rank owns no active cell
    in any slab; the geometry and projection numbers are still the serial ones."""
    case = tmp_path / "corner.py"
    case.write_text(textwrap.dedent(_CORNER))
    serial = _run(1, str(case), 2, 0, "structured", tmp_path / "r1.json")
    parallel = _run(3, str(case), 2, 0, "structured", tmp_path / "r3.json", "graph")
    for study in ("geometry", "project"):
        per_rank = parallel[study]["levels"][0]["active_cell_slabs_per_rank"]
        assert len(per_rank) == 3 and 0 in per_rank, per_rank
    _compare(serial, parallel)


def test_balanced_partition_gives_every_rank_active_cells(tmp_path) -> None:
    """The corner domain again (level 1), with the balanced partition (``rebalance_mesh``):
    every rank owns active cells, the time-averaged imbalance drops, and the projection's
    numbers are still the serial ones."""
    case = tmp_path / "corner.py"
    case.write_text(textwrap.dedent(_CORNER))
    serial = _run(1, str(case), 2, 1, "structured", tmp_path / "r1.json")
    parallel = _run(3, str(case), 2, 1, "structured", tmp_path / "r3.json", "balanced")
    row = parallel["project"]["levels"][0]
    per_rank = row["active_cell_slabs_per_rank"]
    balance = row["imbalance"]
    assert balance["redistributed"] == 1.0
    assert balance["imbalance"] < balance["imbalance_before"] / 1.5, balance
    assert min(per_rank) > 0 and max(per_rank) <= 1.3 * sum(per_rank) / 3, per_rank
    for key in KEYS["project"]:
        a, b = parallel["project"]["levels"][0][key], serial["project"]["levels"][0][key]
        assert abs(a - b) <= RTOL * abs(b), (key, a, b)
