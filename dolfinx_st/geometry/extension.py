r"""FE-blending extension :math:`\mathcal{E}_1` of the deformation into the neighbour layer.

The deformation :math:`D_i` is fixed on the dofs of the active cells. On a neighbour cell
:math:`T \in \mathcal{T}^{\Gamma,+} \setminus \mathcal{T}^\Gamma` (eq.
``eq:intro_Psi_FE_blend``) it is extended hierarchically from the sub-simplices that
:math:`T` shares with active cells (see :func:`extension_operator`): continuous, zero on
the facets that touch no active cell, and with derivatives bounded like those of the
extension :math:`\mathcal{E}^{\partial\mathcal{O}^\Gamma}` of the paper (lemma
``ext_bnd_lemma``). Setting the other *Lagrange* dofs to zero instead would make the
:math:`m`-th derivatives grow like :math:`h^{2-m}` for :math:`q_s \ge 3` and cost
approximation order (for :math:`q_s \le 2` the two coincide).

At :math:`q_s = 2` the extension is curvature matched (``matched=True``, the default of
:class:`~dolfinx_st.geometry.mapping.SpaceTimeMapping`): the midpoint of a layer edge
:math:`e = (a, b)` with a fixed vertex (an edge of no active cell) takes, beside the linear
part :math:`(D_a + D_b)/2`, the curvature :math:`-e^T \bar H e / 8` of :math:`D` along
:math:`e`, with :math:`\bar H` the mean Hessian of :math:`D` at the fixed vertices over the
active cells (:func:`vertex_hessians`). On a layer cell :math:`T_o` whose face :math:`F`
alone is fixed, shared with the active cell :math:`T_j`, this is
:math:`D_o = D_j - D_j(v)\lambda_v` (for :math:`\bar H = \nabla^2 D_j`): :math:`T_j`'s
polynomial continued, less its value at the opposite vertex :math:`v` times the barycentric
coordinate :math:`\lambda_v`. The homogeneous extension has the quadratic modes
:math:`c_e\lambda_a\lambda_b` of the face edges instead, with Hessian
:math:`\sim c_e/\varrho_{T_o}^2` on a thin cell and the factor
:math:`(1 - \lambda_v)^2 \approx (h/\varrho)^2` on :math:`T_j`: the polynomial
extension of :math:`\Theta_h|_{T_o}` that the deformed-patch ghost penalty inverts folds
over :math:`T_j` there. Matched, :math:`I + \nabla D_o = I + \nabla D_j -
D_j(v)\nabla\lambda_v^T` on :math:`T_j` is a rank-one change of :math:`T_j`'s own
:math:`I + \nabla D_j`, the same change as on :math:`T_o`. The values on active dofs and
the zero beyond the layer are unchanged; the correction is :math:`O(h^2|\nabla^2 D|)`
with :math:`m`-th derivatives :math:`O(h^{2-m}|\nabla^2 D|)`, as lemma ``ext_bnd_lemma``
allows. For :math:`q_s \ge 3` the hierarchical extension is used as it is.
"""

from __future__ import annotations

import basix
import numpy as np
import numpy.typing as npt

from dolfinx_st.geometry.averaging import oswald_average
from dolfinx_st.geometry.space import BackgroundSpace

__all__ = ["extend_into_neighbour_layer", "extension_operator", "vertex_hessians"]


def _entity_basis(
    bary: npt.NDArray[np.float64], vertices: list[int], degree: int
) -> npt.NDArray[np.float64]:
    r"""Degree-preserving bubbles of an edge or face at points with barycentrics ``bary``.

    Edge ``(a, b)``: :math:`\lambda_a\lambda_b(\lambda_b - \lambda_a)^j`, ``j <= k - 2``.
    Face ``(a, b, c)``: :math:`\lambda_a\lambda_b\lambda_c(\lambda_b-\lambda_a)^i
    (\lambda_c-\lambda_a)^j`, ``i + j <= k - 3``. Each is a polynomial of its own degree
    (not ``k``) that vanishes on every facet not containing the entity.
    """
    la = bary[:, vertices]
    bubble = np.prod(la, axis=1)
    if len(vertices) == 2:
        t = la[:, 1] - la[:, 0]
        return np.stack([bubble * t**j for j in range(degree - 1)], axis=1)
    t1, t2 = la[:, 1] - la[:, 0], la[:, 2] - la[:, 0]
    terms = [bubble * t1**i * t2**j for i in range(degree - 2) for j in range(degree - 2 - i)]
    return np.stack(terms, axis=1)


