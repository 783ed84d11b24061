r"""Nitsche's method on the moving boundary and the public slab transfer ``st.previous``.

The heat equation :math:`\partial_t u - \Delta u = f` in :math:`\Omega(t)`, :math:`u = g` on
:math:`\Gamma(t)`, by space-time DG in time (upwind at :math:`t_{n-1}` through
:meth:`SpaceTimeFunctionSpace.previous`) with the symmetric Nitsche terms on ``st.dGamma``,

.. math::
    -\int\!\!\int_\Gamma (\partial_n u\,v + \partial_n v\,(u - g))
    + \lambda\frac{k^2}{h}\int\!\!\int_\Gamma (u - g) v,

on a disc that moves and grows. Facts checked (serially and on 2 ranks):

- consistency: an exact solution in :math:`V_h^n` (linear in x and t at k = 1, linear in x
  and quadratic in t at k = 2 with q_s = 2, where :math:`u\circ\Theta_h` stays in the
  space) is reproduced to :math:`\le 10^{-9}` relative in :math:`L^2(\Omega_h(T))` at the
  default settings, with FE blending (transfer by inverse maps) and smooth blending;
- the transfer: with smooth blending the slab ends coincide (no Newton), with FE blending
  they do not and no point fails; bad use raises.
"""

from __future__ import annotations

import warnings

from mpi4py import MPI

import numpy as np
import pytest
import ufl
from dolfinx import fem
from ufl.algorithms.apply_derivatives import apply_derivatives

from dolfinx_st import (
    PatchGhostPenalty,
    SpaceTimeFunctionSpace,
    SpaceTimeLinearProblem,
    SpaceTimeMapping,
    TimeSlab,
    assemble_scalar,
    create_box_mesh,
    time_slabs,
)


def _phi(x, t):
    return np.sqrt((x[0] - 0.3 * t) ** 2 + (x[1] - 0.1 * t) ** 2) - 0.6 - 0.1 * t


def _linear(x, t):
    return 1.0 + x[0] + 2.0 * x[1] + 3.0 * t


def _quadratic_in_t(x, t):
    return 1.0 + x[0] - 2.0 * x[1] + 3.0 * t - 2.0 * t * t


def _nitsche_heat(k, blending, level, exact, *, lam=20.0, t_end=0.5, robin=None):
    """Solve the Nitsche heat problem; per slab ||u - u_h||/||u|| on Omega_h(t_n).

    ``robin=beta``: the Robin condition d_n u + beta u = r instead (natural, no Nitsche).
    """
    h = 0.4 * 2.0**-level
    mesh = create_box_mesh(MPI.COMM_WORLD, (-1.0, -1.0), (1.0, 1.0), h, kind="structured")
    mapping = SpaceTimeMapping(mesh, k, k, blending=blending, outside_box="ignore")
    st = SpaceTimeFunctionSpace(mapping, k, k)
    X, T = ufl.variable(st.x), ufl.variable(st.t)
    u_exact = exact(X, T)
    f = apply_derivatives(ufl.diff(u_exact, T) - ufl.tr(ufl.diff(ufl.diff(u_exact, X), X)))
    g = apply_derivatives(u_exact)
    u, v = st.trial_function(), st.test_function()
    uh = st.function("u")
    previous = st.previous(uh, lambda x: exact(x, 0.0))

    def dn(w):
        return ufl.dot(st.grad(w), st.n)

    penalty = lam * k**2 / st.h
    a = (st.dt(u) * v + ufl.inner(st.grad(u), st.grad(v))) * st.dQ + u * v * st.dOmega_start
    L = f * v * st.dQ + previous.value * v * st.dOmega_start
    if robin is None:
        a = a + (-dn(u) * v - dn(v) * u + penalty * u * v) * st.dGamma
        L = L + (-dn(v) * g + penalty * g * v) * st.dGamma
    else:
        r = apply_derivatives(ufl.dot(ufl.diff(u_exact, X), st.n) + robin * u_exact)
        a = a + robin * u * v * st.dGamma
        L = L + r * v * st.dGamma
    problem = SpaceTimeLinearProblem(
        a, L, st, u=uh, penalty=PatchGhostPenalty(st, 0.05, h_power=1.0)
    )
    error = (uh.value - g) ** 2 * st.dOmega_end
    norm = g**2 * st.dOmega_end
    relative, mismatch, failures = [], [], []
    for slab in time_slabs(t_end, max(2, round(t_end / h)), k):
        mapping.update(_phi, slab)
        st.update()
        mismatch.append(previous.slab_end_mismatch())
        problem.solve()
        failures.append(previous.global_failures())
        e2, n2 = assemble_scalar(st, error), assemble_scalar(st, norm)
        relative.append(np.sqrt(abs(e2) / n2))
    return relative, mismatch, failures, uh


