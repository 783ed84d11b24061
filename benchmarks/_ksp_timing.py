"""One timed PETSc KSP solve of a slab system, shared by the slab-solver benchmarks."""

from __future__ import annotations

import time
from typing import Any


def timed_solve(A: Any, b: Any, prefix: str, comm: Any) -> dict[str, float | int]:
    """Solve ``A x = b`` with a KSP made from the options under ``prefix`` (collective).

    Returns:
        ``iterations``, ``setup_s`` and ``solve_s`` (set-up included; both the maximum over
        the ranks), the relative residual ``residual`` and the KSP's converged ``reason``.
    """
    from mpi4py import MPI
    from petsc4py import PETSc

    comm.Barrier()
    tic = time.perf_counter()
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    ksp.setFromOptions()
    ksp.setOperators(A)
    ksp.setUp()
    comm.Barrier()
    setup = time.perf_counter() - tic
    x = A.createVecRight()
    ksp.solve(b, x)
    comm.Barrier()
    total = time.perf_counter() - tic
    r = b.duplicate()
    A.mult(x, r)
    r.axpy(-1.0, b)
    row = {
        "iterations": ksp.getIterationNumber(),
        "setup_s": comm.allreduce(setup, op=MPI.MAX),
        "solve_s": comm.allreduce(total, op=MPI.MAX),
        "residual": r.norm() / b.norm(),
        "reason": ksp.getConvergedReason(),
    }
    for obj in (ksp, x, r):
        obj.destroy()
    return row