def extension_operator(
    space: BackgroundSpace, fixed: npt.NDArray[np.bool_]
) -> npt.NDArray[np.float64]:
    r"""Matrix mapping nodal values on the ``fixed`` nodes of a cell to all its nodes.

    The extension is hierarchical, like the edge/face modes of a hierarchical H1 basis:
    the fixed vertex values are extended linearly, then each fixed edge's remainder by the
    edge bubbles of :func:`_entity_basis`, then (3D) each fixed face's remainder by face
    bubbles. A mode of degree :math:`p` on a sub-simplex is extended as a polynomial of
    degree :math:`p`, so :math:`\|D^m \mathcal{E}w\|` is bounded by the tangential
    derivatives of order :math:`\ge m` of :math:`w` (lemma ``ext_bnd_lemma``) and not by
    :math:`h^{-m}\|w\|`.

    Args:
        space: Background space (P^{q_s} Lagrange element).
        fixed: Which nodes of the reference cell carry given values, shape ``(num_nodes,)``;
            all the nodes of a union of closed sub-simplices.

    Returns:
        Shape ``(num_nodes, num_nodes)``; columns of non-fixed nodes are zero, rows of
        fixed nodes reproduce the given values.
    """
    element = space.element
    bary = space.node_barycentric
    degree = space.degree
    topology = basix.topology(element.cell_type)
    entity_dofs = element.entity_dofs
    nn = bary.shape[0]
    identity = np.eye(nn)
    operator = np.zeros((nn, nn))
    for v, dofs in enumerate(entity_dofs[0]):
        if fixed[dofs[0]]:
            operator += np.outer(bary[:, v], identity[dofs[0]])
    for dim in range(1, space.tdim):
        for e, dofs in enumerate(entity_dofs[dim]):
            if not dofs or not np.all(fixed[dofs]):
                continue
            basis = _entity_basis(bary, list(topology[dim][e]), degree)  # (nn, n_e)
            # coefficients from the remainder at the entity's own nodes
            solve = np.linalg.inv(basis[dofs])
            remainder = identity[dofs] - operator[dofs]
            operator += basis @ (solve @ remainder)
    return operator


