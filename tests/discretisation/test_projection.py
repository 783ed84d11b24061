"""Tests for projection: the stabilised space-time L2 projection (paper table num_res2).

The system matrix is not exposed by the library; the tests that need it capture the
operator (and ``b . x``) by replacing ``PETSc.KSP`` in the module by a subclass whose
``solve`` records them.
"""

from __future__ import annotations

import dataclasses
import itertools

from mpi4py import MPI
from petsc4py import PETSc

import numpy as np
import pytest

import dolfinx_st.discretisation.assembly as assembly_module
from dolfinx_st.app.cases import load_case
from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.app.studies import projection_study
from dolfinx_st.discretisation.projection import SpaceTimeL2Projection
from dolfinx_st.geometry.blending import FEBlending, SmoothBlending
from dolfinx_st.geometry.mapping import IdentityMapping, SpaceTimeMapping
from dolfinx_st.geometry.slab import TimeSlab, time_slabs

KITE = load_case("kite")


# --- helpers --------------------------------------------------------------------------


class _Captured(list):
    """Records ``{"A": copy of the operator, "bx": b . x}`` of every projection solve."""


@pytest.fixture
def captured(monkeypatch):
    """Record the active-dof system of every SpaceTimeLinearProblem solve."""
    records = _Captured()
    original = assembly_module.SpaceTimeLinearProblem.solve

    def recording_solve(self):
        out = original(self)
        records.append({"A": self.A.duplicate(copy=True), "bx": self.b.dot(self.x)})
        return out

    monkeypatch.setattr(assembly_module.SpaceTimeLinearProblem, "solve", recording_solve)
    yield records
    for record in records:
        record["A"].destroy()


def _dense(matrix: PETSc.Mat) -> np.ndarray:
    """Dense copy of a sequential (COMM_SELF) PETSc matrix."""
    assert matrix.getComm().getSize() == 1
    return matrix.convert("dense").getDenseArray().copy()


def _eigenvalues(matrix: PETSc.Mat) -> np.ndarray:
    dense = _dense(matrix)
    return np.linalg.eigvalsh(0.5 * (dense + dense.T))


def _moving_circle(x, t):
    return np.sqrt((x[0] - 0.2 * t) ** 2 + x[1] ** 2) - 0.6


def _moving_sphere(x, t):
    return np.sqrt((x[0] - 0.2 * t) ** 2 + x[1] ** 2 + x[2] ** 2) - 0.6


def _polynomial(gdim: int, degree: int, time_degree: int, seed: int = 0):
    r"""Random :math:`u(x, t)` of degree :math:`\le k_s` in ``x`` and :math:`\le k_t` in ``t``."""
    rng = np.random.default_rng(seed)
    terms = [
        (a, d, rng.uniform(-1.0, 1.0))
        for a in itertools.product(range(degree + 1), repeat=gdim)
        if sum(a) <= degree
        for d in range(time_degree + 1)
    ]

    def u(x, t):
        value = np.zeros(x.shape[1])
        for powers, d, c in terms:
            term = c * np.asarray(t, dtype=np.float64) ** d
            for i, p in enumerate(powers):
                term = term * x[i] ** p
            value = value + term
        return value

    return u


def _identity_projection(comm, levelset, gdim, h, k_s, k_t, slab=(0.1, 0.35), **kwargs):
    lower, upper = (-1.0,) * gdim, (1.0,) * gdim
    mesh = create_box_mesh(comm, lower, upper, h, kind="structured")
    mapping = IdentityMapping(mesh, 2, 2)
    mapping.update(levelset, TimeSlab(*slab, 2))
    return SpaceTimeL2Projection(mapping, k_s, k_t, **kwargs)


def _kite_mapping(comm, level, degree=2, blending=None, *, kind="structured", t0=0.0):
    mesh = create_box_mesh(comm, *KITE.box, KITE.mesh_size(level), kind=kind)
    mapping = SpaceTimeMapping(mesh, degree, degree, blending=blending)
    mapping.update(KITE.levelset, TimeSlab(t0, t0 + KITE.time_step(level), degree))
    return mapping


# --- 1. exactness on V_h --------------------------------------------------------------


