r"""Slab preconditioning at the Gauss points in time: block Gauss–Seidel over the time points.

A slab matrix of :math:`V_h^n = P^{k_s} \otimes P^{k_t}` (rows and columns numbered
node-major, ``i * n_t + a``, :math:`n_t = k_t + 1`) has one block
:math:`A_{ij} \in \mathbb{R}^{n_t \times n_t}` per pair of spatial dofs. Every term of the DG
slab form that is integrated in time against :math:`\psi_a\psi_b` (diffusion, convection,
the ghost penalty, the mass of the deformed domain, on the domain :math:`\Omega(t)` as it is
*at each time*) is, by the :math:`n_t`-point Gauss–Legendre rule :math:`(\tau_q, \omega_q)`,

.. math::
    \sum_q \omega_q\, c_{ij}(t_q)\, \psi_a(\tau_q)\psi_b(\tau_q)
    = \bigl(\Psi\, \operatorname{diag}_q(\omega_q c_{ij}(t_q))\, \Psi^{\mathsf T}\bigr)_{ab},
    \qquad \Psi_{aq} = \psi_a(\tau_q),

so in the time-point basis :math:`\hat A_{ij} = \Psi^{-1} A_{ij} \Psi^{-\mathsf T}` these
terms are diagonal: :math:`\hat A^{qq}` is the spatial operator at the time :math:`t_q`, with
the domain and the active part of the swept band at :math:`t_q`. What couples the time points
is the time derivative with the upwind jump at :math:`t_{n-1}` (mostly *below* the diagonal,
:math:`q > r`: DG in time is upwind) and the cut cells' time rules with more points. The
preconditioner is the block lower triangle of :math:`\hat A` (block Gauss–Seidel over the time
points),

.. math::
    P = (I \otimes \Psi)\,(\hat D + \hat L)\,(I \otimes \Psi^{\mathsf T}), \qquad
    P^{-1} x: \quad \hat x_i = \Psi^{-1} x_i,\quad
    \hat A^{qq} \hat y_q = \hat x_q - \sum_{r < q} \hat A^{qr} \hat y_r,\quad
    y_i = \Psi^{-\mathsf T} \hat y_i,

with one solver of each spatial :math:`\hat A^{qq}` (:math:`n_x = n / n_t` unknowns) and
:math:`n_t` solves per application: a sparse factorisation (MUMPS LU) in 2D, one GAMG
V-cycle in 3D, where the factorisations cost most of the solve
(:func:`~dolfinx_st.discretisation.solvers.time_point_options`). Unlike the nearest Kronecker
product :math:`S \otimes T` (one :math:`T` for all nodes) it follows a domain that sweeps
cells within a slab: GMRES (to 1e-12) took 32–45 iterations on circle_updown's first slab
(speed 2, 2 cells per slab) at levels 2–5, against 300–420 with :math:`S \otimes T` at
levels 2–4; 22–29 on kite k = 3 levels 1–3 and 15–16 on sphere3d k = 2 levels 1–2 with LU at
the time points, 68–96 at sphere3d levels 2–3 with GAMG (``benchmarks/slab_solvers.py``, the
README's "Slab solvers").
"""

from __future__ import annotations

from typing import Any

from mpi4py import MPI
from petsc4py import PETSc

import numpy as np
import numpy.typing as npt

from dolfinx_st.integration.time_factorisation import time_basis

__all__ = [
    "TIME_POINT_SOLVERS",
    "TimePointGaussSeidel",
    "owned_blocks",
    "resolve_time_point_solver",
    "time_point_basis",
    "time_point_options",
]


