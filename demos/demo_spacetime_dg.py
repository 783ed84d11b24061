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

# # Unfitted space-time DG for convection–diffusion on a moving domain
#
# The geometry $\Theta_h$ exists so that PDEs on moving domains can be solved to high
# order. This demo solves, with the DG-in-time unfitted space-time method of Heimann,
# Lehrenfeld & Preuß (SISC 2023), the problem of ngsxfem's demo
# `spacetimeDG_unfitted.py` (`circle_updown`).
#
# ## The problem
#
# $\Omega(t) = \{x : \phi(x, t) < 0\}$ moves with a velocity $w(x, t)$ with
# $w\cdot n = V_n$ on $\partial\Omega(t)$. Find $u$ with
# $$\partial_t u + w\cdot\nabla u + (\operatorname{div} w)\,u - \alpha\Delta u = f
#   \ \text{in } \Omega(t),\qquad \alpha\,\partial_n u = 0 \ \text{on } \partial\Omega(t),
#   \qquad u(\cdot, 0) = u_0 .$$
# With $w\cdot n = V_n$ this is the conservation law $\partial_t u + \operatorname{div}(wu
# - \alpha\nabla u) = f$ without flux through the moving boundary: for $f = 0$ the total
# mass $\int_{\Omega(t)} u$ is constant.
#
# `circle_updown`: $R = 0.5$, $\rho(t) = \sin(2\pi t)/\pi$,
# $\phi = \sqrt{x^2 + (y - \rho)^2} - R$, $w = (0, \rho'(t))$, $\alpha = 1$,
# $u = \cos(\pi r / R)\sin(\pi t)$ (so $\partial_n u = 0$ on $r = R$), box
# $[-0.6, 0.6]\times[-1, 1]$, $T = 0.5$; $f$ is derived from $u$ with UFL.
#
# ## The discretisation on a slab $I_n = (t_{n-1}, t_n]$
#
# - Active cells $\mathcal{T}^n$: cells $T$ with $(T\times I_n)\cap Q^{lin} \ne \emptyset$.
# - $V_h^n = P^{k_s}_c(\mathcal{T}^n)\otimes P^{k_t}(I_n)$, composed with
#   $(\Theta_h^n)^{-1}$: $v = \hat v\circ(\Theta_h^n)^{-1}$ — continuous in space,
#   discontinuous across slabs.
# - Mapped derivatives at $y = \Theta_h^n(\hat x, t)$:
#   $\nabla v = (\nabla\Theta_h^n)^{-T}\hat\nabla\hat v$,
#   $D_t v = \partial_t\hat v - \partial_t\Theta_h^n\cdot\nabla v$.
# - Find $u_h \in V_h^n$ with, for all $v_h\in V_h^n$,
#   $$\int_{Q_h^n} (D_t u_h + w\cdot\nabla u_h + (\operatorname{div} w) u_h) v_h
#     + \alpha\nabla u_h\cdot\nabla v_h
#     + \int_{\Omega_h^n(t_{n-1})} u_h^+ v_h^+ + J_n(u_h, v_h)
#   = \int_{Q_h^n} f v_h + \int_{\Omega_h^n(t_{n-1})} u_h^{n-1,-} v_h^+ ,$$
#   $u_h^{0,-} = u_0$ evaluated exactly at the quadrature points.
# - Ghost penalty $J_n(u, v) = \gamma_J (1 + \Delta t/h) h^{-2} \int_{I_n}
#   \sum_{F\in\mathcal{F}^n}\int_{\omega_F} (E_1u - E_2u)(E_1v - E_2v)$ on the deformed
#   facet patches, $\gamma_J = 0.05$.
# - The upwind value $u_h^{n-1,-}$ on $\Omega_h^n(t_{n-1})$: with **FE blending**
#   $\Theta_h^{n-1}(\cdot, t_{n-1}) \ne \Theta_h^n(\cdot, t_{n-1})$, and the solver evaluates
#   $u_h^{n-1,-}$ at each quadrature point $y = \Theta_h^n(\hat x_q, t_{n-1})$ through the
#   inverse of $\Theta_h^{n-1}(\cdot, t_{n-1})$ (Newton on the same cell); with **smooth
#   blending** the two mappings coincide and no transfer is needed.
# - Errors: $e_T = \|u(T) - u_h(T^-)\|_{L^2(\Omega_h(T))}$,
#   $e_{\max} = \max_n\|u(t_n) - u_h(t_n^-)\|_{L^2(\Omega_h(t_n))}$,
#   $e_{H^1} = (\int_{Q_h}|\nabla(u - u_h)|^2)^{1/2}$; expected
#   $O(h^{k+1})$, $O(h^{k+1})$, $O(h^k)$ with $k = k_s = k_t = q_s = q_t$, $\Delta t\sim h$.
#
# Here $k = 2$, FE blending, level $i$: the gmsh mesh of size $0.5$ refined $i$ times and
# $2^i$ slabs (as ngsxfem's demo). `DOLFINX_ST_DEMO_LEVELS` sets the number of levels
# (default 3: levels 1–3); `DOLFINX_ST_DEMO_SMALL=1` runs levels 1–2.
# Output: `spacetime_dg_solution.png`, `spacetime_dg_convergence.png`,
# `spacetime_dg.bp` (VTX, open in ParaView).