@pytest.mark.parametrize(
    ("k_s", "k_t", "options"),
    [
        (1, 1, {}),
        (2, 2, {}),
        (2, 2, {"gamma": 10.0}),
        (2, 2, {"dt_over_h_factor": False, "penalty_h_power": 1.0}),
        (2, 2, {"deformed_penalty": True}),
        (2, 1, {}),
        (1, 2, {}),
        (2, 0, {}),
        (3, 3, {}),
    ],
)
def test_reproduces_space_time_polynomials_2d(captured, k_s, k_t, options):
    """Theta_h = id: u in P^{k_s}(x) x P^{k_t}(t) is in V_h, so u_h = u (J(u, .) = 0)."""
    u = _polynomial(2, k_s, k_t, seed=10 * k_s + k_t)
    projection = _identity_projection(MPI.COMM_WORLD, _moving_circle, 2, 0.25, k_s, k_t, **options)
    result = projection.solve(u)
    norm2 = captured[-1]["bx"]  # = x^T A x = ||u_h||^2 + J(u_h, u_h) = ||u||^2_{Q_h}
    assert norm2 > 1e-3
    assert result.error_squared <= 1e-20 * norm2
    assert result.final_error_squared <= 1e-20 * norm2 / 0.25  # per unit time
    assert result.num_dofs % (k_t + 1) == 0


@pytest.mark.parametrize(("k_s", "k_t"), [(1, 1), (2, 2)])
def test_reproduces_space_time_polynomials_3d(captured, k_s, k_t):
    u = _polynomial(3, k_s, k_t, seed=3)
    projection = _identity_projection(MPI.COMM_WORLD, _moving_sphere, 3, 0.5, k_s, k_t)
    result = projection.solve(u)
    norm2 = captured[-1]["bx"]
    assert norm2 > 1e-3
    assert result.error_squared <= 1e-20 * norm2
    assert result.final_error_squared <= 1e-20 * norm2 / 0.25


@pytest.mark.parametrize("blending", [FEBlending(), SmoothBlending(0.1, 4)], ids=["fe", "smooth"])
@pytest.mark.parametrize("deformed_penalty", [False, True])
def test_reproduces_functions_of_time_with_mapping(blending, deformed_penalty):
    """Any Theta_h: u = p(t), p in P^{k_t}, is in V_h o Theta_h^{-1} (sum_a N_a = 1)."""
    mapping = _kite_mapping(MPI.COMM_WORLD, 1, blending=blending, t0=0.1)
    projection = SpaceTimeL2Projection(mapping, 2, 2, deformed_penalty=deformed_penalty)
    result = projection.solve(lambda x, t: 1.0 + t - 3.0 * np.asarray(t) ** 2 + 0.0 * x[0])
    assert result.error_squared <= 1e-24
    assert result.final_error_squared <= 1e-24


@pytest.mark.parametrize("blending", [FEBlending(), SmoothBlending(0.1, 4)], ids=["fe", "smooth"])
def test_isoparametric_linear_functions_need_the_deformed_patch(captured, blending):
    r"""k = q: y -> a + b.y is in V_h o Theta_h^{-1} (isoparametric).

    On the deformed patch, E_1 u = E_2 u = a + b.y, so J(u, .) = 0 and u_h = u. On the
    undeformed patch the two polynomial extensions of Theta_h differ (D is only
    piecewise polynomial), J(u, .) != 0 and the projection is not exact: an O(h^{5/2})
    consistency error (the paper's deformed patch).
    """
    u = lambda x, t: 1.0 + 2.0 * x[0] - x[1] + t  # noqa: E731
    errors = {}
    for deformed in (True, False):
        mapping = _kite_mapping(MPI.COMM_WORLD, 1, blending=blending, t0=0.1)
        projection = SpaceTimeL2Projection(mapping, 2, 2, deformed_penalty=deformed)
        errors[deformed] = projection.solve(u)
    norm2 = captured[0]["bx"]
    assert errors[True].error_squared <= 1e-20 * norm2
    assert errors[True].final_error_squared <= 1e-20 * norm2 / KITE.time_step(1)
    assert errors[False].error_squared >= 1e-8 * norm2


# --- 2. the system matrix -------------------------------------------------------------


