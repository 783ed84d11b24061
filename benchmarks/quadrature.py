"""Quadrature construction per cut cell and space-time mass assembly on the band, per k.

    python benchmarks/quadrature.py [--level 4] [--orders 1 2 3 4]

Kite case, FE blending, one slab in the middle of [0, T]: seconds to build the cut rule
(per cut cell), to map it through Theta_h, and to assemble the mass + ghost-penalty system
of the L2 projection (per band cell), with the number of points per cut cell.
"""

import argparse
import time

from mpi4py import MPI

import numpy as np

from dolfinx_st import SpaceTimeMapping, create_box_mesh, load_case, time_slabs
from dolfinx_st.discretisation.projection import SpaceTimeL2Projection
from dolfinx_st.integration.mapped_rules import map_rule
from dolfinx_st.integration.rules import cut_cell_rule


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--level", type=int, default=4)
    parser.add_argument("--orders", type=int, nargs="+", default=[1, 2, 3, 4])
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    case = load_case("kite")
    mesh = create_box_mesh(comm, *case.box, case.mesh_size(args.level))
    n_slabs = case.num_slabs(args.level)
    print(f"kite level {args.level}: {mesh.topology.index_map(2).size_global} cells")
    print(
        f"{'k':>2} {'cut cells':>9} {'pts/cell':>8} {'rule us/cell':>12} {'map us/cell':>11} "
        f"{'solve() s':>9} {'assembly s':>10} {'band cells':>10} {'ndofs':>7}"
    )
    for k in args.orders:
        mapping = SpaceTimeMapping(mesh, k, k)
        slab = list(time_slabs(case.t_end, n_slabs, k))[n_slabs // 2]
        mapping.update(case.levelset, slab)
        space = mapping.space
        owned = np.arange(space.num_owned_cells, dtype=np.int32)
        cut = owned[mapping.cut_cells[: space.num_owned_cells]]
        tic = time.perf_counter()
        rule = cut_cell_rule(mapping.levelset, cut, degree=2 * k + 2, time_points=2 * k + 2)
        t_rule = time.perf_counter() - tic
        deformation = np.stack([d.x.array.reshape(-1, space.gdim) for d in mapping.deformation])
        basis = slab.basis(rule.tau.ravel()).reshape(-1, *rule.tau.shape)
        tic = time.perf_counter()
        map_rule(space, rule, basis, deformation)
        t_map = time.perf_counter() - tic
        projection = SpaceTimeL2Projection(mapping, k, k)
        tic = time.perf_counter()
        result = projection.solve(case.solution)
        t_solve = time.perf_counter() - tic
        band = int(np.sum((mapping.cut_cells | mapping.inside_cells)[: space.num_owned_cells]))
        print(
            f"{k:>2} {cut.size:>9} {np.count_nonzero(rule.weights) / max(cut.size, 1):>8.0f} "
            f"{1e6 * t_rule / max(cut.size, 1):>12.1f} {1e6 * t_map / max(cut.size, 1):>11.1f} "
            f"{t_solve:>9.3f} {result.seconds['assembly']:>10.3f} {band:>10} {result.num_dofs:>7}"
        )


if __name__ == "__main__":
    main()
