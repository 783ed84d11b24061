"""Per-rank stage seconds of the space-time DG solver: is a parallel run balanced?

The study reports each stage as its maximum over the ranks; this prints every rank's own
sum over the slabs beside its owned cut cells and active cells (summed over the slabs),
for circle_updown on ngsxfem's meshes (``benchmarks/dg_circle_updown.py``'s ``--mesh-dir``).

Example::

    mpiexec -n 2 python benchmarks/dg_per_rank.py --k 2 --level 4
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from mpi4py import MPI

from dg_circle_updown import MESH_DIR, load_mesh
from ngs_venv import ensure_meshes

from dolfinx_st.app.solve import convection_diffusion_study
from dolfinx_st.discretisation import convection_diffusion
from dolfinx_st.integration.forms import Part

CUT = Part.CUT  # the cut part of a measure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--level", type=int, default=4)
    parser.add_argument("--mesh-dir", default=MESH_DIR)
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    comm = MPI.COMM_WORLD
    ensure_meshes("circle_updown", args.mesh_dir, [0, args.level], comm=comm)
    sums: dict[str, float] = {}
    step = convection_diffusion.SpaceTimeConvectionDiffusion.step

    def counted(self, slab):
        result = step(self, slab)
        for key, value in result.seconds.items():
            sums[key] = sums.get(key, 0.0) + value
        sums["cut cells"] = sums.get("cut cells", 0) + int(self.space.cells_of("Q", CUT).size)
        sums["active cells"] = sums.get("active cells", 0) + int(self.space.active_cells().size)
        return result

    convection_diffusion.SpaceTimeConvectionDiffusion.step = counted
    common = dict(
        comm=comm,
        gamma=0.05,
        distance_limiter=0.5,
        mesh_factory=lambda c, i: load_mesh(c, Path(args.mesh_dir) / f"circle_updown_level{i}.npz"),
        levelset_approximation="projection",
    )
    convection_diffusion_study("circle_updown", args.k, [0], **common)  # JIT caches
    sums.clear()
    info = convection_diffusion_study("circle_updown", args.k, [args.level], **common)
    rows = comm.gather(sums)
    if comm.rank == 0:
        print(f"circle_updown k = {args.k}, level {args.level}, {comm.size} rank(s)")
        for key in rows[0]:
            values = [r[key] for r in rows]
            print(
                f"{key:14s}",
                "  ".join(f"{v:9.3f}" if isinstance(v, float) else f"{v:9d}" for v in values),
            )
        print("partition:", info["levels"][-1]["imbalance"])


if __name__ == "__main__":
    main()
