"""Tests for the UFL space-time form layer (:mod:`dolfinx_st.integration.forms`).

Every test asserts a mathematical identity of the discrete space-time integrals:

1. the moment-fitted cut rules are exact on :math:`Q^{lin}` for polynomials within their
   degrees (straight moving cut, closed form), and agree with the subdivision rules of
   :mod:`dolfinx_st.integration.measures` for a rotating cut (gradient of
   :math:`\\phi^{lin}` changing in time);
2. on cells inside for the whole slab (deformed by :math:`\\Theta_h` near the interface)
   the mapped mass and stiffness functionals and matrices equal plain dolfinx on
   ``mapping.deformed_mesh(t_j)`` summed with the same Gauss rule in time;
3. :math:`\\int_{Q_h} f` of a smooth callable converges to the subdivision reference when
   the degrees of the rules increase;
4. isoparametric identities: :math:`y_0 = \\hat x_0 + D_0` lies in
   :math:`V_h \\circ \\Theta_h^{-1}`, so :math:`D_t y_0 = 0`, :math:`\\nabla y_0 = e_0`;
   :math:`D_t t = 1`; and the divergence theorem on :math:`Q_h`;
5. the slab-end and interface measures against the subdivision rules (kite) and closed
   forms (circle, P1 geometry);
6. the fitted weights' statistics;
7. MPI = serial (functionals and a ghost-penalty-stabilised projection);
8. argument errors.

Kite: ``load_case("kite")`` level 2 (h = 0.225, 510 cells), slab [0.125, 0.15625], k = 2.
"""

from __future__ import annotations

import math

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest
import ufl
from dolfinx import fem

from dolfinx_st import (
    FEBlending,
    IdentityMapping,
    SmoothBlending,
    SpaceTimeMapping,
    TimeSlab,
    create_box_mesh,
    load_case,
)
from dolfinx_st.discretisation.assembly import SpaceTimeLinearProblem
from dolfinx_st.discretisation.ghost_penalty import PatchGhostPenalty
from dolfinx_st.integration import measures
from dolfinx_st.integration.compiled import CompiledSpaceTimeForm, assemble_scalar
from dolfinx_st.integration.space import SpaceTimeFunctionSpace

KITE = load_case("kite")
LEVEL = 2
T0 = 0.125
BLENDINGS = {"fe": FEBlending(), "smooth": SmoothBlending(0.1, 4)}

# --- helpers --------------------------------------------------------------------------


def straight(x, t):
    """Straight moving cut: Omega(t) = {x < 0.3 + 0.4 t - 0.1 y} in the unit square."""
    return x[0] - 0.3 - 0.4 * t + 0.1 * x[1]


def rotating(x, t):
    """A line through (0.5, 0.45) rotating in time: grad phi_lin changes with t."""
    angle = 0.3 + 0.8 * t
    return (x[0] - 0.5) * np.cos(angle) + (x[1] - 0.45) * np.sin(angle)


def exact(a: int, b: int, c: int) -> float:
    """Integral of x^a y^b t^c over the straight cut of Q = (0, 1)^2 x (0, 1).

    The x-integral in closed form, y and t by 12-point Gauss (exact: polynomial of degree
    a + b + c + 1 <= 23).
    """
    g, w = np.polynomial.legendre.leggauss(12)
    g, w = 0.5 * (g + 1), 0.5 * w
    y, t = np.meshgrid(g, g, indexing="ij")
    upper = 0.3 + 0.4 * t - 0.1 * y
    return float(np.einsum("i,j,ij->", w, w, upper ** (a + 1) / (a + 1) * y**b * t**c))


def unit_square_mapping(mapping_type, levelset, comm=MPI.COMM_WORLD, q_t=1):
    mesh = create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], 0.2, kind="structured")
    mapping = mapping_type(mesh, 2, q_t, outside_box="ignore")  # the cut meets the box
    mapping.update(levelset, TimeSlab(0.0, 1.0, q_t))
    return mapping


def kite_mapping(blending, comm=MPI.COMM_WORLD, level=LEVEL, degree=2):
    mesh = create_box_mesh(comm, *KITE.box, KITE.mesh_size(level), kind="structured")
    mapping = SpaceTimeMapping(mesh, degree, degree, blending=blending)
    mapping.update(KITE.levelset, TimeSlab(T0, T0 + KITE.time_step(level), degree))
    return mapping


