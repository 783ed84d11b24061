"""Tests for distance: the vectorised distance kernel and its use in the mapping."""

from __future__ import annotations

import re

from mpi4py import MPI

import basix
import numpy as np
import pytest

from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.geometry.blending import FEBlending, SmoothBlending
from dolfinx_st.geometry.distance import (
    DistanceNewtonError,
    line_polynomial_coefficients,
    solve_distance_reference,
    solve_line_polynomials,
)
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import TimeSlab
from dolfinx_st.geometry.space import derivative_multi_indices

EPS = np.finfo(np.float64).eps


def _element(tdim: int, qs: int):
    cell = basix.CellType.triangle if tdim == 2 else basix.CellType.tetrahedron
    return basix.create_element(basix.ElementFamily.P, cell, qs, basix.LagrangeVariant.gll_warped)


def _taylor(tdim: int, qs: int):
    from math import factorial

    alphas = np.array(derivative_multi_indices(tdim, qs), dtype=np.int64)
    inv_fact = np.array([1.0 / np.prod([factorial(a) for a in alpha]) for alpha in alphas])
    return alphas, inv_fact


def _random_problems(tdim: int, qs: int, n: int, seed: int):
    """Random near-linear P^qs cell polynomials, a point, a direction and a nearby target."""
    rng = np.random.default_rng(seed)
    element = _element(tdim, qs)
    nodes = element.points
    grad = rng.uniform(-1, 1, (n, tdim))
    grad += np.sign(grad) * 0.5  # |grad| >= 0.5 in every component
    dofs = (
        nodes @ grad.T + rng.uniform(-1, 1, (1, n)) + 0.1 * rng.uniform(-1, 1, (nodes.shape[0], n))
    ).T  # (n, ndofs)
    point = rng.dirichlet(np.ones(tdim + 1), size=n)[:, 1:]
    tab = np.stack([element.tabulate(1, point[j : j + 1])[:, 0, :, 0] for j in range(n)])
    grad_at = np.einsum("nak,nk->na", tab[:, 1:], dofs)
    direction = grad_at * rng.uniform(0.5, 1.5, (n, 1)) + 0.1 * rng.uniform(-1, 1, (n, tdim))
    value = np.einsum("nk,nk->n", tab[:, 0], dofs)
    target = value + 0.05 * rng.uniform(-1, 1, n) * np.linalg.norm(direction, axis=1)
    return element, dofs, point, direction, target


def _kernel(element, dofs, point, direction, target, qs, **kwargs):
    tdim = point.shape[1]
    alphas, inv_fact = _taylor(tdim, qs)
    derivs = np.stack(
        [
            element.tabulate(qs, point[j : j + 1])[:, 0, :, 0] @ dofs[j]
            for j in range(point.shape[0])
        ]
    )
    coeffs = line_polynomial_coefficients(derivs, direction, alphas, inv_fact, qs)
    scale = np.linalg.norm(direction, axis=1)
    return coeffs, solve_line_polynomials(coeffs, target, scale, **kwargs)


DIM_DEGREE = [(tdim, qs) for tdim in (2, 3) for qs in (1, 2, 3, 4)]


@pytest.mark.parametrize(("tdim", "qs"), DIM_DEGREE)
def test_line_polynomial_is_restriction_of_cell_polynomial(tdim: int, qs: int) -> None:
    element, dofs, point, direction, _ = _random_problems(tdim, qs, 30, seed=tdim * 10 + qs)
    coeffs, _ = _kernel(element, dofs, point, direction, np.zeros(30), qs)
    assert coeffs.shape == (30, qs + 1)
    for s in (-0.3, 0.17, 0.5):
        poly = np.polynomial.polynomial.polyval(s, coeffs.T)
        direct = np.array(
            [
                element.tabulate(0, point[j : j + 1] + s * direction[j])[0, 0, :, 0] @ dofs[j]
                for j in range(30)
            ]
        )
        np.testing.assert_allclose(poly, direct, rtol=0, atol=1e-13 * np.abs(dofs).max())


@pytest.mark.parametrize(("tdim", "qs"), DIM_DEGREE)
def test_kernel_matches_reference_solver(tdim: int, qs: int) -> None:
    n = 60
    element, dofs, point, direction, target = _random_problems(tdim, qs, n, seed=tdim * 100 + qs)
    _, (d, converged, residual) = _kernel(element, dofs, point, direction, target, qs)
    assert np.all(converged)
    reference = np.array(
        [
            solve_distance_reference(element, dofs[j], point[j], direction[j], target[j])
            for j in range(n)
        ]
    )
    np.testing.assert_allclose(d, reference, rtol=0, atol=1e-12)
    assert np.max(np.abs(residual)) <= 1e-13 * np.abs(dofs).max()
    # smallest root: Newton from 0 stays in the basin around d = 0
    assert np.max(np.abs(d) * np.linalg.norm(direction, axis=1)) < 0.2


