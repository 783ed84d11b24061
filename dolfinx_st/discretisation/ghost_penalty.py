r"""Direct (facet-patch) ghost penalty :math:`J` of the stabilised L² projection (SPEC §8).

For an interior facet :math:`F` with neighbouring cells :math:`T_1, T_2` and the patch
:math:`\omega_F = T_1 \cup T_2`, the spatial part of the direct ghost penalty is

.. math::
    J_s(u, v) = \sum_F \int_{\omega_F} (\mathcal{E}_1 u - \mathcal{E}_2 u)
    (\mathcal{E}_1 v - \mathcal{E}_2 v)\,dx,

where :math:`\mathcal{E}_j u` is the polynomial of :math:`u|_{T_j}` (degree :math:`k`)
extended to all of :math:`\omega_F`. The integrals are evaluated per patch with a
basix Gauss-type rule (positive weights) on each of :math:`T_1, T_2`; the extension is
evaluated by pulling the points back with the other cell's (affine or deformed) element
map, since basix tabulates the polynomial basis outside the reference cell too. On the
deformed patch (SPEC §8: "the patch integral lives on the deformed patch") the points of
one cell are mapped into the other through the deformed element maps :math:`F_j + D_j`.
The factor :math:`\gamma` and the time integral are left to the caller.

Everything is vectorised over facets with NumPy; the local matrices are returned as a
dense ``(n, 2 ndofs, 2 ndofs)`` array and turned into COO triplets by
:func:`assemble_ghost_penalty_coo`.
"""

from __future__ import annotations

import functools
import warnings
import weakref
from typing import Literal, Protocol

from mpi4py import MPI

import basix
import dolfinx
import numpy as np
import numpy.typing as npt
from dolfinx import fem

from dolfinx_st.geometry.space import BackgroundSpace

__all__ = [
    "PatchNewtonError",
    "assemble_ghost_penalty_coo",
    "band_facets",
    "patch_penalty_matrices",
]

# Bound on the number of float64 entries of the per-chunk point/basis arrays
# (facets x points x 2 ndofs); 2**22 entries = 32 MiB per array.
_CHUNK_ENTRIES = 2**22


class _Element(Protocol):
    """What is used of a basix element (``basix.create_element`` or ``V.element.basix_element``)."""

    @property
    def cell_type(self) -> basix.CellType: ...

    @property
    def degree(self) -> int: ...

    @property
    def dim(self) -> int: ...

    def tabulate(self, n: int, x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...


class PatchNewtonError(RuntimeError):
    r"""Newton for the deformed pull-back :math:`(F_j + D_j)^{-1}(y)` did not converge.

    Raised on every rank by :func:`patch_penalty_matrices` with a deformation.
    ``total`` is the global number of failed points, ``max_residual`` the largest final
    residual divided by the cell diameter.
    """

    def __init__(self, total: int, max_residual: float):
        """Build the message."""
        self.total = total
        self.max_residual = max_residual
        super().__init__(
            f"deformed patch pull-back: Newton did not converge at {total} quadrature "
            f"point(s) (largest residual / h = {max_residual:.3e}). The deformation is too "
            "large for the patch (the deformed element maps are not invertible on the "
            "neighbour cell): refine the mesh, or raise max_newton_iterations."
        )


def band_facets(
    mesh: dolfinx.mesh.Mesh,
    cut_cells: npt.NDArray[np.bool_],
    band_cells: npt.NDArray[np.bool_],
) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int32]]:
    r"""Interior facets of the ghost-penalty band (SPEC §8).

    A facet :math:`F` is returned if it is interior (two cells :math:`T_1, T_2`), both
    cells are in ``band_cells`` and at least one is in ``cut_cells``. Only facets owned
    by this rank are returned, so that each facet is counted once over all ranks; with
    ``GhostMode.shared_facet`` both cells of an owned facet are local (one may be a
    ghost). Exterior facets are skipped. Collective (checks the ghost mode on every rank
    the first time a mesh is seen; the facet list is cached per mesh).

    Args:
        mesh: The background mesh (``GhostMode.shared_facet`` under MPI).
        cut_cells: Mask over local cells (owned and ghost), shape ``(num_cells,)``.
        band_cells: Mask over local cells (owned and ghost), shape ``(num_cells,)``.

    Returns:
        ``(facets, cell_pairs)``: local facet indices, shape ``(n,)``, and the local
        indices of :math:`(T_1, T_2)`, shape ``(n, 2)``, both ``int32``.

    Raises:
        ValueError: Masks of the wrong shape, or an owned interior facet with only one
            local cell (mesh not ghosted with ``GhostMode.shared_facet``), on every rank.
    """
    tdim = mesh.topology.dim
    cell_map = mesh.topology.index_map(tdim)
    num_cells = cell_map.size_local + cell_map.num_ghosts
    cut = np.asarray(cut_cells, dtype=np.bool_)
    band = np.asarray(band_cells, dtype=np.bool_)
    if cut.shape != (num_cells,) or band.shape != (num_cells,):
        raise ValueError(
            f"cut_cells and band_cells must be masks over the {num_cells} local cells "
            f"(owned and ghost); got shapes {cut.shape} and {band.shape}"
        )
    facets, c1, c2 = _owned_interior_facets(mesh)
    keep = band[c1] & band[c2] & (cut[c1] | cut[c2])
    pairs = np.column_stack([c1[keep], c2[keep]]).astype(np.int32)
    return facets[keep], pairs.reshape(-1, 2)


