"""How the direct solver of the space-time DG slab systems scales from 1 to 2 ranks.

Runs circle_updown (ngsxfem's meshes, the settings of ``dg_circle_updown.py``) at one ``k``
and level, keeps a copy of every slab's matrix and right-hand side, then factorises and
solves all of them with the solver's default (MUMPS LU, QAMD, no scaling), MUMPS under
other fill-reducing orderings, and SuperLU_dist, best of ``--repeat`` rounds, the solvers
taken in turn within a round. It does this serially and under ``mpiexec -n 2`` (one run of
this script launches both) and prints per solver the seconds for all slabs on 1 and 2
ranks, the speed-up, and the largest relative residual.

Beside it, the serial run's own stages say how far 2 ranks can go at all: with ``R`` the
seconds of everything but the solve, a run with solver times ``t_1`` (1 rank) and ``t_2``
(2 ranks) has a speed-up of at most ``(R + t_1) / (R / 2 + t_2)`` ("bound": everything
else perfectly parallel).

Example::

    python benchmarks/dg_slab_solvers.py --k 2 --level 4
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _ksp_timing import timed_solve  # noqa: E402
from dg_circle_updown import MESH_DIR, load_mesh  # noqa: E402
from ngs_venv import ensure_meshes  # noqa: E402

# variants of the solver's default options (MUMPS LU, QAMD in 2D, no scaling): ICNTL(7)
ORDERINGS = {"amd": 0, "amf": 2, "scotch": 3, "metis": 5}


def solver_options(default: dict) -> dict[str, dict]:
    """The solvers to time: the DG solver's default, other orderings, SuperLU_dist."""
    solvers = {"default (qamd)": dict(default)}
    for name, icntl in ORDERINGS.items():
        solvers[f"mumps {name}"] = {**default, "mat_mumps_icntl_7": icntl}
    solvers["mumps metis, scaled"] = {
        k: v for k, v in solvers["mumps metis"].items() if k != "mat_mumps_icntl_8"
    }
    solvers["superlu_dist"] = {
        "ksp_type": "preonly",
        "pc_type": "lu",
        "pc_factor_mat_solver_type": "superlu_dist",
        "aij": True,
    }
    return solvers


def capture_systems(k: int, level: int, mesh_dir: str):
    """Copies of every slab's (A, b) of a circle_updown run, its study info, its options."""
    import warnings

    from mpi4py import MPI

    from dolfinx_st.app.solve import convection_diffusion_study
    from dolfinx_st.discretisation import assembly

    warnings.simplefilter("ignore", UserWarning)
    common = dict(
        comm=MPI.COMM_WORLD,
        gamma=0.05,
        distance_limiter=0.5,
        mesh_factory=lambda c, i: load_mesh(c, Path(mesh_dir) / f"circle_updown_level{i}.npz"),
        levelset_approximation="projection",
    )
    convection_diffusion_study("circle_updown", k, [0], **common)  # JIT caches
    systems = []
    options: dict = {}
    original = assembly.SpaceTimeLinearProblem.assemble

    def capturing(self):
        A, b = original(self)
        systems.append((A.copy(), b.copy()))
        options.update(self.petsc_options)
        return A, b

    assembly.SpaceTimeLinearProblem.assemble = capturing
    try:
        info = convection_diffusion_study("circle_updown", k, [level], **common)
    finally:
        assembly.SpaceTimeLinearProblem.assemble = original
    return systems, info, options


def time_solvers(systems, solvers: dict[str, dict], repeat: int) -> dict[str, dict[str, float]]:
    """Best seconds for all slab systems per solver, and the largest relative residual."""
    from mpi4py import MPI
    from petsc4py import PETSc

    comm = MPI.COMM_WORLD
    converted = {}
    best = {name: float("inf") for name in solvers}
    residual = dict.fromkeys(solvers, 0.0)
    for round_ in range(repeat):
        for name, options in solvers.items():
            if options.get("aij") and name not in converted:
                converted[name] = [(A.copy().convert("aij"), b) for A, b in systems]
            prefix = f"slab_{round_}_{''.join(c for c in name if c.isalnum())}_"
            opts = PETSc.Options()
            for key, value in options.items():
                if key != "aij":
                    opts[prefix + key] = value
            seconds = 0.0
            for A, b in converted.get(name, systems):
                row = timed_solve(A, b, prefix, comm)
                seconds += row["solve_s"]
                residual[name] = max(residual[name], row["residual"])
            best[name] = min(best[name], seconds)
    return {name: {"seconds": best[name], "residual": residual[name]} for name in solvers}


def worker(args: argparse.Namespace) -> None:
    """Capture, time, and write the results (rank 0) to ``args.json``."""
    from mpi4py import MPI

    systems, info, options = capture_systems(args.k, args.level, args.mesh_dir)
    solvers = time_solvers(systems, solver_options(options), args.repeat)
    level = info["levels"][-1]
    if MPI.COMM_WORLD.rank == 0:
        result = {
            "solvers": solvers,
            "num_slabs": len(systems),
            "unknowns": int(systems[-1][0].getSize()[0]),
            "stages": level["seconds"],
        }
        with open(args.json, "w") as f:
            json.dump(result, f)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--level", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--mesh-dir", default=MESH_DIR)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    ensure_meshes("circle_updown", args.mesh_dir, [0, args.level])  # the workers load them
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    mpiexec = Path(sys.executable).parent / "mpiexec"
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for ranks in (1, 2):
            out = os.path.join(tmp, f"r{ranks}.json")
            cmd = [sys.executable, __file__, "--worker", "--json", out]
            cmd += ["--k", str(args.k), "--level", str(args.level), "--repeat", str(args.repeat)]
            cmd += ["--mesh-dir", args.mesh_dir]
            if ranks > 1:
                cmd = [str(mpiexec) if mpiexec.exists() else "mpiexec", "-n", str(ranks), *cmd]
            run = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if run.returncode != 0:
                sys.exit(f"{' '.join(cmd)} failed:\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}")
            results[ranks] = json.load(open(out))
    serial = results[1]
    stages = serial["stages"]
    rest = sum(stages.values()) - stages["solve"]
    print(
        f"circle_updown k = {args.k}, level {args.level}: {serial['num_slabs']} slab systems "
        f"(the last: {serial['unknowns']} unknowns), best of {args.repeat}"
    )
    print(
        f"serial stages: solve {stages['solve']:.2f} s, everything else {rest:.2f} s "
        f"({100 * stages['solve'] / (rest + stages['solve']):.0f} % solve)"
    )
    header = ("1 rank s", 10), ("2 ranks s", 11), ("speed-up", 10), ("bound", 8), ("residual", 10)
    print(f"{'solver':<24}" + "".join(f"{name:>{width}}" for name, width in header))
    for name in serial["solvers"]:
        one, two = (results[r]["solvers"][name] for r in (1, 2))
        speedup = one["seconds"] / two["seconds"]
        bound = (rest + one["seconds"]) / (rest / 2.0 + two["seconds"])
        residual = max(one["residual"], two["residual"])
        print(
            f"{name:<24}{one['seconds']:>10.3f}{two['seconds']:>11.3f}{speedup:>10.2f}"
            f"{bound:>8.2f}{residual:>10.1e}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({str(r): v for r, v in results.items()}, f, indent=1)


if __name__ == "__main__":
    main()
