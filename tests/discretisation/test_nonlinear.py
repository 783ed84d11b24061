r"""Tests for :class:`dolfinx_st.SpaceTimeNonlinearProblem` (Newton on PETSc SNES).

The problem: :math:`u_t - \Delta u + u^3 = f` on the disc :math:`|x - (t/2, 0)| < 0.5`,
natural boundary condition, manufactured :math:`u = 1 + \cos(\pi r/R)\sin(\pi t)` (its
normal derivative vanishes on the moving circle), the upwind DG coupling at
:math:`t_{n-1}` (the previous slab's top values, exact with smooth blending, where the
slab-end meshes coincide), the ghost penalty :math:`\gamma (1 + \Delta t/h) h^{-2}`;
level :math:`i` has :math:`h = 0.4 \cdot 2^{-i}`, :math:`\Delta t = 0.25 \cdot 2^{-i}`.

What is asserted:

1. the Jacobian of :func:`dolfinx_st.derivative` is the derivative of the residual (central
   differences of :meth:`residual`) and a Jacobian passed by hand gives the same Newton;
2. one coarse level: :math:`e_T` small, at most 6 Newton iterations per slab to a relative
   residual of 1e-10, and quadratic convergence (observed order >= 1.8);
3. a linear problem posed as a nonlinear one converges in one iteration to the
   :class:`~dolfinx_st.SpaceTimeLinearProblem` solution (1e-12);
4. 2 ranks give the serial answer (1e-10);
5. (slow) the fitted rate of :math:`e_T` is at least :math:`k + 0.8` for k = 1, 2, 3
   (:math:`T = 0.25`, for k = 3 :math:`T = 0.125`).
"""

from __future__ import annotations

import time

from mpi4py import MPI

import numpy as np
import pytest
import ufl
from dolfinx import fem
from ufl.algorithms.apply_derivatives import apply_derivatives

from dolfinx_st import (
    PatchGhostPenalty,
    SmoothBlending,
    SpaceTimeFunctionSpace,
    SpaceTimeLinearProblem,
    SpaceTimeMapping,
    SpaceTimeNonlinearProblem,
    assemble_scalar,
    create_box_mesh,
    derivative,
    eoc,
    time_slabs,
)
from dolfinx_st.integration.compiled import CompiledSpaceTimeForm

RADIUS, H0, DT0 = 0.5, 0.4, 0.25


def phi(x, t):
    """The disc of radius 0.5 around (t/2, 0)."""
    return np.sqrt((x[0] - 0.5 * t) ** 2 + x[1] ** 2) - RADIUS


def exact(x, t, m):
    """u = 1 + cos(pi r / R) sin(pi t), m the numpy or ufl namespace."""
    r = m.sqrt((x[0] - 0.5 * t) ** 2 + x[1] ** 2)
    return 1.0 + m.cos(m.pi * r / RADIUS) * m.sin(m.pi * t)


class ReactionDiffusion:
    """The space, the forms and the Newton solver of the module's problem at one level."""

    def __init__(
        self, k: int, level: int, comm=MPI.COMM_WORLD, *, cubic: bool = True, t_end: float = 0.25
    ):
        self.k = k
        mesh = create_box_mesh(comm, [-0.7, -0.7], [0.9, 0.7], H0 * 2.0**-level, kind="structured")
        self.mapping = SpaceTimeMapping(mesh, k, k, blending=SmoothBlending(0.25, 4))
        st = SpaceTimeFunctionSpace(self.mapping, k, k)
        self.st = st
        x, t = ufl.variable(st.x), ufl.variable(st.t)
        ue = exact(x, t, ufl)
        reaction = ue**3 if cubic else ue
        f = apply_derivatives(ufl.diff(ue, t) - ufl.tr(ufl.diff(ufl.diff(ue, x), x)) + reaction)
        self.u = st.function("u")
        uh, v = self.u.value, st.test_function()
        self.previous = fem.Function(st.scalar_space)
        self.first = fem.Constant(mesh, 1.0)
        u0 = st.coefficient(lambda x, t: exact(x, 0.0, np))
        start = self.first * u0 + (1 - self.first) * self.previous
        self.F = (
            (st.dt(uh) + (uh**3 if cubic else uh) - f) * v + ufl.inner(st.grad(uh), st.grad(v))
        ) * st.dQ + (uh - start) * v * st.dOmega_start
        self.penalty = PatchGhostPenalty(st, 0.05, h_power=1.0)
        self.error = CompiledSpaceTimeForm(
            st, (uh - apply_derivatives(ue)) ** 2 * st.dOmega_end, quadrature_degree=2 * k + 4
        )
        self.slabs = list(time_slabs(t_end, round(t_end / DT0 * 2**level), k))

    def problem(self, **kwargs) -> SpaceTimeNonlinearProblem:
        return SpaceTimeNonlinearProblem(self.F, self.u, self.st, penalty=self.penalty, **kwargs)

    def enter(self, n: int) -> None:
        """Move to slab n (after slab n - 1 was solved)."""
        self.mapping.update(phi, self.slabs[n])
        self.st.update()

    def next_guess(self) -> None:
        """The top values of the slab just solved: the upwind data and the next guess."""
        self.previous.x.array[:] = self.u.values_at(1.0)
        self.first.value = 0.0
        self.u.coefficients.x.array.reshape(-1, self.k + 1)[:] = self.previous.x.array[:, None]

    def run(self, slabs: int | None = None, **kwargs) -> dict:
        """Solve the slabs (all by default): e_T, iterations, residual histories."""
        problem = self.problem(**kwargs)
        iterations, histories = [], []
        count = len(self.slabs) if slabs is None else slabs
        for n in range(count):
            self.enter(n)
            problem.solve()
            iterations.append(problem.iterations)
            histories.append(problem.residual_norms.copy())
            self.next_guess()
        e_t = float(np.sqrt(assemble_scalar(self.st, self.error)))
        dofs = problem.num_active_dofs
        problem.destroy()
        return {"e_T": e_t, "iterations": iterations, "histories": histories, "dofs": dofs}