def owned_blocks(
    A: PETSc.Mat, nt: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    r"""This rank's :math:`n_t \times n_t` blocks :math:`A_{ij}` of a node-major matrix.

    Args:
        A: The slab matrix (AIJ, BAIJ or SBAIJ; SBAIJ is expanded to both triangles).
        nt: Block size :math:`n_t`.

    Returns:
        ``(rows, columns, blocks)``: owned node rows :math:`i` and global node columns
        :math:`j`, sorted by row then column, shapes ``(num_blocks,)``, and the blocks,
        shape ``(num_blocks, n_t, n_t)`` (``blocks[k, a, b] = A[i * n_t + a, j * n_t + b]``).
    """
    source = A
    if A.getType().endswith("sbaij"):  # rows hold the upper triangle only: take the full matrix
        source = A.convert("aij", PETSc.Mat())
    indptr, indices, data = source.getValuesCSR()
    rstart, _ = source.getOwnershipRange()
    num_nodes = source.getSize()[1] // nt
    if source is not A:
        source.destroy()
    found = _full_blocks(np.asarray(indptr), np.asarray(indices), np.asarray(data), nt)
    if found is not None:
        rows, columns, blocks = found
        return rows + rstart // nt, columns, blocks
    rows = np.repeat(np.arange(rstart, rstart + len(indptr) - 1, dtype=np.int64), np.diff(indptr))
    columns = np.asarray(indices, dtype=np.int64)
    key = (rows // nt) * num_nodes + columns // nt
    pairs, where = np.unique(key, return_inverse=True)
    blocks = np.zeros((pairs.size, nt, nt))
    np.add.at(blocks, (where, rows % nt, columns % nt), data)
    return pairs // num_nodes, pairs % num_nodes, blocks


def _full_blocks(
    indptr: npt.NDArray[np.integer], indices: npt.NDArray[np.integer], data: npt.NDArray, nt: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float64]] | None:
    """:func:`owned_blocks` of local CSR rows where every block is stored whole.

    The library's slab matrices store their blocks whole: then one pass and no sort give
    the blocks (node rows local); ``None`` where the pattern is not so.
    """
    lengths = np.diff(indptr).astype(np.int64)
    if lengths.size % nt or np.any(lengths % nt):
        return None
    per_node = lengths.reshape(-1, nt)
    if np.any(per_node != per_node[:, :1]):
        return None
    row_of = np.repeat(np.arange(lengths.size, dtype=np.int64), lengths)
    position = np.arange(indices.size, dtype=np.int64) - np.asarray(indptr, np.int64)[row_of]
    a = row_of % nt
    # row a of a node has the columns of its row 0; the columns of a block are j * nt + b
    same = indices == indices[np.arange(indices.size) - a * lengths[row_of]]
    if not (np.all(position % nt == indices % nt) and np.all(same)):
        return None
    counts = per_node[:, 0] // nt
    start = np.concatenate([[0], np.cumsum(counts)])
    block = start[row_of // nt] + position // nt
    blocks = np.zeros((int(start[-1]), nt, nt))
    blocks[block, a, position % nt] = data
    first = (a == 0) & (position % nt == 0)
    rows = np.repeat(np.arange(counts.size, dtype=np.int64), counts)
    return rows, np.asarray(indices[first], dtype=np.int64) // nt, blocks


def time_point_basis(nt: int) -> npt.NDArray[np.float64]:
    r""":math:`\Psi_{aq} = \psi_a(\tau_q)`: the time basis at the Gauss–Legendre points.

    Args:
        nt: :math:`n_t = k_t + 1`; :math:`\psi_a` is the library's Lagrange basis of
            :math:`P^{k_t}` (Gauss–Lobatto nodes), :math:`\tau_q \in (0, 1)` the
            :math:`n_t` Gauss points (reference time).

    Returns:
        :math:`\Psi`, shape ``(n_t, n_t)`` (invertible: the Gauss points are distinct).
    """
    points, _ = np.polynomial.legendre.leggauss(nt)
    values, _ = time_basis(nt - 1, (points + 1.0) / 2.0)
    return np.asarray(values, dtype=np.float64)


TIME_POINT_SOLVERS = ("auto", "lu", "amg")
r"""How :class:`~dolfinx_st.discretisation.time_points.TimePointGaussSeidel` solves its spatial
blocks: ``"lu"`` (MUMPS), ``"amg"`` (one GAMG V-cycle) or ``"auto"`` (AMG in 3D at
:math:`k_s \le 2`, LU otherwise: :func:`resolve_time_point_solver`)."""


def resolve_time_point_solver(solver: str, gdim: int, space_degree: int | None = None) -> str:
    r"""``"lu"`` or ``"amg"`` for a :data:`TIME_POINT_SOLVERS` key (``"auto"`` resolved).

    ``"auto"`` is ``"amg"`` in 3D at :math:`k_s \le 2` (or where ``space_degree`` is None) and
    ``"lu"`` otherwise: in 2D MUMPS factorises fast, and at :math:`k_s = 3` one GAMG V-cycle
    per time point costs GMRES 527 iterations on a captured sphere3d level-2 slab (71 912
    unknowns, 2 ranks: 60.0 s, 986 MiB per rank) against 22 with LU (14.2 s, 1 080 MiB;
    MUMPS on the whole slab 26.9 s, 2 214 MiB). At sphere3d k = 3 level 3 (489 876 unknowns
    per slab, 32 slabs, 2 ranks) LU at the time points takes 23–25 iterations per slab and
    9 963 MiB per rank at the peak (``dolfinx-st solve --case sphere3d --k 3 --levels 3``).

    Raises:
        ValueError: ``solver`` is not a key of :data:`TIME_POINT_SOLVERS`.
    """
    if solver not in TIME_POINT_SOLVERS:
        raise ValueError(f"time_point_solver must be one of {TIME_POINT_SOLVERS}, got {solver!r}")
    if solver != "auto":
        return solver
    return "amg" if gdim == 3 and (space_degree is None or space_degree <= 2) else "lu"


def time_point_options(solver: str, gdim: int, space_degree: int | None = None) -> dict[str, Any]:
    r"""The spatial solves :math:`\hat A^{qq}` of the DG slabs' time-point Gauss–Seidel.

    Options under the prefix ``time_point_`` of
    :class:`~dolfinx_st.discretisation.time_points.TimePointGaussSeidel`:

    - ``"lu"``: one MUMPS factorisation per time point, with the ordering and scaling of
      :func:`~dolfinx_st.discretisation.solvers.direct_options`. GMRES then takes 13–45
      iterations per slab (circle_updown k = 2 levels 2–5, sphere3d k = 2 levels 1–3).
    - ``"amg"``: one GAMG V-cycle per time point (plain aggregation, threshold 0.02,
      SOR-preconditioned Chebyshev smoothing), a fixed linear operator, so plain GMRES
      stays valid. Good for :math:`k_s = 2`; at :math:`k_s = 3` GMRES takes 527–728
      iterations per slab (sphere3d levels 1–3), against 19–25 with ``"lu"``. At
      :math:`k_s = 2` GMRES takes more iterations than with LU (68–96 over the slabs of
      sphere3d k = 2 levels 2 and 3 on 2 ranks, 237–364 at circle_updown level 5), but in
      3D the set-up is what costs. At sphere3d k = 2 level 3 (37 000 spatial unknowns per
      time point, 2 ranks) the LU preconditioner's set-up (the block transform and the
      three MUMPS factorisations) took 5.8–6.8 s of a 7.1–8.2 s slab solve; AMG took
      2.0–2.3 s of 4.5–4.6 s, and MUMPS on the whole slab 21–23 s
      (``benchmarks/time_point_solvers.py``). In 2D MUMPS factorises fast and LU stays.
    - ``"auto"``: ``"amg"`` in 3D at :math:`k_s \le 2`, ``"lu"`` otherwise
      (:func:`resolve_time_point_solver`).

    Args:
        solver: A key of :data:`TIME_POINT_SOLVERS`.
        gdim: Space dimension (2 or 3).
        space_degree: :math:`k_s` of the slab space (None: taken as at most 2).

    Returns:
        The options, keys with the prefix ``time_point_``.
    """
    solver = resolve_time_point_solver(solver, gdim, space_degree)
    from dolfinx_st.discretisation.solvers import direct_options  # solvers imports this module

    if solver == "amg":
        options = {
            "ksp_type": "preonly",
            "pc_type": "gamg",
            "pc_gamg_threshold": 0.02,
            # plain aggregation, no aggressive first level: sparser coarse operators, the
            # same iterations, 10-15 % less per slab at sphere3d level 3 (session 12)
            "pc_gamg_agg_nsmooths": 0,
            "pc_gamg_aggressive_coarsening": 0,
            "mg_levels_ksp_type": "chebyshev",
            "mg_levels_pc_type": "sor",
        }
    else:
        # the direct preset's ordering, no scaling (half the setup of MUMPS's defaults on
        # circle_updown level 4)
        options = {
            key: value
            for key, value in direct_options(False, gdim).items()
            if key.startswith("mat_mumps")
        }
    return {f"time_point_{key}": value for key, value in options.items()}


def _spatial_matrix(
    comm: MPI.Comm,
    indptr: npt.NDArray[np.int32],
    columns: npt.NDArray[np.int32],
    values: npt.NDArray[np.float64],
    sizes: tuple[int, int],
) -> PETSc.Mat:
    """An assembled AIJ matrix of this rank's node rows (CSR with global node columns)."""
    S = PETSc.Mat().createAIJ(
        size=(sizes, sizes), csr=(indptr, columns, np.ascontiguousarray(values)), comm=comm
    )
    S.assemble()
    return S


class TimePointGaussSeidel:
    r"""PETSc Python preconditioner: block Gauss–Seidel over the Gauss points in time.

    :math:`P^{-1}` of the module docstring. Used through ``petsc_options`` (``pc_type
    python``, ``pc_python_type
    dolfinx_st.discretisation.time_points.TimePointGaussSeidel``, see
    :func:`~dolfinx_st.discretisation.solvers.iterative_options`); the block size
    :math:`n_t` is the matrix's. Each :math:`\hat A^{qq}` is solved by a KSP under the
    options prefix of the PC plus ``time_point_`` (default: ``preonly`` with MUMPS LU;
    :func:`~dolfinx_st.discretisation.solvers.iterative_options` puts
    :func:`~dolfinx_st.discretisation.solvers.time_point_options` there: the direct
    preset's MUMPS settings in 2D, GAMG in 3D). Attributes
    after ``setUp``:
    ``num_nodes`` (:math:`n_x`, all ranks) and ``upper_residual`` (the relative Frobenius
    norm of the upper triangle :math:`\hat U` that :math:`P` leaves out,
    :math:`\|\hat U\| / \|\hat A\|`, all ranks).
    """

    def __init__(self) -> None:
        """Empty: PETSc calls :meth:`setUp` with the operator."""
        self._ksps: list[PETSc.KSP] = []
        self._mats: dict[tuple[int, int], PETSc.Mat] = {}
        self._vecs: list[PETSc.Vec] = []

    def setUp(self, pc: PETSc.PC) -> None:
        r"""Transform the blocks to the time points; set up the :math:`\hat A^{qq}` solvers."""
        A, _ = pc.getOperators()
        comm = A.getComm().tompi4py()
        nt = max(int(A.getBlockSize()), 1)
        rows, columns, blocks = owned_blocks(A, nt)
        psi_inverse = np.linalg.inv(time_point_basis(nt))
        hat = np.einsum("ab,kbc,dc->kad", psi_inverse, blocks, psi_inverse)
        upper = float(np.sum(np.triu(hat, 1) ** 2))
        total = float(np.sum(hat**2))
        upper, total = comm.allreduce(upper, op=MPI.SUM), comm.allreduce(total, op=MPI.SUM)
        self.upper_residual = float(np.sqrt(upper / max(total, np.finfo(float).tiny)))
        rstart, rend = A.getOwnershipRange()
        n_local = (rend - rstart) // nt
        self.num_nodes = A.getSize()[0] // nt
        counts = np.bincount(rows - rstart // nt, minlength=n_local)
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(PETSc.IntType)
        cols = columns.astype(PETSc.IntType)
        self._destroy()
        sizes = (n_local, self.num_nodes)
        self._mats = {
            (q, r): _spatial_matrix(comm, indptr, cols, hat[:, q, r], sizes)
            for q in range(nt)
            for r in range(q + 1)
        }
        prefix = (pc.getOptionsPrefix() or "") + "time_point_"
        for q in range(nt):
            ksp = PETSc.KSP().create(comm)
            ksp.setOptionsPrefix(prefix)
            ksp.setType("preonly")
            factor = ksp.getPC()
            factor.setType("lu")
            factor.setFactorSolverType("mumps")
            ksp.setFromOptions()
            ksp.setOperators(self._mats[q, q])
            ksp.setUp()
            self._ksps.append(ksp)
        self._nt, self._psi_inverse = nt, psi_inverse
        self._vecs = [self._mats[0, 0].createVecRight() for _ in range(nt + 2)]

    def apply(self, pc: PETSc.PC, x: PETSc.Vec, y: PETSc.Vec) -> None:
        r""":math:`y = P^{-1} x`: forward substitution over the time points (collective)."""
        nt = self._nt
        rhs, scratch, solutions = self._vecs[nt], self._vecs[nt + 1], self._vecs[:nt]
        X = x.array_r.reshape(-1, nt) @ self._psi_inverse.T
        Y = np.empty_like(X)
        for q in range(nt):
            rhs.array[:] = X[:, q]
            for r in range(q):
                self._mats[q, r].mult(solutions[r], scratch)
                rhs.axpy(-1.0, scratch)
            self._ksps[q].solve(rhs, solutions[q])
            Y[:, q] = solutions[q].array_r
        y.array[:] = (Y @ self._psi_inverse).ravel()

    def view(self, pc: PETSc.PC, viewer: PETSc.Viewer) -> None:
        """One line for ``-ksp_view``."""
        viewer.printfASCII(
            f"time-point block Gauss-Seidel: n_x = {getattr(self, 'num_nodes', 0)}, "
            f"upper part left out {getattr(self, 'upper_residual', float('nan')):.3e}\n"
        )

    def _destroy(self) -> None:
        for obj in [*self._ksps, *self._mats.values(), *self._vecs]:
            obj.destroy()
        self._ksps, self._mats, self._vecs = [], {}, []

    def destroy(self, pc: PETSc.PC) -> None:
        """Free the spatial solvers (factorisations or AMG hierarchies) and matrices."""
        self._destroy()
