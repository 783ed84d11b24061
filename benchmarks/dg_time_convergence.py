"""Time convergence of the space-time DG method on a straight moving front (exact geometry).

Ω(t) = {x < 0.3 + 0.2 t} in the unit square, w = (0.2, 0) (w·n = V_n), α = 1,
u = exp(2t) (constant in space, so ∂_n u = 0 and f = 2 exp(2t)), on a fixed mesh with
2, 4, 8, 16 slabs of [0, 1]: prints e_T and the rate in Δt; ``--fixed`` uses a domain that
does not move (the whole box), where DG in time is exact up to quadrature.

Example::

    python benchmarks/dg_time_convergence.py --k 1
"""

import argparse

from mpi4py import MPI

import numpy as np

from dolfinx_st import FEBlending, SpaceTimeMapping, create_box_mesh, time_slabs
from dolfinx_st.app.cases import Case
from dolfinx_st.discretisation.convection_diffusion import SpaceTimeConvectionDiffusion


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--k", type=int, default=1)
    parser.add_argument("--fixed", action="store_true")
    args = parser.parse_args()
    speed = 0.0 if args.fixed else 0.2
    case = Case(
        name="front",
        gdim=2,
        box=((0.0, 0.0), (1.0, 1.0)),
        t_end=1.0,
        levelset=(lambda x, t, m: x[0] - 2.0 + 0.0 * t)
        if args.fixed
        else (lambda x, t, m: x[0] - 0.3 - 0.2 * t),
        velocity=lambda x, t, m: (speed + m.zero(x), m.zero(x)),
        alpha=1.0,
        solution=lambda x, t, m: m.exp(2.0 * t) + m.zero(x),
        h0=0.5,
        dt0=0.125,
    )
    mesh = create_box_mesh(MPI.COMM_WORLD, *case.box, 0.25, kind="structured")
    previous = None
    for n_slabs in (2, 4, 8, 16):
        mapping = SpaceTimeMapping(
            mesh, args.k, args.k, blending=FEBlending(), outside_box="ignore"
        )
        solver = SpaceTimeConvectionDiffusion(mapping, case, args.k, args.k)
        for slab in time_slabs(case.t_end, n_slabs, args.k):
            result = solver.step(slab)
        error = float(np.sqrt(result.error_end_squared))
        rate = "" if previous is None else f"  rate {np.log2(previous / error):.2f}"
        if MPI.COMM_WORLD.rank == 0:
            print(f"{n_slabs:3d} slabs  e_T = {error:.3e}{rate}")
        previous = error


if __name__ == "__main__":
    main()
