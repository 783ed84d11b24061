"""The slab solvers: the nearest-Kronecker preconditioner (the projection) and the
time-point block Gauss-Seidel (the DG slabs) give the direct solution, their iterations do
not grow with refinement, with small cuts or with a fast-moving domain, and ``"auto"``
follows the measured crossover (discretisation/solvers.py, discretisation/time_points.py)."""

from __future__ import annotations

import warnings

from mpi4py import MPI
from petsc4py import PETSc

import numpy as np
import pytest
import scipy.sparse as sp

from dolfinx_st.app.cases import Case, load_case
from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.app.solve import convection_diffusion_study
from dolfinx_st.app.studies import projection_study
from dolfinx_st.discretisation.assembly import check_initial_guess
from dolfinx_st.discretisation.convection_diffusion import SpaceTimeConvectionDiffusion
from dolfinx_st.discretisation.projection import SpaceTimeL2Projection
from dolfinx_st.discretisation.solvers import (
    SlabKSP,
    choose_solver,
    direct_options,
    iterative_options,
    nearest_kronecker,
    remove_options,
    time_point_options,
)
from dolfinx_st.discretisation.time_points import (
    owned_blocks,
    resolve_time_point_solver,
    time_point_basis,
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


def _direct_and_iterative_levels(case: str, comm) -> dict[str, dict]:
    """The level-1 rows of the DG study of ``case`` at k = 2, by solver (direct, iterative)."""
    rows = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for solver in ("direct", "iterative"):
            info = convection_diffusion_study(case, 2, [1], comm=comm, solver=solver)
            rows[solver] = info["levels"][0]
    return rows


def test_iterative_dg_gives_the_direct_solution(comm) -> None:
    """DG kite k = 2, level 1: e_T, e_H1 and the mass of GMRES + Kronecker equal MUMPS's to
    1e-8 relative (tolerance 1e-10 on the residual), on 1 and 2 ranks."""
    rows = _direct_and_iterative_levels("kite", comm)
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
    """sphere3d k = 2, levels 0-2, GMRES + time-point Gauss-Seidel on every slab: e_T
    converges at a fitted rate >= 2.7 (direct: 2.14e-1, 1.29e-2, 1.71e-3), the iterations
    grow by at most 1.5x from level 1 to 2, and level 1 equals the direct solve to 1e-8."""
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


def _block_matrix(blocks_of_pairs, num_nodes: int, nt: int) -> PETSc.Mat:
    """A serial AIJ matrix of block size nt from {(i, j): n_t x n_t block}."""
    dense = np.zeros((num_nodes * nt, num_nodes * nt))
    for (i, j), block in blocks_of_pairs.items():
        dense[i * nt : (i + 1) * nt, j * nt : (j + 1) * nt] = block
    csr = sp.csr_matrix(dense)
    csr.eliminate_zeros()
    A = PETSc.Mat().createAIJ(
        size=dense.shape, csr=(csr.indptr, csr.indices, csr.data), comm=MPI.COMM_SELF
    )
    A.setBlockSize(nt)
    A.assemble()
    return A


def _gmres_iterations(A: PETSc.Mat, options: dict) -> tuple[int, float]:
    """GMRES iterations of A x = b (b random) and the relative error against numpy's solve."""
    prefix = "test_time_points_"
    opts = PETSc.Options()
    for key, value in options.items():
        opts[prefix + key] = value
    ksp = PETSc.KSP().create(MPI.COMM_SELF)
    ksp.setOptionsPrefix(prefix)
    ksp.setFromOptions()
    ksp.setOperators(A)
    b = A.createVecLeft()
    b.array[:] = np.random.default_rng(0).standard_normal(b.getLocalSize())
    x = A.createVecRight()
    ksp.solve(b, x)
    exact = np.linalg.solve(A.convert("dense").getDenseArray(), b.array)
    for key in options:
        opts.delValue(prefix + key)
    return ksp.getIterationNumber(), float(np.linalg.norm(x.array - exact) / np.linalg.norm(exact))


@pytest.mark.skip_in_parallel
@pytest.mark.parametrize("nt", [1, 2, 3, 4])
def test_time_point_gauss_seidel_is_exact_on_lower_triangular_time_coupling(nt) -> None:
    """Blocks Psi (D_ij + L_ij) Psi^T (D diagonal, L strictly lower: the time points couple
    only forwards) are what P = (I (x) Psi)(D + L)(I (x) Psi^T) inverts exactly: GMRES stops
    after one iteration; an upper coupling costs iterations (the test can fail)."""
    rng = np.random.default_rng(nt)
    Psi = time_point_basis(nt)
    num_nodes = 30
    pairs = {(i, i): np.diag(4.0 + rng.random(nt)) for i in range(num_nodes)}
    for i in range(num_nodes - 1):
        for i_, j_ in ((i, i + 1), (i + 1, i)):
            pairs[i_, j_] = np.diag(-rng.random(nt)) + np.tril(rng.random((nt, nt)), -1)
    lower = {key: Psi @ block @ Psi.T for key, block in pairs.items()}
    options = {**iterative_options(False), "ksp_rtol": 1e-12}
    iterations, error = _gmres_iterations(_block_matrix(lower, num_nodes, nt), options)
    assert iterations == 1 and error < 1e-10
    if nt > 1:
        upper = {
            k: Psi @ (b + 0.5 * np.triu(rng.random((nt, nt)), 1)) @ Psi.T for k, b in pairs.items()
        }
        iterations, error = _gmres_iterations(_block_matrix(upper, num_nodes, nt), options)
        assert iterations > 2 and error < 1e-9


@pytest.mark.skip_in_parallel
def test_owned_blocks_reads_whole_and_partial_blocks() -> None:
    """The sort-free path (whole blocks) and the general one (a block with a dropped zero)
    give the same blocks: A[i n_t + a, j n_t + b] = blocks[k, a, b]."""
    rng = np.random.default_rng(3)
    nt, num_nodes = 3, 12
    pairs = {
        (i, j): rng.standard_normal((nt, nt))
        for i in range(num_nodes)
        for j in range(num_nodes)
        if abs(i - j) <= 2
    }
    pairs[0, 1][1, 2] = 0.0  # AIJ drops it: no longer a whole block
    for whole in (True, False):
        if whole:
            pairs[0, 1][1, 2] = 1.0
        else:
            pairs[0, 1][1, 2] = 0.0
        rows, columns, blocks = owned_blocks(_block_matrix(pairs, num_nodes, nt), nt)
        assert len(rows) == len(pairs)
        for i, j, block in zip(rows, columns, blocks, strict=True):
            np.testing.assert_array_equal(block, pairs[int(i), int(j)])


def test_fast_moving_slab_keeps_the_iterations_bounded(comm) -> None:
    """circle_updown k = 2, level 2 (the disc moves at speed 2, two cells per slab on the
    first and last slabs): GMRES + time-point Gauss-Seidel takes at most 40 iterations per
    slab (measured 32, middle slabs 16) and gives the direct e_T to 1e-8; the nearest
    Kronecker product S (x) T takes over 200 on the first slab (measured 309-312)."""
    rows = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for solver in ("direct", "iterative"):
            info = convection_diffusion_study("circle_updown", 2, [2], comm=comm, solver=solver)
            rows[solver] = info["levels"][0]
        kronecker = {
            **iterative_options(False),
            "pc_python_type": "dolfinx_st.discretisation.solvers.KroneckerPreconditioner",
        }
        old = convection_diffusion_study(
            "circle_updown", 2, [2], comm=comm, petsc_options=kronecker
        )["levels"][0]
    assert rows["iterative"]["solver_used"] == ["iterative"]
    assert rows["iterative"]["iterative_fallbacks"] == 0
    assert 10 <= rows["iterative"]["iterations"]["max"] <= 40
    assert old["iterations"]["max"] > 200
    for key in ("e_T", "e_H1", "mass_T"):
        assert rows["iterative"][key] == pytest.approx(rows["direct"][key], rel=1e-8)


def _dg_sliver_iterations(
    comm, offset: float, gamma: float, gdim: int = 2, initial_guess: str = "zero"
) -> tuple[list[int], float]:
    """GMRES + time-point Gauss-Seidel iterations per DG slab (k = 2) behind a front that
    leaves slivers of relative width ``offset`` at t = 0 in the cells of a structured mesh
    (the unit square, h = 1/8, or the unit cube, h = 1/4, where the time points' solves are
    GAMG), and the largest error of u_h = u = 1 + t (u lies in V_h: exact to the tolerance)."""
    h = 0.125 if gdim == 2 else 0.25
    front = 0.25 + offset * h
    case = Case(
        name="sliver_front",
        gdim=gdim,
        box=((0.0,) * gdim, (1.0,) * gdim),
        t_end=0.25,
        levelset=lambda x, t, m: x[0] - front - 0.25 * t,
        velocity=lambda x, t, m: (0.25 + m.zero(x),) + (m.zero(x),) * (gdim - 1),  # w . n = V_n
        alpha=1.0,
        solution=lambda x, t, m: 1.0 + t + m.zero(x),
        h0=h,
        dt0=0.125,
    )
    mesh = create_box_mesh(comm, *case.box, h, kind="structured")
    mapping = SpaceTimeMapping(mesh, 2, 2, outside_box="ignore")
    dg = SpaceTimeConvectionDiffusion(
        mapping, case, 2, 2, gamma=gamma, solver="iterative", initial_guess=initial_guess
    )
    iterations, error = [], 0.0
    for slab in time_slabs(case.t_end, 2, 2):
        result = dg.step(slab)
        iterations.append(dg.problem.iterations)
        error = max(error, float(np.sqrt(result.error_end_squared)))
    return iterations, error


@pytest.mark.parametrize("offset", [1e-2, 1e-4, 1e-6])
def test_dg_tiny_cuts_keep_the_iterations_bounded(comm, offset) -> None:
    """DG slabs with slivers of relative width 1e-2, 1e-4, 1e-6 (gamma = 0.05): at most 12
    GMRES iterations per slab (measured 8-9; 14-15 with gamma = 1e-10, so here the exact
    spatial solves at the time points carry most of the robustness), and u_h = 1 + t to
    1e-8 (measured 4e-14)."""
    iterations, error = _dg_sliver_iterations(comm, offset, 0.05)
    assert max(iterations) <= 12, iterations
    assert error <= 1e-8


def test_the_previous_end_start_keeps_the_solution(comm) -> None:
    """initial_guess="previous_end" starts GMRES from u_h(t_{n-1}^-): the slivers' u_h = 1 + t
    is still exact to 1e-8, in other iteration counts than from zero on the second slab (the
    first starts from u = 0 either way); an unknown start is refused."""
    zero, _ = _dg_sliver_iterations(comm, 1e-2, 0.05)
    guessed, error = _dg_sliver_iterations(comm, 1e-2, 0.05, initial_guess="previous_end")
    assert error <= 1e-8
    assert guessed[0] == zero[0] and guessed[1:] != zero[1:], (zero, guessed)
    with pytest.raises(ValueError, match="initial_guess must be one of"):
        check_initial_guess("last")


@pytest.mark.parametrize("offset", [1e-2, 1e-4, 1e-6])
def test_dg_tiny_cuts_in_3d_keep_the_amg_iterations_bounded(comm, offset) -> None:
    """The same front in the unit cube (h = 1/4), where each time point is one GAMG V-cycle:
    at most 80 GMRES iterations per slab at sliver widths 1e-2, 1e-4, 1e-6 (measured 41 and
    34 at every width serially, 59-60 and 52-53 on 2 ranks, where SOR is per rank), and
    u_h = 1 + t to 1e-8 (measured 2e-13)."""
    iterations, error = _dg_sliver_iterations(comm, offset, 0.05, gdim=3)
    assert max(iterations) <= 80, iterations
    assert error <= 1e-8


def test_without_the_penalty_tiny_cuts_cost_amg_iterations(comm) -> None:
    """Negative control in 3D: with gamma = 1e-10 the 1e-6 slivers take over 150 iterations on
    a slab (measured 278 on the first), so the bound above is the penalty's doing."""
    assert max(_dg_sliver_iterations(comm, 1e-6, 1e-10, gdim=3)[0]) > 150


def test_auto_time_points_are_lu_from_k_s_3_in_3d() -> None:
    """ "auto" is AMG in 3D only at k_s <= 2 (at k_s = 3 GAMG cost 527 GMRES iterations on a
    captured sphere3d slab, LU 22): SlabKSP resolves it by the space degree."""
    assert resolve_time_point_solver("auto", 3, 2) == "amg"
    assert resolve_time_point_solver("auto", 3, None) == "amg"
    assert resolve_time_point_solver("auto", 3, 3) == "lu"
    assert resolve_time_point_solver("auto", 2, 1) == "lu"
    assert resolve_time_point_solver("amg", 3, 4) == "amg"  # an explicit choice stays
    ksp = SlabKSP(MPI.COMM_SELF, "resolve_test_", None, "iterative", False, 3, space_degree=3)
    assert ksp.time_point_solver == "lu"
    assert ksp.options.get("time_point_pc_type") != "gamg"  # LU: the MUMPS keys only
    ksp.destroy()
    with pytest.raises(ValueError, match="time_point_solver must be one of"):
        resolve_time_point_solver("ilu", 3, 2)


@pytest.mark.slow
def test_k_s_3_in_3d_iterates_with_lu_at_the_time_points(comm) -> None:
    """sphere3d k = 3, level 1 (11 768 unknowns per slab): the default solver is GMRES with
    MUMPS LU at the time points ("auto" at k_s = 3), it gives MUMPS's e_T, e_H1 and mass
    to 1e-8, with no fallback, in at most 25 iterations per slab (measured 19-21 on 2 ranks;
    GAMG there took 400-1 666 and failed on 5 slabs)."""
    rows = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for solver in ("direct", "auto"):
            info = convection_diffusion_study("sphere3d", 3, [1], comm=comm, solver=solver)
            rows[solver] = info["levels"][0]
    auto = rows["auto"]
    assert auto["solver_used"] == ["iterative"]
    assert auto["time_point_solver"] == "lu"
    assert auto["iterative_fallbacks"] == 0
    assert 5 < auto["iterations"]["max"] <= 25
    for key in ("e_T", "e_H1", "mass_T"):
        assert auto[key] == pytest.approx(rows["direct"][key], rel=1e-8)


def test_time_point_solves_are_lu_in_2d_and_amg_in_3d() -> None:
    """``time_point_options``: MUMPS (the direct preset's ordering) in 2D, GAMG in 3D, either
    on request, and a clear error for another name."""
    assert iterative_options(False, gdim=2)["time_point_mat_mumps_icntl_7"] == 6  # QAMD
    amg = iterative_options(False, gdim=3)
    assert amg["time_point_pc_type"] == "gamg"
    assert not any(key.startswith("time_point_mat_mumps") for key in amg)
    assert time_point_options("amg", 2)["time_point_pc_type"] == "gamg"
    assert time_point_options("lu", 3)["time_point_mat_mumps_icntl_7"] == 5  # METIS
    assert "time_point_pc_type" not in iterative_options(True, gdim=3)  # CG + Kronecker
    with pytest.raises(ValueError, match="time_point_solver must be one of"):
        time_point_options("ilu", 3)
    with pytest.raises(ValueError, match="time_point_solver must be one of"):
        iterative_options(True, gdim=3, time_point_solver="ilu")  # checked for CG too
    slab_ksp = SlabKSP(MPI.COMM_SELF, "test_tp_", None, "iterative", False, 3, "lu")
    assert slab_ksp.options["time_point_mat_mumps_icntl_7"] == 5
    remove_options("test_tp_", slab_ksp.options)
    slab_ksp.ksp.destroy()


def test_amg_time_points_give_the_direct_solution_in_3d(comm) -> None:
    """sphere3d k = 2, level 1 (2 871 unknowns per slab): GMRES with GAMG at the time points
    gives MUMPS's e_T, e_H1 and mass to 1e-8, on 1 and 2 ranks, with no MUMPS fallback; over
    30 iterations on a slab say that GAMG, not LU, ran at the time points (measured 71-88 on
    2 ranks); ``time_point_solver="lu"`` puts LU there (at most 20, measured 15)."""
    rows = _direct_and_iterative_levels("sphere3d", comm)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        lu = convection_diffusion_study(
            "sphere3d", 2, [1], comm=comm, solver="iterative", time_point_solver="lu"
        )
    assert rows["iterative"]["solver_used"] == ["iterative"]
    assert rows["iterative"]["iterative_fallbacks"] == 0
    assert rows["iterative"]["iterations"]["max"] > 30
    assert lu["time_point_solver"] == "lu"
    assert lu["levels"][0]["time_point_solver"] == "lu"
    assert rows["iterative"]["time_point_solver"] == "amg"  # "auto" at k_s = 2 in 3D
    assert lu["levels"][0]["iterations"]["max"] <= 20  # the choice reaches the preconditioner
    assert lu["levels"][0]["e_T"] == pytest.approx(rows["direct"]["e_T"], rel=1e-8)
    for key in ("e_T", "e_H1", "mass_T"):
        assert rows["iterative"][key] == pytest.approx(rows["direct"][key], rel=1e-8)
