"""Direct-solver benchmark on one slab system of the L² projection.

Builds the projection system of one slab (kite or sphere3d, FE blending), then factorises
and solves it ``--repeat`` times with MUMPS Cholesky under each fill-reducing ordering and
prints milliseconds per solve (best of the repeats), the relative residual, and the growth
of the peak resident memory over the repeats (MB per factorisation). Run it serially and
under ``mpiexec -n 2`` to compare.

Examples::

    python benchmarks/solvers.py --case kite --k 2 --level 4
    mpiexec -n 2 python benchmarks/solvers.py --case kite --k 2 --level 4

The defaults of :class:`dolfinx_st.SpaceTimeL2Projection` (``mumps_ordering="auto"``: QAMD
in 2D, METIS in 3D) come from this benchmark.
"""

import argparse
import resource
import time

from mpi4py import MPI
from petsc4py import PETSc

import numpy as np

import dolfinx_st.discretisation.projection as projection_module
from dolfinx_st import load_case
from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.geometry.blending import FEBlending
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import time_slabs

ORDERINGS = {"amd": 0, "amf": 2, "scotch": 3, "pord": 4, "metis": 5, "qamd": 6}


def slab_system(case_name: str, k: int, level: int, slab_index: int, comm: MPI.Comm):
    """The projection matrix and right-hand side of one slab (copies)."""
    captured = {}

    class CapturingKSP(PETSc.KSP):
        def solve(self, b, x):
            captured["A"] = self.getOperators()[0].duplicate(copy=True)
            captured["b"] = b.copy()
            return super().solve(b, x)

    class PETScProxy:
        KSP = CapturingKSP

        def __getattr__(self, name):
            return getattr(PETSc, name)

    case = load_case(case_name)
    mesh = create_box_mesh(comm, *case.box, case.mesh_size(level))
    mapping = SpaceTimeMapping(mesh, k, k, blending=FEBlending())
    projection = projection_module.SpaceTimeL2Projection(mapping, k, k)
    slabs = list(time_slabs(case.t_end, case.num_slabs(level), k))
    mapping.update(case.levelset, slabs[min(slab_index, len(slabs) - 1)])
    original = projection_module.PETSc
    projection_module.PETSc = PETScProxy()
    try:
        projection.solve(case.solution)
    finally:
        projection_module.PETSc = original
    return captured["A"], captured["b"], mesh


def time_solves(matrix, rhs, ordering: int, repeat: int) -> tuple[float, float, float]:
    """Best seconds per factorise+solve, relative residual, MB of peak-memory growth each."""
    comm = matrix.getComm().tompi4py()
    best = np.inf
    peak_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    for _ in range(repeat):
        comm.Barrier()
        tic = time.perf_counter()
        ksp = PETSc.KSP().create(comm)
        ksp.setOperators(matrix)
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("cholesky")
        pc.setFactorSolverType("mumps")
        pc.setFactorSetUpSolverType()
        pc.getFactorMatrix().setMumpsIcntl(7, ordering)
        x = matrix.createVecRight()
        ksp.solve(rhs, x)
        comm.Barrier()
        best = min(best, time.perf_counter() - tic)
        ksp.destroy()
    residual = rhs.copy()
    matrix.mult(x, residual)
    residual.axpy(-1.0, rhs)
    relative = residual.norm() / rhs.norm()
    peak_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    growth = comm.allreduce((peak_after - peak_before) / repeat, op=MPI.MAX)
    return best, relative, growth


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--case", default="kite")
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--level", type=int, default=4)
    parser.add_argument("--slab", type=int, default=0, help="index of the slab")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--orderings", nargs="+", choices=list(ORDERINGS), default=list(ORDERINGS))
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    tic = time.perf_counter()
    matrix, rhs, _mesh = slab_system(args.case, args.k, args.level, args.slab, comm)
    build = time.perf_counter() - tic
    size = matrix.getSize()[0]
    peak = comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, op=MPI.MAX)
    if comm.rank == 0:
        print(
            f"{args.case} k={args.k} level {args.level}: {size} unknowns, {comm.size} rank(s); "
            f"mesh + mapping + one projection solve {build:.1f} s, peak {peak:.0f} MB/rank"
        )
        print(f"  {'ordering':<10}{'ms/solve':>10}{'residual':>11}{'MB/solve':>10}")
    for name in args.orderings:
        code = ORDERINGS[name]
        seconds, residual, growth = time_solves(matrix, rhs, code, args.repeat)
        if comm.rank == 0:
            print(f"  {name:<10}{1e3 * seconds:>10.1f}{residual:>11.1e}{growth:>10.1f}")


if __name__ == "__main__":
    main()