# +
import inspect
import os
import warnings

from mpi4py import MPI

import numpy as np

from dolfinx_st import FEBlending, SpaceTimeMapping, domain_triangles, time_slabs
from dolfinx_st.app.cases import load_case
from dolfinx_st.app.solve import case_mesh, convection_diffusion_study
from dolfinx_st.discretisation.convection_diffusion import SpaceTimeConvectionDiffusion
from dolfinx_st.io import MovingDomainWriter

warnings.filterwarnings("ignore", category=UserWarning)  # coarse-level limiter notes
comm = MPI.COMM_WORLD
small = os.environ.get("DOLFINX_ST_DEMO_SMALL") == "1"
num_levels = int(os.environ.get("DOLFINX_ST_DEMO_LEVELS", "3"))
if small:
    num_levels = min(num_levels, 2)
levels = list(range(1, num_levels + 1))
k = 2
case = load_case("circle_updown")
# -

# ## The form, as it stands in the library
#
# The solver writes the method in UFL on the form layer
# ({py:mod}`dolfinx_st.integration.forms`): `st.dt` is $D_t$, `st.grad` the mapped
# gradient, `st.dQ` the measure of $Q_h^n$, `st.dOmega_start` that of
# $\Omega_h^n(t_{n-1})$, `u_previous` the upwind value $u_h^{n-1,-}$ at the quadrature
# points. These are its lines (read from the source, so they are the ones that run):

source = inspect.getsource(SpaceTimeConvectionDiffusion.__init__)
start = source.index("# the method, as a user writes it")
end = source.index("self.penalty")
if comm.rank == 0:
    print(inspect.cleandoc(source[start:end]))

# To add a reaction term $c\,u$, one writes `+ c * u * v * st.dQ` into `a`; the ghost
# penalty $J_n$ is added by `PatchGhostPenalty(st, gamma, h_power=1.0)`.
#
# ## One level, slab by slab
#
# The driver loop: one mapping $\Theta_h$ (order $q_s = q_t = k$, FE blending, distance
# limiter $0.5h$ as in ngsxfem's demo) and one solver; each `step(slab)` updates
# $\Theta_h^n$, the quadrature on $Q_h^n$, assembles and solves. Inside a slab,
# `solver.solution.at(t)` is $\hat u_h(\cdot, t)$, to be shown on
# `mapping.deformed_mesh(t)`.

# +
level = levels[-1]
mesh = case_mesh(case, comm, level)
mapping = SpaceTimeMapping(mesh, k, k, blending=FEBlending(), distance_limiter=0.5)
solver = SpaceTimeConvectionDiffusion(mapping, case, k, k, gamma=0.05)
plot_times = (0.125, 0.25, 0.5)
snapshots = []  # (t, points (m, 3, 2), values (m, 3)) on rank 0


def snapshot(t):
    """Triangles of Ω_h(t) only and u_h at their corners (gathered on rank 0)."""
    # the cut cells clipped at phi_h = 0 by the cut subdivision, mapped by Theta_h(., t)
    points, values = domain_triangles(solver.solution, t, refine=1)
    gathered = comm.gather((points, values), root=0)
    if comm.rank == 0:
        snapshots.append(
            (t, np.concatenate([p for p, _ in gathered]), np.concatenate([v for _, v in gathered]))
        )


writer = MovingDomainWriter(
    comm, "spacetime_dg.bp", mapping, fields={"u_h": lambda t: solver.solution.at(t)}
)
for slab in time_slabs(case.t_end, case.num_slabs(level), k):
    result = solver.step(slab)
    for tau in (0.0, 0.5):
        writer.write(slab.t_start + tau * slab.dt)
    for t in plot_times:
        if slab.t_start < t <= slab.t_end + 1e-12:
            snapshot(t)
