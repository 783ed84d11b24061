"""Tests for dolfinx_st.integration.rules: cut space-time rules on Q^lin and the interface rules.

Reference values come from an independent route: a straight space-time cut
``phi = a.x + b t + c`` cuts the prism ``T x I_n`` in a convex polytope of R^{d+1}, which
scipy's Delaunay triangulates; each (d+1)-simplex gets a collapsed (Duffy) Gauss rule,
exact for polynomials. The space-time interface ``{phi = 0}`` is a flat polytope, treated
the same way in its hyperplane. A cut that appears and leaves a cell inside the slab uses
closed-form moments (numpy polynomials).
"""

from __future__ import annotations

import itertools
from math import factorial

from mpi4py import MPI

import basix.ufl
import dolfinx
import numpy as np
import pytest
from scipy.spatial import Delaunay

from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.geometry.levelset import SpaceTimeLevelSet
from dolfinx_st.geometry.mapping import IdentityMapping
from dolfinx_st.geometry.reference_geometry import classify_cells
from dolfinx_st.geometry.slab import TimeSlab
from dolfinx_st.geometry.space import BackgroundSpace
from dolfinx_st.integration.mapped_rules import map_interface_rule, map_rule
from dolfinx_st.integration.rules import (
    cut_cell_rule,
    full_cell_rule,
    interface_rule,
    interface_rule_at,
    negative_part_simplices,
    restrict_rule,
    simplex_rule,
    spatial_rule_at,
    time_pieces,
)

TOL = 1e-12
SKEWED = {
    2: [[0.1, -0.2], [1.3, 0.1], [0.4, 0.9]],
    3: [[0.1, -0.2, 0.0], [1.2, 0.1, 0.1], [0.3, 1.1, -0.1], [0.2, 0.3, 0.9]],
}
# straight space-time cuts (a, b, c): phi = a.x + b t + c, with a topology change inside
# the slab [0.2, 1.2] on the reference cell
STRAIGHT = {
    2: (np.array([1.0, 2.0]), -0.9, -0.62),
    3: (np.array([1.0, 2.0, 3.0]), -1.5, -0.8),
}


# ----------------------------------------------------------------------------- helpers
def _one_cell(dim: int, vertices=None) -> dolfinx.mesh.Mesh:
    """A mesh of one simplex on COMM_SELF."""
    x = np.vstack([np.zeros(dim), np.eye(dim)]) if vertices is None else np.asarray(vertices)
    cell = "triangle" if dim == 2 else "tetrahedron"
    element = basix.ufl.element("Lagrange", cell, 1, shape=(dim,))
    topology = np.arange(dim + 1, dtype=np.int64)[None, :]
    return dolfinx.mesh.create_mesh(MPI.COMM_SELF, topology, element, x.astype(np.float64))


def _linear(a, b: float, c: float):
    """phi = a.x + b t + c, rounded to 1e-14 so that zero vertex values are exact zeros."""

    def phi(x, t):
        return np.round(sum(a[j] * x[j] for j in range(a.size)) + b * t + c, 14)

    return phi


def _monomials(dim: int, space_degree: int, time_degree: int):
    """Exponents (alpha, e) of x^alpha t^e with |alpha| <= space_degree, e <= time_degree."""
    return [
        (alpha, e)
        for alpha in itertools.product(range(space_degree + 1), repeat=dim)
        if sum(alpha) <= space_degree
        for e in range(time_degree + 1)
    ]


def _monomial(alpha, e: int):
    """x^alpha t^e on points of shape (..., dim) and times of shape (...)."""

    def f(x, t):
        return np.prod([x[..., j] ** a for j, a in enumerate(alpha)], axis=0) * t**e

    return f