_KITE_CACHE: dict[str, SpaceTimeMapping] = {}


@pytest.fixture(params=list(BLENDINGS), scope="module")
def kite(request) -> SpaceTimeMapping:
    """The kite mapping (level 2, k = 2) of one blending; never updated by the tests."""
    if request.param not in _KITE_CACHE:
        _KITE_CACHE[request.param] = kite_mapping(BLENDINGS[request.param])
    return _KITE_CACHE[request.param]


def owned_inside_cells(mapping) -> np.ndarray:
    """Owned cells inside for the whole slab (inside and not cut)."""
    nown = mapping.mesh.topology.index_map(mapping.mesh.topology.dim).size_local
    mask = (mapping.inside_cells & ~mapping.cut_cells)[:nown]
    return np.flatnonzero(mask).astype(np.int32)


def smooth_background(x):
    return np.sin(1.3 * x[0] + 0.4) * np.cos(0.9 * x[1]) + 0.2 * x[0]


def relative(value: float, reference: float) -> float:
    return abs(value - reference) / abs(reference)


# --- 1. exactness of the cut rules on Q^lin ---------------------------------------------

MONOMIALS = [(0, 0, 0), (1, 1, 1), (2, 0, 2), (0, 3, 0), (1, 2, 2), (3, 0, 2), (0, 0, 3)]


@pytest.mark.parametrize("mapping_type", [IdentityMapping, SpaceTimeMapping])
def test_polynomials_exact_on_straight_cut(mapping_type) -> None:
    # linear phi: Theta_h = id (|D| ~ 1e-16 for SpaceTimeMapping). quadrature_degree 3,
    # cut_time_points 3: the fitted weights are exact for spatial degree <= 3, time
    # degree <= 2 (t^3 also comes out exact here); inside cells: Gauss, exact anyway.
    # observed: relative errors <= 2e-15.
    mapping = unit_square_mapping(mapping_type, straight)
    st = SpaceTimeFunctionSpace(mapping, 1, 1, quadrature_degree=3, cut_time_points=3).update()
    x, t = st.x, st.t
    for a, b, c in MONOMIALS:
        value = assemble_scalar(st, x[0] ** a * x[1] ** b * t**c * st.dQ)
        assert relative(value, exact(a, b, c)) < 1e-13, (a, b, c, value, exact(a, b, c))
    # the check can fail: spatial degree 4 > quadrature_degree is not integrated exactly
    # (observed relative error 1.1e-4)
    value = assemble_scalar(st, x[0] ** 4 * st.dQ)
    assert relative(value, exact(4, 0, 0)) > 1e-7


def test_rotating_cut_matches_subdivision_rule() -> None:
    # phi_lin(x, t) = sum_i l_i(t) phi_i(x): linear in x, its gradient turns with t (q_t = 2).
    # The fitted weights (moments from the subdivision rule) against the subdivision rule
    # at spatial degree 8, 12 Gauss points per time piece (itself converged to 6e-16).
    # The cut parts' moments are not polynomial in tau here, so the rule sizes are pinned:
    # observed 2e-12 with cut_time_points 5 (7 moment points per piece), 4e-14 with 6.
    # (The default for k_t = 1, cut_time_points 3 / 5 moment points, gives 1e-10 for
    # |Q^lin| and 2.7e-9 for x y t.)
    mapping = unit_square_mapping(IdentityMapping, rotating, q_t=2)
    for cut_time_points in (5, 6):
        st = SpaceTimeFunctionSpace(
            mapping, 1, 1, quadrature_degree=3, cut_time_points=cut_time_points
        ).update()
        x, t = st.x, st.t
        for a, b, c in MONOMIALS[:5]:
            value = assemble_scalar(st, x[0] ** a * x[1] ** b * t**c * st.dQ)
            reference = measures.integrate_spacetime(
                mapping,
                lambda y, s, a=a, b=b, c=c: y[0] ** a * y[1] ** b * s**c,
                degree=8,
                time_points=12,
            )
            assert relative(value, reference) < 1e-10, (cut_time_points, a, b, c)


