"""Slab-by-slab e(t_n) and the total mass of the space-time DG method on circle_updown.

Runs on ngsxfem's own meshes (``build/ngs-meshes/circle_updown_level{i}.npz`` by default, written by
``benchmarks/ngsxfem_dg.py --export-mesh``) or, with ``--gmsh``, on ours, with a chosen
geometry order q_s and number of slabs, to compare with ngsxfem's slab-end errors (its
``slab_end_errors`` in the JSON). This is how the k = 1 difference was traced to the
geometry order (README, "Speed and scaling").

Example::

    python benchmarks/dg_slab_errors.py --k 1 --level 3 --qs 2
"""

import argparse
import sys
from pathlib import Path

from mpi4py import MPI

import numpy as np

from dolfinx_st import FEBlending, SpaceTimeMapping, time_slabs
from dolfinx_st.app.cases import load_case
from dolfinx_st.app.solve import case_mesh
from dolfinx_st.discretisation.convection_diffusion import SpaceTimeConvectionDiffusion

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dg_circle_updown import load_mesh
from ngs_venv import DEFAULT_MESH_DIR, ensure_meshes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--k", type=int, default=1)
    parser.add_argument("--level", type=int, default=3)
    parser.add_argument("--qs", type=int, default=None, help="geometry order (default k)")
    parser.add_argument("--slabs", type=int, default=None, help="default 2^level")
    parser.add_argument("--mesh-dir", default=DEFAULT_MESH_DIR)
    parser.add_argument("--gmsh", action="store_true", help="our gmsh mesh instead")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    case = load_case("circle_updown")
    if args.gmsh:
        mesh = case_mesh(case, comm, args.level)
    else:
        ensure_meshes("circle_updown", args.mesh_dir, [args.level], comm=comm)
        mesh = load_mesh(comm, Path(args.mesh_dir) / f"circle_updown_level{args.level}.npz")
    q_s = args.qs or args.k
    mapping = SpaceTimeMapping(mesh, q_s, args.k, blending=FEBlending(), distance_limiter=0.5)
    solver = SpaceTimeConvectionDiffusion(mapping, case, args.k, args.k)
    n_slabs = args.slabs or 2**args.level
    for slab in time_slabs(case.t_end, n_slabs, args.k):
        result = solver.step(slab)
        if comm.rank == 0:
            print(
                f"t = {slab.t_end:.4f}  e = {np.sqrt(result.error_end_squared):.4e}  "
                f"mass = {result.mass_end: .6e}"
            )


if __name__ == "__main__":
    main()
