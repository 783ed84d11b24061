r"""The displacement of :math:`\Theta_h` at the nodes: distances, search direction, averaging.

Per slab and time node :math:`t_i`: the per-cell :math:`d_{h,i}G_{h,i}` at the P^{q_s}
nodes (``def_dhi``, :func:`cell_displacements`) and the nodal displacement
:math:`D_i = P_h^\Gamma(d_{h,i}G_{h,i})`, extended for FE blending
(:func:`averaged_displacement`), which :class:`~dolfinx_st.geometry.mapping.SpaceTimeMapping`
stores as its :math:`D_i`.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from dolfinx.common import Timer

from dolfinx_st.geometry.averaging import oswald_average
from dolfinx_st.geometry.distance import (
    clamp_distances,
    line_polynomial_coefficients,
    raise_on_failure,
    solve_line_polynomials,
)
from dolfinx_st.geometry.extension import extend_into_neighbour_layer, vertex_hessians
from dolfinx_st.geometry.levelset import SpaceTimeLevelSet
from dolfinx_st.geometry.space import BackgroundSpace

__all__ = ["averaged_displacement", "cell_displacements", "zero_displacements"]


def _seconds(name: str) -> Timer:
    return Timer(f"dolfinx_st: {name}")


def cell_displacements(
    space: BackgroundSpace,
    phi: SpaceTimeLevelSet,
    cells: npt.NDArray[np.int32],
    dof_blending: npt.NDArray[np.float64] | None,
    *,
    search_direction: str,
    max_newton_iterations: int,
    max_distance_ratio: float,
    distance_limiter: float | None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float, int]:
    r"""Per-cell :math:`d_{h,i}G_{h,i}` at the P^{q_s} nodes of ``cells`` (``def_dhi``).

    The search direction :math:`G_{h,i}` (``def:Ghi``; ``search_direction`` "averaged":
    :math:`P_h^\Gamma\nabla\phi_{h,i}`, "cellwise": :math:`\nabla\phi_{h,i}|_T`), then per
    node the scalar Newton for :math:`E_T\phi_{h,i}(x + dG) = \hat\phi_i(x)` (the linear
    interpolant, blended with :math:`\phi_{h,i}` by ``dof_blending`` :math:`b_i` at the nodes
    for smooth blending). A node whose Newton fails or whose :math:`|dG|` exceeds
    ``max_distance_ratio`` :math:`h_T` raises :class:`DistanceNewtonError` on every rank, or
    is clamped by ``distance_limiter`` :math:`\alpha_0`. (With :math:`q_s = 1`,
    :math:`\phi_h = \phi^{lin}` and :math:`d_{h,i} = 0`: the mapping calls
    :func:`zero_displacements` instead.)

    Returns:
        ``(displacement, distances, search_direction_seconds, num_clamped)``: shapes
        ``(T, nc, nn, gdim)`` and ``(T, nc, nn)``, the seconds of the search direction
        :math:`G_{h,i}` and the number of nodes the limiter clamped (all ranks).
    """
    tdim, gdim = space.tdim, space.gdim
    nt = phi.slab.num_nodes
    nn = space.reference_nodes.shape[0]
    nc = cells.size
    tab = space.node_derivatives  # (nder, nn, ndofs)
    dofs = phi.cell_values[:, cells, :]  # (T, nc, ndofs)
    derivs = np.einsum("ajk,tck->tcja", tab, dofs, optimize=True)  # (T, nc, nn, nder)
    inv_jac = space.inverse_jacobians[cells]  # (nc, tdim, gdim)
    grad_ref = derivs[..., 1 : tdim + 1]
    gradient = np.einsum("ckg,tcjk->tcjg", inv_jac, grad_ref)  # J^{-T} grad_ref
    with _seconds("search direction") as timer:
        if search_direction == "averaged":
            stacked = gradient.transpose(1, 2, 0, 3).reshape(nc, nn, nt * gdim)
            averaged, _ = oswald_average(space.dof_index_map, space.cell_dofs[cells], stacked)
            search = (
                averaged[space.cell_dofs[cells]].reshape(nc, nn, nt, gdim).transpose(2, 0, 1, 3)
            )
        else:
            search = gradient
    search_seconds = timer.elapsed().total_seconds()
    direction_ref = np.einsum("ckg,tcjg->tcjk", inv_jac, search)
    vertex_values = phi.vertex_values[:, cells, :]  # (T, nc, tdim+1)
    linear = np.einsum("jv,tcv->tcj", space.node_barycentric, vertex_values)
    if dof_blending is None:
        target = linear
    else:
        b = dof_blending[:, space.cell_dofs[cells]]
        target = (1.0 - b) * linear + b * derivs[..., 0]
    alphas, inv_fact = space.taylor_weights
    coeffs = line_polynomial_coefficients(
        derivs.reshape(-1, derivs.shape[-1]),
        direction_ref.reshape(-1, tdim),
        alphas,
        inv_fact,
        space.degree,
    )
    h = np.broadcast_to(space.cell_diameters[cells][None, :, None], (nt, nc, nn))
    search_norm = np.linalg.norm(search, axis=-1)
    scale = np.maximum(h * search_norm, np.finfo(np.float64).tiny).reshape(-1)
    d, converged, residual = solve_line_polynomials(
        coeffs, target.reshape(-1), scale, max_iterations=max_newton_iterations
    )
    d = d.reshape(nt, nc, nn)
    ratio = np.abs(d) * search_norm / h
    converged = converged.reshape(nt, nc, nn)
    comm = space.mesh.comm
    if distance_limiter is None:
        failed = ~converged | ~(ratio <= max_distance_ratio)
        global_cells = space.mesh.topology.index_map(tdim).local_to_global(cells)
        raise_on_failure(comm, failed, global_cells, residual.reshape(nt, nc, nn), ratio)
        clamped = 0
    else:
        d, clamped = clamp_distances(comm, d, converged, search_norm, h, distance_limiter)
    return d[..., None] * search, d, search_seconds, clamped


def averaged_displacement(
    space: BackgroundSpace,
    displacement: npt.NDArray[np.float64],
    owned_active: npt.NDArray[np.int32],
    active: npt.NDArray[np.bool_],
    fe_blending: bool,
    *,
    matched: bool = True,
) -> npt.NDArray[np.float64]:
    r"""The nodal :math:`D_i = \Theta_{h,i} - \mathrm{id}` from the per-cell :math:`d_{h,i}G_{h,i}`.

    The Oswald average :math:`P_h^\Gamma` (``eq:def:ThehG``) over the owned active cells;
    for FE blending extended into the neighbour layer (``eq:intro_Psi_FE_blend``,
    :func:`~dolfinx_st.geometry.extension.extend_into_neighbour_layer`), zero beyond; at
    :math:`q_s = 2` curvature matched unless ``matched=False`` (see
    :mod:`dolfinx_st.geometry.extension`).

    Args:
        space: The background space P^{q_s}.
        displacement: Per cell and node, ``(q_t + 1, nc, nn, gdim)``.
        owned_active: The ``nc`` cells, ``(nc,)``.
        active: Active flag of every local cell.
        fe_blending: Whether to extend into the neighbour layer.
        matched: The curvature-matched extension at :math:`q_s = 2` (default), else the
            hierarchical one alone.

    Returns:
        Read-only dof values ``(q_t + 1, num_dofs, gdim)``.
    """
    nt, nc, nn, gdim = displacement.shape
    stacked = displacement.transpose(1, 2, 0, 3).reshape(nc, nn, nt * gdim)
    averaged, count = oswald_average(space.dof_index_map, space.cell_dofs[owned_active], stacked)
    if fe_blending:
        hessians = None
        if matched and space.degree == 2:
            hessians = vertex_hessians(space, averaged, owned_active)
        averaged = extend_into_neighbour_layer(space, averaged, count > 0, active, hessians)
    values = np.ascontiguousarray(averaged.reshape(-1, nt, gdim).transpose(1, 0, 2))
    values.flags.writeable = False
    return values


def zero_displacements(
    phi: SpaceTimeLevelSet, cells: npt.NDArray[np.int32], space: BackgroundSpace
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float, int]:
    r"""The displacements of :math:`\Theta_h = \mathrm{id}`.

    Zeros of the shapes of :func:`cell_displacements`, no search
    direction, nothing clamped.
    """
    shape = (phi.slab.num_nodes, cells.size, space.reference_nodes.shape[0], space.gdim)
    return np.zeros(shape), np.zeros(shape[:3]), 0.0, 0