@pytest.mark.parametrize(
    ("k", "blending", "exact"),
    [(1, "fe", _linear), (2, "fe", _quadratic_in_t), (2, "smooth", _quadratic_in_t)],
)
def test_nitsche_reproduces_a_solution_in_the_space(k, blending, exact):
    """Relative L2(Omega_h(t_n)) error <= 1e-9 on every slab (measured 7e-11 at k = 1,
    1e-14 at k = 2; with the old interface time rule 2k_t + 1: 2e-8 and 9e-12)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a transfer failure would fail
        relative, mismatch, failures, _ = _nitsche_heat(k, blending, 2, exact)
    assert max(relative) <= 1e-9
    assert sum(failures) == 0
    if blending == "smooth" or k == 1:  # q_s = 1: Theta_h = id
        assert max(mismatch) == 0.0
    else:  # FE blending: the slab ends differ and the inverse-map transfer is needed
        assert max(mismatch[1:]) > 1e-5


def test_transfer_initial_function_equals_callable():
    r"""u_0 as a P1 Function on the background mesh gives the callable's values (u_0 linear,
    evaluated by the affine pull-back): :math:`\int_{\Omega_h(t_0)} u_0^2` agrees to rounding."""
    mesh = create_box_mesh(MPI.COMM_WORLD, (-1.0, -1.0), (1.0, 1.0), 0.2, kind="structured")
    mapping = SpaceTimeMapping(mesh, 2, 2, outside_box="ignore")
    st = SpaceTimeFunctionSpace(mapping, 2, 2)
    function = fem.Function(fem.functionspace(mesh, ("Lagrange", 1)))
    function.interpolate(lambda x: _linear(x, 0.0))
    uh = st.function()
    from_callable = st.previous(uh, lambda x: _linear(x, 0.0))
    from_function = st.previous(uh, function)
    mapping.update(_phi, TimeSlab(0.0, 0.1, 2))
    st.update()
    assert from_callable.is_initial
    values = [
        assemble_scalar(st, p.value * p.value * st.dOmega_start)
        for p in (from_callable, from_function)
    ]
    assert values[0] > 1.0
    assert values[1] == pytest.approx(values[0], rel=1e-12)


def test_transfer_bad_use_raises():
    mesh = create_box_mesh(MPI.COMM_WORLD, (-1.0, -1.0), (1.0, 1.0), 0.4, kind="structured")
    mapping = SpaceTimeMapping(mesh, 1, 1, outside_box="ignore")
    st = SpaceTimeFunctionSpace(mapping, 1, 1)
    other = SpaceTimeFunctionSpace(mapping, 1, 1)
    with pytest.raises(ValueError, match="same SpaceTimeFunctionSpace"):
        st.previous(other.function(), lambda x: x[0])
    with pytest.raises(TypeError, match="callable"):
        st.previous(st.function(), 1.0)
    with pytest.raises(ValueError, match="on_failure"):
        st.previous(st.function(), lambda x: x[0], on_failure="ignore")
    previous = st.previous(st.function(), lambda x: 1.0 + x[0])
    mapping.update(_phi, TimeSlab(0.0, 0.25, 1))
    st.update()
    # u_h(t_{n-1}) on the whole slab is a user error, reported on every rank
    with pytest.raises(ValueError, match="dOmega_start"):
        assemble_scalar(st, previous.value * st.dQ)
    mapping.update(_phi, TimeSlab(0.5, 0.75, 1))
    with pytest.raises(ValueError, match="consecutive"):
        st.update()


def test_space_time_function_at_physical_points():
    r"""``uh.eval(x, t)`` through the inverse of :math:`\Theta_h(\cdot, t)` (FE blending,
    k = 2): where u_h = u (the consistency case) it gives u(x, t) at points of Omega_h(t)
    to 1e-10, at three times of the last slab; NaN outside the active band; the points
    of each rank are its own (2 ranks: different points per rank)."""
    *_, uh = _nitsche_heat(2, "fe", 2, _quadratic_in_t)
    slab = uh.space.mapping.current_slab()
    rng = np.random.default_rng(7 + MPI.COMM_WORLD.rank)
    for tau in (0.0, 0.4, 1.0):
        t = slab.t_start + tau * slab.dt
        radius = 0.55 * np.sqrt(rng.uniform(size=20))
        angle = rng.uniform(0.0, 2.0 * np.pi, size=20)
        x = np.zeros((3, 21))
        x[0, :20] = 0.3 * t + radius * np.cos(angle)
        x[1, :20] = 0.1 * t + radius * np.sin(angle)
        x[:2, 20] = (0.99, -0.99)  # a corner of the box, far from the disc
        values = uh.eval(x, t)
        assert np.max(np.abs(values[:20] - _quadratic_in_t(x[:, :20], t))) <= 1e-10
        assert np.isnan(values[20])
    with pytest.raises(ValueError, match="outside the current slab"):
        uh.eval(x, slab.t_end + 0.1)


def test_domain_triangles_cover_the_domain_and_carry_u_h():
    r"""``domain_triangles``: u_h at the corners is u (the consistency case, FE blending,
    k = 2) to 1e-10; the summed areas approach |Omega_h(t)| under refinement of the pieces
    (a planar approximation of the curved cells: error O(h^2 4^-r))."""
    from dolfinx_st import domain_triangles
    from dolfinx_st.integration.measures import domain_measure_at

    *_, uh = _nitsche_heat(2, "fe", 2, _quadratic_in_t)
    mapping = uh.space.mapping
    slab = mapping.current_slab()
    t = slab.t_start + 0.3 * slab.dt
    exact_area = domain_measure_at(mapping, 0.3)
    errors = []
    for refine in (0, 1, 2):
        points, values = domain_triangles(uh, t, refine=refine)
        x = np.zeros((3, points.shape[0] * 3))
        x[:2] = points.reshape(-1, 2).T
        assert np.max(np.abs(values.ravel() - _quadratic_in_t(x, t)), initial=0.0) <= 1e-10
        e1, e2 = points[:, 1] - points[:, 0], points[:, 2] - points[:, 0]
        area = 0.5 * np.sum(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]))
        errors.append(abs(MPI.COMM_WORLD.allreduce(area) - exact_area) / exact_area)
    # measured 2.2e-3, 5.4e-4, 1.4e-4: the factor 4 of each refinement
    assert errors[2] <= 1e-3
    assert errors[0] > 3.0 * errors[1] > 9.0 * errors[2]


@pytest.mark.parametrize("k", [1, 2])
def test_robin_condition_reproduces_a_solution_in_the_space(k):
    r"""The natural Robin condition :math:`\partial_n u + \beta u = r` (:math:`\beta = 2`,
    ``beta * u * v * st.dGamma`` in a, ``r * v * st.dGamma`` in L) on the moving boundary,
    FE blending: the solution in V_h^n is reproduced to 1e-9 relative (measured 2.9e-11 at
    k = 1, 3.4e-14 at k = 2)."""
    exact = _linear if k == 1 else _quadratic_in_t
    relative, *_ = _nitsche_heat(k, "fe", 2, exact, robin=2.0)
    assert max(relative) <= 1e-9
