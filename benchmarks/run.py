"""Benchmark entry point: seconds per stage, distance solves per second, dofs, memory peak.

Examples::

    python benchmarks/run.py --study project --case kite --k 2 --levels 3 4
    python benchmarks/run.py --study geometry --case kite --k 4 --levels 4 --ranks 1 2
    python benchmarks/run.py --study pullback --case kite --k 4 --levels 0 1 2

``--study pullback`` counts the ghost-penalty pull-back points per level (all slabs, the
penalty's k + 1 Gauss times): failed (affine pull-back used), recovered by the continuation,
folded (Newton converged on a folded sheet), and the seconds in ``patch_penalty_matrices``.

With several ``--ranks`` each configuration runs under ``mpiexec -n R`` (a subprocess that
writes JSON) and the figures are printed side by side with the speed-up.
"""

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def _pullback(args: argparse.Namespace) -> None:
    import time

    from mpi4py import MPI

    import numpy as np

    from dolfinx_st import load_case
    from dolfinx_st.app.levels import make_blending
    from dolfinx_st.app.meshes import create_box_mesh
    from dolfinx_st.discretisation.ghost_penalty import band_facets
    from dolfinx_st.discretisation.patch_matrices import compute_patch_matrices
    from dolfinx_st.geometry.mapping import SpaceTimeMapping
    from dolfinx_st.geometry.slab import time_slabs

    comm = MPI.COMM_WORLD
    case = load_case(args.case)
    k = args.k
    g = 0.5 * (np.polynomial.legendre.leggauss(k + 1)[0] + 1.0)
    for level in args.levels:
        mesh = create_box_mesh(comm, *case.box, case.mesh_size(level))
        mapping = SpaceTimeMapping(mesh, k, k, blending=make_blending(args.blending, args.wb, 4))
        counts = np.zeros(3, dtype=np.int64)
        worst = seconds = 0.0
        for slab in time_slabs(case.t_end, case.num_slabs(level), k):
            mapping.update(case.levelset, slab)
            band = mapping.cut_cells | mapping.inside_cells
            _, pairs = band_facets(mesh, mapping.cut_cells, band)
            deformation = np.stack(
                [d.x.array.reshape(-1, mesh.geometry.dim) for d in mapping.deformation]
            )
            basis = slab.basis(g)
            for q in range(g.size):
                tic = time.perf_counter()
                _, report = compute_patch_matrices(
                    mapping.space.element,
                    mapping.space,
                    pairs,
                    deformation_values=np.einsum("t,tdg->dg", basis[:, q], deformation),
                    penalty_degree=args.penalty_degree,
                )
                seconds += time.perf_counter() - tic
                counts += (report.failed_points, report.recovered_points, report.folded_points)
                worst = max(worst, report.max_residual_over_h)
        if comm.rank == 0:
            print(
                f"{args.case} k={k} {args.blending} level {level}: failed {counts[0]} "
                f"recovered {counts[1]} folded {counts[2]} max residual/h {worst:.2e} "
                f"seconds {seconds:.1f}",
                flush=True,
            )


def _run_here(args: argparse.Namespace, out: Path) -> None:
    from mpi4py import MPI

    from dolfinx_st import load_case
    from dolfinx_st.app.levels import make_blending
    from dolfinx_st.app.studies import geometry_study, projection_study

    comm = MPI.COMM_WORLD
    case = load_case(args.case)
    blending = make_blending(args.blending, args.wb, 4)
    if args.study == "geometry":
        info = geometry_study(case, args.k, args.levels, comm=comm, blending=blending)
    else:
        info = projection_study(
            case,
            args.k,
            args.levels,
            comm=comm,
            blending=blending,
            solver=args.solver,
            error_degree=args.error_degree,
            penalty_degree=args.penalty_degree,
        )
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    info["memory_peak_mb_per_rank"] = comm.allreduce(peak_mb, op=MPI.MAX)
    if comm.rank == 0:
        out.write_text(json.dumps(info))