# --- 2. mapped mass and stiffness on inside cells = dolfinx on the deformed mesh ----------


def _time_constant_function(st, g):
    w = st.function("g")
    w.coefficients.x.array.reshape(-1, st.num_time_dofs)[:] = g.x.array[:, None]
    return w


def test_inside_cells_match_deformed_mesh(kite) -> None:
    mapping = kite
    st = SpaceTimeFunctionSpace(mapping, 2, 2).update()
    comm = mapping.mesh.comm
    inside = owned_inside_cells(mapping)
    # non-trivial: Theta_h deforms some of these cells (observed max |D| = 0.0145 / 0.0144)
    deformation = np.stack([d.x.array.reshape(-1, 2) for d in mapping.deformation])
    local = np.abs(deformation[:, mapping.space.cell_dofs[inside]]).max(initial=0.0)
    assert comm.allreduce(local, op=MPI.MAX) > 1e-3
    assert comm.allreduce(st.cells_of("Q", 1).size) > 0  # the deformed inside part

    g = fem.Function(st.scalar_space)
    g.interpolate(smooth_background)
    w = _time_constant_function(st, g)
    indicator = fem.Function(fem.functionspace(mapping.mesh, ("DG", 0)))
    indicator.x.array[inside] = 1.0
    indicator.x.scatter_forward()
    grad = st.grad(w.value)
    mass = assemble_scalar(st, indicator * w.value**2 * st.dQ)
    stiffness = assemble_scalar(st, indicator * ufl.inner(grad, grad) * st.dQ)

    # reference: Gauss-Legendre in time (st.time_points), dolfinx on Omega_h(t_j)
    slab = mapping.current_slab()
    tau, weights = np.polynomial.legendre.leggauss(st.time_points)
    tau, weights = 0.5 * (tau + 1.0), 0.5 * weights * slab.dt
    mass_ref = stiffness_ref = 0.0
    for tau_j, w_j in zip(tau, weights, strict=True):
        moved = mapping.deformed_mesh(float(slab.to_physical(tau_j)))
        V = fem.functionspace(moved, ("Lagrange", 2))
        assert np.array_equal(V.dofmap.list, st.scalar_space.dofmap.list)
        g_moved = fem.Function(V)
        g_moved.x.array[:] = g.x.array
        tags = dolfinx.mesh.meshtags(moved, 2, inside, np.ones(inside.size, dtype=np.int32))
        dx = ufl.Measure(
            "dx",
            domain=moved,
            subdomain_data=tags,
            metadata={"quadrature_degree": st.quadrature_degree},
        )
        m = fem.assemble_scalar(fem.form(g_moved**2 * dx(1)))
        s = fem.assemble_scalar(fem.form(ufl.inner(ufl.grad(g_moved), ufl.grad(g_moved)) * dx(1)))
        mass_ref += w_j * comm.allreduce(m)
        stiffness_ref += w_j * comm.allreduce(s)
    # observed: 1.0e-15 (mass), 4e-16 (stiffness)
    assert relative(mass, mass_ref) < 1e-12
    assert relative(stiffness, stiffness_ref) < 1e-12


def test_matrices_apply_to_functionals(kite) -> None:
    """A g . g of u v dQ and grad u . grad v dQ = the functionals of g (all cells)."""
    st = SpaceTimeFunctionSpace(kite, 2, 2).update()
    g = fem.Function(st.scalar_space)
    g.interpolate(smooth_background)
    w = _time_constant_function(st, g)
    u, v = st.trial_function(), st.test_function()
    gw = st.grad(w.value)
    cases = [
        (u * v * st.dQ, w.value**2 * st.dQ),
        (ufl.inner(st.grad(u), st.grad(v)) * st.dQ, ufl.inner(gw, gw) * st.dQ),
    ]
    for a, functional in cases:
        problem = SpaceTimeLinearProblem(a, v * st.dQ, st)
        A, b = problem.assemble()
        x = A.createVecRight()
        nt = st.num_time_dofs
        x.array[:] = w.coefficients.x.array.reshape(-1, nt)[problem._active_local].ravel()
        y = A.createVecLeft()
        A.mult(x, y)
        value = y.dot(x)
        # observed: <= 2.3e-15
        assert relative(value, assemble_scalar(st, functional)) < 1e-12
        # and b = int v: b . x = int_Q g
        assert relative(b.dot(x), assemble_scalar(st, w.value * st.dQ)) < 1e-12
        for obj in (x, y):
            obj.destroy()
        problem.destroy()