writer.write(case.t_end)
writer.close()
if comm.rank == 0:
    print(
        f"level {level}: e_T = {np.sqrt(result.error_end_squared):.3e}, "
        f"mass at T = {result.mass_end:.6f}, active dofs = {result.num_dofs}, "
        f"slab-end mismatch = {result.slab_end_mismatch:.1e}"
    )
# -

# ## $u_h$ on $\Omega_h(t)$ at three times
#
# `tripcolor` of the $P^2$ solution on $\Omega_h(t)$ only (`domain_triangles`: the cells
# inside, and the cut cells clipped at $\phi^{lin}(\cdot, t) = 0$ by the cut subdivision,
# each piece refined once and mapped by $\Theta_h(\cdot, t)$), not on the extension over
# the active band, with the exact interface $r = R$ dashed. The VTX output carries
# $\phi_h$ (`phi_h`), so ParaView can clip at $\phi_h = 0$ the same way.

# +
if comm.rank == 0:
    import matplotlib.pyplot as plt
    from matplotlib.tri import Triangulation

    fig, axes = plt.subplots(
        1, len(snapshots), figsize=(4 * len(snapshots), 5), layout="constrained"
    )
    vmin = min(v.min() for _, _, v in snapshots)
    vmax = max(v.max() for _, _, v in snapshots)
    theta = np.linspace(0, 2 * np.pi, 200)
    for ax, (t, points, values) in zip(np.atleast_1d(axes), snapshots, strict=True):
        xy = points.reshape(-1, 2)
        tri = Triangulation(xy[:, 0], xy[:, 1], np.arange(xy.shape[0]).reshape(-1, 3))
        image = ax.tripcolor(tri, values.ravel(), shading="gouraud", vmin=vmin, vmax=vmax)
        ax.triplot(tri, lw=0.1, color="k", alpha=0.2)
        rho = np.sin(2 * np.pi * t) / np.pi
        ax.plot(0.5 * np.cos(theta), rho + 0.5 * np.sin(theta), "w--", lw=1)
        ax.set_title(f"$u_h$ at t = {t:g}")
        ax.set_aspect("equal")
        ax.set_xlim(-0.6, 0.6)
        ax.set_ylim(-1.0, 1.0)
    fig.colorbar(image, ax=axes)
    fig.savefig("spacetime_dg_solution.png", dpi=120)
    plt.close(fig)
# -

# ## Convergence
#
# {py:func}`~dolfinx_st.app.solve.convection_diffusion_study` runs the same loop per level
# and records $e_T$, $e_{\max}$, $e_{H^1}$ with EOCs, the mass, dofs and seconds.

# +
info = convection_diffusion_study(case, k, levels, comm=comm, distance_limiter=0.5)
rows = info["levels"]
if comm.rank == 0:
    print(f"{'lvl':>3} {'h':>7} {'e_T':>9} {'eoc':>5} {'e_max':>9} {'e_H1':>9} {'eoc':>5}")
    for r in rows:
        eoc_t = "-" if r["eoc_T"] is None else f"{r['eoc_T']:.2f}"
        eoc_h1 = "-" if r["eoc_H1"] is None else f"{r['eoc_H1']:.2f}"
        print(
            f"{r['level']:>3} {r['h']:7.4f} {r['e_T']:9.2e} {eoc_t:>5} {r['e_max']:9.2e}"
            f" {r['e_H1']:9.2e} {eoc_h1:>5}"
        )
    import matplotlib.pyplot as plt

    h = np.array([r["h"] for r in rows])
    fig, ax = plt.subplots(figsize=(5, 4))
    for key, label in (("e_T", "$e_T$"), ("e_max", "$e_{max}$"), ("e_H1", "$e_{H^1}$")):
        ax.loglog(h, [r[key] for r in rows], "o-", label=label)
    ax.loglog(h, rows[-1]["e_T"] * (h / h[-1]) ** (k + 1), "k--", label=f"$h^{k + 1}$")
    ax.loglog(h, rows[-1]["e_H1"] * (h / h[-1]) ** k, "k:", label=f"$h^{k}$")
    ax.set_xlabel("h")
    ax.set_ylabel("error")
    ax.legend()
    ax.set_title(f"circle_updown, k = {k}, FE blending")
    fig.tight_layout()
    fig.savefig("spacetime_dg_convergence.png", dpi=120)
    plt.close(fig)
# -