@pytest.mark.parametrize(
    ("blending", "deformed_penalty"),
    [(FEBlending(), False), (SmoothBlending(0.1, 4), False), (FEBlending(), True)],
    ids=["fe", "smooth", "fe-deformed"],
)
def test_parallel_equals_serial(blending, deformed_penalty):
    """Kite, k = 2, level 2, first two slabs: the errors do not depend on the partition."""
    level = 2
    dt = KITE.time_step(level)
    results = {}
    for name, comm in (("world", MPI.COMM_WORLD), ("self", MPI.COMM_SELF)):
        mesh = create_box_mesh(comm, *KITE.box, KITE.mesh_size(level), kind="structured")
        mapping = SpaceTimeMapping(mesh, 2, 2, blending=blending)
        projection = SpaceTimeL2Projection(mapping, 2, 2, deformed_penalty=deformed_penalty)
        results[name] = []
        for slab in time_slabs(2 * dt, 2, 2):
            mapping.update(KITE.levelset, slab)
            results[name].append(projection.solve(KITE.solution))
    for world, serial in zip(results["world"], results["self"], strict=True):
        assert world.num_dofs == serial.num_dofs
        assert world.error_squared > 0.0
        assert world.error_squared == pytest.approx(serial.error_squared, rel=1e-10)
        assert world.final_error_squared == pytest.approx(serial.final_error_squared, rel=1e-10)


@pytest.mark.parametrize(
    ("blending", "deformed_penalty"),
    [(None, False), (FEBlending(), False), (SmoothBlending(0.1, 4), False), (FEBlending(), True)],
    ids=["identity", "fe", "smooth", "fe-deformed"],
)
def test_matrix_is_symmetric_positive_definite(captured, blending, deformed_penalty):
    # the whole matrix (AIJ): the default SBAIJ stores one triangle, symmetric by storage
    if blending is None:
        projection = _identity_projection(
            MPI.COMM_SELF, _moving_circle, 2, 0.25, 2, 2, matrix_type="aij"
        )
    else:
        mapping = _kite_mapping(MPI.COMM_SELF, 1, blending=blending)
        projection = SpaceTimeL2Projection(
            mapping, 2, 2, deformed_penalty=deformed_penalty, matrix_type="aij"
        )
    projection.solve(KITE.solution)
    matrix = captured[-1]["A"]
    dense = _dense(matrix.duplicate(copy=True))
    assert matrix.isSymmetric(1e-10 * np.abs(dense).max())
    assert np.abs(dense - dense.T).max() <= 1e-13 * np.abs(dense).max()
    eigenvalues = _eigenvalues(matrix)
    assert eigenvalues[0] > 0.0
    assert eigenvalues[-1] / eigenvalues[0] < 1e6  # observed ~1e4 (gamma = 0.05)


@pytest.mark.parametrize("k", [1, 2])
@pytest.mark.parametrize("eps", [1e-2, 1e-6])
def test_constants_see_the_space_time_volume(captured, k, eps):
    """1^T A 1 = |Q_h^n| + J(1, 1) = dt |{x < 0.5 + eps}| (J vanishes on constants).

    The straight front x = 0.5 + eps is exact for phi^lin; the band is the cells with
    x <= 0.75, so the unknowns are the P^k dofs with x <= 0.75, times k_t + 1.
    """
    dt = 0.25
    projection = _identity_projection(
        MPI.COMM_WORLD, lambda x, t: x[0] - 0.5 - eps, 2, 0.25, k, k, slab=(0.1, 0.1 + dt)
    )
    result = projection.solve(lambda x, t: np.ones(x.shape[1]))
    assert result.error_squared <= 1e-26
    matrix = captured[-1]["A"]
    ones = matrix.createVecRight()
    ones.set(1.0)
    volume = ones.dot(matrix * ones)
    assert volume == pytest.approx(dt * 2.0 * (1.5 + eps), rel=1e-12)
    columns, rows = 7 * k + 1, 8 * k + 1  # P^k nodes of [-1, 0.75] x [-1, 1]
    assert result.num_dofs == columns * rows * (k + 1)