@pytest.mark.parametrize("time_degree", [0, 1, 2])
def test_factorised_assembly_equals_blocked(kite, monkeypatch, time_degree) -> None:
    """Assembled through the blocks of the time factors, A and b equal the blocked assembly.

    The form uses all four pairs (value, derivative) x (value, derivative) of trial and test
    factors, on inside, deformed and cut cells and at the slab start; k_t = 0 has no
    derivative factor (it is zero).
    """
    st = SpaceTimeFunctionSpace(kite, 2, time_degree).update()
    u, v = st.trial_function(), st.test_function()
    w = ufl.as_vector([1.0 - st.x[1] ** 2, 0.3 * st.x[0]])
    a = (
        (st.dt(u) + ufl.dot(w, st.grad(u))) * v * st.dQ
        + (1.0 + st.x[0] ** 2) * ufl.inner(st.grad(u), st.grad(v)) * st.dQ
        + 0.7 * u * st.dt(v) * st.dQ
        + 0.2 * st.dt(u) * st.dt(v) * st.dQ
        + u * v * st.dOmega_start
    )
    L = (st.x[0] + st.t) * v * st.dQ + 0.4 * st.dt(v) * st.dQ + v * st.dOmega_start

    def assembled():
        problem = SpaceTimeLinearProblem(a, L, st)
        A, b = problem.assemble()
        dense, rhs = A.convert("dense").getDenseArray().copy(), b.array.copy()
        problem.destroy()
        return dense, rhs

    A_factorised, b_factorised = assembled()
    monkeypatch.setattr(st.factorisation, "split", lambda *args: None)
    A_blocked, b_blocked = assembled()
    # observed: <= 4e-16 relative to the largest entry
    scale = np.abs(A_blocked).max()
    assert np.abs(A_factorised - A_blocked).max() <= 1e-13 * scale
    assert np.abs(b_factorised - b_blocked).max() <= 1e-13 * np.abs(b_blocked).max()


# --- 3. cut cells against a refined reference ---------------------------------------------


def smooth_callable(y, t):
    return np.cos(y[0]) * np.exp(y[1] * t)


def test_callable_converges_to_subdivision_reference(kite) -> None:
    reference = measures.integrate_spacetime(kite, smooth_callable, degree=14, time_points=10)
    # reference self-check: degree 16 / 12 points changes it by 3e-17
    errors = []
    for degree, points in ((2, 2), (4, 3), (6, 5)):
        st = SpaceTimeFunctionSpace(
            kite, 2, 2, quadrature_degree=degree, time_points=points, cut_time_points=points
        ).update()
        value = assemble_scalar(st, st.coefficient(smooth_callable) * st.dQ)
        errors.append(relative(value, reference))
    # observed FE: 3.6e-7, 8.2e-10, 2.7e-14; smooth: 2.6e-7, 6.2e-10, 1.3e-15.
    # (Higher degrees stop improving: (8, 6) gives 2.6e-13 and (10, 8) 4.8e-12, also for
    # f = 1; the monomial fit of the cut weights loses digits there.)
    assert errors[0] > 10 * errors[1] > 100 * errors[2], errors
    assert errors[2] < 1e-11
    # defaults (quadrature_degree 6, cut_time_points 7)
    st = SpaceTimeFunctionSpace(kite, 2, 2).update()
    value = assemble_scalar(st, st.coefficient(smooth_callable) * st.dQ)
    assert relative(value, reference) < 1e-9


# --- 4. mapped time derivative and gradient (isoparametric) --------------------------------


