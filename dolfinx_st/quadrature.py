r"""Space-time quadrature on :math:`Q^{lin}` and on the mapped :math:`Q_h` (SPEC §6).

Per cell :math:`T \times I_n`: the slab is split at the roots of the vertex polynomials
:math:`\tau \mapsto \phi^{lin}(v, \tau)` (where the topology of the cut changes), each piece
gets a Gauss–Legendre rule in time, and at every time point the part of :math:`T` where the
linear :math:`\phi^{lin}(\cdot, t) < 0` is subdivided into simplices (2D: up to 2 triangles,
3D: up to 3 tetrahedra) with positive-weight Gauss rules. Cells with one sign over the whole
slab use the plain tensor rule. On the mapped domain,

.. math::
    \int_{I_n}\int_{\Omega_h(t)} f\,dy\,dt
    = \int_{I_n}\int_{\Omega^{lin}(t)} f(\Theta_h(x,t), t)\,|\det\nabla\Theta_h(x,t)|\,dx\,dt.
"""

from __future__ import annotations

from dataclasses import dataclass

import basix
import numpy as np
import numpy.typing as npt

from dolfinx_st.levelset import SpaceTimeLevelSet
from dolfinx_st.slab import roots_in_unit_interval
from dolfinx_st.space import BackgroundSpace