def observed_orders(norms: np.ndarray) -> np.ndarray:
    r"""Orders :math:`\log(r_{i+1}/r_i) / \log(r_i/r_{i-1})` above the rounding floor."""
    r = norms[norms > 1e-13 * norms[0]]
    logs = np.log(r)
    return (logs[2:] - logs[1:-1]) / (logs[1:-1] - logs[:-2])


# --- 1. the Jacobian ----------------------------------------------------------------------


def test_jacobian_is_the_derivative_of_the_residual() -> None:
    # observed: relative difference 2.0e-11 (1.4e-11 on 2 ranks; epsilon 1e-4, central
    # differences of a cubic residual)
    case = ReactionDiffusion(2, 1)
    case.enter(0)
    st, u = case.st, case.u
    rng = np.random.default_rng(7)
    base = 1.0 + 0.3 * rng.standard_normal(u.coefficients.x.array.shape)
    direction = rng.standard_normal(base.shape)
    u.coefficients.x.array[:] = base
    problem = case.problem()
    x = problem.x  # sets the slab up, from u (before any solve)
    assert problem.solver is not None and problem.A is not None
    nt = st.num_time_dofs
    assert np.array_equal(x.array, base.reshape(-1, nt)[problem.active_dofs].ravel())
    problem.solver.computeJacobian(x, problem.A, problem.A)
    w = x.duplicate()
    u.coefficients.x.array[:] = direction
    problem.function_to_vector(w)
    jw = problem.A.createVecLeft()
    problem.A.mult(w, jw)
    eps = 1e-4
    residuals = []
    for sign in (1.0, -1.0):
        u.coefficients.x.array[:] = base + sign * eps * direction
        residuals.append(problem.residual().copy())
    difference = (residuals[0] - residuals[1]) / (2 * eps)
    difference.axpy(-1.0, jw)
    assert difference.norm() <= 1e-9 * jw.norm(), (difference.norm(), jw.norm())
    # the Gateaux derivative along a function is the Jacobian applied to it (rank 1)
    direction_function = st.function("w")
    direction_function.coefficients.x.array[:] = direction
    along = derivative(case.F, u, direction_function)
    assert along.rank == 1
    problem.destroy()


def test_blocked_derivative_where_u_enters_otherwise() -> None:
    # u^3 written with the time basis on the other side of the dot is not the node of
    # u.value: its derivative is taken along the blocked trial function (not
    # time-factorised), with the same Newton (observed: 4 iterations both, equal to 9e-16)
    case = ReactionDiffusion(1, 1)
    case.enter(0)
    st, u = case.st, case.u
    other = ufl.dot(u.coefficients, st.time_basis_values) ** 3 * st.test_function() * st.dQ
    answers = []
    for F in (case.F, case.F - u.value**3 * st.test_function() * st.dQ + other):
        u.coefficients.x.array[:] = 0.0
        problem = SpaceTimeNonlinearProblem(F, u, st, penalty=case.penalty)
        problem.solve()
        answers.append((problem.iterations, u.coefficients.x.array.copy()))
        problem.destroy()
    (n_a, a), (n_b, b) = answers
    assert n_a == n_b
    assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(a))