def test_isoparametric_coordinate_and_time(kite) -> None:
    mapping = kite
    st = SpaceTimeFunctionSpace(mapping, 2, 2).update()  # k_s = q_s, k_t = q_t
    nt = st.num_time_dofs
    volume = assemble_scalar(st, 1.0 * st.dQ)
    # y_0 = x_0 + D_0(x, t) at each time node
    X = st.scalar_space.tabulate_dof_coordinates()
    y = st.function("y")
    blocks = y.coefficients.x.array.reshape(-1, nt)
    for j, D in enumerate(mapping.deformation):
        blocks[:, j] = X[:, 0] + D.x.array.reshape(-1, st.gdim)[:, 0]
    e0 = ufl.as_vector([1.0, 0.0])
    dty = assemble_scalar(st, st.dt(y.value) ** 2 * st.dQ)
    grad_err = assemble_scalar(st, ufl.inner(st.grad(y.value) - e0, st.grad(y.value) - e0) * st.dQ)
    # observed: 2e-29 and 3.4e-29 relative to |Q_h|
    assert dty <= 1e-20 * volume
    assert grad_err <= 1e-20 * volume
    # without the mapping term the reference time derivative of y_0 is not zero
    # (observed 1.4e-5 (FE), 2.0e-4 (smooth) times |Q_h|)
    dhat = ufl.replace(y.value, {st.time_basis_values: st.time_basis_derivatives})
    assert assemble_scalar(st, dhat**2 * st.dQ) > 1e-7 * volume

    # .at(t_j) is block j
    slab = mapping.current_slab()
    t_end = float(slab.to_physical(1.0))
    assert np.allclose(y.at(t_end).x.array, blocks[:, -1], rtol=0, atol=1e-14)

    # u = t (time only): D_t u = 1, so int D_t u = |Q_h|
    time_function = st.function("t")
    time_function.coefficients.x.array.reshape(-1, nt)[:] = slab.to_physical(slab.tau)[None, :]
    value = assemble_scalar(st, st.dt(time_function.value) * st.dQ)
    # observed: 5e-14 against the subdivision rule, 2e-16 against 1 dQ
    assert relative(value, measures.spacetime_volume(mapping)) < 1e-10
    assert relative(value, volume) < 1e-13


def test_divergence_theorem_on_mapped_domain(kite) -> None:
    """int_Q div w = int_I int_Gamma(t) w . n (Omega_h(t) is inside the box)."""
    st = SpaceTimeFunctionSpace(kite, 2, 2).update()
    x = st.x
    w = ufl.as_vector([x[0] ** 2 * x[1], ufl.sin(x[1]) + x[0]])
    lhs = assemble_scalar(st, st.div(w) * st.dQ)
    rhs = assemble_scalar(st, ufl.dot(w, st.n) * st.dGamma)
    # observed: 1.7e-12
    assert relative(lhs, rhs) < 1e-9
    lhs = assemble_scalar(st, 2.0 * st.dQ)
    rhs = assemble_scalar(st, ufl.dot(x, st.n) * st.dGamma)
    assert relative(lhs, rhs) < 1e-9  # observed 1.5e-13


# --- 5. slab-end and interface measures -----------------------------------------------------


def test_slab_end_and_interface_measures_kite(kite) -> None:
    st = SpaceTimeFunctionSpace(kite, 2, 2).update()
    # observed relative differences to the subdivision rules: 4e-14 (end, start, Q),
    # 7e-12 (interface: the Nanson factor on the fitted rule; the reference itself moves by
    # 3e-12 from the default to degree 12 / 10 time points)
    pairs = [
        (1.0 * st.dOmega_end, measures.domain_measure_at(kite, 1.0)),
        (1.0 * st.dOmega_start, measures.domain_measure_at(kite, 0.0)),
        (1.0 * st.dGamma, measures.spacetime_interface_measure(kite)),
        (1.0 * st.dQ, measures.spacetime_volume(kite)),
    ]
    for form, reference in pairs:
        assert relative(assemble_scalar(st, form), reference) < 1e-8, list(form.integrands)


