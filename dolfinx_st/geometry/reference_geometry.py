r"""The P1 reference geometry :math:`Q^{lin}`: cut, inside and active cells of a slab."""

from __future__ import annotations

from math import comb

import numpy as np
import numpy.typing as npt

from dolfinx_st.geometry.levelset import SpaceTimeLevelSet
from dolfinx_st.geometry.slab import roots_in_unit_interval

__all__ = ["classify_cells", "slab_sample_times"]


def _nodal_to_bernstein(nodes: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Matrix mapping values at ``nodes`` to Bernstein coefficients on [0, 1]."""
    q = nodes.size - 1
    k = np.arange(q + 1)
    binom = np.array([comb(q, j) for j in k], dtype=np.float64)
    bernstein_at_nodes = (
        binom[None, :] * nodes[:, None] ** k[None, :] * (1 - nodes[:, None]) ** (q - k)[None, :]
    )
    return np.linalg.inv(bernstein_at_nodes)


def slab_sample_times(
    vertex_values: npt.NDArray[np.float64], nodes: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    r"""Per-cell reference times at which the sign pattern of :math:`\phi^{lin}` is sampled.

    The vertex polynomials :math:`\tau \mapsto \phi^{lin}(v, \tau)` of a cell have constant
    signs between consecutive roots, so the midpoints of the sub-intervals of [0, 1] cut at
    all vertex roots, plus both ends, see every sign pattern the cell takes in the slab.

    Args:
        vertex_values: :math:`\phi^{lin}_i(v)`, shape ``(q_t + 1, num_cells, tdim + 1)``.
        nodes: Reference time nodes, shape ``(q_t + 1,)``.

    Returns:
        Shape ``(num_cells, m)``, sorted per row, in reference time.
    """
    q1, nc, nv = vertex_values.shape
    per_vertex = vertex_values.transpose(1, 2, 0).reshape(nc * nv, q1)
    roots = roots_in_unit_interval(per_vertex, nodes).reshape(nc, nv * (q1 - 1))
    breaks = np.sort(np.concatenate([np.zeros((nc, 1)), roots, np.ones((nc, 1))], axis=1), axis=1)
    breaks = np.where(np.isnan(breaks), 1.0, breaks)
    mids = 0.5 * (breaks[:, 1:] + breaks[:, :-1])
    return np.concatenate([breaks[:, :1], mids, np.ones((nc, 1))], axis=1)


def classify_cells(
    levelset: SpaceTimeLevelSet,
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    r"""Cut cells :math:`\mathcal{T}^\Gamma_{b1}` and cells meeting :math:`\Omega^{lin}(t)`.

    A cell is *cut* in :math:`I_n` if :math:`\partial\Omega^{lin}(t) \cap T \neq \emptyset`
    for some :math:`t \in I_n`, i.e. its vertex values take both signs (or a zero) at one
    time; found from the roots of the vertex polynomials, not by sampling. A cell is
    *inside* (meets :math:`\Omega^{lin}(t)`) if some vertex value is negative at some time.

    Bernstein coefficients bound a polynomial on [0, 1]: a cell whose vertex polynomials all
    have positive (all negative) Bernstein coefficients keeps one sign in the slab, so only
    the other cells, those near the interface, need the roots.

    Returns:
        ``(cut, inside)`` boolean masks over all local cells (owned and ghost).
    """
    space = levelset.space
    slab = levelset.slab
    vertex_dofs = np.unique(space.vertex_dofs)
    bernstein = _nodal_to_bernstein(slab.tau) @ levelset.nodal_values[:, vertex_dofs]
    sign_class = np.zeros(space.num_dofs, dtype=np.int8)
    sign_class[vertex_dofs[np.all(bernstein > 0, axis=0)]] = 1
    sign_class[vertex_dofs[np.all(bernstein < 0, axis=0)]] = -1
    cell_class = sign_class[space.vertex_dofs]
    positive = np.all(cell_class == 1, axis=1)
    negative = np.all(cell_class == -1, axis=1)
    cut = np.zeros(space.num_cells, dtype=bool)
    inside = negative.copy()
    candidates = np.flatnonzero(~(positive | negative))
    if candidates.size:
        vertex_values = levelset.vertex_values[:, candidates]
        tau = slab_sample_times(vertex_values, slab.tau)  # (n, m)
        n, m = tau.shape
        basis = slab.basis(tau.ravel()).reshape(-1, n, m)  # (q+1, n, m)
        values = np.einsum("icm,icv->cmv", basis, vertex_values)
        vmin = values.min(axis=2)
        vmax = values.max(axis=2)
        cut[candidates] = np.any((vmin <= 0.0) & (vmax >= 0.0), axis=1)
        inside[candidates] = np.any(vmin < 0.0, axis=1)
    return cut, inside


def _reference_vertices(tdim: int) -> npt.NDArray[np.float64]:
    return np.vstack([np.zeros(tdim), np.eye(tdim)])


def _edges(tdim: int) -> npt.NDArray[np.int64]:
    nv = tdim + 1
    return np.array([(a, b) for a in range(nv) for b in range(a + 1, nv)], dtype=np.int64)


def interface_pieces(
    vertex_values: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    r"""Simplices of the interface :math:`\{\phi^{lin} = 0\} \cap T` in reference coordinates.

    :math:`\phi^{lin}` is linear on each cell, so the interface is a segment (2D) or a
    triangle or quadrilateral (3D, split into two triangles). A vertex with value 0 counts
    as positive, so no 0/0 occurs.

    Args:
        vertex_values: :math:`\phi^{lin}` at the cell vertices, shape ``(n, tdim + 1)``.

    Returns:
        ``(rows, pieces)``: for each piece the row of ``vertex_values`` it comes from,
        shape ``(m,)``, and its vertices, shape ``(m, tdim, tdim)``.
    """
    nv = vertex_values.shape[1]
    tdim = nv - 1
    ref = _reference_vertices(tdim)
    edges = _edges(tdim)
    fa = vertex_values[:, edges[:, 0]]
    fb = vertex_values[:, edges[:, 1]]
    crossing = (fa < 0.0) != (fb < 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(crossing, fa / (fa - fb), 0.0)
    points = ref[edges[:, 0]][None] + s[..., None] * (ref[edges[:, 1]] - ref[edges[:, 0]])[None]
    ncross = crossing.sum(axis=1)
    order = np.argsort(~crossing, axis=1, kind="stable")
    if tdim == 2:
        rows = np.flatnonzero(ncross == 2)
        sel = order[rows, :2]
        pieces = np.take_along_axis(points[rows], sel[..., None], axis=1)
        return rows, pieces
    rows3 = np.flatnonzero(ncross == 3)
    tri = np.take_along_axis(points[rows3], order[rows3, :3, None], axis=1)
    rows4 = np.flatnonzero(ncross == 4)
    quad = np.take_along_axis(points[rows4], order[rows4, :4, None], axis=1)
    if rows4.size:
        # order the four crossing points cyclically in the interface plane
        centre = quad.mean(axis=1, keepdims=True)
        # reference vertices are 0, e_1, e_2, e_3: the gradient of the linear function
        normal = vertex_values[rows4, 1:] - vertex_values[rows4, :1]
        e1 = quad[:, 0] - centre[:, 0]
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(normal, e1)
        rel = quad - centre
        angle = np.arctan2(np.einsum("npk,nk->np", rel, e2), np.einsum("npk,nk->np", rel, e1))
        quad = np.take_along_axis(quad, np.argsort(angle, axis=1)[..., None], axis=1)
    rows = np.concatenate([rows3, rows4, rows4])
    pieces = np.concatenate([tri, quad[:, [0, 1, 2]], quad[:, [0, 2, 3]]])
    return rows, pieces
