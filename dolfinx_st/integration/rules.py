r"""Space-time quadrature on :math:`Q^{lin}` and on the mapped :math:`Q_h`.

The quadrature of Section "Space-Time isoparametric mapping" of the paper (iterated
integrals in time and simplex subdivision on the reference configuration of
:math:`I_h^1\phi_h`, following its reference HLP2022, Section 5).

Per cell :math:`T \times I_n`: the slab is split at the roots of the vertex polynomials
:math:`\tau \mapsto \phi^{lin}(v, \tau)` (where the topology of the cut changes), each piece
gets a Gauss–Legendre rule in time, and at every time point the part of :math:`T` where the
linear :math:`\phi^{lin}(\cdot, t) < 0` is subdivided into simplices (2D: up to 2 triangles,
3D: up to 3 tetrahedra) with positive-weight Gauss rules. Cells with one sign over the whole
slab use the plain tensor rule. The interface :math:`\partial\Omega^{lin}(t) \cap T` is a
segment (2D) or one or two triangles (3D) with Gauss rules. On the mapped domain,

.. math::
    \int_{I_n}\int_{\Omega_h(t)} f\,dy\,dt
    = \int_{I_n}\int_{\Omega^{lin}(t)} f(\Theta_h(x,t), t)\,|\det\nabla\Theta_h(x,t)|\,dx\,dt,

and on the mapped interface Nanson's formula
:math:`ds_y = |\det\nabla\Theta_h|\,|\nabla\Theta_h^{-T} n^{lin}|\,ds_x`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import basix
import numpy as np
import numpy.typing as npt

from dolfinx_st import _kernels as kernels
from dolfinx_st.geometry.levelset import SpaceTimeLevelSet
from dolfinx_st.geometry.reference_geometry import interface_pieces
from dolfinx_st.geometry.slab import gauss_legendre, roots_in_unit_interval
from dolfinx_st.geometry.space import BackgroundSpace

__all__ = [
    "CellRule",
    "InterfaceRule",
    "cut_cell_moments",
    "cut_cell_rule",
    "cut_cell_time_samples",
    "full_cell_rule",
    "interface_rule",
    "interface_rule_at",
    "negative_part_simplices",
    "restrict_rule",
    "simplex_rule",
    "spatial_rule_at",
    "time_pieces",
]


@dataclass(frozen=True)
class CellRule:
    r"""A space-time rule on a set of cells, padded to the same number of points per cell.

    Attributes:
        cells: Local cell indices, shape ``(n,)``.
        tau: Reference times in [0, 1], shape ``(n, p)``.
        points: Reference points of the cell, shape ``(n, p, tdim)``.
        weights: Physical weights (``dt`` and :math:`|\det J_T|` included; 0 for padding),
            shape ``(n, p)``.
        shared_points: The reference points ``(p, tdim)`` if they are the same for every
            cell (plain rules), else None.
        points_per_time: If set, the points of each cell come in consecutive blocks of
            this size that share one time (space-time tensor structure), else None.
    """

    cells: npt.NDArray[np.int32]
    tau: npt.NDArray[np.float64]
    points: npt.NDArray[np.float64]
    weights: npt.NDArray[np.float64]
    shared_points: npt.NDArray[np.float64] | None = None
    points_per_time: int | None = None

    @property
    def num_points(self) -> int:
        """Points per cell (padded)."""
        return int(self.weights.shape[1])


@dataclass(frozen=True)
class InterfaceRule(CellRule):
    r"""A rule on the interface pieces :math:`\partial\Omega^{lin}(t) \cap T` of cells.

    Same layout as :class:`CellRule`; ``weights`` are physical surface weights (segment
    length or triangle area of the P1 piece, times the Gauss time weight including
    :math:`\Delta t` for a space-time rule). Padding points have weight 0.

    Attributes:
        normals: Unit normal :math:`n^{lin} = \nabla\phi^{lin}/|\nabla\phi^{lin}|` of the
            P1 piece in physical coordinates (towards :math:`\phi^{lin} > 0`), shape
            ``(n, p, gdim)``.
    """

    normals: npt.NDArray[np.float64] | None = None


def simplex_rule(tdim: int, degree: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Positive-weight rule on the reference simplex, exact for polynomials of ``degree``.

    basix's default rule of the lowest degree >= ``degree`` whose weights are all positive
    (up to ``degree + 2``), else the collapsed
    Gauss–Jacobi rule (some default tetrahedron rules have a negative weight).
    """
    cell = basix.CellType.triangle if tdim == 2 else basix.CellType.tetrahedron
    for trial in range(max(degree, 1), max(degree, 1) + 3):
        points, weights = map(np.asarray, basix.make_quadrature(cell, trial))
        if np.all(weights > 0):
            return points, weights
    jacobi = basix.make_quadrature(cell, max(degree, 1), rule=basix.QuadratureType.gauss_jacobi)
    return np.asarray(jacobi[0]), np.asarray(jacobi[1])