def test_circle_measures_p1_geometry() -> None:
    """phi = |x| - R(t), R = 0.5 + 0.1 t, IdentityMapping: O(h^2) to the closed forms."""

    def radius(t):
        return 0.5 + 0.1 * t

    t1 = 0.5
    closed = np.array(
        [
            math.pi * radius(t1) ** 2,  # |Omega(t_1)|
            math.pi * radius(0.0) ** 2,  # |Omega(t_0)|
            math.pi * (radius(t1) ** 2 - radius(0.0) ** 2) / 0.1,  # int 2 pi R dt
            math.pi * (radius(t1) ** 3 - radius(0.0) ** 3) / 0.3,  # int pi R^2 dt
        ]
    )
    errors = []
    for h in (0.2, 0.1):
        mesh = create_box_mesh(MPI.COMM_WORLD, [-1.0, -1.0], [1.0, 1.0], h, kind="structured")
        mapping = IdentityMapping(mesh, 1, 1)
        mapping.update(lambda x, t: np.sqrt(x[0] ** 2 + x[1] ** 2) - radius(t), TimeSlab(0, t1, 1))
        st = SpaceTimeFunctionSpace(mapping, 1, 1).update()
        values = [
            assemble_scalar(st, 1.0 * measure)
            for measure in (st.dOmega_end, st.dOmega_start, st.dGamma, st.dQ)
        ]
        errors.append(np.abs(np.array(values) - closed) / closed)
    # observed h = 0.2: 2.2e-2, 2.6e-2, 7.0e-3, 2.4e-2; h = 0.1: 5.3e-3, 7.1e-3, 1.7e-3, 6.0e-3
    assert np.all(errors[1] < 1e-2), errors
    assert np.all(errors[0] / errors[1] > 3.0), errors  # second order


# --- 6. fitted weights ----------------------------------------------------------------------


@pytest.mark.skip_in_parallel  # serial counts; the parallel reduction is tested below
def test_weight_statistics() -> None:
    # straight cut, k_s = 1, quadrature_degree 3, cut_time_points 3 (exactness: test 1).
    # observed: 2592 factors, 829 negative (32 %), most negative -1.084, largest 3.29
    mapping = unit_square_mapping(IdentityMapping, straight)
    st = SpaceTimeFunctionSpace(mapping, 1, 1, quadrature_degree=3, cut_time_points=3).update()
    stats = st.weight_statistics()
    assert all(math.isfinite(v) for v in stats.values())
    assert stats["num_weights"] > 0
    assert 0 < stats["num_negative"] < stats["num_weights"]
    assert -5.0 < stats["most_negative"] < 0.0 < stats["largest"] < 10.0
    # kite, k = 2, defaults (FE and smooth blending alike: the fit is on Q^lin).
    # observed: 25344 factors, 8492 negative (34 %), most negative -0.171, largest 1.198
    if "fe" not in _KITE_CACHE:
        _KITE_CACHE["fe"] = kite_mapping(BLENDINGS["fe"])
    st = SpaceTimeFunctionSpace(_KITE_CACHE["fe"], 2, 2).update()
    stats = st.weight_statistics()
    assert all(math.isfinite(v) for v in stats.values())
    assert 0 < stats["num_negative"] < stats["num_weights"]
    assert -1.0 < stats["most_negative"] < 0.0 < stats["largest"] < 5.0


def test_weight_statistics_reduction_on_two_ranks() -> None:
    # the statistics are reduced over the ranks (buffer Allreduce): on COMM_WORLD they equal
    # the serial ones; this once deadlocked on 2 ranks (an array through pickle-based MAX)
    stats = []
    for comm in (MPI.COMM_WORLD, MPI.COMM_SELF):
        mesh = create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], 0.2, kind="structured")
        mapping = IdentityMapping(mesh, 2, 1, outside_box="ignore")
        mapping.update(straight, TimeSlab(0.0, 1.0, 1))
        st = SpaceTimeFunctionSpace(mapping, 1, 1, quadrature_degree=3, cut_time_points=3)
        stats.append(st.update().weight_statistics())
    world, serial = stats
    assert world["num_weights"] == serial["num_weights"] > 0
    assert world["num_negative"] == serial["num_negative"]
    assert world["most_negative"] == pytest.approx(serial["most_negative"], rel=1e-12)
    assert world["largest"] == pytest.approx(serial["largest"], rel=1e-12)


# --- 7. MPI = serial ------------------------------------------------------------------------


