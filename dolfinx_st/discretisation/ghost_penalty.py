r"""The deformed-patch ghost penalty :math:`J` of the slab systems, and its band of facets.

:class:`PatchGhostPenalty` is the penalty

.. math::
    J(u, v) = \gamma\,(1 + \Delta t/h_F)\,h_F^{-2p} \int_{I_n} \sum_{F \in \mathcal{F}^n}
    \int_{\omega_F} (\mathcal{E}_1 u - \mathcal{E}_2 u)(\mathcal{E}_1 v - \mathcal{E}_2 v)

on the facets :math:`\mathcal{F}^n` of :func:`band_facets` (interior facets with a cut cell
on one side), with the patch matrices of
:func:`~dolfinx_st.discretisation.patch_matrices.compute_patch_matrices`; it adds them to
dolfinx's block CSR matrix of a slab (:func:`add_patch_blocks`) without forming the
space-time blocks.
"""

from __future__ import annotations

import warnings
import weakref
from typing import Any, Literal

from mpi4py import MPI

import dolfinx
import numpy as np
import numpy.typing as npt

from dolfinx_st._deprecation import moved_names
from dolfinx_st.discretisation.patch_matrices import compute_patch_matrices
from dolfinx_st.discretisation.penalty_report import PullBackReport
from dolfinx_st.geometry.slab import gauss_legendre
from dolfinx_st.integration.space import SpaceTimeFunctionSpace
from dolfinx_st.integration.time_factorisation import time_basis

__all__ = ["PatchGhostPenalty", "band_facets"]

__getattr__ = moved_names(
    __name__,
    {
        "PatchNewtonError": "dolfinx_st.discretisation.penalty_report",
        "PenaltyMatrices": "dolfinx_st.discretisation.penalty_report",
        "patch_penalty_matrices": "dolfinx_st.discretisation.patch_matrices",
        "_CHUNK_ENTRIES": "dolfinx_st.discretisation.patch_matrices",
        "_Element": "dolfinx_st._inverse_map:Element",
        "_affine_maps": "dolfinx_st.discretisation.patch_matrices",
        "_positive_quadrature": "dolfinx_st.discretisation.patch_matrices",
        "_patch_matrices_chunk": "dolfinx_st.discretisation.patch_matrices",
        "_det_small": "dolfinx_st._inverse_map:det_small",
        "_solve_small": "dolfinx_st._inverse_map:solve_small",
        "_values_and_gradients": "dolfinx_st._inverse_map:values_and_gradients",
        "_continued_pull_back": "dolfinx_st._inverse_map:continued_pull_back",
        "invert_deformed_maps": "dolfinx_st._inverse_map",
        "batched_newton": "dolfinx_st._newton",
        "BackgroundSpace": "dolfinx_st.geometry.space",
    },
)