def _rule_on_simplices(
    simplices: npt.NDArray[np.float64],
    volumes: npt.NDArray[np.float64],
    points: npt.NDArray[np.float64],
    weights: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """A reference-simplex rule pushed to sub-simplices ``(n, K, tdim + 1, tdim)``.

    Returns:
        Points ``(n, K, nq, tdim)`` (reference coordinates of the cell) and weights
        ``(n, K, nq)`` (reference-cell measure).
    """
    edges = simplices[:, :, 1:] - simplices[:, :, :1]
    mapped = simplices[:, :, None, 0] + np.matmul(points, edges)  # (n, K, nq, tdim)
    return mapped, (volumes / weights.sum())[:, :, None] * weights


def negative_part_simplices(
    vertex_values: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Subdivide :math:`\{f < 0\} \cap \hat T` of a linear ``f`` into simplices.

    Vertices with ``f >= 0`` count as positive (a zero vertex value never divides by zero).
    2D: 0, 1 (one or three negative vertices) or 2 triangles (two negative vertices).
    3D: a tetrahedron (one negative vertex), a prism split into 3 tetrahedra (two or three
    negative vertices) or the whole cell. Unused slots have zero volume.

    Args:
        vertex_values: ``f`` at the reference vertices, shape ``(n, tdim + 1)``.

    Returns:
        ``(simplices, volumes)``: vertices of shape ``(n, K, tdim + 1, tdim)`` (K = 2 in 2D,
        3 in 3D) in reference coordinates, and their measures ``(n, K)`` (reference cell
        measure 1/2 or 1/6).
    """
    return kernels.negative_part_simplices(vertex_values)  # compiled, one loop per row


def time_pieces(
    vertex_values: npt.NDArray[np.float64], nodes: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Sub-intervals of [0, 1] between the roots of a cell's vertex polynomials.

    Args:
        vertex_values: :math:`\phi^{lin}_i(v)`, shape ``(q_t + 1, n, tdim + 1)``.
        nodes: Reference time nodes, shape ``(q_t + 1,)``.

    Returns:
        ``(start, length)`` of shape ``(n, s)``: the non-empty pieces of each cell first,
        ``s`` the largest number of pieces of any cell; unused pieces have length 0.
    """
    q1, n, nv = vertex_values.shape
    roots = roots_in_unit_interval(vertex_values.transpose(1, 2, 0).reshape(n * nv, q1), nodes)
    roots = roots.reshape(n, nv * (q1 - 1))
    breaks = np.sort(np.concatenate([np.zeros((n, 1)), roots, np.ones((n, 1))], axis=1), axis=1)
    breaks = np.where(np.isnan(breaks), 1.0, breaks)
    start = breaks[:, :-1]
    length = np.diff(breaks, axis=1)
    order = np.argsort(length <= 0.0, axis=1, kind="stable")
    start = np.take_along_axis(start, order, axis=1)
    length = np.take_along_axis(length, order, axis=1)
    s = max(int(np.max(np.sum(length > 0.0, axis=1), initial=1)), 1)
    return start[:, :s], length[:, :s]


def cut_cell_rule(
    levelset: SpaceTimeLevelSet,
    cells: npt.NDArray[np.int32],
    *,
    degree: int,
    time_points: int,
    side: int = -1,
) -> CellRule:
    r"""Space-time rule for :math:`Q^{lin} \cap (T \times I_n)` on the given cells.

    At every time point the spatial rule on :math:`T \cap \{\phi^{lin}(\cdot, t) < 0\}` is
    exact for polynomials of degree ``degree``; all weights are positive. In time the
    Gauss–Legendre rule of each piece is exact for polynomials of degree
    ``2 time_points - 1`` in :math:`\tau` *only where* :math:`\nabla\phi^{lin}` *is constant
    in time* on the cell (vertex differences :math:`\phi^{lin}(v_a, t) - \phi^{lin}(v_b, t)`
    independent of :math:`t`): then the cut points on the edges move polynomially in time
    and :math:`t \mapsto \int_{T \cap \Omega^{lin}(t)} p(x, t)\,dx` is a polynomial. In
    general the cut points :math:`\phi^{lin}_a / (\phi^{lin}_a - \phi^{lin}_b)` are
    rational in :math:`\tau`; the integral is smooth on each piece (the pieces end at the
    topology changes) and the time rule converges at its order, but is not exact.

    Args:
        levelset: The slab's discrete level set (its vertex values define
            :math:`\phi^{lin}`).
        cells: Local cell indices, shape ``(n,)``.
        degree: Spatial polynomial degree of exactness.
        time_points: Gauss–Legendre points per time piece.
        side: -1 for :math:`\{\phi^{lin} < 0\}` (the domain), +1 for the complement.

    Returns:
        The padded :class:`CellRule`.
    """
    space = levelset.space
    tdim = space.tdim
    n = cells.size
    tau, time_weights, values = cut_cell_time_samples(levelset, cells, time_points=time_points)
    m = tau.shape[1]
    simplices, volumes = negative_part_simplices(-side * values.reshape(n * m, tdim + 1))
    xi, xw = simplex_rule(tdim, degree)
    K = simplices.shape[1]
    points, weights = _rule_on_simplices(simplices, volumes, xi, xw)  # (nm, K, nq, ...)
    det = np.abs(np.linalg.det(space.jacobians[cells]))
    weights = (
        weights.reshape(n, m, K, xw.size)
        * (time_weights.reshape(n, m) * det[:, None])[:, :, None, None]
    )
    nq = xw.size
    tau_points = np.broadcast_to(tau[:, :, None, None], (n, m, K, nq))
    return _compress_blocks(
        CellRule(
            cells=cells,
            tau=tau_points.reshape(n, m * K * nq),
            points=points.reshape(n, m * K * nq, tdim),
            weights=weights.reshape(n, m * K * nq),
            points_per_time=K * nq,
        )
    )


def cut_cell_time_samples(
    levelset: SpaceTimeLevelSet, cells: npt.NDArray[np.int32], *, time_points: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""The time samples of :func:`cut_cell_rule`: Gauss points on each time piece.

    Returns:
        ``(tau, time_weights, values)``: reference times ``(n, m)``, weights
        :math:`\omega\,\Delta t` (0 on unused pieces) ``(n, m)`` and :math:`\phi^{lin}` at the
        cell vertices there ``(n, m, tdim + 1)``.
    """
    slab = levelset.slab
    vertex_values = levelset.vertex_values[:, cells]  # (q+1, n, nv)
    n = cells.size
    start, length = time_pieces(vertex_values, slab.tau)  # (n, s)
    g, gw = gauss_legendre(time_points)
    m = start.shape[1] * g.size
    tau = (start[:, :, None] + length[:, :, None] * g).reshape(n, m)
    time_weights = (length[:, :, None] * gw * slab.dt).reshape(n, m)
    basis = slab.basis(tau.ravel()).reshape(slab.num_nodes, n, m)
    values = np.einsum("icm,icv->cmv", basis, vertex_values)
    return tau, time_weights, values


def cut_cell_moments(
    levelset: SpaceTimeLevelSet,
    cells: npt.NDArray[np.int32],
    alphas: npt.NDArray[np.int64],
    num_time: int,
    *,
    degree: int,
    time_points: int,
    side: int = -1,
) -> npt.NDArray[np.float64]:
    r"""Moments of :func:`cut_cell_rule`'s rule, without forming its points (compiled).

    :math:`\sum w\,\hat x^\alpha P_b(2\tau - 1)` over the rule of
    :func:`cut_cell_rule` with the same ``degree``, ``time_points`` and ``side``, divided by
    :math:`|\det J_T|` (reference measure), for :math:`\alpha` in ``alphas (N_a, tdim)``
    and :math:`b < N_b =` ``num_time``.

    Returns:
        Shape ``(n, N_a, N_b)``.
    """
    tau, time_weights, values = cut_cell_time_samples(levelset, cells, time_points=time_points)
    points, weights = simplex_rule(levelset.space.tdim, degree)
    return kernels.cut_cell_moments(
        -side * values, time_weights, tau, points, weights, alphas, num_time
    )


def _compress_blocks(rule: CellRule) -> CellRule:
    """Drop the time blocks of zero weight (empty time pieces) common to all cells.

    Per cell the blocks with a nonzero weight are moved first (order kept), then the
    trailing blocks that are empty in every cell are dropped.
    """
    size = rule.points_per_time
    if rule.cells.size == 0 or size is None:
        return rule
    n, p = rule.weights.shape
    blocks = rule.weights.reshape(n, p // size, size)
    empty = ~np.any(blocks != 0.0, axis=2)  # (n, m)
    order = np.argsort(empty, axis=1, kind="stable")
    keep = max(int(np.max(np.sum(~empty, axis=1))), 1)
    order = order[:, :keep]

    def take(a: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        shaped = a.reshape(n, p // size, size, *a.shape[2:])
        index = order.reshape(n, keep, *([1] * (shaped.ndim - 2)))
        return np.take_along_axis(shaped, index, axis=1).reshape(n, keep * size, *a.shape[2:])

    return CellRule(
        cells=rule.cells,
        tau=take(rule.tau),
        points=take(rule.points),
        weights=take(rule.weights),
        points_per_time=size,
    )


def spatial_rule_at(
    levelset: SpaceTimeLevelSet, tau: float, *, degree: int, cells: npt.NDArray[np.int32]
) -> tuple[CellRule, CellRule]:
    r"""Spatial rules for :math:`\Omega^{lin}(t) \cap T` at one reference time ``tau``.

    Args:
        levelset: The slab's discrete level set.
        tau: Reference time in [0, 1].
        degree: Spatial polynomial degree of exactness.
        cells: Candidate local cells.

    Returns:
        ``(cut, full)``: the subdivision of the negative part of the cells cut at ``tau``,
        and the plain Gauss rule (shared points) on cells entirely inside. Weights include
        :math:`|\det J_T|`, no time weight.
    """
    space = levelset.space
    values = levelset.vertex_values_at([tau])[0][cells]  # (n, nv)
    inside = np.all(values < 0.0, axis=1)
    cut = np.any(values < 0.0, axis=1) & ~inside
    cut_cells = cells[cut]
    simplices, volumes = negative_part_simplices(values[cut])
    xi, xw = simplex_rule(space.tdim, degree)
    points, weights = _rule_on_simplices(simplices, volumes, xi, xw)
    det = np.abs(np.linalg.det(space.jacobians[cut_cells]))
    weights = weights * det[:, None, None]
    n = cut_cells.size
    p = weights.shape[1] * xw.size
    cut_rule = CellRule(
        cells=cut_cells,
        tau=np.full((n, p), float(tau)),
        points=points.reshape(n, p, space.tdim),
        weights=weights.reshape(n, p),
        points_per_time=p,
    )
    full_cells = cells[inside]
    det = np.abs(np.linalg.det(space.jacobians[full_cells]))
    full_rule = CellRule(
        cells=full_cells,
        tau=np.full((full_cells.size, xw.size), float(tau)),
        points=np.broadcast_to(xi, (full_cells.size, *xi.shape)),
        weights=det[:, None] * xw[None, :],
        shared_points=xi,
        points_per_time=xw.size,
    )
    return cut_rule, full_rule


def full_cell_rule(
    space: BackgroundSpace,
    cells: npt.NDArray[np.int32],
    dt: float,
    *,
    degree: int,
    time_points: int,
) -> CellRule:
    """Plain tensor rule on whole cells times the whole slab (cells not cut in the slab).

    Args:
        space: Background space.
        cells: Local cell indices, shape ``(n,)``.
        dt: Slab length.
        degree: Spatial polynomial degree of exactness.
        time_points: Gauss–Legendre points in time.

    Returns:
        The :class:`CellRule` (same reference points for every cell).
    """
    g, gw = gauss_legendre(time_points)
    gw = gw * dt
    xi, xw = simplex_rule(space.tdim, degree)
    n = cells.size
    tau = np.repeat(g, xw.size)
    points = np.tile(xi, (time_points, 1))
    ref_weights = np.outer(gw, xw).ravel()
    det = np.abs(np.linalg.det(space.jacobians[cells]))
    return CellRule(
        cells=cells,
        tau=np.broadcast_to(tau, (n, tau.size)),
        points=np.broadcast_to(points, (n, *points.shape)),
        weights=det[:, None] * ref_weights[None, :],
        shared_points=points,
        points_per_time=xw.size,
    )


def restrict_rule(rule: CellRule, keep: npt.NDArray[np.bool_]) -> CellRule:
    """The rule on the cells ``rule.cells[keep]`` (an :class:`InterfaceRule` stays one)."""
    per_cell = {name: getattr(rule, name)[keep] for name in ("cells", "tau", "points", "weights")}
    if isinstance(rule, InterfaceRule) and rule.normals is not None:
        per_cell["normals"] = rule.normals[keep]
    return dataclasses.replace(rule, **per_cell)


def _facet_rule(tdim: int, degree: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Positive rule on the reference interval (2D) or triangle (3D), weights summing to 1."""
    if tdim == 2:
        g, gw = gauss_legendre(max(degree, 0) // 2 + 1)
        return g[:, None], gw
    xi, xw = simplex_rule(2, degree)
    return xi, xw / xw.sum()


def _interface_points(
    space: BackgroundSpace,
    cells: npt.NDArray[np.int32],
    values: npt.NDArray[np.float64],
    degree: int,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Interface quadrature for rows of linear vertex values, one row per (cell, time).

    Args:
        space: Background space.
        cells: Local cell of each row, shape ``(r,)``.
        values: :math:`\phi^{lin}` at the cell vertices, shape ``(r, tdim + 1)``.
        degree: Polynomial degree of exactness on each piece.

    Returns:
        ``(points, weights, normals)``: reference points ``(r, K nq, tdim)``, physical
        surface weights ``(r, K nq)`` (0 on absent pieces; K = 1 in 2D, 2 in 3D) and unit
        physical normals ``(r, K nq, gdim)``.
    """
    tdim, gdim = space.tdim, space.gdim
    r = values.shape[0]
    K = 1 if tdim == 2 else 2
    rows, pieces = interface_pieces(values)
    order = np.argsort(rows, kind="stable")
    rows, pieces = rows[order], pieces[order]
    _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    slot = np.arange(rows.size) - first[inverse]
    padded = np.zeros((r, K, tdim, tdim))
    padded[rows, slot] = pieces
    jac = space.jacobians[cells]  # (r, gdim, tdim)
    ref_edges = padded[:, :, 1:] - padded[:, :, :1]  # (r, K, tdim - 1, tdim)
    edges = np.einsum("rgt,rkjt->rkjg", jac, ref_edges)
    if tdim == 2:
        measure = np.linalg.norm(edges[:, :, 0], axis=-1)
    else:
        measure = 0.5 * np.linalg.norm(np.cross(edges[:, :, 0], edges[:, :, 1]), axis=-1)
    xi, xw = _facet_rule(tdim, degree)
    points = padded[:, :, None, 0] + np.matmul(xi, ref_edges)
    weights = measure[:, :, None] * xw  # (r, K, nq)
    grad_ref = values[:, 1:] - values[:, :1]
    grad = np.einsum("rtg,rt->rg", space.inverse_jacobians[cells], grad_ref)
    norm = np.linalg.norm(grad, axis=-1, keepdims=True)
    normal = grad / np.where(norm > 0.0, norm, 1.0)
    nq = xw.size
    normals = np.broadcast_to(normal[:, None, :], (r, K * nq, gdim))
    return points.reshape(r, K * nq, tdim), weights.reshape(r, K * nq), normals


def interface_rule(
    levelset: SpaceTimeLevelSet,
    cells: npt.NDArray[np.int32],
    *,
    degree: int,
    time_points: int,
) -> InterfaceRule:
    r"""Space-time rule for :math:`\int_{I_n}\int_{\partial\Omega^{lin}(t)\cap T} f\,ds\,dt`.

    Time pieces and Gauss–Legendre points as in :func:`cut_cell_rule`; at each time point
    the interface pieces of :func:`~dolfinx_st.geometry.reference_geometry.interface_pieces`
    (a segment in 2D, one or two triangles in 3D) with a Gauss rule of ``degree``; the
    physical measure of a piece from the affine map :math:`F_T`: the length
    :math:`|J_T(B - A)|` of a segment, the area :math:`\frac12|J_T(B-A)\times J_T(C-A)|`
    of a triangle. All weights are non-negative.

    Args:
        levelset: The slab's discrete level set.
        cells: Local cell indices, shape ``(n,)`` (usually the cut cells).
        degree: Polynomial degree of exactness on each piece.
        time_points: Gauss–Legendre points per time piece.

    Returns:
        The padded :class:`InterfaceRule` (weights include ``dt``), with
        ``p = s * time_points * K * nq`` points per cell.
    """
    space = levelset.space
    slab = levelset.slab
    tdim = space.tdim
    vertex_values = levelset.vertex_values[:, cells]  # (q+1, n, nv)
    n = cells.size
    start, length = time_pieces(vertex_values, slab.tau)
    g, gw = gauss_legendre(time_points)
    m = start.shape[1] * time_points
    tau = (start[:, :, None] + length[:, :, None] * g).reshape(n, m)
    time_weights = (length[:, :, None] * gw * slab.dt).reshape(n, m)
    basis = slab.basis(tau.ravel()).reshape(slab.num_nodes, n, m)
    values = np.einsum("icm,icv->cmv", basis, vertex_values).reshape(n * m, tdim + 1)
    points, weights, normals = _interface_points(space, np.repeat(cells, m), values, degree)
    p = weights.shape[1]
    weights = weights.reshape(n, m, p) * time_weights[:, :, None]
    return InterfaceRule(
        cells=cells,
        tau=np.repeat(tau, p, axis=1),
        points=points.reshape(n, m * p, tdim),
        weights=weights.reshape(n, m * p),
        normals=normals.reshape(n, m * p, space.gdim),
    )


def interface_rule_at(
    levelset: SpaceTimeLevelSet, tau: float, *, degree: int, cells: npt.NDArray[np.int32]
) -> InterfaceRule:
    r"""Rule for :math:`\int_{\partial\Omega^{lin}(t)} f\,ds` at one reference time ``tau``.

    Args:
        levelset: The slab's discrete level set.
        tau: Reference time in [0, 1].
        degree: Polynomial degree of exactness on each piece.
        cells: Candidate local cells; those with vertex values of both signs at ``tau``
            (a zero counts as positive) are kept.

    Returns:
        The :class:`InterfaceRule` (weights are lengths/areas, no time weight).
    """
    space = levelset.space
    values = levelset.vertex_values_at([tau])[0][cells]
    negative = values < 0.0
    keep = np.any(negative, axis=1) & ~np.all(negative, axis=1)
    kept = cells[keep]
    points, weights, normals = _interface_points(space, kept, values[keep], degree)
    return InterfaceRule(
        cells=kept,
        tau=np.full(weights.shape, float(tau)),
        points=points,
        weights=weights,
        normals=np.ascontiguousarray(normals),
    )