__all__ = [
    "CellRule",
    "cut_cell_rule",
    "full_cell_rule",
    "map_rule",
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
    """

    cells: npt.NDArray[np.int32]
    tau: npt.NDArray[np.float64]
    points: npt.NDArray[np.float64]
    weights: npt.NDArray[np.float64]
    shared_points: npt.NDArray[np.float64] | None = None

    @property
    def num_points(self) -> int:
        """Points per cell (padded)."""
        return int(self.weights.shape[1])


def simplex_rule(tdim: int, degree: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Positive-weight rule on the reference simplex, exact for polynomials of ``degree``.

    basix's default rule of the lowest degree >= ``degree`` whose weights are all positive
    (up to ``degree + 2``), else the collapsed
    Gauss–Jacobi rule (some default tetrahedron rules have a negative weight).
    """
    cell = basix.CellType.triangle if tdim == 2 else basix.CellType.tetrahedron
    for trial in range(max(degree, 1), max(degree, 1) + 3):
        points, weights = basix.make_quadrature(cell, trial)
        if np.all(weights > 0):
            return points, weights
    return basix.make_quadrature(cell, max(degree, 1), rule=basix.QuadratureType.gauss_jacobi)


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
    n, nv = vertex_values.shape
    tdim = nv - 1
    ref = np.vstack([np.zeros(tdim), np.eye(tdim)])
    negative = vertex_values < 0.0
    order = np.argsort(~negative, axis=1, kind="stable")  # negative vertices first
    f = np.take_along_axis(vertex_values, order, axis=1)
    v = ref[order]  # (n, nv, tdim)
    num_neg = negative.sum(axis=1)

    def cross(a: int, b: int) -> npt.NDArray[np.float64]:
        with np.errstate(divide="ignore", invalid="ignore"):
            s = f[:, a] / (f[:, a] - f[:, b])
        s = np.where(np.isfinite(s), s, 0.0)
        return v[:, a] + s[:, None] * (v[:, b] - v[:, a])

    K = 2 if tdim == 2 else 3
    simplices = np.zeros((n, K, nv, tdim))
    if tdim == 2:
        one = num_neg == 1
        p01, p02, p12 = cross(0, 1), cross(0, 2), cross(1, 2)
        simplices[one, 0] = np.stack([v[one, 0], p01[one], p02[one]], axis=1)
        two = num_neg == 2
        simplices[two, 0] = np.stack([v[two, 0], v[two, 1], p12[two]], axis=1)
        simplices[two, 1] = np.stack([v[two, 0], p12[two], p02[two]], axis=1)
        full = num_neg == 3
        simplices[full, 0] = v[full]
    else:
        one = num_neg == 1
        simplices[one, 0] = np.stack(
            [v[one, 0], cross(0, 1)[one], cross(0, 2)[one], cross(0, 3)[one]], axis=1
        )
        # prism with bottom A_i and top B_i joined along A_i B_i, split into 3 tetrahedra
        two = num_neg == 2
        three = num_neg == 3
        bottom = np.zeros((n, 3, tdim))
        top = np.zeros((n, 3, tdim))
        bottom[two] = np.stack([v[two, 0], cross(0, 2)[two], cross(0, 3)[two]], axis=1)
        top[two] = np.stack([v[two, 1], cross(1, 2)[two], cross(1, 3)[two]], axis=1)
        bottom[three] = v[three, :3]
        top[three] = np.stack([cross(0, 3)[three], cross(1, 3)[three], cross(2, 3)[three]], axis=1)
        prism = two | three
        a, b = bottom[prism], top[prism]
        simplices[prism, 0] = np.stack([a[:, 0], a[:, 1], a[:, 2], b[:, 0]], axis=1)
        simplices[prism, 1] = np.stack([a[:, 1], a[:, 2], b[:, 0], b[:, 1]], axis=1)
        simplices[prism, 2] = np.stack([a[:, 2], b[:, 0], b[:, 1], b[:, 2]], axis=1)
        full = num_neg == 4
        simplices[full, 0] = v[full]
    edges = simplices[:, :, 1:] - simplices[:, :, :1]
    factorial = 2.0 if tdim == 2 else 6.0
    volumes = np.abs(np.linalg.det(edges)) / factorial
    return simplices, volumes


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

    Exact for polynomials of degree ``degree`` in space and ``2 time_points - 1`` in time
    on each time piece; all weights are positive.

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
    slab = levelset.slab
    tdim = space.tdim
    vertex_values = levelset.vertex_values[:, cells]  # (q+1, n, nv)
    n = cells.size
    start, length = time_pieces(vertex_values, slab.tau)  # (n, s)
    g, gw = np.polynomial.legendre.leggauss(time_points)
    g, gw = 0.5 * (g + 1.0), 0.5 * gw
    tau = start[:, :, None] + length[:, :, None] * g  # (n, s, nt)
    time_weights = length[:, :, None] * gw * slab.dt
    m = tau.shape[1] * tau.shape[2]
    tau = tau.reshape(n, m)
    basis = slab.basis(tau.ravel()).reshape(-1, n, m)
    values = np.einsum("icm,icv->cmv", basis, vertex_values)  # (n, m, nv)
    simplices, volumes = negative_part_simplices(-side * values.reshape(n * m, -1))
    xi, xw = simplex_rule(tdim, degree)
    ref_measure = xw.sum()
    K = simplices.shape[1]
    edges = simplices[:, :, 1:] - simplices[:, :, :1]  # (nm, K, tdim, tdim)
    points = simplices[:, :, None, 0] + np.einsum("qk,nKkd->nKqd", xi, edges)
    weights = (volumes / ref_measure)[:, :, None] * xw  # (nm, K, nq)
    det = np.abs(np.linalg.det(space.jacobians[cells]))
    weights = (
        weights.reshape(n, m, K, -1) * (time_weights.reshape(n, m) * det[:, None])[:, :, None, None]
    )
    nq = xw.size
    tau_points = np.broadcast_to(tau[:, :, None, None], (n, m, K, nq))
    return CellRule(
        cells=cells,
        tau=tau_points.reshape(n, -1).copy(),
        points=points.reshape(n, m * K * nq, tdim),
        weights=weights.reshape(n, -1),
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
    edges = simplices[:, :, 1:] - simplices[:, :, :1]
    points = simplices[:, :, None, 0] + np.einsum("qk,nKkd->nKqd", xi, edges)
    det = np.abs(np.linalg.det(space.jacobians[cut_cells]))
    weights = (volumes / xw.sum())[:, :, None] * xw * det[:, None, None]
    n = cut_cells.size
    cut_rule = CellRule(
        cells=cut_cells,
        tau=np.full((n, weights.shape[1] * xw.size), float(tau)),
        points=points.reshape(n, -1, space.tdim),
        weights=weights.reshape(n, -1),
    )
    full_cells = cells[inside]
    det = np.abs(np.linalg.det(space.jacobians[full_cells]))
    full_rule = CellRule(
        cells=full_cells,
        tau=np.full((full_cells.size, xw.size), float(tau)),
        points=np.broadcast_to(xi, (full_cells.size, *xi.shape)),
        weights=det[:, None] * xw[None, :],
        shared_points=xi,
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
    g, gw = np.polynomial.legendre.leggauss(time_points)
    g, gw = 0.5 * (g + 1.0), 0.5 * gw * dt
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
    )


def restrict_rule(rule: CellRule, keep: npt.NDArray[np.bool_]) -> CellRule:
    """The rule on the cells ``rule.cells[keep]``."""
    return CellRule(
        cells=rule.cells[keep],
        tau=rule.tau[keep],
        points=rule.points[keep],
        weights=rule.weights[keep],
        shared_points=rule.shared_points,
    )


def map_rule(
    space: BackgroundSpace,
    rule: CellRule,
    basis_in_time: npt.NDArray[np.float64],
    deformation: npt.NDArray[np.float64] | None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Push a rule on :math:`Q^{lin}` to :math:`Q_h`: points :math:`\Theta_h(x,t)` and weights.

    Args:
        space: Background space of the deformation.
        rule: Rule on reference cells.
        basis_in_time: :math:`\ell_i(	au)` at the rule's times, shape ``(T, n, p)``.
        deformation: :math:`D_i` dof values, shape ``(T, num_dofs, gdim)``, or None for
            :math:`\Theta_h = \mathrm{id}`.

    Returns:
        ``(points, weights)``: physical points :math:`y = \Theta_h(x, t)` of shape
        ``(n, p, gdim)`` and weights times :math:`|\det
    abla\Theta_h|`, shape ``(n, p)``.
    """
    shared = rule.shared_points
    x = space.push_forward(rule.cells, rule.points if shared is None else shared)
    if deformation is None:
        return x, rule.weights
    tdim = space.tdim
    n, p = rule.weights.shape
    local = deformation[:, space.cell_dofs[rule.cells]]  # (T, n, ndofs, gdim)
    if shared is not None:
        tab = space.element.tabulate(1, shared)[..., 0]  # (1+tdim, p, ndofs)
        values = np.einsum("pa,tcag->tcpg", tab[0], local, optimize=True)
        grads = np.einsum("kpa,tcag->tcpgk", tab[1:], local, optimize=True)
    else:
        tab = space.element.tabulate(1, rule.points.reshape(-1, tdim))[..., 0]
        tab = tab.reshape(1 + tdim, n, p, -1)
        values = np.einsum("cpa,tcag->tcpg", tab[0], local, optimize=True)
        grads = np.einsum("kcpa,tcag->tcpgk", tab[1:], local, optimize=True)
    disp = np.einsum("tcp,tcpg->cpg", basis_in_time, values)
    grad_ref = np.einsum("tcp,tcpgk->cpgk", basis_in_time, grads)
    grad = np.einsum("cpgk,cki->cpgi", grad_ref, space.inverse_jacobians[rule.cells])
    jac = grad + np.eye(space.gdim)
    return x + disp, rule.weights * np.abs(np.linalg.det(jac))
