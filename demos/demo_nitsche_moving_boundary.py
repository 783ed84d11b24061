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

# # Your own PDE: the heat equation with Dirichlet data on a moving boundary
#
# The form layer is meant for problems the library does not ship. This demo poses one in
# about 30 lines of user code: the heat equation on a disc that moves and grows,
# $$\partial_t u - \Delta u = f \ \text{in } \Omega(t),\qquad u = g \ \text{on }
#   \Gamma(t) = \partial\Omega(t),\qquad u(\cdot, 0) = u_0,$$
# $\Omega(t) = \{|x - c(t)| < R(t)\}$, $c(t) = (0.3t, 0.1t)$, $R(t) = 0.6 + 0.1t$,
# $t \in [0, 0.5]$, with the exact solution $u = \sin(x + 2t)\cos(y)$ (so $g \ne 0$) and
# $f$ derived from it with UFL.
#
# ## The method on a slab $I_n$
#
# DG in time with the upwind value $u_h^{n-1,-}$ at $t_{n-1}$ (the public transfer
# `st.previous`), the symmetric Nitsche terms on $\Gamma_h(t)$ with the penalty
# $\lambda k^2/h$ (`st.h`, `st.n` the outward normal of $\Omega_h(t)$) and the ghost
# penalty $J_n$: find $u_h\in V_h^n$ with
# $$\int_{Q_h^n} D_t u_h\, v + \nabla u_h\cdot\nabla v
#   + \int_{\Omega_h^n(t_{n-1})} u_h^+ v^+
#   + \int_{I_n}\int_{\Gamma_h(t)} \big(-\partial_n u_h\, v - \partial_n v\,u_h
#   + \tfrac{\lambda k^2}{h} u_h v\big) + J_n(u_h, v)
#   = \int_{Q_h^n} f v + \int_{\Omega_h^n(t_{n-1})} u_h^{n-1,-} v^+
#   + \int_{I_n}\int_{\Gamma_h(t)} \big(-\partial_n v\,g + \tfrac{\lambda k^2}{h} g v\big).$$
#
# Errors: $e_T = \|u(T) - u_h(T^-)\|_{L^2(\Omega_h(T))}$ and
# $e_{H^1} = (\int_{Q_h}|\nabla(u - u_h)|^2)^{1/2}$, expected $O(h^{k+1})$ and $O(h^k)$ with
# $k = k_s = k_t = q_s = q_t$ and $\Delta t \sim h$. `DOLFINX_ST_DEMO_ORDERS` sets $k$
# (default 2, e.g. `1,2,3`), `DOLFINX_ST_DEMO_LEVELS` the number of levels (default 4:
# levels 1–4, h = 0.2 ... 0.025); `DOLFINX_ST_DEMO_SMALL=1` runs levels 1–3. Output:
# `nitsche_rates.json`.

# +
import json
import os
import warnings

from mpi4py import MPI

import numpy as np
import ufl
from ufl.algorithms.apply_derivatives import apply_derivatives

from dolfinx_st import (
    PatchGhostPenalty,
    SpaceTimeFunctionSpace,
    SpaceTimeLinearProblem,
    SpaceTimeMapping,
    assemble_scalar,
    create_box_mesh,
    eoc,
    time_slabs,
)

warnings.filterwarnings("ignore", category=UserWarning)  # coarse-level penalty notes
comm = MPI.COMM_WORLD
small = os.environ.get("DOLFINX_ST_DEMO_SMALL") == "1"
num_levels = 3 if small else int(os.environ.get("DOLFINX_ST_DEMO_LEVELS", "4"))
orders = [int(k) for k in os.environ.get("DOLFINX_ST_DEMO_ORDERS", "2").split(",")]
blendings = os.environ.get("DOLFINX_ST_DEMO_BLENDING", "fe").split(",")
T_END = 0.5


def phi(x, t):
    """The level set of the moving, growing disc (x of shape (3, n))."""
    return np.hypot(x[0] - 0.3 * t, x[1] - 0.1 * t) - 0.6 - 0.1 * t


def exact(x, t, m):
    """The exact solution, in numpy (m = np) or UFL (m = ufl)."""
    return m.sin(x[0] + 2.0 * t) * m.cos(x[1])


# -

# ## The user code
#
# The whole problem: space, data, forms, problem, slab loop. `st.previous(uh, u0)` is
# $u_0$ on the first slab and afterwards $u_h$ of the last slab at $t_{n-1}$, evaluated
# through the inverse of the previous mapping (exact at the quadrature points; with FE
# blending the slab-end meshes differ).