# --- 3. the ghost penalty -------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 2])
def test_ghost_penalty_makes_conditioning_robust_to_small_cuts(captured, k):
    """Front x = 0.5 + eps: slivers of width eps in the column [0.5, 0.75].

    Without a (real) penalty the condition number blows up as eps -> 0; with
    gamma = 0.05 it is bounded independently of eps.
    """
    u = lambda x, t: np.cos(3.0 * x[0]) * np.exp(x[1] * t)  # noqa: E731
    cond = {}
    for eps, gamma in itertools.product((1e-2, 1e-6), (0.05, 1e-12)):
        projection = _identity_projection(
            MPI.COMM_SELF, lambda x, t, e=eps: x[0] - 0.5 - e, 2, 0.25, k, k, gamma=gamma
        )
        projection.solve(u)
        eigenvalues = _eigenvalues(captured[-1]["A"])
        assert eigenvalues[0] > 0.0
        cond[eps, gamma] = eigenvalues[-1] / eigenvalues[0]
    # observed: k=1: 4.9e2, 5.2e2 | 1.3e7, 1.8e13;  k=2: 3.0e4, 3.5e4 | 3.4e11, 1.8e14
    assert cond[1e-6, 0.05] < 1e5
    assert cond[1e-6, 0.05] < 2.0 * cond[1e-2, 0.05]
    assert cond[1e-6, 1e-12] > 1e2 * cond[1e-2, 1e-12]
    assert cond[1e-6, 1e-12] > 1e6 * cond[1e-6, 0.05]


# --- 4. convergence smoke test --------------------------------------------------------


def test_kite_convergence_smoke():
    """Kite, k = 2, FE blending, levels 1-3, first two slabs of each level."""
    errors_q, errors_t, sizes = [], [], []
    for level in (1, 2, 3):
        dt = KITE.time_step(level)
        mesh = create_box_mesh(MPI.COMM_WORLD, *KITE.box, KITE.mesh_size(level))
        mapping = SpaceTimeMapping(mesh, 2, 2, blending=FEBlending())
        projection = SpaceTimeL2Projection(mapping, 2, 2)
        err_q = 0.0
        for slab in time_slabs(2 * dt, 2, 2):
            mapping.update(KITE.levelset, slab)
            result = projection.solve(KITE.solution)
            err_q += result.error_squared
        errors_q.append(np.sqrt(err_q))
        errors_t.append(np.sqrt(result.final_error_squared))
        sizes.append(KITE.mesh_size(level))
    rate = np.polyfit(np.log(sizes), np.log(errors_q), 1)[0]
    assert rate >= 2.5, (rate, errors_q)  # observed ~4.7 (u ~ t near t = 0, short interval)
    assert errors_t[0] > errors_t[1] > errors_t[2]


# --- 5. bad input ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_mapping():
    mesh = create_box_mesh(MPI.COMM_WORLD, (-1.0, -1.0), (1.0, 1.0), 0.5, kind="structured")
    return IdentityMapping(mesh, 1, 1)


@pytest.mark.parametrize("time_degree", [-1, 1.5])
def test_bad_time_degree(small_mapping, time_degree):
    with pytest.raises(ValueError, match="time degree"):
        SpaceTimeL2Projection(small_mapping, 1, time_degree)


@pytest.mark.parametrize("gamma", [0.0, -0.05, float("nan")])
def test_bad_gamma(small_mapping, gamma):
    with pytest.raises(ValueError, match="gamma"):
        SpaceTimeL2Projection(small_mapping, 1, 1, gamma=gamma)


def test_solve_needs_a_slab():
    mesh = create_box_mesh(MPI.COMM_WORLD, (-1.0, -1.0), (1.0, 1.0), 0.5, kind="structured")
    projection = SpaceTimeL2Projection(IdentityMapping(mesh, 1, 1), 1, 1)
    with pytest.raises(RuntimeError, match="update"):
        projection.solve(lambda x, t: x[0])


def test_study_needs_a_solution():
    case = dataclasses.replace(KITE, solution=None)
    with pytest.raises(ValueError, match="solution"):
        projection_study(case, 2, [0], comm=MPI.COMM_WORLD)


def test_iterative_solver_matches_direct() -> None:
    # CG on the SPD mass + penalty system reaches the direct (Cholesky) solution
    case = load_case("kite")
    mesh = create_box_mesh(MPI.COMM_WORLD, *case.box, case.mesh_size(2), kind="structured")
    results = []
    for solver in ("mumps", "cg", "asm"):
        mapping = SpaceTimeMapping(mesh, 2, 2)
        projection = SpaceTimeL2Projection(mapping, 2, 2, solver=solver)
        slab = next(iter(time_slabs(case.t_end, case.num_slabs(2), 2)))
        mapping.update(case.levelset, slab)
        results.append(projection.solve(case.solution))
    direct, *iterative = results
    for result in iterative:
        assert abs(result.error_squared - direct.error_squared) <= 1e-8 * direct.error_squared
    with pytest.raises(ValueError):
        SpaceTimeL2Projection(mapping, 2, 2, solver="lu")