class PatchGhostPenalty:
    r"""The direct (facet-patch) ghost penalty :math:`J` on the deformed patches.

    Args:
        space: The space-time space of the unknowns.
        gamma: :math:`\gamma` (paper: 0.05).
        h_power: :math:`p` of :math:`h_F^{-2p}` (0 for the L² projection, 1 for the
            convection–diffusion problem).
        dt_over_h_factor: Multiply by :math:`1 + \Delta t/h_F`.
        time_points: Gauss points in time (default :math:`k_t + 1`: exact for
            :math:`\psi_j\psi_l` on a fixed patch; each costs one patch assembly).
        deformed: Integrate on the deformed patch (default) or on the background patch.
        penalty_degree: Spatial degree of the patch rule (default: the library's rule).
        on_fold: Where the neighbour's deformed map folds: ``"one_sided"`` (default) or
            ``"affine"`` (the former affine pull-back; see
            :func:`~dolfinx_st.discretisation.patch_matrices.compute_patch_matrices`).
    """

    def __init__(
        self,
        space: SpaceTimeFunctionSpace,
        gamma: float = 0.05,
        *,
        h_power: float = 0.0,
        dt_over_h_factor: bool = True,
        time_points: int | None = None,
        deformed: bool = True,
        penalty_degree: int | None = None,
        on_fold: Literal["one_sided", "affine"] = "one_sided",
    ):
        """Store the parameters; :meth:`blocks` computes the patch matrices per slab."""
        if not gamma > 0:
            raise ValueError(f"ghost-penalty gamma must be > 0, got {gamma}")
        if on_fold not in ("one_sided", "affine"):
            raise ValueError(f"on_fold must be 'one_sided' or 'affine', got {on_fold!r}")
        self.space = space
        self.gamma = float(gamma)
        self.h_power = float(h_power)
        self.dt_over_h_factor = dt_over_h_factor
        self.time_points = int(time_points or space.time_degree + 1)
        self.deformed = deformed
        self.penalty_degree = penalty_degree
        self.on_fold: Literal["one_sided", "affine"] = on_fold
        self.report = PullBackReport()
        """The :class:`~dolfinx_st.discretisation.penalty_report.PullBackReport` of the last
        :meth:`factored_blocks`, summed over the time points (all ranks)."""
        self._band: tuple[Any, npt.NDArray[np.int32], npt.NDArray[np.int32]] | None = None

    def _band_facets(self) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int32]]:
        """Owned penalty facets and their cell pairs, found once per slab."""
        mapping = self.space.mapping
        geometry = mapping.geometry
        if self._band is None or self._band[0] is not geometry:
            band = mapping.cut_cells | mapping.inside_cells
            self._band = (geometry, *band_facets(mapping.mesh, mapping.cut_cells, band))
        return self._band[1], self._band[2]

    @property
    def affine_points(self) -> int:
        """Points of the last slab (all ranks, all time points) with the affine pull-back."""
        return self.report.affine_points

    @property
    def one_sided_points(self) -> int:
        """Points of the last slab (all ranks, all time points) left out with their half patch.

        These have no pull-back; the patch is integrated over the other cell only.
        """
        return self.report.one_sided_points

    @property
    def max_residual(self) -> float:
        """Largest pull-back residual / h at those points (0 where there are none)."""
        return self.report.max_residual_over_h

    def facet_pairs(self) -> npt.NDArray[np.int32]:
        """Cell pairs ``(n, 2)`` of the penalty facets owned by this rank."""
        return self._band_facets()[1]

    def facets(self) -> npt.NDArray[np.int32]:
        """Owned facets of the penalty (local indices)."""
        return self._band_facets()[0]

    def factored_blocks(
        self,
    ) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.float64], npt.NDArray[np.float64]] | None:
        r"""The patch matrices as a sum over the penalty's time points (collective).

        :math:`A_F = \sum_q S_{F,q} \otimes T_q` with the spatial matrix :math:`S_{F,q}` of
        the patch deformed to :math:`t_q` (scaled by :math:`\gamma_J (1 + \Delta t/h)
        h^{-2p}`) and :math:`T_q = \omega_q \Delta t\, \psi(\tau_q)\psi(\tau_q)^T`; the
        undeformed patch has one term, :math:`T = \sum_q T_q`.

        Returns:
            ``(dofs, spatial, time_factors)``: dofs ``(n, 2 nd)``, :math:`S` of shape
            ``(n, 2 nd, 2 nd, Q)`` and :math:`T` of shape ``(Q, nt, nt)``; None where no rank
            has a facet.
        """
        st = self.space
        mapping = st.mapping
        slab = mapping.current_slab()
        pairs = self.facet_pairs()
        comm = mapping.mesh.comm
        self.report = PullBackReport()
        if comm.allreduce(pairs.shape[0], op=MPI.SUM) == 0:
            return None
        g, gw = gauss_legendre(self.time_points)
        gw = gw * slab.dt
        psi, _ = time_basis(st.time_degree, g)
        element = st.space.element
        options: dict[str, Any] = {"on_fold": self.on_fold}
        if self.penalty_degree is not None:
            options["penalty_degree"] = self.penalty_degree
        report = PullBackReport()
        time_factors = np.einsum("q,jq,lq->qjl", gw, psi, psi)
        moving = False
        if self.deformed:
            deformation = np.stack([d.x.array.reshape(-1, st.gdim) for d in mapping.deformation])
            # D = 0 on every rank (q_s = 1, IdentityMapping): the deformed patch is the affine one
            moving = bool(comm.allreduce(int(np.any(deformation != 0.0)), op=MPI.MAX))
        if moving:
            geometry_basis = slab.basis(g)
            spatial = np.empty((pairs.shape[0], 2 * element.dim, 2 * element.dim, g.size))
            for q in range(g.size):
                d_q = np.einsum("t,tdg->dg", geometry_basis[:, q], deformation)
                m, report_q = compute_patch_matrices(
                    element, mapping.space, pairs, deformation_values=d_q, **options
                )
                report = report + report_q  # global counts (collective call)
                spatial[..., q] = m
        else:
            m, _ = compute_patch_matrices(element, mapping.space, pairs, **options)
            spatial = m[..., None]
            time_factors = time_factors.sum(axis=0, keepdims=True)
        h = np.max(mapping.space.cell_diameters[pairs], axis=1)
        scale = self.gamma * h ** (-2.0 * self.h_power)
        if self.dt_over_h_factor:
            scale = scale * (1.0 + slab.dt / h)
        spatial *= scale[:, None, None, None]
        dofs = np.concatenate(
            [st.space.cell_dofs[pairs[:, 0]], st.space.cell_dofs[pairs[:, 1]]], axis=1
        )
        self.report = report
        if self.affine_points:
            warnings.warn(
                f"ghost penalty: the deformed-patch pull-back did not converge at "
                f"{self.affine_points} quadrature points (largest residual "
                f"{self.max_residual:.2e} h); the affine pull-back was used there",
                stacklevel=2,
            )
        return dofs, spatial, time_factors


