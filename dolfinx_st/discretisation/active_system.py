r"""The slab system on its active dofs: dolfinx's block CSR matrix as one PETSc matrix.

A slab's forms are assembled into dolfinx's block CSR matrix (one block of
:math:`n_t \times n_t = (k_t + 1)^2` time coefficients per pair of spatial dofs) and block
vector over all dofs of the background space. :func:`restrict_to_active` keeps the rows
and columns of the active dofs (the owned rows with entries, numbered contiguously across
the ranks) and makes them one PETSc matrix of block size :math:`n_t` (BAIJ, SBAIJ: the
blocks on and above the diagonal, or AIJ); :class:`ActiveLayout` records how, so that the
values of a matrix of the same pattern can be written into the PETSc matrix again
(:meth:`ActiveLayout.blocks_of`, the Newton iterations of
:class:`~dolfinx_st.discretisation.nonlinear.SpaceTimeNonlinearProblem`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import numpy as np
import numpy.typing as npt

__all__ = ["ActiveLayout", "restrict_to_active"]


def _petsc_csr(indptr: npt.NDArray, indices: npt.NDArray, data: npt.NDArray) -> tuple:
    """CSR arrays in PETSc's index type, the values flat and contiguous."""
    return (
        indptr.astype(PETSc.IntType),
        indices.astype(PETSc.IntType),
        np.ascontiguousarray(data, dtype=PETSc.ScalarType).ravel(),
    )


@dataclass(frozen=True)
class ActiveLayout:
    r"""How the owned blocks of dolfinx's block matrix became the blocks of ``A``.

    Attributes:
        active: Owned local (block) dofs of ``A``'s rows, in their order, shape ``(m,)``.
        num_active_dofs: Rows of ``A`` on all ranks, :math:`n_t` times the active dofs.
        blocks: Blocks in dolfinx's owned rows (``indptr[num_owned]``).
        order: Permutation of those blocks into ``A``'s order (None: already in it).
        upper: Mask of the blocks on and above the diagonal, after ``order`` (SBAIJ only).
        indptr: ``A``'s block CSR row pointer (PETSc's index type).
        indices: ``A``'s block CSR global block columns.
        data: A copy of ``A``'s blocks, ``(nnz, n_t^2)``, where it was asked to be kept.
    """

    active: npt.NDArray[np.int64]
    num_active_dofs: int
    blocks: int
    order: npt.NDArray[np.int64] | None
    upper: npt.NDArray[np.bool_] | None
    indptr: npt.NDArray
    indices: npt.NDArray
    data: npt.NDArray[np.float64] | None = None

    def blocks_of(self, values: npt.NDArray[np.float64], nt: int) -> npt.NDArray[np.float64]:
        """The blocks ``(nnz, n_t^2)`` of ``A``'s CSR from the values of a dolfinx matrix.

        Args:
            values: ``data`` of a dolfinx block CSR matrix of the same pattern.
            nt: The time dofs :math:`n_t` per spatial dof.
        """
        data = values[: self.blocks * nt * nt].reshape(-1, nt * nt)
        if self.order is not None:
            data = data[self.order]
        if self.upper is not None:
            data = data[self.upper]
        return data


def restrict_to_active(
    A: dolfinx.la.MatrixCSR,
    b: Any,
    num_owned: int,
    nt: int,
    matrix_type: str,
    comm: MPI.Comm,
    keep_data: bool = False,
) -> tuple[PETSc.Mat, PETSc.Vec, ActiveLayout]:
    r"""``A`` and ``b`` on the active dofs as a PETSc matrix and vector (collective).

    Call after the ghost rows were sent to their owners (``scatter_reverse``).

    Args:
        A: dolfinx's block CSR matrix of the slab (blocks :math:`n_t \times n_t`).
        b: dolfinx's block vector of the slab.
        num_owned: Owned (block) dofs of this rank, the owned rows of ``A``.
        nt: :math:`n_t = k_t + 1`.
        matrix_type: ``"aij"``, ``"baij"`` or ``"sbaij"``.
        comm: The mesh's communicator.
        keep_data: Keep a copy of the blocks in the layout (:attr:`ActiveLayout.data`).

    Returns:
        ``(A, b, layout)``: the PETSc matrix of block size :math:`n_t`, its vector and the
        :class:`ActiveLayout`.
    """
    # active dofs: owned rows with entries; number them contiguously across ranks
    n_owned = num_owned
    indptr = A.indptr[: n_owned + 1].astype(np.int64)
    owned_blocks = int(indptr[-1])
    counts = np.diff(indptr)
    active = np.flatnonzero(counts > 0)
    n_active = active.size
    offset = comm.exscan(n_active) or 0
    total = comm.allreduce(n_active)
    col_map = A.index_map(1)
    numbers = dolfinx.la.vector(col_map, bs=1)
    numbers.array[:] = -1.0
    numbers.array[active] = offset + np.arange(n_active)
    numbers.scatter_forward()
    col_numbers = np.rint(numbers.array).astype(np.int64)
    rows = np.repeat(np.arange(n_owned, dtype=np.int64), counts)
    cols = col_numbers[A.indices[: indptr[-1]]]
    if np.any(cols < 0):
        raise RuntimeError("a matrix entry couples to a dof without a row; report this bug")
    row_active = np.full(n_owned, -1, dtype=np.int64)
    row_active[active] = np.arange(n_active)
    # rows are sorted; columns within a row are sorted by local index, which is the
    # order of the active numbers except for ghost columns (parallel): sort only then
    order: npt.NDArray[np.int64] | None = None
    upper: npt.NDArray[np.bool_] | None = None
    if cols.size > 1 and not np.all((np.diff(cols) > 0) | (np.diff(rows) > 0)):
        # rows sorted, each row's owned columns sorted, its ghost columns behind them:
        # timsort (numpy's stable sort) runs through the sorted runs in linear time
        order = np.argsort(rows * max(total, 1) + cols, kind="stable")
        rows, cols = rows[order], cols[order]
    size = (n_active * nt, total * nt)
    block_rows = row_active[rows]
    # the time blocks as they are (sbaij: the blocks on and above the diagonal)
    if matrix_type == "sbaij":
        upper = cols >= offset + block_rows
        block_rows, cols = block_rows[upper], cols[upper]
    block_indptr = np.concatenate([[0], np.cumsum(np.bincount(block_rows, minlength=n_active))])
    csr = _petsc_csr(block_indptr, cols, np.zeros(0))[:2]
    layout = ActiveLayout(active, total * nt, owned_blocks, order, upper, *csr)
    data = layout.blocks_of(A.data, nt)
    create = PETSc.Mat().createSBAIJ if matrix_type == "sbaij" else PETSc.Mat().createBAIJ
    matrix = create(
        size=(size, size), bsize=nt, csr=_petsc_csr(block_indptr, cols, data), comm=comm
    )
    matrix.assemble()
    if matrix_type == "aij":
        matrix.convert("aij")  # in place, in PETSc (what every preconditioner takes)
    vector = matrix.createVecLeft()
    vector.array[:] = b.array.reshape(-1, nt)[active].ravel()
    if keep_data:
        layout = replace(layout, data=np.array(data))
    return matrix, vector, layout