def _functionals_and_projection(comm) -> tuple[np.ndarray, dict[str, float]]:
    mapping = kite_mapping(SmoothBlending(0.1, 4), comm=comm)
    st = SpaceTimeFunctionSpace(mapping, 2, 2).update()
    x = st.x
    f = st.coefficient(KITE.solution)
    values = [
        assemble_scalar(st, 1.0 * st.dQ),
        assemble_scalar(st, ufl.sin(x[0]) * st.t * st.dQ),
        assemble_scalar(st, x[1] ** 2 * st.dOmega_end),
        assemble_scalar(st, ufl.dot(x, st.n) * st.dGamma),
    ]
    u, v = st.trial_function(), st.test_function()
    problem = SpaceTimeLinearProblem(
        u * v * st.dQ, f * v * st.dQ, st, penalty=PatchGhostPenalty(st, 0.05)
    )
    uh = problem.solve()
    values += [
        assemble_scalar(st, uh.value**2 * st.dQ),
        assemble_scalar(st, (uh.value - f) ** 2 * st.dQ),
        assemble_scalar(st, uh.value * st.dOmega_end),
        assemble_scalar(st, st.dt(uh.value) * st.dQ),
        float(problem.num_active_dofs),
    ]
    problem.destroy()
    return np.array(values)


def test_mpi_equals_serial() -> None:
    # observed: largest relative difference 7.5e-15 (2 ranks).
    # (the fitted weights' statistics are not compared: weight_statistics() deadlocks on
    # more than one rank, see test_weight_statistics_reduction_on_two_ranks)
    parallel = _functionals_and_projection(MPI.COMM_WORLD)
    serial = _functionals_and_projection(MPI.COMM_SELF)
    assert np.all(np.abs(parallel - serial) <= 1e-10 * np.abs(serial)), (parallel, serial)
    # the projection is accurate (so the equality is about a meaningful solution)
    assert parallel[5] < 1e-4 * parallel[4]


# --- 8. errors ------------------------------------------------------------------------------


def test_assemble_before_update_raises() -> None:
    mesh = create_box_mesh(MPI.COMM_WORLD, [-1.0, -1.0], [1.0, 1.0], 0.5, kind="structured")
    mapping = SpaceTimeMapping(mesh, 1, 1)
    st = SpaceTimeFunctionSpace(mapping, 1, 1)  # the mapping has no slab yet
    u, v = st.trial_function(), st.test_function()
    problem = SpaceTimeLinearProblem(u * v * st.dQ, v * st.dQ, st)
    mapping.update(lambda x, t: np.sqrt(x[0] ** 2 + x[1] ** 2) - 0.6, TimeSlab(0.0, 0.5, 1))
    with pytest.raises(RuntimeError, match="update"):
        assemble_scalar(st, 1.0 * st.dQ)
    with pytest.raises(RuntimeError, match="update"):
        problem.assemble()
    st.update()
    assert assemble_scalar(st, 1.0 * st.dQ) > 0.0
    # the mapping moves to the next slab: stale until st.update() again
    mapping.update(lambda x, t: np.sqrt(x[0] ** 2 + x[1] ** 2) - 0.6, TimeSlab(0.5, 1.0, 1))
    with pytest.raises(RuntimeError, match="update"):
        assemble_scalar(st, 1.0 * st.dQ)
    with pytest.raises(RuntimeError, match="update"):
        st.weight_statistics()
    problem.destroy()


def test_bad_arguments() -> None:
    mesh = create_box_mesh(MPI.COMM_WORLD, [-1.0, -1.0], [1.0, 1.0], 0.5, kind="structured")
    mapping = IdentityMapping(mesh, 1, 1)
    with pytest.raises(ValueError, match="k_s"):
        SpaceTimeFunctionSpace(mapping, 0, 1)
    with pytest.raises(ValueError, match="k_s"):
        SpaceTimeFunctionSpace(mapping, 1.5, 1)
    with pytest.raises(ValueError, match="k_t"):
        SpaceTimeFunctionSpace(mapping, 1, -1)
    with pytest.raises(ValueError, match="time_points"):
        SpaceTimeFunctionSpace(mapping, 1, 1, time_points=-2)
    st = SpaceTimeFunctionSpace(mapping, 1, 1)
    u, v = st.trial_function(), st.test_function()
    a = u * v * st.dQ
    with pytest.raises(ValueError, match="rank"):
        SpaceTimeLinearProblem(a, a, st)  # bilinear a passed as L
    with pytest.raises(ValueError, match="rank"):
        SpaceTimeLinearProblem(v * st.dQ, v * st.dQ, st)  # linear a
    with pytest.raises(ValueError, match="arities"):
        (a + v * st.dGamma).rank  # different arities on different measures
    with pytest.raises(ValueError, match="functional"):
        assemble_scalar(st, CompiledSpaceTimeForm(st, v * st.dQ))