def block_positions(A: dolfinx.la.MatrixCSR, rows: npt.NDArray, cols: npt.NDArray) -> npt.NDArray:
    """Positions of blocks ``(rows[i], cols[i])`` (local row and column numbers) in ``A``."""
    indptr = A.indptr
    num_cols = A.index_map(1).size_local + A.index_map(1).num_ghosts
    row_of = np.repeat(np.arange(indptr.size - 1, dtype=np.int64), np.diff(indptr))
    keys = row_of * num_cols + A.indices
    wanted = rows.astype(np.int64) * num_cols + cols
    position = np.searchsorted(keys, wanted)
    if np.any(position >= keys.size) or np.any(keys[np.minimum(position, keys.size - 1)] != wanted):
        raise RuntimeError("ghost-penalty block outside the sparsity pattern")
    return position


def dof_block_positions(A: dolfinx.la.MatrixCSR, dofs: npt.NDArray) -> npt.NDArray:
    """Positions in ``A`` of the blocks coupling each row of local dofs ``(n, L)`` with itself.

    Returns shape ``(n, L * L)``, row-major over the pairs ``(dofs[i, a], dofs[i, b])``; the
    columns are translated to ``A``'s column numbering (its ghosts may differ from the rows').
    """
    n, L = dofs.shape
    local_cols = A.index_map(1).global_to_local(
        A.index_map(0).local_to_global(dofs.ravel().astype(np.int32))
    )
    rows = np.repeat(dofs, L, axis=1).ravel()
    cols = np.tile(local_cols.reshape(n, L), (1, L)).ravel()
    return block_positions(A, rows, cols).reshape(n, L * L)


def add_patch_blocks(
    A: dolfinx.la.MatrixCSR,
    dofs: npt.NDArray,
    spatial: npt.NDArray,
    time_factors: npt.NDArray,
) -> None:
    r"""Add :math:`\sum_q S_{F,q} \otimes T_q` (see ``factored_blocks``) into ``A``.

    The spatial entries are summed into the blocks of ``A`` per time point (one
    ``bincount`` of the ``n (2 nd)^2`` entries each), and only then multiplied by the time
    factors: the ``(n, 2 nd, 2 nd, nt, nt)`` matrices are never formed (126 MB per slab of
    the kite at k = 4, level 3).
    """
    nq = time_factors.shape[0]
    nt2 = time_factors.shape[1] * time_factors.shape[2]
    position = dof_block_positions(A, dofs).ravel()
    blocks = A.data.reshape(-1, nt2)
    touched = np.flatnonzero(np.bincount(position, minlength=blocks.shape[0]))
    flat = spatial.reshape(-1, nq)
    summed = np.stack(
        [
            np.bincount(position, weights=flat[:, q], minlength=blocks.shape[0])[touched]
            for q in range(nq)
        ],
        axis=1,
    )
    blocks[touched] += summed @ time_factors.reshape(nq, nt2)


def band_facets(
    mesh: dolfinx.mesh.Mesh,
    cut_cells: npt.NDArray[np.bool_],
    band_cells: npt.NDArray[np.bool_],
) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int32]]:
    r"""Interior facets of the ghost-penalty band (facets with a cut cell on one side).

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
    # T_1 = the cell whose vertex opposite F comes first in lexicographic (x, y, z) order:
    # the patch computation (its origin, the Newton pull-backs, and so which points fall
    # back to the affine one or reach another sheet of a folded map) is then the same
    # operation sequence on every partition. Global cell numbers are not: dolfinx numbers
    # cells by owning rank.
    x = mesh.geometry.x
    nodes = mesh.geometry.dofmaps[0]
    n1, n2 = nodes[c1], nodes[c2]
    opposite_1 = n1[~(n1[:, :, None] == n2[:, None, :]).any(axis=2)]
    opposite_2 = n2[~(n2[:, :, None] == n1[:, None, :]).any(axis=2)]
    bad = opposite_1.shape != c1.shape or opposite_2.shape != c2.shape
    if mesh.comm.allreduce(int(bad), op=MPI.MAX):
        raise ValueError(
            "ghost penalty: two cells share a facet but not its vertices (the penalty "
            "needs an affine simplex mesh with P1 geometry)"
        )
    difference = x[opposite_2] - x[opposite_1]
    axis = np.argmax(difference != 0.0, axis=1)  # the first coordinate in which they differ
    swap = difference[np.arange(difference.shape[0]), axis] < 0.0
    c1[swap], c2[swap] = c2[swap], c1[swap]
    result = (facets, c1, c2)
    _INTERIOR_FACETS[mesh] = result
    return result