# +
def solve(k, level, blending="fe", lam=20.0, gamma=0.5):
    """e_T and e_H1 of the Nitsche heat problem at one level (h = 0.4 / 2^level)."""
    h = 0.4 * 2.0**-level
    mesh = create_box_mesh(comm, (-0.9, -0.9), (1.1, 1.0), h, kind="structured")
    mapping = SpaceTimeMapping(mesh, k, k, blending=blending, outside_box="ignore")
    st = SpaceTimeFunctionSpace(mapping, k, k)
    X, T = ufl.variable(st.x), ufl.variable(st.t)
    u_ex = exact(X, T, ufl)
    f = apply_derivatives(ufl.diff(u_ex, T) - ufl.tr(ufl.diff(ufl.diff(u_ex, X), X)))
    g = apply_derivatives(u_ex)
    u, v, uh = st.trial_function(), st.test_function(), st.function("u")
    previous = st.previous(uh, lambda x: exact(x, 0.0, np))

    def dn(w):
        return ufl.dot(st.grad(w), st.n)

    penalty = lam * k**2 / st.h
    a = (
        (st.dt(u) * v + ufl.inner(st.grad(u), st.grad(v))) * st.dQ
        + u * v * st.dOmega_start
        + (-dn(u) * v - dn(v) * u + penalty * u * v) * st.dGamma
    )
    L = (
        f * v * st.dQ
        + previous.value * v * st.dOmega_start
        + (-dn(v) * g + penalty * g * v) * st.dGamma
    )
    problem = SpaceTimeLinearProblem(
        a, L, st, u=uh, penalty=PatchGhostPenalty(st, gamma, h_power=1.0)
    )
    grad_error = st.grad(uh.value) - apply_derivatives(ufl.diff(u_ex, X))
    error_end = (uh.value - g) ** 2 * st.dOmega_end(degree=2 * k + 4)
    error_h1 = ufl.inner(grad_error, grad_error) * st.dQ(degree=2 * k + 2)
    e_h1 = 0.0
    for slab in time_slabs(T_END, max(2, round(T_END / h)), k):
        mapping.update(phi, slab)
        st.update()
        problem.solve()
        e_h1 += assemble_scalar(st, error_h1)
    return np.sqrt(abs(assemble_scalar(st, error_end))), np.sqrt(abs(e_h1))


# -

# The ghost penalty is $\gamma_J (1 + \Delta t/h) h^{-2}$ with $\gamma_J = 0.5$, ten
# times the DG solver's: with Nitsche's terms it must control $\partial_n u_h$ on small cut
# pieces, and with $\gamma_J = 0.05$ one slab of $k = 1$, level 4 (h = 0.025, $t = 0.25$)
# gave $\int_{I_n}\int|\nabla(u - u_h)|^2 = 1.7\cdot 10^{-3}$ against $1.5\cdot 10^{-6}$ on
# its neighbours.
#
# ## Rate table
#
# `DOLFINX_ST_DEMO_BLENDING=fe,smooth` adds smooth blending (no transfer needed there).

# +
results = {}
for k, blending in [(k, b) for k in orders for b in blendings]:
    levels = list(range(1, num_levels + 1))
    errors = np.array([solve(k, level, blending) for level in levels])
    h = 0.4 * 2.0 ** -np.array(levels, dtype=float)
    results[f"{k},{blending}"] = {
        "h": h.tolist(),
        "e_T": errors[:, 0].tolist(),
        "e_H1": errors[:, 1].tolist(),
        "eoc_T": eoc(errors[:, 0], h).tolist(),
        "eoc_H1": eoc(errors[:, 1], h).tolist(),
        "fitted_T": float(np.polyfit(np.log(h), np.log(errors[:, 0]), 1)[0]),
        "fitted_H1": float(np.polyfit(np.log(h), np.log(errors[:, 1]), 1)[0]),
    }
    if comm.rank == 0:
        print(f"k = {k}, {blending} blending")
        print("level  h         e_T        eoc    e_H1       eoc")
        r = results[f"{k},{blending}"]
        for i, level in enumerate(levels):
            rate_t = f"{r['eoc_T'][i]:5.2f}" if i else "    -"
            rate_h = f"{r['eoc_H1'][i]:5.2f}" if i else "    -"
            print(f"{level:<6} {h[i]:.3e} {r['e_T'][i]:.3e} {rate_t}  {r['e_H1'][i]:.3e} {rate_h}")
        print(f"fitted rates: e_T {r['fitted_T']:.2f}, e_H1 {r['fitted_H1']:.2f}")
if comm.rank == 0:
    with open("nitsche_rates.json", "w") as out:
        json.dump(results, out, indent=1)
# -
