"""The slab solvers: the nearest-Kronecker preconditioner gives the direct solution, its
iterations do not grow with refinement or with small cuts, and ``"auto"`` follows the
measured crossover (discretisation/solvers.py)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from dolfinx_st.app.cases import load_case
from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.app.solve import convection_diffusion_study
from dolfinx_st.app.studies import projection_study
from dolfinx_st.discretisation.projection import SpaceTimeL2Projection
from dolfinx_st.discretisation.solvers import (
    choose_solver,
    direct_options,
    iterative_options,
    nearest_kronecker,
)
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import time_slabs


def test_nearest_kronecker_recovers_a_kronecker_product() -> None:
    """Blocks s_ij T (plus nothing) give back s and T up to the scaling s T = s' T'."""
    rng = np.random.default_rng(1)
    T = rng.standard_normal((3, 3)) + 3.0 * np.eye(3)
    s = rng.standard_normal(40)
    fitted_s, fitted_T = nearest_kronecker(s[:, None, None] * T)
    np.testing.assert_allclose(
        fitted_s[:, None, None] * fitted_T, s[:, None, None] * T, rtol=1e-12, atol=1e-12
    )
    assert np.trace(fitted_T) > 0


def test_choose_solver_follows_the_crossover() -> None:
    """2D stays direct; 3D switches at the measured size; names are checked."""
    assert choose_solver("auto", 10**7, 2) == "direct"
    assert choose_solver("auto", 3_000, 3) == "direct"
    assert choose_solver("auto", 50_000, 3) == "iterative"
    assert choose_solver("direct", 50_000, 3) == "direct"
    with pytest.raises(ValueError, match="'direct', 'iterative' or 'auto'"):
        choose_solver("mumps", 10, 2)  # type: ignore[arg-type]
    assert direct_options(True, 3)["mat_mumps_icntl_7"] == 5  # METIS in 3D
    assert iterative_options(True)["ksp_type"] == "cg"


def test_iterative_dg_gives_the_direct_solution(comm) -> None:
    """DG kite k = 2, level 1: e_T, e_H1 and the mass of GMRES + Kronecker equal MUMPS's to
    1e-8 relative (tolerance 1e-10 on the residual), on 1 and 2 ranks."""
    rows = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for solver in ("direct", "iterative"):
            info = convection_diffusion_study("kite", 2, [1], comm=comm, solver=solver)
            rows[solver] = info["levels"][0]
    assert rows["direct"]["solver_used"] == ["direct"]
    assert rows["iterative"]["solver_used"] == ["iterative"]
    assert rows["iterative"]["iterations"]["max"] > 1
    for key in ("e_T", "e_H1", "mass_T"):
        assert rows["iterative"][key] == pytest.approx(rows["direct"][key], rel=1e-8)


def test_iterative_projection_gives_the_direct_solution(comm) -> None:
    """Projection kite k = 2, level 1: CG + Kronecker equals MUMPS Cholesky to 1e-8."""
    case = load_case("kite")
    direct = projection_study(case, 2, [1], comm=comm, solver="direct")["levels"][0]
    iterative = projection_study(case, 2, [1], comm=comm, solver="iterative")["levels"][0]
    for key in ("err_T", "err_Q"):
        assert iterative[key] == pytest.approx(direct[key], rel=1e-8)
    assert 1 < iterative["iterations"]["max"] <= 25


@pytest.mark.slow
def test_projection_iterations_do_not_grow_with_refinement(comm) -> None:
    """h-robust: the CG iterations of the Kronecker preconditioner over kite levels 1-3
    grow by at most 1.3x (measured 14-16 with GMRES, 18-19 with CG, at levels 2-4)."""
    info = projection_study(load_case("kite"), 2, [1, 2, 3], comm=comm, solver="iterative")
    maxima = [row["iterations"]["max"] for row in info["levels"]]
    assert max(maxima) <= 1.3 * min(maxima)


def _sliver_iterations(comm, offset: float, gamma: float) -> list[int]:
    """CG + Kronecker iterations per slab of the projection behind a front that leaves
    slivers of relative width ``offset`` in the cells of a structured mesh."""
    h = 0.125
    mesh = create_box_mesh(comm, (-1.0, -1.0), (1.0, 1.0), h, kind="structured")
    front = -0.5 + offset * h

    def phi(x, t):
        return x[0] - front - 0.25 * t

    def u(x, t):
        return np.cos(x[0] + x[1]) * (1.0 + t)

    mapping = SpaceTimeMapping(mesh, 2, 2, outside_box="ignore")
    projection = SpaceTimeL2Projection(mapping, 2, 2, gamma=gamma, solver="iterative")
    iterations = []
    for slab in time_slabs(0.125, 2, 2):
        mapping.update(phi, slab)
        projection.solve(u)
        iterations.append(projection.problem.iterations)
    return iterations


@pytest.mark.parametrize("offset", [1e-2, 1e-4, 1e-6])
def test_tiny_cuts_keep_the_iterations_bounded(comm, offset) -> None:
    """With the ghost penalty (gamma = 0.05) in S, CG + Kronecker takes at most 25
    iterations per slab at every sliver width (measured 17)."""
    assert max(_sliver_iterations(comm, offset, 0.05)) <= 25


def test_without_the_penalty_tiny_cuts_cost_iterations(comm) -> None:
    """Negative control: with gamma = 1e-10 the same slivers take over 50 iterations
    (measured 61-184), so the bound above is the penalty's doing."""
    assert max(_sliver_iterations(comm, 1e-4, 1e-10)) > 50


@pytest.mark.slow
def test_sphere3d_dg_rate_with_the_iterative_solver(comm) -> None:
    """sphere3d k = 2, levels 0-2, GMRES + Kronecker on every slab: e_T converges at a
    fitted rate >= 2.7 (direct: 2.14e-1, 1.29e-2, 1.71e-3), the iterations grow by at most
    1.5x from level 1 to 2, and level 1 equals the direct solve to 1e-8."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        info = convection_diffusion_study("sphere3d", 2, [0, 1, 2], comm=comm, solver="iterative")
        direct = convection_diffusion_study("sphere3d", 2, [1], comm=comm, solver="direct")
    rows = info["levels"]
    h = np.array([r["h"] for r in rows])
    e = np.array([r["e_T"] for r in rows])
    rate = np.polyfit(np.log(h), np.log(e), 1)[0]
    assert rate >= 2.7, (rate, e)
    assert rows[2]["iterations"]["max"] <= 1.5 * rows[1]["iterations"]["max"]
    assert rows[1]["e_T"] == pytest.approx(direct["levels"][0]["e_T"], rel=1e-8)
