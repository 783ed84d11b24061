"""Cost of the Newton iterations of :class:`dolfinx_st.SpaceTimeNonlinearProblem` per stage.

The problem: u_t - Δu + u³ = f on a disc of radius 0.5 moving to the right (centre
(t/2, 0)), homogeneous natural boundary condition, u = 1 + cos(π r / R) sin(π t), smooth
blending w_b = 0.25, ghost penalty γ = 0.05 (1 + Δt/h) h^-2, upwind DG coupling in time;
level i has h = 0.4·2^-i and Δt = 0.25·2^-i (the sizes of the tests and the demo).

For each of the first ``--slabs`` slabs it prints the per-slab setup (sparsity, the
u-independent assembly, ghost penalty, PETSc matrix) and then, per Newton iteration, the
residual assembly, the Jacobian assembly (only the u-dependent terms, written into the
same PETSc matrix) and the rest (the KSP: the MUMPS factorisation, symbolic only in the
first iteration, and the solve; the line search). The criterion of issue 26: each later
iteration <= 0.5x the first one (setup included, the cost of a slab's first linear
system).

Example::

    python benchmarks/nonlinear_newton.py --k 2 --level 4 --slabs 3
"""

from __future__ import annotations

import argparse
import time

from mpi4py import MPI

import numpy as np
import ufl
from dolfinx import fem
from ufl.algorithms.apply_derivatives import apply_derivatives

from dolfinx_st import (
    PatchGhostPenalty,
    SmoothBlending,
    SpaceTimeFunctionSpace,
    SpaceTimeMapping,
    SpaceTimeNonlinearProblem,
    create_box_mesh,
    time_slabs,
)

RADIUS, T_END, H0, DT0 = 0.5, 0.25, 0.4, 0.25


def phi(x, t):
    """The moving disc."""
    return np.sqrt((x[0] - 0.5 * t) ** 2 + x[1] ** 2) - RADIUS


def exact(x, t, m):
    """The manufactured solution (m: numpy or ufl)."""
    r = m.sqrt((x[0] - 0.5 * t) ** 2 + x[1] ** 2)
    return 1.0 + m.cos(m.pi * r / RADIUS) * m.sin(m.pi * t)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--level", type=int, default=4)
    parser.add_argument("--slabs", type=int, default=3)
    args = parser.parse_args()
    k, level = args.k, args.level
    comm = MPI.COMM_WORLD
    tic = time.perf_counter()
    mesh = create_box_mesh(comm, [-0.7, -0.7], [1.0, 0.7], H0 * 2.0**-level, kind="structured")
    mapping = SpaceTimeMapping(mesh, k, k, blending=SmoothBlending(0.25, 4))
    st = SpaceTimeFunctionSpace(mapping, k, k)
    x, t = ufl.variable(st.x), ufl.variable(st.t)
    ue = exact(x, t, ufl)
    f = apply_derivatives(ufl.diff(ue, t) - ufl.tr(ufl.diff(ufl.diff(ue, x), x)) + ue**3)
    u, v = st.function("u"), st.test_function()
    previous = fem.Function(st.scalar_space)
    first = fem.Constant(mesh, 1.0)
    u0 = st.coefficient(lambda x, t: exact(x, 0.0, np))
    start = first * u0 + (1 - first) * previous
    F = (
        (st.dt(u.value) + u.value**3 - f) * v + ufl.inner(st.grad(u.value), st.grad(v))
    ) * st.dQ + (u.value - start) * v * st.dOmega_start
    penalty = PatchGhostPenalty(st, 0.05, h_power=1.0)
    problem = SpaceTimeNonlinearProblem(F, u, st, penalty=penalty)
    if comm.rank == 0:
        print(
            f"k = {k}, level {level}, {comm.size} rank(s); setup and JIT "
            f"{time.perf_counter() - tic:.2f} s"
        )
    slabs = list(time_slabs(T_END, round(T_END / DT0) * 2**level, k))
    for n, slab in enumerate(slabs[: args.slabs]):
        mapping.update(phi, slab)
        st.update()
        problem.solve()
        setup = problem.seconds
        newton = problem.newton_seconds
        slab_setup = sum(setup.values())
        first_total = slab_setup + newton[0]["total"]
        if comm.rank == 0:
            print(
                f"\nslab {n} [{slab.t_start:.5f}, {slab.t_end:.5f}]: "
                f"{problem.num_active_dofs} unknowns, {problem.iterations} iterations, "
                f"residuals {' '.join(f'{r:.1e}' for r in problem.residual_norms)}"
            )
            print(
                "  per-slab setup: "
                + ", ".join(f"{key} {1e3 * s:.1f} ms" for key, s in setup.items())
            )
            print(
                "  iteration | residual ms | jacobian ms | solve+rest ms | total ms | "
                "/ first (setup incl.) | / first iteration"
            )
            for i, stages in enumerate(newton):
                print(
                    f"  {i + 1:9d} | {1e3 * stages['residual']:11.1f} | "
                    f"{1e3 * stages['jacobian']:11.1f} | {1e3 * stages['solve']:13.1f} | "
                    f"{1e3 * stages['total']:8.1f} | "
                    f"{(stages['total'] + (slab_setup if i == 0 else 0)) / first_total:21.2f} | "
                    f"{stages['total'] / newton[0]['total']:17.2f}"
                )
        previous.x.array[:] = u.values_at(1.0)
        first.value = 0.0
        u.coefficients.x.array.reshape(-1, k + 1)[:] = previous.x.array[:, None]
    problem.destroy()


if __name__ == "__main__":
    main()