def test_jacobian_by_hand_gives_the_same_newton() -> None:
    # observed: the same iterations [4, 3], residual histories and e_T to the last bit
    default = ReactionDiffusion(1, 1).run(slabs=2)
    case = ReactionDiffusion(1, 1)
    # (and the Jacobian's values written into an AIJ matrix instead of BAIJ)
    by_hand = case.run(slabs=2, J=derivative(case.F, case.u), matrix_type="aij")
    assert by_hand["iterations"] == default["iterations"]
    for a, b in zip(by_hand["histories"], default["histories"], strict=True):
        assert np.allclose(a, b, rtol=1e-8, atol=1e-12 * b[0])
    assert abs(by_hand["e_T"] - default["e_T"]) <= 1e-12 * default["e_T"]


# --- 2. one coarse level --------------------------------------------------------------------


def test_reaction_diffusion_one_level() -> None:
    # observed (k = 2, level 1, 2 slabs): e_T 6.5e-03, iterations [4, 3], relative
    # residuals 4e-15 and 1e-13, observed orders on the first slab 1.73, 2.15
    result = ReactionDiffusion(2, 1).run()
    assert result["e_T"] < 1e-2, result["e_T"]
    assert max(result["iterations"]) <= 6, result["iterations"]
    for norms in result["histories"]:
        assert norms[-1] <= 1e-10 * norms[0], norms
    # quadratic convergence on the first slab (from u = 0): at least 3 steps above rounding
    orders = observed_orders(result["histories"][0])
    assert orders.size >= 1 and orders[-1] >= 1.8, (orders, result["histories"][0])


# --- 3. a linear problem as a nonlinear one ---------------------------------------------------


def test_linear_problem_converges_in_one_iteration() -> None:
    # observed: 1 iteration, largest difference 1.4e-15 of the largest coefficient
    case = ReactionDiffusion(2, 1, cubic=False)
    case.enter(0)
    st = case.st
    problem = case.problem()
    problem.solve()
    assert problem.iterations == 1
    assert problem.num_iteration_forms == {"residual": 0, "jacobian": 0}  # all once per slab
    nonlinear = case.u.coefficients.x.array.copy()
    # the same problem written as a(u, v) = L(v): F = a(u_h, v) - L(v)
    u, v = st.trial_function(), st.test_function()
    x, t = ufl.variable(st.x), ufl.variable(st.t)
    ue = exact(x, t, ufl)
    f = apply_derivatives(ufl.diff(ue, t) - ufl.tr(ufl.diff(ufl.diff(ue, x), x)) + ue)
    u0 = st.coefficient(lambda x, t: exact(x, 0.0, np))
    a = (st.dt(u) * v + u * v + ufl.inner(st.grad(u), st.grad(v))) * st.dQ + u * v * st.dOmega_start
    L = f * v * st.dQ + u0 * v * st.dOmega_start
    linear = SpaceTimeLinearProblem(a, L, st, penalty=case.penalty)
    linear.solve()
    reference = linear.u.coefficients.x.array
    assert np.max(np.abs(nonlinear - reference)) <= 1e-12 * np.max(np.abs(reference))
    problem.destroy()
    linear.destroy()


def test_symmetric_jacobian_by_cholesky() -> None:
    # a nonlinear L2 projection, (u + u^3 - g) v: its Jacobian (1 + 3 u^2) is symmetric, so
    # MUMPS Cholesky on the SBAIJ upper triangle gives the LU answer
    # observed: 4 iterations each, largest difference 3.2e-15 of the largest coefficient
    case = ReactionDiffusion(1, 1)
    case.enter(0)
    st, u = case.st, case.u
    v = st.test_function()
    g = st.coefficient(lambda x, t: np.cos(x[0]) + t)
    F = (u.value + u.value**3 - g - g**3) * v * st.dQ
    answers = []
    for options in ({}, {"pc_type": "cholesky"}):
        u.coefficients.x.array[:] = 1.0
        problem = SpaceTimeNonlinearProblem(F, u, st, penalty=case.penalty, petsc_options=options)
        problem.solve()
        assert problem.iterations <= 6
        answers.append((problem.matrix_type, u.coefficients.x.array.copy()))
        problem.destroy()
    assert [a[0] for a in answers] == ["baij", "sbaij"]
    lu, cholesky = (a[1] for a in answers)
    assert np.max(np.abs(lu - cholesky)) <= 1e-10 * np.max(np.abs(lu))


