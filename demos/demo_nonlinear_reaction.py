# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
#       format_version: '1.5'
#       jupytext_version: 1.16.4
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# # A nonlinear reaction–diffusion problem on a moving domain, by Newton (SNES)
#
# ## The problem
#
# The disc $\Omega(t) = \{|x - (t/2, 0)| < R\}$, $R = 0.5$, moves to the right. Find $u$
# with
# $$\partial_t u - \Delta u + u^3 = f \ \text{in } \Omega(t),\qquad
#   \partial_n u = 0 \ \text{on } \partial\Omega(t),\qquad u(\cdot, 0) = u_0,$$
# for the manufactured $u = 1 + \cos(\pi r/R)\sin(\pi t)$, $r = |x - (t/2, 0)|$ (its normal
# derivative vanishes on the moving circle), $f$ derived from $u$ with UFL, $T = 0.25$.
#
# ## The discretisation on a slab $I_n$
#
# $V_h^n = (P^k(\mathcal{T}^n)\otimes P^k(I_n))\circ(\Theta_h^n)^{-1}$ with the
# parametric mapping $\Theta_h^n$ (smooth blending, so that the slab-end meshes coincide and
# $u_h^{n-1,-}$ is the previous slab's top value on the same dofs). Find $u_h \in V_h^n$
# with, for all $v \in V_h^n$,
# $$F(u_h; v) = \int_{Q_h^n} (D_t u_h + u_h^3 - f)\,v + \nabla u_h\cdot\nabla v
#   + \int_{\Omega_h^n(t_{n-1})} (u_h^+ - u_h^{n-1,-})\,v^+ \; + J_n(u_h, v) = 0,$$
# $J_n$ the deformed-patch ghost penalty $\gamma (1 + \Delta t/h) h^{-2}$,
# $\gamma = 0.05$. `SpaceTimeNonlinearProblem` solves it by Newton (PETSc SNES, line search,
# relative residual $10^{-10}$) with the Jacobian `derivative(F, u)`; per slab only the
# terms of $F$ that are nonlinear in $u_h$ (here $u_h^3 v$) are assembled at every
# iteration, the rest and $J_n$ once. Expected: $e_T = \|u(T) - u_h(T)\|_{L^2(\Omega_h(T))}
# = O(h^{k+1})$ with $\Delta t \sim h$.
#
# Level $i$: $h = 0.4\cdot 2^{-i}$, $\Delta t = 0.25\cdot 2^{-i}$.
# `DOLFINX_ST_DEMO_LEVELS` (default 3: levels 1–3), `DOLFINX_ST_DEMO_ORDERS` (default
# "1 2"); `DOLFINX_ST_DEMO_SMALL=1` runs levels 1–2.

# +
import os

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
    assemble_scalar,
    create_box_mesh,
    eoc,
    time_slabs,
)
from dolfinx_st.integration.compiled import CompiledSpaceTimeForm

comm = MPI.COMM_WORLD
num_levels = int(os.environ.get("DOLFINX_ST_DEMO_LEVELS", "3"))
if os.environ.get("DOLFINX_ST_DEMO_SMALL") == "1":
    num_levels = min(num_levels, 2)
levels = list(range(1, num_levels + 1))
orders = [int(k) for k in os.environ.get("DOLFINX_ST_DEMO_ORDERS", "1 2").replace(",", " ").split()]
T, R = 0.25, 0.5


def phi(x, t):
    return np.sqrt((x[0] - 0.5 * t) ** 2 + x[1] ** 2) - R


def exact(x, t, m):  # m: numpy or ufl
    return 1.0 + m.cos(m.pi * m.sqrt((x[0] - 0.5 * t) ** 2 + x[1] ** 2) / R) * m.sin(m.pi * t)


# -

# ## The solver, as a user writes it


def solve(k, level):
    mesh = create_box_mesh(comm, [-0.7, -0.7], [0.9, 0.7], 0.4 * 2.0**-level, kind="structured")
    mapping = SpaceTimeMapping(mesh, k, k, blending=SmoothBlending(0.25, 4))
    st = SpaceTimeFunctionSpace(mapping, k, k)
    x, t = ufl.variable(st.x), ufl.variable(st.t)
    ue = exact(x, t, ufl)
    f = apply_derivatives(ufl.diff(ue, t) - ufl.tr(ufl.diff(ufl.diff(ue, x), x)) + ue**3)
    u, v = st.function("u"), st.test_function()
    previous, first = fem.Function(st.scalar_space), fem.Constant(mesh, 1.0)
    u0 = st.coefficient(lambda x, t: exact(x, 0.0, np))
    u_minus = first * u0 + (1 - first) * previous  # u_h^{n-1,-}: u_0 on the first slab
    F = ((st.dt(u.value) + u.value**3 - f) * v + ufl.inner(st.grad(u.value), st.grad(v))) * st.dQ
    F += (u.value - u_minus) * v * st.dOmega_start
    problem = SpaceTimeNonlinearProblem(F, u, st, penalty=PatchGhostPenalty(st, 0.05, h_power=1))
    error = CompiledSpaceTimeForm(
        st, (u.value - ue) ** 2 * st.dOmega_end, quadrature_degree=2 * k + 4
    )
    iterations = []
    for slab in time_slabs(T, 2**level, k):
        mapping.update(phi, slab)
        st.update()
        problem.solve()  # from the guess in u
        iterations.append(problem.iterations)
        previous.x.array[:] = u.values_at(1.0)  # the top values: upwind data and next guess
        first.value = 0.0
        u.coefficients.x.array.reshape(-1, k + 1)[:] = previous.x.array[:, None]
    e_T = np.sqrt(assemble_scalar(st, error))
    per_iteration = problem.newton_seconds[-1]["total"]
    problem.destroy()
    return e_T, iterations, per_iteration


# ## The rate table and the Newton iterations

for k in orders:
    errors, sizes = [], []
    if comm.rank == 0:
        print(f"k = {k}\n  level | e_T       | EOC  | Newton iterations per slab | last iteration")
    for level in levels:
        e_T, iterations, seconds = solve(k, level)
        errors.append(e_T)
        sizes.append(0.4 * 2.0**-level)
        rate = eoc(errors, sizes)[-1]
        if comm.rank == 0:
            print(f"  {level:5d} | {e_T:.3e} | {rate:4.2f} | {iterations!s:26s} | {seconds:.3f} s")
    if comm.rank == 0 and len(errors) > 1:
        print(f"k = {k}: EOC (last) {eoc(errors, sizes)[-1]:.2f}")
