r"""The nearest Kronecker product :math:`A \approx S \otimes T` of a slab matrix.

:class:`KroneckerPreconditioner` is the projection's preconditioner
:math:`P^{-1} = S^{-1} \otimes T^{-1}` built from it.

The slab matrices have a block of :math:`n_t = k_t + 1` time dofs for every pair of spatial
dofs. Where domain and coefficients do not change within the slab, every block is
:math:`s_{ij} T` for one :math:`n_t \times n_t` matrix :math:`T`; :func:`nearest_kronecker`
fits :math:`s_{ij}` and :math:`T` to the blocks, and :class:`KroneckerPreconditioner` applies
:math:`S^{-1} \otimes T^{-1}` with one MUMPS factorisation of the spatial :math:`S`. It is the
preconditioner of the symmetric (projection) slabs in
:func:`~dolfinx_st.discretisation.solvers.iterative_options`;
``dolfinx_st.discretisation.solvers`` re-exports both names.
"""

from __future__ import annotations

from typing import Any

from mpi4py import MPI
from petsc4py import PETSc

import numpy as np
import numpy.typing as npt

from dolfinx_st.discretisation.time_points import owned_blocks

__all__ = ["KroneckerPreconditioner", "nearest_kronecker"]


def nearest_kronecker(
    blocks: npt.NDArray[np.float64], comm: MPI.Comm | None = None, iterations: int = 5
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""The nearest Kronecker product :math:`A \approx S \otimes T` of a block matrix.

    Minimises :math:`\sum_{ij} \|A_{ij} - s_{ij} T\|_F^2` by alternating least squares
    (:math:`s_{ij} = \langle A_{ij}, T\rangle / \|T\|^2`,
    :math:`T = \sum s_{ij} A_{ij} / \|s\|^2`), started from :math:`T = I`, the sums over
    the blocks of all ranks of ``comm``. The sign is fixed so that
    :math:`\operatorname{tr} T > 0`.

    Args:
        blocks: This rank's :math:`A_{ij}`, shape ``(num_blocks, n_t, n_t)``.
        comm: Communicator whose ranks hold the other blocks (None: these are all).
        iterations: Alternating steps.

    Returns:
        ``(s, T)``: this rank's :math:`s_{ij}`, shape ``(num_blocks,)``, and :math:`T`,
        shape ``(n_t, n_t)`` (the same on every rank).
    """

    def total(value: Any) -> Any:
        return value if comm is None else comm.allreduce(value, op=MPI.SUM)

    tiny = np.finfo(np.float64).tiny
    T = np.eye(blocks.shape[1])
    for _ in range(iterations):
        s = np.einsum("kab,ab->k", blocks, T) / np.sum(T * T)
        T = total(np.einsum("kab,k->ab", blocks, s)) / max(total(float(s @ s)), tiny)
    if np.trace(T) < 0:
        T = -T
    return np.einsum("kab,ab->k", blocks, T) / np.sum(T * T), T


class KroneckerPreconditioner:
    r"""PETSc Python preconditioner :math:`P^{-1} = S^{-1} \otimes T^{-1}` (module docstring).

    Used through ``petsc_options`` (``pc_type python``, ``pc_python_type
    dolfinx_st.discretisation.kronecker.KroneckerPreconditioner``, see
    :func:`~dolfinx_st.discretisation.solvers.iterative_options`). The block size
    :math:`n_t` is the matrix's block size (the slab matrices have :math:`k_t + 1`);
    :math:`S` is factorised by MUMPS (Cholesky where :math:`A` is marked symmetric or is
    SBAIJ, LU otherwise), on the communicator of :math:`A`. Attributes after ``setUp``:
    ``time_matrix`` (:math:`T`), ``num_nodes`` (:math:`n_x`, all ranks), ``fit_residual``
    (relative Frobenius misfit :math:`\|A - S \otimes T\| / \|A\|`, all ranks).
    """

    def __init__(self) -> None:
        """Empty: PETSc calls :meth:`setUp` with the operator."""
        self._ksp: PETSc.KSP | None = None
        self._S: PETSc.Mat | None = None

    def setUp(self, pc: PETSc.PC) -> None:
        r"""Fit :math:`S \otimes T` to the operator and factorise :math:`S` (collective)."""
        A, _ = pc.getOperators()
        comm = A.getComm().tompi4py()
        nt = max(int(A.getBlockSize()), 1)
        symmetric = A.getType().endswith("sbaij") or bool(
            A.isSymmetricKnown()[0] and A.isSymmetricKnown()[1]
        )
        rows, columns, blocks = owned_blocks(A, nt)
        s, T = nearest_kronecker(blocks, comm)
        misfit = comm.allreduce(float(np.sum((blocks - s[:, None, None] * T) ** 2)), op=MPI.SUM)
        total = comm.allreduce(float(np.sum(blocks**2)), op=MPI.SUM)
        self.fit_residual = float(np.sqrt(misfit / max(total, np.finfo(float).tiny)))
        self.time_matrix = T
        self._time_inverse_t = np.linalg.inv(T).T
        rstart, rend = A.getOwnershipRange()
        n_local = (rend - rstart) // nt
        self.num_nodes = A.getSize()[0] // nt
        counts = np.bincount(rows - rstart // nt, minlength=n_local)
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(PETSc.IntType)
        self._destroy()
        S = PETSc.Mat().createAIJ(
            size=((n_local, self.num_nodes), (n_local, self.num_nodes)),
            csr=(indptr, columns.astype(PETSc.IntType), s),
            comm=comm,
        )
        S.assemble()
        ksp = PETSc.KSP().create(comm)
        ksp.setType("preonly")
        factor = ksp.getPC()
        if symmetric:
            S.setOption(PETSc.Mat.Option.SYMMETRIC, True)
            factor.setType("cholesky")
        else:
            factor.setType("lu")
        factor.setFactorSolverType("mumps")
        ksp.setOperators(S)
        ksp.setUp()
        self._S, self._ksp, self._nt = S, ksp, nt
        self._rhs, self._sol = S.createVecRight(), S.createVecRight()

    def apply(self, pc: PETSc.PC, x: PETSc.Vec, y: PETSc.Vec) -> None:
        r""":math:`y = (S^{-1} \otimes T^{-1}) x`: one solve with :math:`S` per time column."""
        assert self._ksp is not None
        X = x.array_r.reshape(-1, self._nt) @ self._time_inverse_t
        Y = y.array.reshape(-1, self._nt)
        for a in range(self._nt):
            self._rhs.array[:] = X[:, a]
            self._ksp.solve(self._rhs, self._sol)
            Y[:, a] = self._sol.array_r

    def view(self, pc: PETSc.PC, viewer: PETSc.Viewer) -> None:
        """One line for ``-ksp_view``."""
        viewer.printfASCII(
            f"Kronecker S (x) T: n_x = {getattr(self, 'num_nodes', 0)}, "
            f"fit residual {getattr(self, 'fit_residual', float('nan')):.3e}\n"
        )

    def _destroy(self) -> None:
        for obj in (self._ksp, self._S):
            if obj is not None:
                obj.destroy()
        self._ksp = self._S = None

    def destroy(self, pc: PETSc.PC) -> None:
        """Free the factorisation of :math:`S`."""
        self._destroy()