def vertex_hessians(
    space: BackgroundSpace,
    values: npt.NDArray[np.float64],
    owned_active: npt.NDArray[np.int32],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Mean physical Hessian :math:`\bar H` of a P2 field at the vertices of the active cells.

    :math:`\bar H_a = \frac{1}{n_a}\sum_{T \ni a} \nabla_x^2 D|_T` over the :math:`n_a`
    active cells containing the vertex :math:`a`, over all ranks (Oswald average, so ghost
    vertices carry the same values as their owners); it feeds the curvature-matched
    extension of :func:`extend_into_neighbour_layer`.

    Args:
        space: Background space of degree :math:`q_s = 2`.
        values: Dof values of :math:`D`, shape ``(num_dofs, m)`` (``m`` stacked fields,
            e.g. time nodes times components), up to date on the active cells' dofs.
        owned_active: The owned active cells, shape ``(n,)``.

    Returns:
        ``(hessians, count)``: shape ``(num_dofs, m, gdim, gdim)`` (zero off the active
        cells' vertices) and the number of active cells per dof, ``(num_dofs,)``.

    Raises:
        ValueError: ``space.degree != 2`` (the Hessian of P2 is constant per cell).
    """
    if space.degree != 2:
        raise ValueError(f"vertex_hessians needs q_s = 2, got {space.degree}")
    tdim, gdim = space.tdim, space.gdim
    tab = np.asarray(space.element.tabulate(2, np.zeros((1, tdim))))[:, 0, :, 0]  # (derivs, nn)
    second = np.empty((tdim, tdim, tab.shape[1]))
    for k in range(tdim):
        for m in range(tdim):
            alpha = [0] * tdim
            alpha[k] += 1
            alpha[m] += 1
            second[k, m] = tab[basix.index(*alpha)]
    cells = np.asarray(owned_active)
    reference = np.einsum("kln,cnf->cfkl", second, values[space.cell_dofs[cells]])
    inverse = space.inverse_jacobians[cells]  # (n, tdim, gdim): d X_k / d x_i
    physical = np.einsum("cki,cfkl,clj->cfij", inverse, reference, inverse)
    width = physical.shape[1] * gdim * gdim
    stacked = np.repeat(physical.reshape(cells.size, 1, width), tdim + 1, axis=1)
    averaged, count = oswald_average(
        space.dof_index_map, space.cell_dofs[cells][:, : tdim + 1], stacked
    )
    return averaged.reshape(-1, values.shape[1], gdim, gdim), count


def _midpoint_curvature(
    space: BackgroundSpace,
    cells: npt.NDArray[np.int64],
    pattern: npt.NDArray[np.bool_],
    hessians: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]],
) -> npt.NDArray[np.float64]:
    r"""The curvature :math:`-e^T \bar H e / 8` at the free edge midpoints of some layer cells.

    For each edge :math:`e = (a, b)` of the cells whose midpoint is free (``~pattern``) and
    with a fixed vertex, :math:`\bar H` is the mean of :func:`vertex_hessians` over the
    edge's fixed vertices: a function of the edge alone, so every cell and rank sharing the
    edge adds the same value. Shape ``(n, num_nodes, m)``, zero at the other nodes.
    """
    hessian, count = hessians
    topology = basix.topology(space.element.cell_type)
    dofs = space.cell_dofs[cells]
    correction = np.zeros((cells.size, pattern.size, hessian.shape[1]))
    for e, nodes in enumerate(space.element.entity_dofs[1]):
        a, b = topology[1][e]
        if pattern[nodes[0]] or not (pattern[a] or pattern[b]):
            continue
        edge = space.dof_coordinates[dofs[:, b]] - space.dof_coordinates[dofs[:, a]]
        total = np.zeros((cells.size, hessian.shape[1]))
        number = np.zeros(cells.size)
        for vertex in (a, b):
            has = count[dofs[:, vertex]] > 0
            along = np.einsum("ci,cfij,cj->cf", edge, hessian[dofs[:, vertex]], edge)
            total += np.where(has[:, None], along, 0.0)
            number += has
        correction[:, nodes[0]] = -0.125 * total / np.maximum(number, 1.0)[:, None]
    return correction


def extend_into_neighbour_layer(
    space: BackgroundSpace,
    values: npt.NDArray[np.float64],
    fixed_dofs: npt.NDArray[np.bool_],
    active_cells: npt.NDArray[np.bool_],
    hessians: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]] | None = None,
) -> npt.NDArray[np.float64]:
    r"""Apply :math:`\mathcal{E}_1` on all local cells next to the active ones.

    Args:
        space: Background space.
        values: Dof values, shape ``(num_dofs, m)``, correct on the fixed dofs (ghosts
            included) and zero elsewhere.
        fixed_dofs: Dofs touched by an active cell on any rank, shape ``(num_dofs,)``.
        active_cells: Active-cell mask over local cells.
        hessians: :func:`vertex_hessians` of ``values`` for the curvature-matched
            extension at :math:`q_s = 2` (see the module docstring); None: the
            hierarchical extension alone.

    Returns:
        The extended values, shape ``(num_dofs, m)`` (ghosts included; every rank computes
        the same values on shared dofs, as each cell's result depends only on its own data).
    """
    out = values.copy()
    cell_fixed = fixed_dofs[space.cell_dofs]  # (nc, nn)
    layer = np.flatnonzero(~active_cells & cell_fixed.any(axis=1))
    if layer.size == 0:
        return out
    patterns, inverse = np.unique(cell_fixed[layer], axis=0, return_inverse=True)
    for p, pattern in enumerate(patterns):
        cells = layer[inverse.ravel() == p]
        operator = extension_operator(space, pattern)
        if not np.any(operator[~pattern]):
            continue
        dofs = space.cell_dofs[cells]  # (n, nn)
        extended = np.einsum("ij,cjm->cim", operator, values[dofs])
        if hessians is not None and space.degree == 2:
            extended += _midpoint_curvature(space, cells, pattern, hessians)
        free = ~pattern
        out[dofs[:, free]] = extended[:, free]
    return out