def _duffy_rule(n: int, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Collapsed Gauss rule on the reference n-simplex, exact for polynomials of degree."""
    g, gw = np.polynomial.legendre.leggauss((degree + n) // 2 + 1)
    g, gw = 0.5 * (g + 1.0), 0.5 * gw
    s = np.array(list(itertools.product(g, repeat=n)))
    w = np.prod(np.array(list(itertools.product(gw, repeat=n))), axis=1)
    points = np.zeros_like(s)
    remaining = np.ones(s.shape[0])
    for k in range(n):  # x_k = s_k prod_{j<k} (1 - s_j), Jacobian prod_k (1 - s_k)^(n-1-k)
        points[:, k] = remaining * s[:, k]
        w = w * (1.0 - s[:, k]) ** (n - 1 - k)
        remaining = remaining * (1.0 - s[:, k])
    return points, w


def _polytope_integral(vertices: np.ndarray, f, degree: int) -> float:
    """Integral of f over the convex hull of ``vertices`` (N, n), exact for polynomials."""
    n = vertices.shape[1]
    xi, xw = _duffy_rule(n, degree)
    tri = Delaunay(vertices)
    total = 0.0
    for simplex in vertices[tri.simplices]:
        edges = simplex[1:] - simplex[0]
        points = simplex[0] + xi @ edges
        total += abs(np.linalg.det(edges)) * float(xw @ f(points))
    return total


def _prism_pairs(cell_vertices: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """All vertices (x, t) of the prism T x [t0, t1], shape (2 (d+1), d+1)."""
    return np.array([[*v, t] for t in (t0, t1) for v in cell_vertices])


def _cut_vertices(prism: np.ndarray, g: np.ndarray, keep_zero: bool = True) -> np.ndarray:
    """Vertices of {g <= 0} in the hull of ``prism`` for a linear g given at its vertices."""
    points = [p for p, v in zip(prism, g, strict=True) if v < 0 or (keep_zero and v == 0)]
    for i, j in itertools.combinations(range(len(prism)), 2):
        if (g[i] < 0 < g[j]) or (g[j] < 0 < g[i]):
            s = g[i] / (g[i] - g[j])
            points.append(prism[i] + s * (prism[j] - prism[i]))
    return np.array(points)


def _straight_reference(cell_vertices, a, b, c, t0, t1, f, degree, side=-1) -> float:
    """Exact integral of f(x, t) over {side * phi < 0} in T x [t0, t1]."""
    prism = _prism_pairs(cell_vertices, t0, t1)
    g = -side * (prism[:, :-1] @ a + b * prism[:, -1] + c)
    vertices = _cut_vertices(prism, g)
    if vertices.shape[0] <= prism.shape[1]:
        return 0.0
    return _polytope_integral(vertices, lambda p: f(p[:, :-1], p[:, -1]), degree)


def _straight_interface_reference(cell_vertices, a, b, c, t0, t1, f, degree) -> float:
    r"""Exact \int_I \int_{Gamma(t) cap T} f ds dt for phi = a.x + b t + c."""
    prism = _prism_pairs(cell_vertices, t0, t1)
    g = prism[:, :-1] @ a + b * prism[:, -1] + c
    points = [p for p, v in zip(prism, g, strict=True) if v == 0]
    for i, j in itertools.combinations(range(len(prism)), 2):
        if (g[i] < 0 < g[j]) or (g[j] < 0 < g[i]):
            points.append(prism[i] + g[i] / (g[i] - g[j]) * (prism[j] - prism[i]))
    points = np.array(points)
    normal = np.append(a, b)
    basis = np.linalg.svd(normal[None, :])[2][1:].T  # (d+1, d) orthonormal, in the plane
    local = (points - points[0]) @ basis
    scale = np.linalg.norm(a) / np.linalg.norm(normal)  # ds dt = scale dS
    n = local.shape[1]
    xi, xw = _duffy_rule(n, degree)
    total = 0.0
    for simplex in local[Delaunay(local).simplices]:
        edges = simplex[1:] - simplex[0]
        p = points[0] + (simplex[0] + xi @ edges) @ basis.T
        total += abs(np.linalg.det(edges)) * float(xw @ f(p[:, :-1], p[:, -1]))
    return scale * total


def _apply(space: BackgroundSpace, slab: TimeSlab, rule, f) -> float:
    """Sum of w f(x, t) of a rule on Q^lin (Theta_h = id)."""
    basis = slab.basis(np.ravel(rule.tau)).reshape(-1, *np.shape(rule.tau))
    x, w = map_rule(space, rule, basis, None)
    t = slab.to_physical(np.broadcast_to(rule.tau, w.shape))
    return float(np.sum(w * f(x, t)))


def _apply_interface(space, slab, rule, f) -> float:
    x = space.push_forward(rule.cells, rule.points)
    t = slab.to_physical(rule.tau)
    return float(np.sum(rule.weights * f(x, t)))


# ------------------------------------------------------------------ straight cut tables
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("skewed", [False, True], ids=["reference", "skewed"])
@pytest.mark.parametrize("side", [-1, 1], ids=["neg", "pos"])
def test_straight_cut_exact(dim: int, skewed: bool, side: int) -> None:
    space_degree, time_degree = (4, 2) if dim == 2 else (3, 2)
    vertices = np.array(SKEWED[dim]) if skewed else None
    mesh = _one_cell(dim, vertices)
    space = BackgroundSpace(mesh, 1)
    a, b, c = STRAIGHT[dim]
    slab = TimeSlab(0.2, 1.2, 1)
    phi = SpaceTimeLevelSet(space, _linear(a, b, c), slab)
    cut, _ = classify_cells(phi)
    assert cut.all()
    cells = np.array([0], dtype=np.int32)
    time_points = (space_degree + time_degree + dim + 2) // 2
    rule = cut_cell_rule(phi, cells, degree=space_degree, time_points=time_points, side=side)
    assert np.all(np.isfinite(rule.weights)) and np.all(rule.weights >= 0)
    cell_vertices = space.cell_vertices[0]
    errors = []
    for alpha, e in _monomials(dim, space_degree, time_degree):
        f = _monomial(alpha, e)
        exact = _straight_reference(
            cell_vertices, a, b, c, slab.t_start, slab.t_end, f, space_degree + e, side
        )
        errors.append(abs(_apply(space, slab, rule, f) - exact))
    assert max(errors) < TOL


@pytest.mark.parametrize("dim", [2, 3])
def test_straight_cut_exact_on_mesh(comm, dim: int) -> None:
    """The cut volume and moments over [0,1]^d x I_n, summed over owned cells and ranks."""
    h = 0.25 if dim == 2 else 0.5
    mesh = create_box_mesh(comm, np.zeros(dim), np.ones(dim), h, kind="structured")
    space = BackgroundSpace(mesh, 1)
    a, b, c = np.linspace(1.0, 0.4, dim), -0.7, -0.35 * dim
    slab = TimeSlab(0.0, 0.5, 1)
    phi = SpaceTimeLevelSet(space, _linear(a, b, c), slab)
    cut, inside = classify_cells(phi)
    owned = np.arange(space.num_owned_cells, dtype=np.int32)
    degree = 2
    rules = [
        cut_cell_rule(phi, owned[cut[owned]], degree=degree, time_points=3),
        full_cell_rule(space, owned[(inside & ~cut)[owned]], slab.dt, degree=degree, time_points=3),
    ]
    box = np.array(list(itertools.product([0.0, 1.0], repeat=dim)))
    prism = np.array([[*v, t] for t in (slab.t_start, slab.t_end) for v in box])
    vertices = _cut_vertices(prism, prism[:, :-1] @ a + b * prism[:, -1] + c)
    for alpha, e in [((0,) * dim, 0), ((1,) + (0,) * (dim - 1), 1), ((0,) * (dim - 1) + (2,), 0)]:
        f = _monomial(alpha, e)
        local = sum(_apply(space, slab, r, f) for r in rules if r.cells.size)
        computed = comm.allreduce(local, op=MPI.SUM)
        exact = _polytope_integral(vertices, lambda p, f=f: f(p[:, :-1], p[:, -1]), degree + e)
        assert abs(computed - exact) < TOL


@pytest.mark.parametrize("dim", [2, 3])
def test_interface_rule_straight_exact(dim: int) -> None:
    r"""\int_I \int_{Gamma(t) cap T} x^alpha t^e ds dt for a straight space-time cut."""
    degree = 3
    mesh = _one_cell(dim, SKEWED[dim])
    space = BackgroundSpace(mesh, 1)
    a, b, c = STRAIGHT[dim]
    slab = TimeSlab(0.2, 1.2, 1)
    phi = SpaceTimeLevelSet(space, _linear(a, b, c), slab)
    rule = interface_rule(phi, np.array([0], dtype=np.int32), degree=degree, time_points=5)
    assert np.all(rule.weights >= 0)
    assert np.allclose(np.linalg.norm(rule.normals, axis=-1), 1.0)
    # the normal is grad phi / |grad phi|
    assert np.allclose(rule.normals, a / np.linalg.norm(a))
    vertices = space.cell_vertices[0]
    errors = []
    for alpha, e in _monomials(dim, degree, 2):
        f = _monomial(alpha, e)
        exact = _straight_interface_reference(vertices, a, b, c, 0.2, 1.2, f, degree + e)
        errors.append(abs(_apply_interface(space, slab, rule, f) - exact))
    assert max(errors) < TOL


def test_interface_segment_length_exact() -> None:
    """x = 1 cuts the triangle (0,0), (2,0), (0.5,1.5) in the segment (1,0)-(1,1)."""
    mesh = _one_cell(2, [[0.0, 0.0], [2.0, 0.0], [0.5, 1.5]])
    space = BackgroundSpace(mesh, 1)
    slab = TimeSlab(0.0, 1.0, 1)
    phi = SpaceTimeLevelSet(space, lambda x, t: x[0] - 1.0 + 0.0 * t, slab)
    rule = interface_rule_at(phi, 0.3, degree=4, cells=np.array([0], dtype=np.int32))
    assert abs(rule.weights.sum() - 1.0) < TOL
    for k in range(5):
        moment = _apply_interface(space, slab, rule, lambda x, t, k=k: x[..., 1] ** k)
        assert abs(moment - 1.0 / (k + 1)) < TOL
    assert np.allclose(rule.normals, [1.0, 0.0])


@pytest.mark.parametrize(
    ("vertices", "a", "c", "exact"),
    [
        (None, [0.0, 0.0, 1.0], -0.3, 0.5 * 0.7**2),
        (SKEWED[3], [1.0, 1.0, 1.0], -0.6, None),
        (None, [1.0, 1.0, 1.0], -0.6, 0.5 * np.sqrt(3) * 0.6**2),
        (None, [1.0, 1.0, 0.0], -0.6, np.sqrt(2) * 0.6 * 0.4),  # a quadrilateral
        (None, [1.0, 1.0, 1.0], -1.0, 0.5 * np.sqrt(3)),  # a face of the cell
        ([[0, 0, 0], [2, 0, 0], [0, 1.5, 0], [0.3, 0.2, 1]], [0.0, 0.0, 1.0], -0.25, 1.5 * 0.75**2),
    ],
    ids=["z-plane", "skewed-tri", "triangle", "quad", "face", "skewed-z"],
)
def test_interface_area_in_tet_exact(vertices, a, c: float, exact) -> None:
    mesh = _one_cell(3, vertices)
    space = BackgroundSpace(mesh, 1)
    slab = TimeSlab(0.0, 1.0, 1)
    a = np.asarray(a)
    levelset = SpaceTimeLevelSet(space, _linear(a, 0.0, c), slab)
    rule = interface_rule_at(levelset, 0.5, degree=2, cells=np.array([0], dtype=np.int32))
    if exact is None:  # flat polygon of the independent reference (times |I| = 1)
        exact = _straight_interface_reference(
            space.cell_vertices[0], a, 0.0, c, 0.0, 1.0, lambda x, t: np.ones(x.shape[0]), 0
        )
    assert np.all(rule.weights >= 0)
    assert abs(rule.weights.sum() - exact) < TOL
    for k in range(3):  # moments: the P1 piece rule of degree 2 is exact for them
        f = _monomial((k, 0, 2 - k), 0)
        reference = _straight_interface_reference(space.cell_vertices[0], a, 0.0, c, 0.0, 1.0, f, 2)
        assert abs(_apply_interface(space, slab, rule, f) - reference) < TOL


# ---------------------------------------------------------------- degenerate and moving
@pytest.mark.parametrize(
    ("dim", "a", "b", "c"),
    [
        (2, [1.0, -1.0], 0.0, 0.0),  # zero at vertex 0 for all t (cut through a vertex)
        (2, [1.0, 1.0], -1.0, 0.0),  # zero at vertex 0 at t = 0, on an edge at t = 1
        (2, [1.0, 0.0], 0.0, -1.0),  # zero on an edge, cell inside
        (3, [1.0, -1.0, 0.5], 0.0, 0.0),
        (3, [1.0, 1.0, 1.0], -1.0, 0.0),  # vertex at t = 0, a face at t = 1
        (3, [1.0, 1.0, 0.0], -1.0, 0.0),  # zero on an edge at t = 1
    ],
)
def test_cut_through_vertex(dim: int, a, b: float, c: float) -> None:
    a = np.asarray(a)
    mesh = _one_cell(dim)
    space = BackgroundSpace(mesh, 1)
    slab = TimeSlab(0.0, 1.0, 1)
    phi = SpaceTimeLevelSet(space, _linear(a, b, c), slab)
    values = phi.vertex_values[:, 0]
    assert np.any(values == 0.0)
    cells = np.array([0], dtype=np.int32)
    for side in (-1, 1):
        rule = cut_cell_rule(phi, cells, degree=2, time_points=4, side=side)
        assert np.all(np.isfinite(rule.weights)) and np.all(rule.weights >= 0)
        assert np.all(np.isfinite(rule.points))
        for alpha, e in _monomials(dim, 2, 1):
            f = _monomial(alpha, e)
            exact = _straight_reference(space.cell_vertices[0], a, b, c, 0.0, 1.0, f, 2 + e, side)
            assert abs(_apply(space, slab, rule, f) - exact) < TOL
    for tau in (0.0, 0.5, 1.0):
        cut_rule, _full_rule = spatial_rule_at(phi, tau, degree=2, cells=cells)
        assert np.all(np.isfinite(cut_rule.weights)) and np.all(cut_rule.weights >= 0)
        surface = interface_rule_at(phi, tau, degree=2, cells=cells)
        assert np.all(np.isfinite(surface.weights)) and np.all(surface.weights >= 0)
        assert np.all(np.isfinite(surface.normals))
    surface = interface_rule(phi, cells, degree=2, time_points=3)
    assert np.all(np.isfinite(surface.weights)) and np.all(surface.weights >= 0)


def _entering_moment(dim: int, alpha, e: int, side: int) -> float:
    r"""Exact \int_0^1 \int_{\{x_0 < X(t)\} \cap \hat T} x^alpha t^e for X = 1.2 - 3.2 (t-1/2)^2.

    The interface x_0 = X(t) sweeps across the reference simplex and leaves it through the
    vertex e_0 at t = 1/4 (the cell is inside on (1/4, 3/4)) and comes back at t = 3/4.
    """
    P = np.polynomial.Polynomial
    a0, rest = alpha[0], alpha[1:]
    m = sum(rest) + dim - 1
    # \int_{y >= 0, |y| <= 1 - x} y^rest dy = (1 - x)^m prod(rest!) / m!
    const = np.prod([factorial(r) for r in rest]) / factorial(m)
    slice_moment = P([0.0] * a0 + [1.0]) * P([1.0, -1.0]) ** m * const
    G = slice_moment.integ()  # G(X) = \int_0^X slice(x) dx
    full = G(1.0)
    X = P([1.2 - 0.8, 3.2, -3.2])  # 1.2 - 3.2 (t - 1/2)^2
    te = P([0.0] * e + [1.0])
    neg_piece = (G(X) * te).integ()
    neg = neg_piece(0.25) - neg_piece(0.0) + neg_piece(1.0) - neg_piece(0.75)
    neg += full * ((te.integ())(0.75) - (te.integ())(0.25))
    total = full * ((te.integ())(1.0) - (te.integ())(0.0))
    return neg if side == -1 else total - neg


@pytest.mark.parametrize("dim", [2, 3])
def test_cut_enters_and_leaves(dim: int) -> None:
    mesh = _one_cell(dim)
    space = BackgroundSpace(mesh, 1)
    slab = TimeSlab(0.0, 1.0, 2)
    phi = SpaceTimeLevelSet(space, lambda x, t: x[0] - 1.2 + 3.2 * (t - 0.5) ** 2, slab)
    cut, inside = classify_cells(phi)
    assert cut[0] and inside[0]
    start, length = time_pieces(phi.vertex_values, slab.tau)
    assert np.allclose(np.sort(start[0]), [0.0, 0.25, 0.75])
    assert np.allclose(length[0][np.argsort(start[0])], [0.25, 0.5, 0.25])
    cells = np.array([0], dtype=np.int32)
    for side in (-1, 1):
        rule = cut_cell_rule(phi, cells, degree=2, time_points=6, side=side)
        assert np.all(rule.weights >= 0)
        for alpha, e in _monomials(dim, 2, 2):
            exact = _entering_moment(dim, alpha, e, side)
            assert abs(_apply(space, slab, rule, _monomial(alpha, e)) - exact) < TOL
    # inside on (1/4, 3/4): no interface, the whole cell at tau = 1/2
    cut_rule, full_rule = spatial_rule_at(phi, 0.5, degree=2, cells=cells)
    assert cut_rule.cells.size == 0 and full_rule.cells.size == 1
    assert interface_rule_at(phi, 0.5, degree=2, cells=cells).cells.size == 0


# ------------------------------------------------------------------- positivity, splits
def _curved(dim: int):
    def phi(x, t):
        r = np.sqrt(sum((x[j] - 0.45 - 0.1 * j - 0.2 * t) ** 2 for j in range(dim)))
        return r - 0.3 - 0.1 * np.sin(5 * t)

    return phi


@pytest.mark.parametrize("dim", [2, 3])
def test_weights_positive_and_parts_sum_to_cell(comm, dim: int) -> None:
    h = 0.25 if dim == 2 else 0.34
    mesh = create_box_mesh(comm, np.zeros(dim), np.ones(dim), h, kind="structured")
    space = BackgroundSpace(mesh, 2)
    slab = TimeSlab(0.0, 0.8, 3)
    phi = SpaceTimeLevelSet(space, _curved(dim), slab)
    cut, _inside = classify_cells(phi)
    owned = np.arange(space.num_owned_cells, dtype=np.int32)
    cells = owned[cut[owned]]
    full_cells = owned[~cut[owned]]
    f = _monomial((1,) + (2,) * (dim - 1), 3)
    for degree in range(1, 11):
        _points, weights = simplex_rule(dim, degree)
        assert np.all(weights > 0)
        neg = cut_cell_rule(phi, cells, degree=degree, time_points=2, side=-1)
        pos = cut_cell_rule(phi, cells, degree=degree, time_points=2, side=1)
        full = full_cell_rule(space, cells, slab.dt, degree=degree, time_points=2)
        plain = full_cell_rule(space, full_cells, slab.dt, degree=degree, time_points=2)
        for rule in (neg, pos, full, plain):
            assert np.all(np.isfinite(rule.weights)) and np.all(rule.weights >= 0)
        assert np.allclose(neg.weights.sum(1) + pos.weights.sum(1), full.weights.sum(1), 1e-13)
        if degree >= 2 * dim - 1:  # f has spatial degree 2 dim - 1 and time degree 3
            split = _apply(space, slab, neg, f) + _apply(space, slab, pos, f)
            whole = _apply(space, slab, full, f)
            assert abs(split - whole) < TOL
        surface = interface_rule(phi, cells, degree=degree, time_points=2)
        assert np.all(np.isfinite(surface.weights)) and np.all(surface.weights >= 0)
    measures = np.abs(np.linalg.det(space.jacobians[cells]))
    assert np.allclose(full.weights.sum(1), measures * slab.dt / factorial(dim))


@pytest.mark.parametrize("dim", [2, 3])
def test_negative_part_simplices_measures(dim: int) -> None:
    """Negative and positive subdivisions of random linear functions tile the cell."""
    rng = np.random.default_rng(7)
    values = rng.uniform(-1, 1, size=(500, dim + 1))
    values[:50, 0] = 0.0  # vertex values exactly zero
    values[50:60, :2] = 0.0
    neg, vol_neg = negative_part_simplices(values)
    _pos, vol_pos = negative_part_simplices(-values)
    assert np.all(np.isfinite(neg)) and np.all(vol_neg >= 0) and np.all(vol_pos >= 0)
    assert np.allclose(vol_neg.sum(1) + vol_pos.sum(1), 1.0 / factorial(dim), atol=1e-15)
    # the barycentre of each negative simplex has f <= 0
    centre = neg.mean(axis=2)
    f = values[:, :1] + np.einsum("nkd,nd->nk", centre, values[:, 1:] - values[:, :1])
    assert np.all((f <= 1e-14) | (vol_neg == 0))


def test_restrict_keeps_interface_normals() -> None:
    mesh = _one_cell(2)
    space = BackgroundSpace(mesh, 1)
    phi = SpaceTimeLevelSet(space, lambda x, t: x[0] - 0.3 + 0 * t, TimeSlab(0.0, 1.0, 1))
    rule = interface_rule(phi, np.array([0], dtype=np.int32), degree=2, time_points=2)
    kept = restrict_rule(rule, np.array([True]))
    assert kept.normals is not None and kept.normals.shape == rule.normals.shape
    empty = restrict_rule(rule, np.array([False]))
    assert empty.normals.shape[0] == 0


def test_nanson_for_affine_deformation() -> None:
    """A P1 deformation D = (A - I) x maps a segment of length L to |A (B - A)|."""
    mesh = _one_cell(2, [[0.0, 0.0], [2.0, 0.0], [0.5, 1.5]])
    space = BackgroundSpace(mesh, 1)
    slab = TimeSlab(0.0, 1.0, 1)
    phi = SpaceTimeLevelSet(space, lambda x, t: x[0] - 1.0 + 0.0 * t, slab)
    rule = interface_rule_at(phi, 0.5, degree=2, cells=np.array([0], dtype=np.int32))
    A = np.array([[1.3, 0.4], [-0.2, 0.9]])
    D = space.dof_coordinates @ (A - np.eye(2)).T
    deformation = np.stack([D, D])
    basis = slab.basis(rule.tau.ravel()).reshape(-1, *rule.tau.shape)
    y, w = map_interface_rule(space, rule, basis, deformation)
    assert abs(w.sum() - np.linalg.norm(A @ np.array([0.0, 1.0]))) < TOL
    assert np.allclose(y, space.push_forward(rule.cells, rule.points) @ A.T)
    cut, _ = spatial_rule_at(phi, 0.5, degree=2, cells=np.array([0], dtype=np.int32))
    _, wv = map_rule(
        space, cut, slab.basis(cut.tau.ravel()).reshape(-1, *cut.tau.shape), deformation
    )
    assert abs(wv.sum() - abs(np.linalg.det(A)) * cut.weights.sum()) < TOL
    with pytest.raises(ValueError, match="normals"):
        map_interface_rule(space, cut, basis, deformation)


# ------------------------------------------------------------------------ MPI = serial
def _identity_measures(comm, dim: int, slab_measures) -> np.ndarray:
    h = 0.25 if dim == 2 else 0.5
    mesh = create_box_mesh(comm, np.zeros(dim), np.ones(dim), h, kind="structured")
    mapping = IdentityMapping(mesh, 2, 2)
    mapping.update(_curved(dim), TimeSlab(0.1, 0.5, 2))
    return slab_measures(mapping)


@pytest.mark.parametrize("dim", [2, 3])
def test_identity_measures_mpi_equals_serial(comm, dim: int, slab_measures) -> None:
    parallel = _identity_measures(comm, dim, slab_measures)
    serial = _identity_measures(MPI.COMM_SELF, dim, slab_measures)
    assert np.all(parallel > 0)
    assert np.allclose(parallel, serial, rtol=1e-13, atol=0)