_INTERIOR_FACETS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _owned_interior_facets(
    mesh: dolfinx.mesh.Mesh,
) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int32], npt.NDArray[np.int32]]:
    """Owned interior facets and their two local cells, computed once per mesh.

    Collective on the first call for a mesh (checks the ghost mode on every rank).
    """
    cached = _INTERIOR_FACETS.get(mesh)
    if cached is not None:
        return cached
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim - 1, tdim)
    f2c = mesh.topology.connectivity(tdim - 1, tdim)
    offsets = np.asarray(f2c.offsets)
    links = np.asarray(f2c.array)
    num_owned = mesh.topology.index_map(tdim - 1).size_local
    counts = np.diff(offsets[: num_owned + 1])
    one_cell = np.zeros(num_owned, dtype=np.bool_)
    one_cell[counts == 1] = True
    exterior = np.asarray(dolfinx.mesh.exterior_facet_indices(mesh.topology))
    one_cell[exterior[exterior < num_owned]] = False
    missing = mesh.comm.allreduce(int(one_cell.sum()), op=MPI.SUM)
    if missing > 0:
        raise ValueError(
            f"{missing} owned interior facet(s) have only one local cell: create the mesh "
            "with ghost_mode=dolfinx.mesh.GhostMode.shared_facet for the ghost penalty"
        )
    facets = np.flatnonzero(counts == 2).astype(np.int32)
    first = offsets[facets]
    c1, c2 = links[first].astype(np.int32), links[first + 1].astype(np.int32)
    # T_1 = the cell of smaller global index: the patch computation (its origin, the
    # Newton pull-backs, and so which points fall back to the affine one) is then the
    # same operation sequence on every partition
    cell_map = mesh.topology.index_map(tdim)
    global_1 = cell_map.local_to_global(c1)
    global_2 = cell_map.local_to_global(c2)
    swap = global_2 < global_1
    c1[swap], c2[swap] = c2[swap], c1[swap]
    result = (facets, c1, c2)
    _INTERIOR_FACETS[mesh] = result
    return result


def _affine_maps(
    vertices: npt.NDArray[np.float64],
) -> tuple[
    npt.NDArray[np.float64],
    npt.NDArray[np.float64],
    npt.NDArray[np.float64],
    npt.NDArray[np.float64],
]:
    """Origins, Jacobians, inverses and ``|det J|`` of the cells, shapes ``(..., gdim)`` etc."""
    origin = vertices[..., 0, :]
    jac = np.swapaxes(vertices[..., 1:, :] - vertices[..., :1, :], -1, -2)
    return origin, jac, np.linalg.inv(jac), np.abs(np.linalg.det(jac))