@pytest.mark.parametrize(("tdim", "qs"), [(2, 2), (2, 3), (2, 4), (3, 2), (3, 3)])
def test_newton_converges_quadratically(tdim: int, qs: int) -> None:
    n = 60
    element, dofs, point, direction, target = _random_problems(tdim, qs, n, seed=7 + qs + tdim)
    coeffs, (root, converged, _) = _kernel(element, dofs, point, direction, target, qs)
    # Kantorovich-type constant C = max|g''| / (2 min|g'|^2) on [-2|d*|, 2|d*|] around 0
    s = np.linspace(-2, 2, 81)[:, None] * np.abs(root)[None, :]  # (81, n)
    dg = np.polynomial.polynomial.polyval(
        s, np.polynomial.polynomial.polyder(coeffs.T), tensor=False
    )
    ddg = np.polynomial.polynomial.polyval(
        s, np.polynomial.polynomial.polyder(coeffs.T, 2), tensor=False
    )
    C = np.max(np.abs(ddg), axis=0) / (2 * np.min(np.abs(dg), axis=0) ** 2)
    res = [np.abs(coeffs[:, 0] - target)]
    for k in range(1, 6):
        _, (_, _, r) = _kernel(
            element, dofs, point, direction, target, qs, max_iterations=k, step_tolerance=0.0
        )
        res.append(np.abs(r))
    res = np.array(res)  # (6, n)
    local = converged & (C * res[0] < 0.25)  # inside the region of quadratic convergence
    assert local.sum() >= n // 2
    seen = 0
    for k in range(5):
        check = local & (res[k] > 1e-7)  # above the rounding floor of the square
        seen += check.sum()
        assert np.all(res[k + 1][check] <= 1.5 * C[check] * res[k][check] ** 2)
    assert seen >= n
    assert np.max(res[-1][local]) <= 1e-14 * np.abs(dofs).max()


def _circle(x, t):
    return np.sqrt((x[0] - 0.48 - 0.3 * t) ** 2 + (x[1] - 0.51) ** 2) - 0.3


def _global_max(comm, a) -> float:
    return comm.allreduce(float(np.max(np.abs(a), initial=0.0)), op=MPI.MAX)


@pytest.mark.parametrize("blending", [FEBlending(), SmoothBlending(0.05, 4)], ids=["fe", "smooth"])
def test_distance_zero_at_vertices_and_second_order(comm, blending) -> None:
    maxima, sizes = [], []
    for n in (8, 16, 32):
        h = 1.0 / n
        mesh = create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], h, kind="structured")
        mapping = SpaceTimeMapping(mesh, 2, 2, blending=blending)
        mapping.update(_circle, TimeSlab(0.0, 0.1, 2))
        d = mapping.distance_values
        assert d.shape == (3, mapping.owned_active_cells.size, 6)
        assert _global_max(comm, d[..., :3]) <= 1e-13 * h
        maxima.append(_global_max(comm, d))
        sizes.append(h)
    assert maxima[-1] > 0
    ratios = np.array(maxima[:-1]) / np.array(maxima[1:])
    assert np.all(ratios >= 3.3), ratios
    # |d| <= C h^2 with a modest constant (curvature 1/0.3, |grad phi| = 1)
    assert max(m / h**2 for m, h in zip(maxima, sizes, strict=True)) < 2.0


@pytest.mark.parametrize("blending", [FEBlending(), SmoothBlending(0.05, 4)], ids=["fe", "smooth"])
@pytest.mark.parametrize("search", ["averaged", "cellwise"])
@pytest.mark.parametrize(("dim", "qs"), [(2, 1), (2, 2), (2, 3), (3, 2)])
def test_linear_levelset_gives_zero_distance(comm, blending, search, dim: int, qs: int) -> None:
    if dim == 2:
        mesh = create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], 0.125, kind="structured")

        def phi(x, t):
            return x[0] + 0.3 * x[1] - 0.4 - 0.2 * t
    else:
        mesh = create_box_mesh(comm, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 0.25, kind="structured")

        def phi(x, t):
            return x[0] + 0.3 * x[1] - 0.2 * x[2] - 0.4 - 0.2 * t

    mapping = SpaceTimeMapping(mesh, qs, 2, blending=blending, search_direction=search)
    mapping.update(phi, TimeSlab(0.0, 0.5, 2))
    assert comm.allreduce(mapping.owned_active_cells.size, op=MPI.SUM) > 0
    assert _global_max(comm, mapping.distance_values) <= 100 * EPS


