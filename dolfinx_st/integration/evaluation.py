r"""Post-processing of a space-time function on :math:`\Omega_h(t)`.

- :func:`evaluate_space_time_function`: :math:`u_h(y, t)` at physical points, through the
  inverse of :math:`\Theta_h(\cdot, t)`;
- :func:`domain_triangles`: triangles covering :math:`\Omega_h(t)` only (2D), the cut cells
  clipped at :math:`\phi^{lin}(\cdot, t) = 0` by the cut subdivision and mapped by
  :math:`\Theta_h(\cdot, t)`, with the values of :math:`u_h` at their vertices: for pictures
  of the solution on the domain, not on the whole active band.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from mpi4py import MPI

import numpy as np
import numpy.typing as npt

from dolfinx_st._inverse_map import invert_deformed_maps
from dolfinx_st.integration.rules import negative_part_simplices

if TYPE_CHECKING:
    from dolfinx_st.integration.space import SpaceTimeFunction

__all__ = ["domain_triangles", "evaluate_space_time_function"]


def evaluate_space_time_function(
    u: SpaceTimeFunction, x: npt.ArrayLike, t: float
) -> npt.NDArray[np.float64]:
    r"""Values :math:`u_h(y, t)` at physical points :math:`y` of :math:`\Omega_h(t)` (collective).

    :math:`u_h(y, t) = \hat u(\hat x, \tau)` with :math:`\Theta_h(\hat x, t) = y`: the
    candidate cells of :math:`y` come from a bounding-box tree of the background mesh
    padded by :math:`\max|D(t)|`, the preimage :math:`\hat x` from Newton on each candidate
    (:func:`~dolfinx_st._kernels.invert_deformed_maps`), accepted where it lies in the
    reference cell (to 1e-10), among the owned active cells of the slab (:math:`u_h` and
    its extension: the active band). Points found on no rank's cells get NaN.

    Args:
        u: A function of the current slab.
        x: Points of this rank, shape ``(3, n)`` or ``(gdim, n)`` (dolfinx's convention).
        t: Time in the current slab :math:`[t_{n-1}, t_n]`.

    Returns:
        Shape ``(n,)``: the values at this rank's points.
    """
    import dolfinx.geometry

    space = u.space
    mapping = space.mapping
    slab = mapping.current_slab()
    comm = space.mesh.comm
    if not (slab.t_start - 1e-12 * slab.dt <= t <= slab.t_end + 1e-12 * slab.dt):
        raise ValueError(
            f"t = {t} is outside the current slab [{slab.t_start}, {slab.t_end}]: evaluate "
            "u_h in the slab it was solved on"
        )
    points = np.atleast_2d(np.asarray(x, dtype=np.float64))
    gspace = mapping.space
    gdim = gspace.gdim
    if points.shape[0] not in (gdim, 3):
        raise ValueError(f"points must have shape (3, n) or ({gdim}, n), got {points.shape}")
    mine = np.ascontiguousarray(points[:gdim].T)  # (n, gdim)
    # every rank looks for every point on its own cells (post-processing: few points)
    counts = comm.allgather(mine.shape[0])
    everyone = np.concatenate(comm.allgather(mine)) if sum(counts) else np.zeros((0, gdim))
    tau = float(slab.to_reference(t))
    deformation = mapping.deformation_values_at([tau])[0]  # (num_dofs, gdim)
    pad = float(comm.allreduce(float(np.max(np.abs(deformation), initial=0.0)), op=MPI.MAX))
    mesh = space.mesh
    tdim = mesh.topology.dim
    tree = dolfinx.geometry.bb_tree(
        mesh, tdim, padding=1.01 * pad + 1e-12, entities=space.active_cells().astype(np.int32)
    )
    padded = np.zeros((everyone.shape[0], 3))
    padded[:, :gdim] = everyone
    candidates = dolfinx.geometry.compute_collisions_points(tree, padded)
    offsets = np.asarray(candidates.offsets)
    cells = np.asarray(candidates.array, dtype=np.int32)
    point_of = np.repeat(np.arange(everyone.shape[0]), np.diff(offsets))
    values = np.full(everyone.shape[0], np.nan)
    if cells.size:
        centroid = np.full((cells.size, 1, tdim), 1.0 / (tdim + 1))
        target = everyone[point_of][:, None, :] - gspace.cell_vertices[cells, 0][:, None]
        xi, done, _, _ = invert_deformed_maps(
            gspace.element,
            gspace.jacobians[cells],
            deformation[gspace.cell_dofs[cells]],
            target,
            centroid,
            gspace.cell_diameters[cells],
            tolerance=1e-13,
            max_iterations=30,
        )
        xi = xi[:, 0]
        inside = done[:, 0] & np.all(xi >= -1e-10, axis=1) & (xi.sum(axis=1) <= 1.0 + 1e-10)
        if np.any(inside):
            uspace = space.space
            tab = np.asarray(uspace.element.tabulate(0, xi[inside]))[0, :, :, 0]
            top = u.values_at(tau)
            found = np.einsum("mk,mk->m", tab, top[uspace.cell_dofs[cells[inside]]])
            # a point on a shared facet: any of its cells (u_h is continuous in space)
            values[point_of[inside]] = found
    flags = (~np.isnan(values)).astype(np.int32)
    owner = np.zeros_like(flags)
    comm.Allreduce(flags * (comm.rank + 1), owner, op=MPI.MAX)
    result = np.where(owner == comm.rank + 1, np.nan_to_num(values), 0.0)
    total = np.zeros_like(result)
    comm.Allreduce(result, total, op=MPI.SUM)
    total[owner == 0] = np.nan
    start = int(np.sum(counts[: comm.rank]))
    return total[start : start + mine.shape[0]]


def _refined_triangles(level: int) -> npt.NDArray[np.float64]:
    """Barycentric corners ``(4**level, 3, 3)`` of the uniform refinement of a triangle."""
    tris = np.array([np.eye(3)])
    for _ in range(level):
        a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        tris = np.concatenate(
            [np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
        )
    return tris


def domain_triangles(
    u: SpaceTimeFunction, t: float, *, refine: int = 1
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Triangles of :math:`\Omega_h(t)` (this rank's cells), :math:`u_h` at their corners (2D).

    Cells inside at :math:`t` (all vertex values of :math:`\phi^{lin}(\cdot, t)` negative)
    and the negative parts of the cut cells (the cut subdivision of
    :func:`~dolfinx_st.integration.rules.negative_part_simplices`), each split into
    ``4**refine`` sub-triangles in reference coordinates and mapped by
    :math:`\Theta_h(\cdot, t)`, so that the curved boundary shows. Only owned active cells;
    gather over the ranks for a picture.

    Args:
        u: A function of the current slab.
        t: Time in the current slab.
        refine: Uniform refinements of each piece (>= 0).

    Returns:
        ``(points, values)``: corners ``(m, 3, 2)`` (physical) and :math:`u_h` there
        ``(m, 3)``.
    """
    space = u.space
    mapping = space.mapping
    gspace = mapping.space
    if gspace.tdim != 2:
        raise ValueError("domain_triangles draws 2D domains; use the VTX output (phi_h) in 3D")
    if int(refine) != refine or refine < 0:
        raise ValueError(f"refine must be an integer >= 0, got {refine}")
    slab = mapping.current_slab()
    if not (slab.t_start - 1e-12 * slab.dt <= t <= slab.t_end + 1e-12 * slab.dt):
        raise ValueError(f"t = {t} is outside the current slab [{slab.t_start}, {slab.t_end}]")
    tau = float(slab.to_reference(t))
    cells = space.active_cells()
    values = mapping.levelset.vertex_values_at([tau])[0][cells]  # (n, 3)
    full = np.all(values < 0.0, axis=1)
    cut = np.any(values < 0.0, axis=1) & ~full
    reference = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    pieces = [np.broadcast_to(reference, (int(full.sum()), 3, 2))]
    owners = [cells[full]]
    if np.any(cut):
        simplices, volumes = negative_part_simplices(values[cut])  # (c, K, 3, 2)
        keep = volumes > 0.0
        pieces.append(simplices[keep])
        owners.append(np.repeat(cells[cut], keep.sum(axis=1)))
    corners = np.concatenate(pieces) if pieces else np.zeros((0, 3, 2))
    owner = np.concatenate(owners).astype(np.int32)
    bary = _refined_triangles(int(refine))  # (r, 3, 3)
    xi = np.einsum("rkv,mvd->mrkd", bary, corners).reshape(-1, 3, 2)  # (m r, 3, 2)
    owner = np.repeat(owner, bary.shape[0])
    flat = xi.reshape(owner.size, 3, 2)
    tab_g = np.asarray(gspace.element.tabulate(0, flat.reshape(-1, 2)))[0, :, :, 0]
    tab_g = tab_g.reshape(owner.size, 3, -1)
    deformation = mapping.deformation_values_at([tau])[0][gspace.cell_dofs[owner]]  # (m, nd, g)
    points = gspace.push_forward(owner, flat) + np.einsum("mkd,mdg->mkg", tab_g, deformation)
    uspace = space.space
    tab_u = np.asarray(uspace.element.tabulate(0, flat.reshape(-1, 2)))[0, :, :, 0]
    tab_u = tab_u.reshape(owner.size, 3, -1)
    top = u.values_at(tau)[uspace.cell_dofs[owner]]  # (m, nd_u)
    return points, np.einsum("mkd,md->mk", tab_u, top)