def test_mixed_arities_on_one_measure_raise() -> None:
    mesh = create_box_mesh(MPI.COMM_WORLD, [-1.0, -1.0], [1.0, 1.0], 0.5, kind="structured")
    st = SpaceTimeFunctionSpace(IdentityMapping(mesh, 1, 1), 1, 1)
    u, v = st.trial_function(), st.test_function()
    with pytest.raises(ValueError, match="arities"):
        (u * v * st.dQ + v * st.dQ).rank


@pytest.mark.parametrize("name", ["quadrature_degree", "time_points", "cut_time_points"])
def test_zero_rule_sizes_raise(name) -> None:
    mesh = create_box_mesh(MPI.COMM_WORLD, [-1.0, -1.0], [1.0, 1.0], 0.5, kind="structured")
    mapping = IdentityMapping(mesh, 1, 1)
    with pytest.raises(ValueError, match=name):
        SpaceTimeFunctionSpace(mapping, 1, 1, **{name: 0})


def test_nan_from_a_callable_raises_on_every_rank() -> None:
    # a NaN on one rank only: every rank raises (no rank is left in a collective call)
    comm = MPI.COMM_WORLD
    mesh = create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], 0.25, kind="structured")
    mapping = IdentityMapping(mesh, 1, 1, outside_box="ignore")
    mapping.update(straight, TimeSlab(0.0, 1.0, 1))
    st = SpaceTimeFunctionSpace(mapping, 1, 1).update()

    def bad(x, t):
        values = np.ones(x.shape[1])
        if comm.rank == comm.size - 1:
            values[0] = np.nan
        return values

    with pytest.raises(ValueError, match="NaN"):
        assemble_scalar(st, st.coefficient(bad) * st.dQ)


def test_old_homes_still_work_with_a_deprecation_warning() -> None:
    # issue 21 split integration/forms.py: the old module path and the old (kind, part)
    # methods of the space give the same objects and values, with a DeprecationWarning
    import dolfinx_st.integration.compiled as compiled
    import dolfinx_st.integration.forms as forms
    import dolfinx_st.integration.space as space
    from dolfinx_st.integration.forms import Part
    from dolfinx_st.integration.time_factorisation import time_block_weights

    with pytest.warns(DeprecationWarning, match="moved to dolfinx_st.integration.space"):
        assert forms.SpaceTimeFunctionSpace is space.SpaceTimeFunctionSpace
    with pytest.warns(DeprecationWarning, match="moved to dolfinx_st.integration.compiled"):
        assert forms.assemble_scalar is compiled.assemble_scalar
    with pytest.raises(AttributeError):
        _ = forms.no_such_name
    mapping = unit_square_mapping(IdentityMapping, straight)
    st = SpaceTimeFunctionSpace(mapping, 1, 1, quadrature_degree=3, cut_time_points=3).update()
    table = st.quadrature[st.dQ, Part.CUT].table
    with pytest.warns(DeprecationWarning, match=r"st.quadrature\[measure, part\].table"):
        old = st.time_table("Q", 2)
    assert np.array_equal(old["tau"], table.tau) and np.array_equal(old["psi"], table.psi)
    with pytest.warns(DeprecationWarning, match="time_block_weights"):
        steady = st.time_block_weights("Q", Part.FIXED, (0, 1), -1, 2)
    expected = time_block_weights(st.quadrature[st.dQ, Part.FIXED].table, (0, 1), 2, None)
    assert np.array_equal(steady, expected)
    with pytest.warns(DeprecationWarning, match="SpaceTimeMeasure.parts"):
        assert st.parts("interface") == (Part.CUT,)