def test_one_symbolic_factorisation_per_slab() -> None:
    # the Jacobian's values go into the same PETSc matrix: MUMPS analyses it once per slab
    # and factorises it once per Newton iteration (observed: iterations [4, 3])
    from petsc4py import PETSc

    PETSc.Log.begin()
    symbolic, numeric = (PETSc.Log.Event(f"MatLUFactor{e}") for e in ("Sym", "Num"))
    case = ReactionDiffusion(1, 1)
    problem = case.problem()
    for n in range(2):
        case.enter(n)
        counts = [e.getPerfInfo()["count"] for e in (symbolic, numeric)]
        problem.solve()
        assert problem.iterations >= 2
        assert symbolic.getPerfInfo()["count"] - counts[0] == 1
        assert numeric.getPerfInfo()["count"] - counts[1] == problem.iterations
        case.next_guess()
    problem.destroy()


# --- 4. MPI = serial --------------------------------------------------------------------------


def test_mpi_equals_serial() -> None:
    # observed (2 ranks): e_T equal to 2.5e-15 relative, residual histories to 1.3e-15 of
    # the first residual, the same iterations [4, 3]
    parallel = ReactionDiffusion(1, 1, MPI.COMM_WORLD).run(slabs=2)
    serial = ReactionDiffusion(1, 1, MPI.COMM_SELF).run(slabs=2)
    assert parallel["iterations"] == serial["iterations"]
    assert abs(parallel["e_T"] - serial["e_T"]) <= 1e-10 * serial["e_T"]
    assert parallel["dofs"] == serial["dofs"]
    for a, b in zip(parallel["histories"], serial["histories"], strict=True):
        assert np.allclose(a, b, rtol=1e-8, atol=1e-10 * b[0])


def test_rebuild_takes_changed_slab_data() -> None:
    # the upwind data enter the once-per-slab vector b: after a change within the slab,
    # rebuild() gives what a new problem gives (observed: 4 iterations each, equal)
    case = ReactionDiffusion(1, 1)
    case.enter(0)
    problem = case.problem(petsc_options={"snes_rtol": 1e-12})
    assert problem.tolerances[0] == 1e-12
    problem.solve()
    before = case.u.coefficients.x.array.copy()
    case.first.value = 0.5  # u_minus = u_0 / 2
    problem.rebuild()
    case.u.coefficients.x.array[:] = 0.0  # the same initial guess for both
    problem.solve()
    rebuilt = case.u.coefficients.x.array.copy()
    fresh = case.problem(petsc_options={"snes_rtol": 1e-12})
    case.u.coefficients.x.array[:] = 0.0
    fresh.solve()
    assert fresh.iterations >= 3
    scale = np.max(np.abs(rebuilt))
    assert np.max(np.abs(rebuilt - before)) > 1e-2 * scale
    assert np.max(np.abs(rebuilt - case.u.coefficients.x.array)) <= 1e-12 * scale
    problem.destroy()
    fresh.destroy()


# --- 5. errors --------------------------------------------------------------------------------


def test_failed_newton_raises_naming_the_slab() -> None:
    case = ReactionDiffusion(1, 1)
    case.enter(0)
    problem = case.problem(petsc_options={"snes_max_it": 1})
    with pytest.raises(RuntimeError, match=r"slab \[0, 0.125\].*last residual norm"):
        problem.solve()
    problem.destroy()


def test_bad_arguments() -> None:
    case = ReactionDiffusion(1, 1)
    st = case.st
    with pytest.raises(ValueError, match="rank 1"):
        SpaceTimeNonlinearProblem(st.trial_function() * st.test_function() * st.dQ, case.u, st)
    with pytest.raises(TypeError, match="SpaceTimeFunction"):
        SpaceTimeNonlinearProblem(case.F, case.u.coefficients, st)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="SpaceTimeForm"):
        derivative(case.F.integrands[st.dQ], case.u)  # type: ignore[arg-type]


# --- 6. rates (slow) --------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("k", [1, 2, 3])
def test_rates(k: int) -> None:
    # observed: fitted 1.91 (k = 1), 2.96 (k = 2), 4.08 (k = 3, on T = 0.125 to halve the
    # 60 s of its level 4); at most 4 Newton iterations a slab; 11, 38 and 74 s (loaded)
    levels = [1, 2, 3, 4]
    tic = time.perf_counter()
    errors, iterations = [], []
    for level in levels:
        result = ReactionDiffusion(k, level, t_end=0.125 if k == 3 else 0.25).run()
        errors.append(result["e_T"])
        iterations.append(max(result["iterations"]))
    h = H0 * 2.0 ** -np.array(levels, dtype=float)
    rate = np.polyfit(np.log(h), np.log(errors), 1)[0]
    print(
        f"k = {k}: e_T {errors}, EOC {eoc(errors, h)}, fitted {rate:.2f}, "
        f"max iterations {iterations}, {time.perf_counter() - tic:.1f} s"
    )
    assert rate >= k + 0.8, (errors, rate)
    assert max(iterations) <= 6
