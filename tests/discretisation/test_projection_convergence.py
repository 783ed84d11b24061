"""Slow tier: the stabilised L2 projection against the paper's table num_res2."""

import json
from pathlib import Path

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st import FEBlending, SmoothBlending, load_case
from dolfinx_st.app.studies import projection_study

PAPER = json.loads((Path(__file__).parents[1] / "data" / "paper_results.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize(
    ("blending", "key"),
    [(FEBlending(), "fe"), (SmoothBlending(0.1, 4), "smooth_wb0.1_s4")],
    ids=["fe", "smooth0.1"],
)
def test_kite_projection_k2(blending, key) -> None:
    info = projection_study(load_case("kite"), 2, [2, 3, 4], comm=MPI.COMM_WORLD, blending=blending)
    h = np.array([r["h"] for r in info["levels"]])
    err_q = np.array([r["err_Q"] for r in info["levels"]])
    rate = np.polyfit(np.log(h), np.log(err_q), 1)[0]
    assert rate >= 3 - 0.3, rate
    paper = PAPER["l2_projection"][key]["2"]
    for r in info["levels"][1:]:  # levels 3, 4: the paper is asymptotic there
        for norm in ("err_T", "err_Q"):
            ratio = r[norm] / paper[norm][r["level"]]
            assert 0.75 <= ratio <= 1.25, (norm, r["level"], ratio)


@pytest.mark.slow
def test_sphere3d_projection_k1_rate() -> None:
    # 3D: L2(Q_h) of the k = 1 projection on levels 0-2 (23 129 tets), expected O(h^2)
    info = projection_study(load_case("sphere3d"), 1, [0, 1, 2], comm=MPI.COMM_WORLD)
    h = np.array([r["h"] for r in info["levels"]])
    err_q = np.array([r["err_Q"] for r in info["levels"]])
    assert np.all(np.diff(err_q) < 0)
    last = np.log(err_q[-2] / err_q[-1]) / np.log(h[-2] / h[-1])
    assert last >= 2 - 0.2, last