def _det_small(a: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Determinants of many 2x2 or 3x3 matrices, shape ``(..., d, d)``."""
    if a.shape[-1] == 2:
        return a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    return (
        a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
        - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
        + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0])
    )


def _solve_small(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Solve many 2x2 or 3x3 systems ``a x = b`` (Cramer); ``a (..., d, d)``, ``b (..., d)``."""
    a = a.copy()
    det = _det_small(a)
    d = a.shape[-1]
    x = np.empty(b.shape)
    for i in range(d):
        column = a[..., :, i].copy()
        a[..., :, i] = b
        x[..., i] = _det_small(a)
        a[..., :, i] = column
    return x / det[..., None]


def _pull_back(
    geometry_element: _Element,
    jac: npt.NDArray[np.float64],
    deformation: npt.NDArray[np.float64],
    target: npt.NDArray[np.float64],
    start: npt.NDArray[np.float64],
    h: npt.NDArray[np.float64],
    *,
    tolerance: float,
    max_iterations: int,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_], npt.NDArray[np.float64]]:
    r"""Newton for :math:`J X + D(X) = y` (coordinates relative to the cell origin).

    Vectorised over cells; each iteration works only on the cells that still have a
    point that has not converged (an active set), so a few points that cannot be
    inverted do not make every cell pay ``max_iterations`` steps.

    Args:
        geometry_element: Element of the deformation :math:`D` (degree :math:`q_s`).
        jac: Cell Jacobians, shape ``(c, gdim, tdim)``.
        deformation: Dof values of :math:`D` on each cell, ``(c, ngdofs, gdim)``.
        target: :math:`y - v_0`, shape ``(c, nq, gdim)``.
        start: Initial reference points, shape ``(c, nq, tdim)``.
        h: Length scale per cell, shape ``(c,)``.
        tolerance: Converged when :math:`|J X + D(X) - y| \le` ``tolerance * h``.
        max_iterations: Newton step limit.

    Returns:
        ``(X, failed, residual_over_h)``, shapes ``(c, nq, tdim)``, ``(c, nq)``, ``(c, nq)``.
    """
    c, nq, tdim = start.shape
    gdim = deformation.shape[2]
    x_ref = start.copy()
    # The reference gradient of D is a P^{q_s - 1} polynomial: interpolate it once per cell
    # and evaluate it with values only (basix derivative tables cost ~8x a value table).
    degree = geometry_element.degree
    if degree > 1:
        gradient_element = _gradient_element(geometry_element.cell_type, degree - 1)
        gradient_nodes = np.asarray(gradient_element.points)
    else:
        gradient_nodes = np.zeros((1, tdim))
    node_tab = geometry_element.tabulate(1, gradient_nodes)[1:, :, :, 0]  # (tdim, na, ngdofs)
    gradient_dofs = np.einsum("tab,cbg->cagt", node_tab, deformation).reshape(c, -1, gdim * tdim)
    jac_t = jac.transpose(0, 2, 1)
    residual_over_h = np.zeros((c, nq))
    done = np.zeros((c, nq), dtype=np.bool_)
    active = np.arange(c)  # cells with a point still iterating
    for iteration in range(max_iterations + 1):
        x_active = x_ref[active]
        values = geometry_element.tabulate(0, x_active.reshape(-1, tdim))[0, :, :, 0]
        residual = (
            x_active @ jac_t[active]
            + values.reshape(active.size, nq, -1) @ deformation[active]
            - target[active]
        )  # (a, nq, gdim)
        ratio = np.linalg.norm(residual, axis=-1) / h[active, None]
        residual_over_h[active] = ratio
        converged = ratio <= tolerance
        done[active] = converged
        going = ~np.all(converged, axis=1)
        if iteration == max_iterations or not going.any():
            break
        active, x_active = active[going], x_active[going]
        residual, converged = residual[going], converged[going]
        if degree > 1:
            gtab = gradient_element.tabulate(0, x_active.reshape(-1, tdim))[0, :, :, 0]
            grad = (gtab.reshape(active.size, nq, -1) @ gradient_dofs[active]).reshape(
                active.size, nq, gdim, tdim
            )
        else:
            grad = gradient_dofs[active].reshape(active.size, 1, gdim, tdim)
        step = _solve_small(jac[active, None] + grad, residual)
        step[converged] = 0.0  # converged points stay where they are
        x_ref[active] = x_active - step
    return x_ref, ~done, residual_over_h


