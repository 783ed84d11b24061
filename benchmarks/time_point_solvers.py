"""The DG slab solve on captured slabs: MUMPS LU against GMRES + time-point Gauss–Seidel with
MUMPS LU or GAMG at the time points (``time_point_options``), side by side in one run.

The script runs the study once (``convection_diffusion_study``, ``mpiexec -n R``) up to the
slabs asked for, writes their (A, b) as PETSc binaries to ``build/captured-slabs/``, then
solves them with each solver in a process of its own (so that each peak memory is that
solver's), on the same ranks, and prints per slab the unknowns, the Krylov iterations, the
seconds of the set-up (factorisations / AMG hierarchies) and of the whole solve, the
relative residual and the peak resident memory per rank (loading included).

Example (the README's "Slab solvers", sphere3d k = 2 level 3, 2 ranks)::

    python benchmarks/time_point_solvers.py --case sphere3d --k 2 --level 3 --slabs 0 2 --ranks 2
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _ksp_timing import timed_solve  # noqa: E402

SOLVERS = ("direct", "lu", "amg")


def capture(args: argparse.Namespace) -> None:
    """Run the study and write the slabs ``args.slabs`` to ``args.out``; stop after the last."""
    import warnings

    from mpi4py import MPI
    from petsc4py import PETSc

    from dolfinx_st.app.solve import convection_diffusion_study
    from dolfinx_st.discretisation import assembly

    warnings.simplefilter("ignore", UserWarning)
    original = assembly.SpaceTimeLinearProblem.assemble
    count = [0]

    class Captured(BaseException):  # not an Exception: the study records those per level
        pass

    def capturing(self):
        A, b = original(self)
        n = count[0]
        count[0] += 1
        if n in args.slabs:
            viewer = PETSc.Viewer().createBinary(f"{args.out}/slab{n}.bin", "w", comm=A.getComm())
            A.view(viewer)
            b.view(viewer)
            viewer.destroy()
        if n >= max(args.slabs):
            raise Captured
        return A, b

    assembly.SpaceTimeLinearProblem.assemble = capturing
    try:
        convection_diffusion_study(args.case, args.k, [args.level], comm=MPI.COMM_WORLD)
    except Captured:
        pass
    finally:
        assembly.SpaceTimeLinearProblem.assemble = original


def solve(args: argparse.Namespace) -> None:
    """Solve the captured slabs with ``args.solver``; rank 0 writes one JSON line per slab."""
    from mpi4py import MPI
    from petsc4py import PETSc

    from dolfinx_st.app.cases import load_case
    from dolfinx_st.discretisation.solvers import direct_options, iterative_options

    comm = MPI.COMM_WORLD
    gdim = load_case(args.case).gdim
    if args.solver == "direct":
        options = direct_options(False, gdim)
    else:
        options = iterative_options(False, gdim=gdim, time_point_solver=args.solver)
    prefix = f"captured_{args.solver}_"
    database = PETSc.Options()
    for key, value in options.items():
        database[prefix + key] = value
    rows = []
    for n in args.slabs:
        viewer = PETSc.Viewer().createBinary(f"{args.out}/slab{n}.bin", "r", comm=comm)
        A = PETSc.Mat().create(comm)
        A.setType("baij")
        A.setBlockSize(args.k + 1)  # n_t = k_t + 1 with k_t = k, as the study
        A.load(viewer)
        b = PETSc.Vec().create(comm)
        b.load(viewer)
        viewer.destroy()
        rows.append({"slab": n, "unknowns": A.getSize()[0], **timed_solve(A, b, prefix, comm)})
        for obj in (A, b):
            obj.destroy()
    peak = comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, op=MPI.MAX)
    if comm.rank == 0:
        for row in rows:
            print(json.dumps({"solver": args.solver, **row, "peak_rss_mb": peak}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--case", default="sphere3d")
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--level", type=int, default=3)
    parser.add_argument("--slabs", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--ranks", type=int, default=2)
    parser.add_argument("--out", default=str(ROOT / "build" / "captured-slabs"))
    parser.add_argument("--stage", choices=("capture", "solve"), help=argparse.SUPPRESS)
    parser.add_argument("--solver", choices=SOLVERS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.stage == "capture":
        return capture(args)
    if args.stage == "solve":
        return solve(args)
    os.makedirs(args.out, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    mpi = ["mpiexec", "-n", str(args.ranks), sys.executable, __file__, *sys.argv[1:]]
    subprocess.run([*mpi, "--stage", "capture"], check=True, env=env)
    rows = []
    for solver in SOLVERS:
        out = subprocess.run(
            [*mpi, "--stage", "solve", "--solver", solver],
            check=True,
            env=env,
            capture_output=True,
            text=True,
        ).stdout
        rows += [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    print(f"{args.case} k = {args.k} level {args.level}, {args.ranks} rank(s)")
    print("solver  slab  unknowns  its   setup s  solve s  residual  peak MB/rank")
    for row in rows:
        print(
            f"{row['solver']:7s} {row['slab']:4d} {row['unknowns']:9d} {row['iterations']:4d}"
            f" {row['setup_s']:8.2f} {row['solve_s']:8.2f} {row['residual']:9.1e}"
            f" {row['peak_rss_mb']:10.0f}"
        )


if __name__ == "__main__":
    main()