def test_fill_reducing_ordering_does_not_change_the_solution() -> None:
    # a direct Cholesky solve is exact up to rounding whatever the elimination order
    case = load_case("kite")
    mesh = create_box_mesh(MPI.COMM_WORLD, *case.box, case.mesh_size(2), kind="structured")
    solutions = []
    for ordering in ("auto", "amd", "metis", "qamd"):
        mapping = SpaceTimeMapping(mesh, 2, 2)
        projection = SpaceTimeL2Projection(mapping, 2, 2, mumps_ordering=ordering)
        slab = next(iter(time_slabs(case.t_end, case.num_slabs(2), 2)))
        mapping.update(case.levelset, slab)
        projection.solve(case.solution)
        solutions.append(projection.solution)
    assert SpaceTimeL2Projection(mapping, 2, 2).mumps_ordering == "qamd"  # auto in 2D
    scale = np.max(np.abs(solutions[0]))
    for other in solutions[1:]:
        assert np.max(np.abs(other - solutions[0])) <= 1e-12 * scale
    with pytest.raises(ValueError, match="mumps_ordering"):
        SpaceTimeL2Projection(mapping, 2, 2, mumps_ordering="rcm")


def _rss_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


@pytest.mark.mpi_only
def test_memory_stays_flat_over_slabs() -> None:
    """In parallel, petsc4py defers destroying collective objects: one KSP reused per
    problem, every slab object destroyed and ``garbage_cleanup`` at slab ends keep the
    resident memory flat (before: ~1 MB per slab and factorisation, issue 12)."""
    comm = MPI.COMM_WORLD
    mesh = create_box_mesh(comm, *KITE.box, KITE.mesh_size(2), kind="structured")
    mapping = SpaceTimeMapping(mesh, 2, 2)
    projection = SpaceTimeL2Projection(mapping, 2, 2)
    dt = KITE.time_step(2)
    slabs = list(time_slabs(KITE.t_end, KITE.num_slabs(2), 2))
    rss = []
    for i in range(64):
        mapping.update(KITE.levelset, slabs[i % len(slabs)])
        projection.solve(KITE.solution)
        rss.append(comm.allreduce(_rss_mb(), op=MPI.MAX))
    assert dt > 0
    growth = rss[-1] - rss[15]
    assert growth < 4.0, f"RSS grew {growth:.1f} MB from slab 16 to 64: {rss[::8]}"


def test_empty_domain_gives_a_zero_result() -> None:
    # phi > 0 everywhere on the slab: no active cell on any rank, u_h = 0, errors 0
    mesh = create_box_mesh(MPI.COMM_WORLD, (-1.0, -1.0), (1.0, 1.0), 0.5, kind="structured")
    mapping = SpaceTimeMapping(mesh, 2, 2)
    mapping.update(lambda x, t: x[0] ** 2 + x[1] ** 2 + 1.0, TimeSlab(0.0, 0.25, 2))
    projection = SpaceTimeL2Projection(mapping, 2, 2)
    result = projection.solve(lambda x, t: 1.0 + x[0])
    assert result.num_dofs == 0
    assert result.error_squared == 0.0
    assert result.final_error_squared == 0.0
    assert not np.any(projection.solution)


@pytest.mark.parametrize("matrix_type", ["aij", "baij"])
def test_block_matrix_types_give_the_same_solution(matrix_type):
    """The default SBAIJ (one triangle of the time blocks, MUMPS Cholesky), BAIJ (MUMPS
    LU) and AIJ give the same u_h and errors to rounding, serially and on 2 ranks."""
    comm = MPI.COMM_WORLD
    results = {}
    for kind in ("auto", matrix_type):
        options = None
        if kind == "baij":
            options = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
        mapping = _kite_mapping(comm, 1, blending=FEBlending())
        projection = SpaceTimeL2Projection(mapping, 2, 2, matrix_type=kind, petsc_options=options)
        result = projection.solve(KITE.solution)
        expected = {"auto": "sbaij", "aij": "aij", "baij": "baij"}[kind]
        assert projection.problem.A.getType().endswith(expected)
        results[kind] = (result.error_squared, projection.solution.copy())
    (e0, u0), (e1, u1) = results["auto"], results[matrix_type]
    assert e0 > 0.0
    np.testing.assert_allclose(e1, e0, rtol=1e-10)
    np.testing.assert_allclose(u1, u0, rtol=0, atol=1e-10 * np.abs(u0).max())
