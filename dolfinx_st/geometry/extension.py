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
"""

from __future__ import annotations

import basix
import numpy as np
import numpy.typing as npt

from dolfinx_st.geometry.space import BackgroundSpace

__all__ = ["extend_into_neighbour_layer", "extension_operator"]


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


def extend_into_neighbour_layer(
    space: BackgroundSpace,
    values: npt.NDArray[np.float64],
    fixed_dofs: npt.NDArray[np.bool_],
    active_cells: npt.NDArray[np.bool_],
) -> npt.NDArray[np.float64]:
    r"""Apply :math:`\mathcal{E}_1` on all local cells next to the active ones.

    Args:
        space: Background space.
        values: Dof values, shape ``(num_dofs, m)``, correct on the fixed dofs (ghosts
            included) and zero elsewhere.
        fixed_dofs: Dofs touched by an active cell on any rank, shape ``(num_dofs,)``.
        active_cells: Active-cell mask over local cells.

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
        free = ~pattern
        out[dofs[:, free]] = extended[:, free]
    return out
