r"""Ghost-penalty stabilised space-time L² projection on :math:`Q_h^n` (SPEC §8).

Per slab find :math:`u_h \in V_h^{k_s,k_t}(\mathcal{E}Q^{lin}) \circ (\Theta^{st})^{-1}` with

.. math::
    (u_h, v_h)_{Q_h^n} + J(u_h, v_h) = (u, v_h)_{Q_h^n} \quad \forall v_h,

:math:`V_h^{k_s,k_t}` = spatial P^{k_s} on the cells that meet :math:`\Omega^{lin}(t)` for
some :math:`t \in I_n` times P^{k_t} in time, and the direct ghost penalty
:math:`J(u, v) = \gamma (1 + \Delta t/h_F)\,h_F^{-2p} \int_{I_n} \sum_F \int_{\omega_F}
(\mathcal{E}_1 u - \mathcal{E}_2 u)(\mathcal{E}_1 v - \mathcal{E}_2 v)` on the facets of the
band with a cut cell on one side, on the deformed patch. Dofs outside the band are not
unknowns. The element and patch matrices are summed per spatial dof pair (one
``(k_t+1) x (k_t+1)`` time block each), rows owned by another rank are sent there, and
each rank builds its rows of a PETSc SBAIJ matrix of block size ``k_t + 1`` (or AIJ);
solved with MUMPS Cholesky (or CG).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import numpy as np
import numpy.typing as npt

from dolfinx_st._typing import SpaceTimeCallable
from dolfinx_st.discretisation.ghost_penalty import band_facets, patch_penalty_matrices
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import TimeSlab
from dolfinx_st.geometry.space import BackgroundSpace
from dolfinx_st.integration.mapped_rules import map_rule
from dolfinx_st.integration.measures import evaluate_at_points
from dolfinx_st.integration.rules import (
    CellRule,
    cut_cell_rule,
    full_cell_rule,
    restrict_rule,
    spatial_rule_at,
)

__all__ = ["ProjectionResult", "SpaceTimeL2Projection"]

# MUMPS ICNTL(7): sequential fill-reducing orderings
_MUMPS_ORDERINGS = {"amd": 0, "amf": 2, "scotch": 3, "pord": 4, "metis": 5, "qamd": 6}



@dataclass
class ProjectionResult:
    r"""Errors and sizes of the projection on one slab.

    Attributes:
        error_squared: :math:`\|u - u_h\|^2_{L^2(Q_h^n)}` (all ranks).
        final_error_squared: :math:`\|u - u_h\|^2_{L^2(\Omega_h(t_n))}` (all ranks).
        num_dofs: Global number of space-time unknowns.
        seconds: Wall time per stage on this rank.
        penalty_affine_points: Quadrature points (all ranks, all penalty time points) where
            the deformed-patch pull-back did not converge and the affine one was used.
    """

    error_squared: float
    final_error_squared: float
    num_dofs: int
    seconds: dict[str, float] = field(default_factory=dict)
    penalty_affine_points: int = 0


def _band_numbering(
    space: BackgroundSpace, band_cells: npt.NDArray[np.int32]
) -> tuple[npt.NDArray[np.int64], int, int, int]:
    """Global numbers of the dofs of ``band_cells`` (local, owned and ghost): -1 elsewhere.

    Each rank numbers its owned selected dofs contiguously from ``offset``.

    Returns:
        ``(numbers, offset, num_owned_selected, num_global_selected)``.
    """
    index_map = space.dof_index_map
    size_local = index_map.size_local
    flags = dolfinx.la.vector(index_map, bs=1)
    flags.array[:] = 0.0
    flags.array[np.unique(space.cell_dofs[band_cells])] = 1.0
    flags.scatter_reverse(dolfinx.la.InsertMode.add)
    owned_selected = np.flatnonzero(flags.array[:size_local] > 0)
    comm = space.mesh.comm
    n_owned = owned_selected.size
    offset = comm.exscan(n_owned) or 0
    total = comm.allreduce(n_owned)
    numbers = dolfinx.la.vector(index_map, bs=1)
    numbers.array[:] = -1.0
    numbers.array[owned_selected] = offset + np.arange(n_owned, dtype=np.float64)
    numbers.scatter_forward()
    return np.rint(numbers.array).astype(np.int64), offset, n_owned, total


def _sum_blocks(
    dofs: list[npt.NDArray[np.int64]],
    matrices: list[npt.NDArray[np.float64]],
    num_dofs: int,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """Sum element matrices per spatial dof pair (one block of ``W`` numbers per pair).

    A pair ``(row, col)`` of global spatial dofs is the key ``row * num_dofs + col``.

    Args:
        dofs: Per group, global spatial dof numbers of each element, shape ``(n, L)``.
        matrices: Per group, element matrices of shape ``(n, L, L, W)``: for each pair
            of local dofs its time block (``W = nt * nt``) or any other fixed-width data.
        num_dofs: Global number of spatial dofs.

    Returns:
        ``(keys, blocks)``: every pair once, keys sorted, blocks of shape ``(m, W)``.
    """
    keys, blocks = [], []
    for d, m in zip(dofs, matrices, strict=True):
        n, L = d.shape
        keys.append((d[:, :, None] * num_dofs + d[:, None, :]).ravel())
        blocks.append(m.reshape(n * L * L, -1))
    return _sum_keyed(np.concatenate(keys), np.concatenate(blocks))


def _sum_keyed(
    key: npt.NDArray[np.int64], block: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """Sum blocks ``(m, W)`` with equal keys; keys sorted and unique on output."""
    if key.size == 0:
        return key.copy(), block.reshape(0, *block.shape[1:])
    order = np.argsort(key)  # quicksort: 1.5x faster than stable here, sums are order-free
    key = key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    return key[starts], np.add.reduceat(block[order], starts, axis=0)


def _merge_sorted(
    key_a: npt.NDArray[np.int64],
    blocks_a: npt.NDArray[np.float64],
    key_b: npt.NDArray[np.int64],
    blocks_b: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """Sum two block lists whose keys are each sorted and unique.

    Keys of ``b`` found in ``a`` are added in place, the others inserted at their sorted
    positions: linear in the sizes, where a sort of the concatenation is not.
    """
    position = np.searchsorted(key_a, key_b)
    found = position < key_a.size
    found[found] = key_a[position[found]] == key_b[found]
    blocks_a = blocks_a.copy()
    blocks_a[position[found]] += blocks_b[found]
    new = ~found
    key = np.insert(key_a, position[new], key_b[new])
    return key, np.insert(blocks_a, position[new], blocks_b[new], axis=0)


def _rows_to_owners(
    comm: MPI.Comm,
    keys: npt.NDArray[np.int64],
    blocks: npt.NDArray[np.float64],
    offset: int,
    num_dofs: int,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """Send summed blocks of rows owned by other ranks to their owners and add them up.

    The band numbering gives each rank a contiguous range of global rows starting at its
    ``offset``; blocks from ghost cells and ghost-penalty patches can fall in another
    rank's range. One all-to-all of the counts and two of the data (keys, blocks; only
    the interface rows travel).

    Args:
        comm: The mesh communicator.
        keys: Sorted unique pair keys ``row * num_dofs + col``, shape ``(m,)``.
        blocks: Their blocks, shape ``(m, W)``.
        offset: First global row of this rank.
        num_dofs: Global number of spatial dofs.

    Returns:
        The keys and blocks of this rank's rows only, summed, keys sorted.
    """
    width = blocks.shape[1]
    starts = np.asarray(comm.allgather(offset), dtype=np.int64)
    owner = np.searchsorted(starts, keys // num_dofs, side="right") - 1
    mine = owner == comm.rank
    away = np.flatnonzero(~mine)
    away = away[np.argsort(owner[away], kind="stable")]
    send_counts = np.bincount(owner[away], minlength=comm.size).astype(np.int64)
    recv_counts = np.empty_like(send_counts)
    comm.Alltoall(send_counts, recv_counts)

    def exchange(values: npt.NDArray, width: int, mpi_type: MPI.Datatype) -> npt.NDArray:
        send = np.ascontiguousarray(values)
        recv = np.empty((int(recv_counts.sum()), *values.shape[1:]), dtype=values.dtype)
        sc, rc = send_counts * width, recv_counts * width
        sd = np.concatenate([[0], np.cumsum(sc)[:-1]])
        rd = np.concatenate([[0], np.cumsum(rc)[:-1]])
        comm.Alltoallv([send, (sc, sd), mpi_type], [recv, (rc, rd), mpi_type])
        return recv

    received = _sum_keyed(
        exchange(keys[away], 1, MPI.INT64_T), exchange(blocks[away], width, MPI.DOUBLE)
    )
    # this rank's blocks are sorted and unique already: merge what came in
    return _merge_sorted(keys[mine], blocks[mine], *received)


def _blocks_to_csr(
    row_dofs: npt.NDArray[np.int64],
    col_dofs: npt.NDArray[np.int64],
    blocks: npt.NDArray[np.float64],
    num_dofs: int,
    nt: int,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """CSR arrays of summed blocks sorted by (row, col), without a sort.

    ``row_dofs`` are local row numbers in ``[0, num_dofs)``, ``col_dofs`` global ones,
    ``blocks`` the time blocks, shape ``(m, nt * nt)``.

    Row ``(r, j)`` holds, for each block ``(r, c)`` in column order, the entries
    ``(c, l)``; its position follows from the block counts per row dof.
    """
    m = blocks.shape[0]
    count = np.bincount(row_dofs, minlength=num_dofs)  # blocks per row dof
    first = np.concatenate([[0], np.cumsum(count)[:-1]])  # first block of each row dof
    within = np.arange(m) - first[row_dofs]  # block rank inside its row dof
    width = count[row_dofs] * nt  # entries per space-time row of that row dof
    base = first[row_dofs] * nt * nt
    j = np.arange(nt)
    position = (
        base[:, None, None]
        + j[None, :, None] * width[:, None, None]
        + within[:, None, None] * nt
        + j[None, None, :]
    )
    indices = np.empty(m * nt * nt, dtype=np.int64)
    data = np.empty(m * nt * nt)
    indices[position.ravel()] = np.broadcast_to(
        col_dofs[:, None, None] * nt + j[None, None, :], (m, nt, nt)
    ).ravel()
    data[position.ravel()] = blocks.ravel()
    row_width = np.repeat(count * nt, nt)
    indptr = np.concatenate([[0], np.cumsum(row_width)])
    return indptr, indices, data


class SpaceTimeL2Projection:
    r"""The stabilised space-time L² projection of the paper's section "Interpolation Quality".

    Args:
        mapping: Space-time mapping; :meth:`solve` uses its current slab.
        degree: Spatial order :math:`k_s` of the unknowns.
        time_degree: Temporal order :math:`k_t` of the unknowns.
        gamma: Ghost-penalty parameter :math:`\gamma` (paper: 0.05).
        dt_over_h_factor: Multiply the penalty by :math:`1 + \Delta t/h_F`.
        penalty_h_power: :math:`p` of the factor :math:`h_F^{-2p}` (0 for the L² projection).
        deformed_penalty: Integrate the patch penalty on the deformed patch (default; it
            vanishes on :math:`V_h \circ \Theta_h^{-1}` functions that are polynomials on the
            deformed patch, which the background-patch version does not), else on the
            background patch.
        quadrature_degree: Spatial degree of the rules (default :math:`2k_s + 2`).
        time_points: Gauss points per time piece (default :math:`k_t + q_t + 2`).
        penalty_time_points: Gauss points in time for :math:`J` (default :math:`k_t + 1`,
            exact for :math:`\psi_j\psi_l` on a fixed patch; each point costs one deformed
            patch assembly).
        solver: ``"mumps"`` (direct Cholesky, default), ``"asm"`` (conjugate gradients
            preconditioned by additive Schwarz with overlap 1 and a sequential MUMPS
            Cholesky per rank; measured as fast as ``"mumps"`` on 2 ranks, 14 iterations on
            the 3D sphere) or ``"cg"`` (conjugate gradients with Jacobi preconditioning).
        solver_rtol: Relative residual tolerance of ``"asm"`` and ``"cg"``.
        mumps_ordering: Fill-reducing ordering of the MUMPS Cholesky factorisation (its
            ``ICNTL(7)``): ``"auto"`` takes ``"qamd"`` in 2D and ``"metis"`` in 3D, which
            measured fastest on the kite and sphere slabs (``benchmarks/solvers.py``);
            or one of ``"amd"``, ``"amf"``, ``"scotch"``, ``"pord"``, ``"metis"``, ``"qamd"``.
        matrix_type: PETSc format of the system: ``"sbaij"`` (default; block size
            :math:`k_t + 1`, upper blocks only: the summed time blocks are its data without
            reordering) or ``"aij"`` (full scalar CSR, for solvers that need it).
    """

    def __init__(
        self,
        mapping: SpaceTimeMapping,
        degree: int,
        time_degree: int,
        *,
        gamma: float = 0.05,
        dt_over_h_factor: bool = True,
        penalty_h_power: float = 0.0,
        deformed_penalty: bool = True,
        quadrature_degree: int | None = None,
        time_points: int | None = None,
        penalty_time_points: int | None = None,
        solver: Literal["mumps", "asm", "cg"] = "mumps",
        solver_rtol: float = 1e-13,
        mumps_ordering: str = "auto",
        matrix_type: Literal["sbaij", "aij"] = "sbaij",
    ):
        """Create the unknowns' space; nothing is assembled before :meth:`solve`."""
        if solver not in ("mumps", "asm", "cg"):
            raise ValueError(f"solver must be 'mumps', 'asm' or 'cg', got {solver!r}")
        if mumps_ordering != "auto" and mumps_ordering not in _MUMPS_ORDERINGS:
            raise ValueError(
                f"mumps_ordering must be 'auto' or one of {sorted(_MUMPS_ORDERINGS)}, "
                f"got {mumps_ordering!r}"
            )
        if mumps_ordering == "auto":
            mumps_ordering = "qamd" if mapping.mesh.geometry.dim == 2 else "metis"
        self.mumps_ordering = mumps_ordering
        if matrix_type not in ("sbaij", "aij"):
            raise ValueError(f"matrix_type must be 'sbaij' or 'aij', got {matrix_type!r}")
        self.matrix_type = matrix_type
        self.solver = solver
        self.solver_rtol = float(solver_rtol)
        if int(time_degree) != time_degree or time_degree < 0:
            raise ValueError(f"time degree k_t must be an integer >= 0, got {time_degree}")
        if not gamma > 0:
            raise ValueError(f"ghost-penalty gamma must be > 0, got {gamma}")
        self.mapping = mapping
        same = int(degree) == mapping.degree
        self.space = mapping.space if same else BackgroundSpace(mapping.mesh, degree)
        self.time_degree = int(time_degree)
        self.gamma = float(gamma)
        self.dt_over_h_factor = dt_over_h_factor
        self.penalty_h_power = float(penalty_h_power)
        self.deformed_penalty = deformed_penalty
        self.quadrature_degree = quadrature_degree or 2 * self.space.degree + 2
        self.time_points = time_points or self.time_degree + mapping.time_degree + 2
        self.penalty_time_points = penalty_time_points or self.time_degree + 1
        self.solution: npt.NDArray[np.float64] | None = None

    def _time_basis(self, slab: TimeSlab, tau: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        r"""Basis :math:`\psi_j(\tau)` of P^{k_t}, shape ``(k_t + 1, *tau.shape)``."""
        if self.time_degree == 0:
            return np.ones((1, *tau.shape))
        unknown_slab = TimeSlab(slab.t_start, slab.t_end, self.time_degree)
        return unknown_slab.basis(tau.ravel()).reshape(-1, *tau.shape)

    def _geometry(self, rule: CellRule, deformation: npt.NDArray[np.float64]):
        slab = self.mapping.current_slab()
        basis = slab.basis(rule.tau.ravel()).reshape(-1, *rule.tau.shape)
        moved = None if self._undeformed(rule.cells, deformation).all() else deformation
        return map_rule(self.mapping.space, rule, basis, moved)

    def _undeformed(
        self, cells: npt.NDArray[np.int32], deformation: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.bool_]:
        r"""Cells on which :math:`D_i = 0` at every dof and time node (:math:`\Theta_h = id`)."""
        local = deformation[:, self.mapping.space.cell_dofs[cells]]  # (T, n, ndofs, gdim)
        return ~np.any(local != 0.0, axis=(0, 2, 3))

    def _split_by_deformation(
        self, rule: CellRule, deformation: npt.NDArray[np.float64]
    ) -> list[CellRule]:
        """Split a rule into its cells with and without deformation (cheaper mapping)."""
        fixed = self._undeformed(rule.cells, deformation)
        return [restrict_rule(rule, fixed), restrict_rule(rule, ~fixed)]

    def _rules(self, cells_cut: npt.NDArray[np.int32], cells_full: npt.NDArray[np.int32]):
        phi = self.mapping.levelset
        assert phi is not None
        slab = phi.slab
        return [
            cut_cell_rule(
                phi, cells_cut, degree=self.quadrature_degree, time_points=self.time_points
            ),
            full_cell_rule(
                self.mapping.space,
                cells_full,
                slab.dt,
                degree=self.quadrature_degree,
                time_points=self.time_points,
            ),
        ]

    def _tensor_basis(
        self, rule: CellRule, slab: TimeSlab
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], bool]:
        r"""Spatial basis per time block and time basis per block (space-time tensor form).

        The rule's points come in blocks of ``points_per_time`` points sharing one time.

        Returns:
            ``(spatial, temporal, shared)``: :math:`N_a` of shape ``(m, q, nd)`` (shared
            points) or ``(n, m, q, nd)``, :math:`\psi_j(\tau_m)` of shape ``(n, m, nt)``.
        """
        n, p = rule.weights.shape
        q = rule.points_per_time or 1
        m = p // q
        element = self.space.element
        temporal = np.moveaxis(self._time_basis(slab, rule.tau[:, ::q]), 0, -1)  # (n, m, nt)
        if rule.shared_points is not None:
            spatial = element.tabulate(0, rule.shared_points)[0, :, :, 0]
            return spatial.reshape(m, q, -1), temporal, True
        tdim = rule.points.shape[2]
        spatial = element.tabulate(0, rule.points.reshape(-1, tdim))[0, :, :, 0]
        return spatial.reshape(n, m, q, -1), temporal, False

    @staticmethod
    def _local_system(
        weights: npt.NDArray[np.float64],
        values: npt.NDArray[np.float64],
        spatial: npt.NDArray[np.float64],
        temporal: npt.NDArray[np.float64],
        shared: bool,
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Local mass matrices ``(n, nd, nd, nt * nt)`` and load vectors ``(n, nd * nt)``.

        Each local dof pair gets its ``nt x nt`` time block.

        The spatial mass is formed per time block first, then the time basis is applied,
        so the cost is ``m q nd^2 + m nd^2 nt^2`` per cell instead of ``m q nd^2 nt^2``.
        """
        n, m, nt = temporal.shape
        w = weights.reshape(n, m, -1)
        wu = (weights * values).reshape(n, m, -1)
        if shared:
            outer = np.einsum("mqa,mqb->mqab", spatial, spatial)
            mass = np.einsum("cmq,mqab->cmab", w, outer, optimize=True)
            load = np.einsum("cmq,mqa->cma", wu, spatial, optimize=True)
        else:
            mass = np.einsum("cmq,cmqa,cmqb->cmab", w, spatial, spatial, optimize=True)
            load = np.einsum("cmq,cmqa->cma", wu, spatial, optimize=True)
        nd = mass.shape[-1]
        local = np.einsum("cmab,cmj,cml->cabjl", mass, temporal, temporal, optimize=True)
        rhs = np.einsum("cma,cmj->caj", load, temporal, optimize=True)
        return local.reshape(n, nd, nd, nt * nt), rhs.reshape(n, nd * nt)

    @staticmethod
    def _evaluate_uh(
        coefficients: npt.NDArray[np.float64],
        spatial: npt.NDArray[np.float64],
        temporal: npt.NDArray[np.float64],
        shared: bool,
    ) -> npt.NDArray[np.float64]:
        """:math:`u_h` at the rule points from per-cell coefficients ``(n, nd * nt)``."""
        n, _, nt = temporal.shape
        c = coefficients.reshape(n, -1, nt)
        in_time = np.einsum("caj,cmj->cma", c, temporal)
        if shared:
            return np.einsum("mqa,cma->cmq", spatial, in_time).reshape(n, -1)
        return np.einsum("cmqa,cma->cmq", spatial, in_time).reshape(n, -1)

    def solve(self, solution: SpaceTimeCallable) -> ProjectionResult:
        r"""Assemble and solve on the mapping's current slab; return the errors.

        Args:
            solution: The function :math:`u(x, t)` to project, ``x`` of shape ``(3, n)``.

        Returns:
            :class:`ProjectionResult` with :math:`\|u - u_h\|^2` on :math:`Q_h^n` and on
            :math:`\Omega_h(t_n)`.
        """
        mapping = self.mapping
        slab = mapping.current_slab()
        space = self.space
        comm = space.mesh.comm
        seconds: dict[str, float] = {}
        tic = time.perf_counter()
        num_owned = space.num_owned_cells
        cut = mapping.cut_cells
        band = cut | mapping.inside_cells
        owned = np.arange(num_owned, dtype=np.int32)
        cells_cut = owned[cut[:num_owned]]
        cells_full = owned[(band & ~cut)[:num_owned]]
        numbers, offset, n_owned, n_global = _band_numbering(space, np.flatnonzero(band))
        nt = self.time_degree + 1
        deformation = np.stack([d.x.array.reshape(-1, space.gdim) for d in mapping.deformation])
        cut_rule, full_rule = self._rules(cells_cut, cells_full)
        rules = [cut_rule, *self._split_by_deformation(full_rule, deformation)]
        seconds["quadrature"] = time.perf_counter() - tic

        tic = time.perf_counter()
        element_dofs: list[npt.NDArray[np.int64]] = []
        element_matrices: list[npt.NDArray[np.float64]] = []
        rhs_rows, rhs_vals = [], []
        cache = []
        for rule in rules:
            if rule.cells.size == 0:
                continue
            y, w = self._geometry(rule, deformation)
            u = evaluate_at_points(solution, y, slab.to_physical(rule.tau))
            spatial, temporal, shared = self._tensor_basis(rule, slab)
            local, local_rhs = self._local_system(w, u, spatial, temporal, shared)
            gdofs = numbers[space.cell_dofs[rule.cells]]  # (n, ndofs)
            st = (gdofs[:, :, None] * nt + np.arange(nt)).reshape(gdofs.shape[0], -1)
            element_dofs.append(gdofs)
            element_matrices.append(local)
            rhs_rows.append(st.ravel())
            rhs_vals.append(local_rhs.ravel())
            local_st = (space.cell_dofs[rule.cells][:, :, None] * nt + np.arange(nt)).reshape(
                rule.cells.size, -1
            )
            cache.append((u, w, (spatial, temporal, shared), local_st))
        seconds["assembly"] = time.perf_counter() - tic

        tic = time.perf_counter()
        penalty = self._penalty(cut, band, numbers, deformation)
        affine_points = 0 if penalty is None else penalty[3]
        seconds["ghost_penalty"] = time.perf_counter() - tic

        tic = time.perf_counter()
        size = (n_owned * nt, n_global * nt)
        keys, blocks = _sum_blocks(element_dofs, element_matrices, n_global)
        if penalty is not None:
            # the penalty is summed with one number per time point and dof pair, and only
            # then expanded to time blocks: ~nt^2 / (k_t + 1) less data through the sort
            patch_dofs, spatial, time_factors = penalty[:3]
            penalty_keys, penalty_sums = _sum_blocks([patch_dofs], [spatial], n_global)
            keys, blocks = _merge_sorted(keys, blocks, penalty_keys, penalty_sums @ time_factors)
        if comm.size > 1:
            keys, blocks = _rows_to_owners(comm, keys, blocks, offset, n_global)
        row_dofs, col_dofs = np.divmod(keys, n_global)
        if self.matrix_type == "sbaij":
            # symmetric block CSR: the upper time blocks are the data as they are
            upper = col_dofs >= row_dofs
            local_rows = row_dofs[upper] - offset
            indptr = np.concatenate([[0], np.cumsum(np.bincount(local_rows, minlength=n_owned))])
            matrix = PETSc.Mat().createSBAIJ(
                size=(size, size),
                bsize=nt,
                csr=(
                    indptr.astype(PETSc.IntType),
                    col_dofs[upper].astype(PETSc.IntType),
                    blocks[upper].ravel(),
                ),
                comm=comm,
            )
        else:
            indptr, indices, data = _blocks_to_csr(row_dofs - offset, col_dofs, blocks, n_owned, nt)
            matrix = PETSc.Mat().createAIJ(
                size=(size, size),
                csr=(indptr.astype(PETSc.IntType), indices.astype(PETSc.IntType), data),
                comm=comm,
            )
        matrix.assemble()
        rhs = matrix.createVecLeft()
        rhs.set(0.0)
        if rhs_rows:
            rhs.setValues(
                np.concatenate(rhs_rows).astype(PETSc.IntType),
                np.concatenate(rhs_vals),
                addv=PETSc.InsertMode.ADD_VALUES,
            )
        rhs.assemble()
        seconds["petsc_matrix"] = time.perf_counter() - tic

        tic = time.perf_counter()
        ksp = PETSc.KSP().create(comm)
        ksp.setOperators(matrix)
        pc = ksp.getPC()
        if self.solver == "mumps":
            # the system is symmetric positive definite: Cholesky halves the factorisation
            matrix.setOption(PETSc.Mat.Option.SPD, True)
            ksp.setType("preonly")
            self._mumps_cholesky(pc)
        elif self.solver == "asm":
            # CG with additive Schwarz (overlap 1, the symmetric "basic" variant) and a
            # sequential MUMPS Cholesky of each rank's overlapping block
            matrix.setOption(PETSc.Mat.Option.SPD, True)
            ksp.setType("cg")
            pc.setType("asm")
            pc.setASMOverlap(1)
            pc.setASMType(PETSc.PC.ASMType.BASIC)
            ksp.setTolerances(rtol=self.solver_rtol, atol=0.0, max_it=1000)
            ksp.setUp()
            for sub in pc.getASMSubKSP():
                sub.setType("preonly")
                self._mumps_cholesky(sub.getPC())
        else:
            # SPD and well conditioned (mass + ghost penalty): CG to a tight tolerance
            ksp.setType("cg")
            pc.setType("jacobi")
            ksp.setTolerances(rtol=self.solver_rtol, atol=0.0, max_it=10000)
        x = matrix.createVecRight()
        ksp.solve(rhs, x)
        reason = ksp.getConvergedReason()
        if reason < 0:
            raise RuntimeError(f"L2 projection solve failed (KSP reason {reason})")
        seconds["solve"] = time.perf_counter() - tic

        tic = time.perf_counter()
        coefficients = self._distribute(x.getArray(readonly=True), numbers, n_owned)
        err_q = 0.0
        for u, w, basis, local_st in cache:
            uh = self._evaluate_uh(coefficients[local_st], *basis)
            err_q += float(np.sum(w * (u - uh) ** 2))
        err_t = self._final_error(solution, coefficients, deformation)
        seconds["errors"] = time.perf_counter() - tic
        for obj in (ksp, matrix, rhs, x):
            obj.destroy()
        self.solution = coefficients
        return ProjectionResult(
            error_squared=comm.allreduce(err_q, op=MPI.SUM),
            final_error_squared=comm.allreduce(err_t, op=MPI.SUM),
            num_dofs=n_global * nt,
            seconds=seconds,
            penalty_affine_points=affine_points,
        )

    def _mumps_cholesky(self, pc: PETSc.PC) -> None:
        """Make ``pc`` a MUMPS Cholesky factorisation with the chosen ordering."""
        pc.setType("cholesky")
        pc.setFactorSolverType("mumps")
        pc.setFactorSetUpSolverType()
        pc.getFactorMatrix().setMumpsIcntl(7, _MUMPS_ORDERINGS[self.mumps_ordering])

    def _final_error(
        self,
        solution: SpaceTimeCallable,
        coefficients: npt.NDArray[np.float64],
        deformation: npt.NDArray[np.float64],
    ) -> float:
        r"""Local part of the squared L² error on :math:`\Omega_h(t_n)` (reference time 1)."""
        mapping = self.mapping
        phi = mapping.levelset
        assert phi is not None
        slab = phi.slab
        cells = np.arange(self.space.num_owned_cells, dtype=np.int32)
        nt = self.time_degree + 1
        error = 0.0
        for part in spatial_rule_at(phi, 1.0, degree=self.quadrature_degree, cells=cells):
            for rule in self._split_by_deformation(part, deformation):
                if rule.cells.size == 0:
                    continue
                y, w = self._geometry(rule, deformation)
                basis = self._tensor_basis(rule, slab)
                st = (self.space.cell_dofs[rule.cells][:, :, None] * nt + np.arange(nt)).reshape(
                    rule.cells.size, -1
                )
                uh = self._evaluate_uh(coefficients[st], *basis)
                u = evaluate_at_points(solution, y, np.full(w.shape, slab.t_end))
                error += float(np.sum(w * (u - uh) ** 2))
        return error

    def _distribute(
        self, owned_values: npt.NDArray[np.float64], numbers: npt.NDArray[np.int64], n_owned: int
    ) -> npt.NDArray[np.float64]:
        """Space-time coefficients on all local dofs, ghosts by a forward scatter.

        Returns:
            Shape ``(num_local_dofs * (k_t + 1),)``, entry ``dof * (k_t + 1) + j``; zero
            on dofs outside the band.
        """
        nt = self.time_degree + 1
        index_map = self.space.dof_index_map
        values = dolfinx.la.vector(index_map, bs=nt)
        data = values.array.reshape(-1, nt)
        data[:] = 0.0
        local_owned = np.flatnonzero(numbers[: index_map.size_local] >= 0)
        data[local_owned] = owned_values.reshape(n_owned, nt)
        values.scatter_forward()
        return values.array.copy()

    def _penalty(
        self,
        cut: npt.NDArray[np.bool_],
        band: npt.NDArray[np.bool_],
        numbers: npt.NDArray[np.int64],
        deformation: npt.NDArray[np.float64],
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.float64], int] | None:
        r"""Patch dofs and the factors of :math:`J` per penalty time point (collective).

        :math:`J` on a patch is :math:`\sum_q S_q \otimes (w_q \psi(g_q) \psi(g_q)^T)`, the
        spatial patch matrix :math:`S_q` at the Gauss time :math:`g_q` (deformed patch at
        that time) times a rank-one time block.

        Returns:
            ``(dofs, spatial, time_factors, num_affine_points)``: dofs ``(n, 2 nd)``,
            :math:`S_q` scaled by the penalty factor, ``(n, 2 nd, 2 nd, Q)``, time blocks
            ``(Q, nt * nt)``, or ``None`` when no rank has a band facet.
        """
        mapping = self.mapping
        slab = mapping.current_slab()
        _, pairs = band_facets(mapping.mesh, cut, band)
        if mapping.mesh.comm.allreduce(pairs.shape[0], op=MPI.SUM) == 0:
            return None
        g, gw = np.polynomial.legendre.leggauss(self.penalty_time_points)
        g, gw = 0.5 * (g + 1.0), 0.5 * gw * slab.dt
        psi = self._time_basis(slab, g)  # (nt, Q)
        affine_points = 0
        if self.deformed_penalty:
            geometry_basis = slab.basis(g)  # (T, Q)
            report: dict[str, float] = {}
            spatial = []
            for q in range(g.size):
                d_q = np.einsum("t,tdg->dg", geometry_basis[:, q], deformation)
                spatial.append(
                    patch_penalty_matrices(
                        self.space.element,
                        mapping.space,
                        pairs,
                        deformation_values=d_q,
                        on_newton_failure="affine_quiet",
                        report=report,
                    )
                )
                affine_points += int(report["failed_points"])
            matrices = np.stack(spatial, axis=-1)  # (n, 2nd, 2nd, Q)
            time_factors = np.einsum("q,jq,lq->qjl", gw, psi, psi).reshape(g.size, -1)
        else:
            matrices = patch_penalty_matrices(self.space.element, mapping.space, pairs)[..., None]
            time_factors = np.einsum("q,jq,lq->jl", gw, psi, psi).reshape(1, -1)
        h = np.max(mapping.space.cell_diameters[pairs], axis=1)
        scale = self.gamma * h ** (-2.0 * self.penalty_h_power)
        if self.dt_over_h_factor:
            scale = scale * (1.0 + slab.dt / h)
        matrices *= scale[:, None, None, None]
        patch_dofs = numbers[
            np.concatenate(
                [self.space.cell_dofs[pairs[:, 0]], self.space.cell_dofs[pairs[:, 1]]], axis=1
            )
        ]
        return patch_dofs, matrices, time_factors, affine_points