@functools.cache
def _gradient_element(cell: basix.CellType, degree: int) -> basix.finite_element.FiniteElement:
    """The P^degree Lagrange element that holds the reference gradient of D (created once)."""
    return basix.create_element(
        basix.ElementFamily.P, cell, degree, basix.LagrangeVariant.gll_warped
    )


def _positive_quadrature(
    cell: basix.CellType, degree: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Return the basix default rule of the smallest degree >= ``degree`` with positive weights.

    Some Xiao-Gimbutas tetrahedron rules (degrees 3, 7, 8) have a negative weight; a
    positive rule makes every :math:`A_F` a sum of positive semi-definite terms.
    """
    for d in range(max(degree, 0), degree + 10):
        points, weights = basix.make_quadrature(cell, d)
        if np.all(np.asarray(weights) > 0):
            return np.asarray(points, dtype=np.float64), np.asarray(weights, dtype=np.float64)
    raise ValueError(f"no positive basix quadrature rule of degree {degree}..{degree + 9}")


def _patch_matrices_chunk(
    element: _Element,
    vertices: npt.NDArray[np.float64],
    points: npt.NDArray[np.float64],
    weights: npt.NDArray[np.float64],
    geometry_element: _Element | None,
    deformation: npt.NDArray[np.float64] | None,
    *,
    tolerance: float,
    max_iterations: int,
) -> tuple[npt.NDArray[np.float64], int, float]:
    r"""Local matrices of :math:`J_s` for one chunk of patches.

    Args:
        element: Element of :math:`u` (P^k).
        vertices: Shape ``(n, 2, tdim + 1, gdim)``.
        points: Reference quadrature points, ``(nq, tdim)``.
        weights: Reference quadrature weights, ``(nq,)``.
        geometry_element: Element of the deformation, or ``None`` (undeformed).
        deformation: Deformation dofs per cell, ``(n, 2, ngdofs, gdim)``, or ``None``.
        tolerance: Newton tolerance relative to the cell diameter.
        max_iterations: Newton step limit.

    Returns:
        ``(matrices, num_failed, max_residual_over_h)``; matrices of shape
        ``(n, 2 ndofs, 2 ndofs)``.
    """
    n = vertices.shape[0]
    nq, tdim = points.shape
    nd = element.dim
    # Work relative to the first vertex of T_1: all coordinates are O(h).
    local = vertices - vertices[:, :1, :1, :]
    origin, jac, inv_jac, det = _affine_maps(local)  # (n,2,g), (n,2,g,t), (n,2,t,g), (n,2)
    edges = local[:, :, :, None, :] - local[:, :, None, :, :]
    h = np.sqrt(np.max(np.sum(edges**2, axis=-1), axis=(2, 3)))  # (n, 2)
    basis_q = element.tabulate(0, points)[0, :, :, 0]  # (nq, nd)

    # Physical points x = F_j(X_q) and weights on T_j.
    x = origin[:, :, None, :] + points @ jac.swapaxes(-1, -2)  # (n, 2, nq, g)
    w = np.broadcast_to(weights[None, None, :] * det[:, :, None], (n, 2, nq))
    other = [1, 0]
    # affine correspondence F_o^{-1}(F_j(X_q)): the Newton start on the deformed patch
    # (D is continuous across F, so Phi_o^{-1}(Phi_j(X_q)) is close to it)
    x_affine_other = (x - origin[:, other, None, :]) @ inv_jac[:, other].swapaxes(-1, -2)
    if deformation is not None:
        assert geometry_element is not None
        gtab = geometry_element.tabulate(1, points)[..., 0]  # (tdim+1, nq, ngdofs)
        x = x + gtab[0] @ deformation
        grad = np.stack([gtab[1 + t] @ deformation for t in range(tdim)], axis=-1)
        w = weights[None, None, :] * np.abs(_det_small(jac[:, :, None] + grad))

    # Reference points of x in the other cell o = 1 - j (affine pull-back, then Newton).
    rel = x - origin[:, other, None, :]
    x_other = rel @ inv_jac[:, other].swapaxes(-1, -2)  # (n, 2, nq, t)
    num_failed = 0
    max_residual = 0.0
    if deformation is not None:
        assert geometry_element is not None
        x_new, failed, res = _pull_back(
            geometry_element,
            jac[:, other].reshape(n * 2, *jac.shape[2:]),
            deformation[:, other].reshape(n * 2, *deformation.shape[2:]),
            rel.reshape(n * 2, nq, -1),
            x_affine_other.reshape(n * 2, nq, tdim),
            h[:, other].reshape(n * 2),
            tolerance=tolerance,
            max_iterations=max_iterations,
        )
        # points where the deformed map could not be inverted keep the affine pull-back
        x_new[failed] = x_other.reshape(n * 2, nq, tdim)[failed]
        x_other = x_new.reshape(n, 2, nq, tdim)
        num_failed = int(failed.sum())
        max_residual = float(res[failed].max(initial=0.0))
    basis_other = element.tabulate(0, x_other.reshape(-1, tdim))[0, :, :, 0].reshape(n, 2, nq, nd)

    # Difference vectors d = [N^{(1)}, -N^{(2)}] at the points of T_1 and of T_2.
    diff = np.empty((n, 2, nq, 2 * nd))
    diff[:, 0, :, :nd] = basis_q
    diff[:, 0, :, nd:] = -basis_other[:, 0]
    diff[:, 1, :, :nd] = basis_other[:, 1]
    diff[:, 1, :, nd:] = -basis_q
    diff = diff.reshape(n, 2 * nq, 2 * nd)
    diff *= np.sqrt(w).reshape(n, 2 * nq, 1)
    matrices = np.matmul(diff.transpose(0, 2, 1), diff)
    matrices = 0.5 * (matrices + matrices.transpose(0, 2, 1))  # exactly symmetric
    return matrices, num_failed, max_residual


def patch_penalty_matrices(
    element: _Element,
    patches: BackgroundSpace | npt.NDArray[np.float64],
    cell_pairs: npt.NDArray[np.int32] | None = None,
    *,
    quadrature_degree: int | None = None,
    deformation_values: npt.NDArray[np.float64] | None = None,
    max_newton_iterations: int = 20,
    newton_tolerance: float = 1e-13,
    chunk_size: int | None = None,
    on_newton_failure: Literal["raise", "affine", "affine_quiet"] = "raise",
    report: dict[str, float] | None = None,
) -> npt.NDArray[np.float64]:
    r"""Local matrices of the direct ghost penalty :math:`J_s` on facet patches (SPEC §8).

    For each patch :math:`\omega_F = T_1 \cup T_2` the matrix :math:`A_F` with
    :math:`J_s(u, v)|_{\omega_F} = v_F^T A_F u_F`, dofs ordered ``[dofs of T_1, dofs of
    T_2]``:

    .. math::
        A_F = \sum_{j=1,2}\sum_q w_q\,|\det DF_j(\hat x_q)|\; d_{j,q} d_{j,q}^T,\qquad
        d_{1,q} = [N(\hat x_q), -N(\hat x^{(2)}_q)],\quad
        d_{2,q} = [N(\hat x^{(1)}_q), -N(\hat x_q)],

    with :math:`(\hat x_q, w_q)` a Gauss rule on the reference cell and
    :math:`\hat x^{(o)}_q = F_o^{-1}(F_j(\hat x_q))` the reference point of the same
    physical point in the other cell, where the P^k basis :math:`N` is evaluated outside
    the reference cell (the polynomial extension :math:`\mathcal{E}_o`).

    With ``deformation_values`` (the displacement :math:`D = \Theta_h - \mathrm{id}` at
    one time, a P^{q_s} field of ``patches``) the patch is the deformed one: the maps are
    :math:`\Phi_j = F_j + D_j` (:math:`D_j` the polynomial of :math:`D` on :math:`T_j`),
    the weights carry :math:`|\det D\Phi_j|`, and :math:`\hat x^{(o)}_q =
    \Phi_o^{-1}(\Phi_j(\hat x_q))` is found by Newton, started at the affine pull-back
    and stopped at ``|residual| <= newton_tolerance * h_{T_o}``.

    Args:
        element: basix P^k element of :math:`u` (e.g. ``V.element.basix_element``).
        patches: A :class:`BackgroundSpace` (then ``cell_pairs`` is needed), or the
            vertex coordinates of the patches, shape ``(n, 2, tdim + 1, gdim)``, in the
            vertex order that the dof numbering of ``element`` refers to.
        cell_pairs: Local cell indices :math:`(T_1, T_2)`, shape ``(n, 2)``, e.g. from
            :func:`band_facets`; only with a :class:`BackgroundSpace`.
        quadrature_degree: Degree of the rule on each cell. Default :math:`2k` (exact
            on the undeformed patch); with a deformation :math:`2k + d(q_s - 1)`. The
            basix default rule of the smallest degree >= this with positive weights is
            used (the tetrahedron rules of degree 3, 7, 8 have a negative weight).
        deformation_values: Dof values of :math:`D` in ``patches.vector_space``, shape
            ``(num_dofs, gdim)`` (ghosts included), or ``None`` for the undeformed patch.
        max_newton_iterations: Newton step limit of the deformed pull-back.
        newton_tolerance: Newton tolerance relative to the cell diameter.
        chunk_size: Patches per vectorised chunk; default keeps each chunk array below
            32 MiB.
        on_newton_failure: ``"raise"`` (:class:`PatchNewtonError`) or ``"affine"``: use
            the affine pull-back at the points where the deformed map of the other cell
            could not be inverted (coarse meshes with large deformations) and warn, or
            ``"affine_quiet"``: the same without the warning (the caller reads ``report``).
        report: If given, filled with ``"failed_points"`` (over all ranks) and
            ``"max_residual_over_h"`` of the deformed pull-back (the call is then collective).

    Returns:
        Local matrices, shape ``(n, 2 ndofs, 2 ndofs)``, symmetric positive semi-definite.

    Raises:
        ValueError: Inconsistent shapes or arguments.
        PatchNewtonError: With a deformation, if the pull-back did not converge at some
            point of some rank (raised on every rank: the call is then collective).
    """
    tdims = {basix.CellType.triangle: 2, basix.CellType.tetrahedron: 3}
    if element.cell_type not in tdims:
        raise ValueError(f"element must be on triangles or tetrahedra, got {element.cell_type}")
    tdim = tdims[element.cell_type]
    geometry_element: _Element | None = None
    cell_deformation: npt.NDArray[np.float64] | None = None
    comm: MPI.Comm | None = None
    if isinstance(patches, BackgroundSpace):
        if cell_pairs is None:
            raise ValueError("cell_pairs (n, 2) is needed with a BackgroundSpace")
        pairs = np.asarray(cell_pairs, dtype=np.int32).reshape(-1, 2)
        vertices = patches.cell_vertices[pairs]
        if deformation_values is not None:
            values = np.asarray(deformation_values, dtype=np.float64)
            if values.shape != (patches.num_dofs, patches.gdim):
                raise ValueError(
                    f"deformation_values must have shape {(patches.num_dofs, patches.gdim)}, "
                    f"got {values.shape}"
                )
            geometry_element = patches.element
            cell_deformation = values[patches.cell_dofs[pairs]]  # (n, 2, ngdofs, gdim)
            comm = patches.mesh.comm
    else:
        if cell_pairs is not None:
            raise ValueError("cell_pairs is only used with a BackgroundSpace")
        if deformation_values is not None:
            raise ValueError("deformation_values needs a BackgroundSpace (its P^{q_s} dofs)")
        vertices = np.asarray(patches, dtype=np.float64)
    if vertices.ndim != 4 or vertices.shape[1:3] != (2, tdim + 1) or vertices.shape[3] != tdim:
        raise ValueError(
            f"patch vertices must have shape (n, 2, {tdim + 1}, {tdim}) for a "
            f"{element.cell_type.name} element, got {vertices.shape}"
        )
    if max_newton_iterations < 0 or not newton_tolerance > 0:
        raise ValueError("max_newton_iterations must be >= 0 and newton_tolerance > 0")

    k = element.degree
    if quadrature_degree is None:
        quadrature_degree = 2 * k
        if geometry_element is not None:
            quadrature_degree += tdim * (geometry_element.degree - 1)
    points, weights = _positive_quadrature(element.cell_type, int(quadrature_degree))

    n = vertices.shape[0]
    nd = element.dim
    if chunk_size is None:
        width = 2 * nd  # entries per point of the largest per-chunk arrays
        if geometry_element is not None:
            width = max(width, (tdim + 1) * geometry_element.dim * tdim)
        chunk_size = max(1, _CHUNK_ENTRIES // (2 * points.shape[0] * width))
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    matrices = np.empty((n, 2 * nd, 2 * nd))
    num_failed = 0
    max_residual = 0.0
    for start in range(0, n, chunk_size):
        stop = min(start + chunk_size, n)
        chunk, failed, residual = _patch_matrices_chunk(
            element,
            vertices[start:stop],
            points,
            weights,
            geometry_element,
            None if cell_deformation is None else cell_deformation[start:stop],
            tolerance=newton_tolerance,
            max_iterations=max_newton_iterations,
        )
        matrices[start:stop] = chunk
        num_failed += failed
        max_residual = max(max_residual, residual)
    if on_newton_failure not in ("raise", "affine", "affine_quiet"):
        raise ValueError(
            f"on_newton_failure must be 'raise', 'affine' or 'affine_quiet', "
            f"got {on_newton_failure!r}"
        )
    if report is not None:
        report["failed_points"] = 0
        report["max_residual_over_h"] = 0.0
    if comm is not None:
        total = comm.allreduce(num_failed, op=MPI.SUM)
        if total > 0:
            worst = comm.allreduce(max_residual, op=MPI.MAX)
            if report is not None:
                report["failed_points"] = total
                report["max_residual_over_h"] = worst
            if on_newton_failure == "raise":
                raise PatchNewtonError(total, worst)
            if on_newton_failure == "affine" and comm.rank == 0:
                warnings.warn(
                    f"deformed patch pull-back did not converge at {total} point(s) "
                    f"(largest residual / h = {worst:.2e}); the affine pull-back is used there",
                    stacklevel=2,
                )
    return matrices


def _patch_matrix_reference(
    element: _Element, vertices: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    r"""Undeformed :math:`A_F` of one patch through transfer matrices (for testing only).

    :math:`\mathcal{E}_2 u|_{T_1}` is a P^k polynomial on :math:`T_1`, so it equals the
    interpolant with nodal values :math:`P u_2`, :math:`P_{ab} = N_b(F_2^{-1}F_1(\xi_a))`
    (:math:`\xi_a` the reference nodes). With the reference mass matrix :math:`M`,
    :math:`A_F = |\det J_1| [I, -P]^T M [I, -P] + |\det J_2| [Q, -I]^T M [Q, -I]`,
    :math:`Q_{ab} = N_b(F_1^{-1}F_2(\xi_a))`.

    Args:
        element: basix P^k Lagrange element (its ``points`` are the nodes).
        vertices: Shape ``(2, tdim + 1, gdim)``.

    Returns:
        Shape ``(2 ndofs, 2 ndofs)``.
    """
    nodes = np.asarray(element.points, dtype=np.float64)  # type: ignore[attr-defined]
    nd = element.dim
    q_points, q_weights = basix.make_quadrature(element.cell_type, 2 * element.degree)
    basis = element.tabulate(0, np.asarray(q_points))[0, :, :, 0]
    mass = basis.T @ (np.asarray(q_weights)[:, None] * basis)
    origin, jac, inv_jac, det = _affine_maps(np.asarray(vertices, dtype=np.float64))
    blocks = []
    for j, o in ((0, 1), (1, 0)):
        x = origin[j] + nodes @ jac[j].T
        transfer = element.tabulate(0, (x - origin[o]) @ inv_jac[o].T)[0, :, :, 0]
        b = np.zeros((nd, 2 * nd))
        b[:, j * nd : (j + 1) * nd] = np.eye(nd) if j == 0 else -np.eye(nd)
        b[:, o * nd : (o + 1) * nd] = -transfer if j == 0 else transfer
        blocks.append(det[j] * b.T @ mass @ b)
    return blocks[0] + blocks[1]


def assemble_ghost_penalty_coo(
    space: fem.FunctionSpace | BackgroundSpace,
    cell_pairs: npt.NDArray[np.int32],
    local_matrices: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int32], npt.NDArray[np.float64]]:
    r"""COO triplets of :math:`J_s` in the local dof numbering of a scalar space.

    Entry ``(i, j)`` of ``local_matrices[f]`` goes to the local dofs
    ``[dofs(T_1), dofs(T_2)][i], [...][j]``. Duplicate ``(row, col)`` pairs occur (dofs
    shared by :math:`T_1` and :math:`T_2`, and by several patches) and must be summed
    (``ADD_VALUES``, ``scipy.sparse.coo_array``). Map to global indices with
    ``space.dofmap.index_map.local_to_global``.

    Args:
        space: The scalar P^k space of :math:`u` (or a :class:`BackgroundSpace`, whose
            ``scalar_space`` is used).
        cell_pairs: Local cells :math:`(T_1, T_2)`, shape ``(n, 2)``.
        local_matrices: From :func:`patch_penalty_matrices`, ``(n, 2 ndofs, 2 ndofs)``.

    Returns:
        ``(rows, cols, values)``, each of shape ``(n (2 ndofs)^2,)``.

    Raises:
        ValueError: Blocked space, or shapes that do not match.
    """
    V = space.scalar_space if isinstance(space, BackgroundSpace) else space
    if V.dofmap.index_map_bs != 1:
        raise ValueError("assemble_ghost_penalty_coo needs a scalar space (block size 1)")
    pairs = np.asarray(cell_pairs, dtype=np.int32).reshape(-1, 2)
    dofmap = np.asarray(V.dofmap.list)
    nd = dofmap.shape[1]
    A = np.asarray(local_matrices, dtype=np.float64)
    if A.shape != (pairs.shape[0], 2 * nd, 2 * nd):
        raise ValueError(
            f"local_matrices must have shape {(pairs.shape[0], 2 * nd, 2 * nd)}, got {A.shape}"
        )
    dofs = dofmap[pairs].reshape(-1, 2 * nd)
    rows = np.repeat(dofs, 2 * nd, axis=1).astype(np.int32)
    cols = np.tile(dofs, (1, 2 * nd)).astype(np.int32)
    return rows.ravel(), cols.ravel(), A.reshape(-1)
