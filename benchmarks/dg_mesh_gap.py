"""circle_updown DG, one level in one process: our gmsh mesh against netgen's, after a warm-up.

``dolfinx-st solve --case circle_updown`` meshes the box with gmsh (edges of about h), while
``benchmarks/dg_circle_updown.py`` loads netgen's ``maxh = 0.5`` mesh refined i times, which
has fewer cells at the same nominal h (issue 22: the CLI's level wall against the
benchmark's). This runs the level on both meshes, with phi_h by interpolation (the CLI's
default) and by projection (the benchmark's), alternately ``--repeat`` times, after one
untimed warm-up level (numba's set-up, the JIT caches), and prints cells, unknowns per slab,
e_T, the level wall and the CPU seconds of each. The netgen meshes come from
``ngsxfem_dg.py --export-mesh DIR`` (``dg_circle_updown.py`` writes them to its
``--mesh-dir``)::

    OMP_NUM_THREADS=1 python benchmarks/dg_mesh_gap.py --k 2 --level 4 --mesh-dir build/ngs-meshes
"""

from __future__ import annotations

import argparse
import resource
import time
import warnings
from pathlib import Path

from dg_circle_updown import load_mesh
from ngs_venv import DEFAULT_MESH_DIR, ensure_meshes


def _cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    """Warm up, then the level on each mesh and phi_h, alternately."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--level", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--mesh-dir", default=DEFAULT_MESH_DIR)
    args = parser.parse_args()
    from mpi4py import MPI

    from dolfinx_st.app.solve import convection_diffusion_study

    warnings.simplefilter("ignore", UserWarning)
    comm = MPI.COMM_WORLD
    ensure_meshes("circle_updown", args.mesh_dir, [args.level], comm=comm)
    path = Path(args.mesh_dir) / f"circle_updown_level{args.level}.npz"

    def netgen(c, level):
        return load_mesh(c, path)

    common = {"comm": comm, "gamma": 0.05, "distance_limiter": 0.5, "progress": False}
    convection_diffusion_study("circle_updown", args.k, [0], **common)  # warm-up
    variants = [
        ("gmsh mesh, phi_h interpolation (the CLI)", None, "interpolation"),
        ("netgen mesh, phi_h projection (the benchmark)", netgen, "projection"),
        ("netgen mesh, phi_h interpolation", netgen, "interpolation"),
    ]
    print(f"circle_updown k = {args.k}, level {args.level}; CPU = user + system seconds")
    for _ in range(args.repeat):
        for name, factory, levelset in variants:
            cpu = _cpu()
            start = time.perf_counter()
            info = convection_diffusion_study(
                "circle_updown",
                args.k,
                [args.level],
                mesh_factory=factory,
                levelset_approximation=levelset,
                **common,
            )
            wall, cpu = time.perf_counter() - start, _cpu() - cpu
            r = info["levels"][0]
            if comm.rank == 0:
                print(
                    f"{name:46s} cells {r['n_cells']:6d} unknowns/slab {r['ndofs']:6d}"
                    f" e_T {r['e_T']:.4e} level wall {r['wall']:6.2f} ({wall:6.2f}) cpu {cpu:6.2f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