def test_distance_exactly_zero_where_blending_is_one(comm) -> None:
    mesh = create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], 0.125, kind="structured")
    blending = SmoothBlending(0.02, 3)
    mapping = SpaceTimeMapping(mesh, 3, 2, blending=blending)
    mapping.update(_circle, TimeSlab(0.0, 0.2, 2))
    cells = mapping.owned_active_cells
    b = blending(mapping.levelset.cell_values)[:, cells, :]
    d = mapping.distance_values
    assert b.shape == d.shape
    one = b == 1.0
    assert comm.allreduce(int(one.sum()), op=MPI.SUM) > 0
    assert comm.allreduce(int(np.count_nonzero(d[one])), op=MPI.SUM) == 0
    # and nonzero distances elsewhere (the test is not trivial)
    assert _global_max(comm, d[~one]) > 1e-4


def test_newton_failure_raises_on_every_rank(comm) -> None:
    mesh = create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], 0.125, kind="structured")
    mapping = SpaceTimeMapping(mesh, 2, 2, max_distance_ratio=1e-6)
    raised, err = 0, None
    try:
        mapping.update(_circle, TimeSlab(0.0, 0.1, 2))
    except DistanceNewtonError as e:
        raised, err = 1, e
    assert comm.allreduce(raised, op=MPI.SUM) == comm.size
    assert isinstance(err, RuntimeError)
    message = str(err)
    assert err.total >= 1 and len(err.failures) >= 1
    num_cells = mesh.topology.index_map(2).size_global
    for cell, node, time_node, residual, ratio in err.failures:
        assert 0 <= cell < num_cells
        assert 0 <= node < 6 and 0 <= time_node < 3
        assert ratio > 1e-6
        assert f"cell {cell} (global)" in message
        assert np.isfinite(residual)
    assert re.search(r"residual [-+0-9.e]+", message)
    assert f"at {err.total} node(s)" in message
    # the same count on every rank
    assert comm.allreduce(err.total, op=MPI.MAX) == comm.allreduce(err.total, op=MPI.MIN)


def test_too_few_newton_iterations_raise(comm) -> None:
    mesh = create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], 0.125, kind="structured")
    mapping = SpaceTimeMapping(mesh, 3, 2, max_newton_iterations=1)
    raised = 0
    try:
        mapping.update(_circle, TimeSlab(0.0, 0.1, 2))
    except DistanceNewtonError as e:
        raised = 1
        assert "residual" in str(e)
    assert comm.allreduce(raised, op=MPI.SUM) == comm.size


def test_node_with_residual_at_rounding_has_converged() -> None:
    """A distance solve whose residual is at rounding level counts as converged.

    g(d) = a (d - r)^2 has a double root: the search line is tangent to the level line
    there, g'(d) -> 0 and Newton's steps stay far above the step test while the residual
    is already 1e-17. Such a node solves eq. def_dhi to machine precision.
    """
    rng = np.random.default_rng(0)
    n = 50
    root = rng.uniform(0.05, 0.4, n)
    a = rng.uniform(0.5, 3.0, n)
    coeffs = np.stack([a * root**2, -2.0 * a * root, a], axis=1)
    d, converged, residual = solve_line_polynomials(
        coeffs, np.zeros(n), np.ones(n), max_iterations=40
    )
    assert converged.all()
    assert np.abs(residual).max() < 1e-14 * np.abs(coeffs).max()
    assert np.abs(d - root).max() < 1e-7  # a double root: sqrt(eps) accuracy
    # at least one of them failed the step test (the case of the 12 nodes)
    from dolfinx_st._newton import batched_newton

    def evaluate(x, points):
        c = coeffs[points]
        return c[:, 0] + x * (c[:, 1] + x * c[:, 2]), c[:, 1] + 2.0 * x * c[:, 2]

    plain = batched_newton(evaluate, np.zeros(n), max_iterations=40, step_tolerance=1e-10)
    assert not plain.converged.all()


def test_node_without_root_is_not_converged() -> None:
    """Negative control: g(d) = d^2 + 1 has no real root, so no residual is at rounding."""
    coeffs = np.array([[1.0, 0.0, 1.0], [1.0, 0.5, 1.0]])
    _, converged, residual = solve_line_polynomials(
        coeffs, np.zeros(2), np.ones(2), max_iterations=40
    )
    assert not converged.any()
    assert np.all(np.abs(residual) >= 0.75)