def _print(results: dict[int, dict]) -> None:
    ranks = sorted(results)
    first = results[ranks[0]]
    print(f"{first['case']} {first.get('blending')} k={first['k']}")
    for i, level in enumerate(first["levels"]):
        stages = list(level["seconds"])
        print(f" level {level['level']} (h={level['h']:.4g}, cells={level['n_cells']})")
        header = "   stage" + "".join(f"{f'{r} rank(s)':>14}" for r in ranks)
        print(header)
        for stage in stages:
            row = "".join(
                f"{results[r]['levels'][i]['seconds'].get(stage, 0.0):>14.3f}" for r in ranks
            )
            print(f"   {stage:<16}{row}")
        for key in (
            "distance_solves_per_second",
            "ndofs",
            "n_active_cells",
            "active_cell_slabs",
            "penalty_affine_points",
            "geometry_error",
            "err_Q",
        ):
            if key in level:
                row = "".join(f"{results[r]['levels'][i][key]:>14.4g}" for r in ranks)
                print(f"   {key:<16}{row}")
        for key in ("active_cell_slabs_per_rank", "cut_cell_slabs_per_rank"):
            if key in level:
                # partition balance: max over mean of the per-rank counts (1 = balanced)
                row = "".join(
                    f"{max(c) / (sum(c) / len(c)) if sum(c) else 1.0:>14.3f}"
                    for c in (results[r]["levels"][i][key] for r in ranks)
                )
                print(f"   {key.replace('_slabs_per_rank', ' max/mean'):<16}{row}")
        if "active_cell_slabs" in level:
            # cost per active cell and slab: flat over levels means linear in the band
            per_cell = [
                1e6 * results[r]["levels"][i]["seconds"]["total"] / level["active_cell_slabs"]
                for r in ranks
            ]
            row = "".join(f"{value:>14.1f}" for value in per_cell)
            print(f"   {'us/active cell':<16}{row}")
        if len(ranks) > 1:
            base = results[ranks[0]]["levels"][i]["seconds"]["total"]
            speed = "".join(
                f"{base / results[r]['levels'][i]['seconds']['total']:>14.2f}" for r in ranks
            )
            print(f"   {'speed-up':<16}{speed}")
    mem = "".join(f"{results[r]['memory_peak_mb_per_rank']:>14.0f}" for r in ranks)
    print(f"   {'peak MB/rank':<16}{mem}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--study", choices=["geometry", "project", "pullback"], default="project")
    parser.add_argument("--case", default="kite")
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--levels", type=int, nargs="+", default=[3])
    parser.add_argument("--blending", choices=["fe", "smooth"], default="fe")
    parser.add_argument("--wb", type=float, default=0.1)
    parser.add_argument("--ranks", type=int, nargs="+", default=[1])
    parser.add_argument("--solver", choices=["mumps", "asm", "cg"], default="mumps")
    parser.add_argument("--error-degree", type=int, default=None)
    parser.add_argument("--penalty-degree", type=int, default=None)
    parser.add_argument("--child-output", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.study == "pullback":
        _pullback(args)
        return
    if args.child_output:
        _run_here(args, Path(args.child_output))
        return
    local = Path(sys.executable).parent / "mpiexec"
    mpiexec = str(local) if local.exists() else shutil.which("mpiexec")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in args.ranks:
            out = Path(tmp) / f"ranks{r}.json"
            cmd = [sys.executable, __file__, *sys.argv[1:], "--child-output", str(out)]
            if r > 1:
                cmd = [mpiexec, "-n", str(r), *cmd]
            env = {**os.environ, "OMP_NUM_THREADS": "1"}
            subprocess.run(cmd, check=True, env=env)
            results[r] = json.loads(out.read_text())
    _print(results)


if __name__ == "__main__":
    main()
