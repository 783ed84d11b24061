"""Stage timings of the form-layer L2 projection system (kite, k = 2).

    python benchmarks/forms.py [--levels 3 4] [--degree 2] [--all-slabs]
    mpiexec -n 2 python benchmarks/forms.py

Per level: one slab in the middle of [0, T] (and, with ``--all-slabs``, every slab), FE
blending; the seconds of ``SpaceTimeL2Projection.solve`` by stage from
``ProjectionResult.seconds`` on rank 0, summed over the slabs: ``quadrature``
(``st.update()``; the fitted weights are computed lazily, so they fall in ``assembly``),
``sparsity``, ``assembly``, ``ghost_penalty``, ``petsc_matrix``, ``solve``, ``errors``;
and the mapping update for reference. ``setup`` is the projection's construction (ffcx
JIT, cached on disk after the first run).
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

from mpi4py import MPI

from dolfinx_st import SpaceTimeMapping, create_box_mesh, load_case, time_slabs
from dolfinx_st.discretisation.projection import SpaceTimeL2Projection

STAGES = ("quadrature", "sparsity", "assembly", "ghost_penalty", "petsc_matrix", "solve", "errors")


def run(level: int, degree: int, all_slabs: bool, comm: MPI.Comm) -> None:
    case = load_case("kite")
    mesh = create_box_mesh(comm, *case.box, case.mesh_size(level), kind="structured")
    n_slabs = case.num_slabs(level)
    slabs = list(time_slabs(case.t_end, n_slabs, degree))
    chosen = slabs if all_slabs else [slabs[n_slabs // 2]]
    mapping = SpaceTimeMapping(mesh, degree, degree)
    tic = time.perf_counter()
    projection = SpaceTimeL2Projection(mapping, degree, degree)
    setup = time.perf_counter() - tic
    totals: dict[str, float] = defaultdict(float)
    dofs = 0
    for slab in chosen:
        tic = time.perf_counter()
        mapping.update(case.levelset, slab)
        totals["mapping"] += time.perf_counter() - tic
        result = projection.solve(case.solution)
        for stage, seconds in result.seconds.items():
            totals[stage] += seconds
        dofs = max(dofs, result.num_dofs)
    if comm.rank == 0:
        cells = mesh.topology.index_map(mesh.topology.dim).size_global
        label = "all slabs" if all_slabs else "one slab"
        print(
            f"level {level} ({cells} cells, {len(chosen)} slab(s), {label}, k = {degree}, "
            f"{comm.size} rank(s)): setup {setup:.2f} s, max dofs {dofs}"
        )
        for stage in ("mapping", *STAGES):
            print(f"  {stage:>14}: {totals.get(stage, 0.0):8.3f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--levels", type=int, nargs="+", default=[3, 4])
    parser.add_argument("--degree", type=int, default=2)
    parser.add_argument("--all-slabs", action="store_true", help="also time every slab")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    for level in args.levels:
        run(level, args.degree, False, comm)
        if args.all_slabs:
            run(level, args.degree, True, comm)


if __name__ == "__main__":
    main()
