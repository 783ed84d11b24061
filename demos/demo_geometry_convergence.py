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

# # Geometry convergence on the kite
#
# This demo reproduces the paper's geometry study (figure `fig:geom_approx_conv`):
#
# - the level set of a circle that deforms into a kite, $\phi = r - 1$ with
#   $r = \sqrt{(x - \rho)^2 + y^2}$, $\rho = (1 - y^2)t$, on $[-1.6, 2.1]\times[-1.6, 1.6]$,
#   $T = 0.5$;
# - the space-time mapping $\Theta_h$ of order $k = q_s = q_t$ with smooth blending
#   ($w_b = 0.1$, $s = 4$) and FE blending;
# - the geometry error
#   $$\max_{t} \mathrm{dist}^*(t)
#     = \max_t \max_{x \in \partial\Omega^{lin}(t)} |\phi(\Theta_h(x,t), t)|,$$
#   which converges like $h^{k+1} = \Delta t^{k+1}$ under simultaneous refinement
#   $h = 0.9\cdot 2^{-i}$, $\Delta t = T\cdot 2^{-i-2}$.
#
# The default size finishes in about a minute. Set `DOLFINX_ST_DEMO_LEVELS=5` (number of
# levels) and `DOLFINX_ST_DEMO_ORDERS=1,2,3,4` for the full study.

# ## Parameters

# +
import os

from mpi4py import MPI

import numpy as np

from dolfinx_st import (
    FEBlending,
    IdentityMapping,
    SmoothBlending,
    SpaceTimeLevelSet,
    SpaceTimeMapping,
    classify_cells,
    create_box_mesh,
    geometry_error,
    geometry_study,
    load_case,
    oswald_average,
    time_slabs,
)

try:  # the table formatters move from app.cli to app.report
    from dolfinx_st.app.report import format_geometry_table
except ImportError:
    from dolfinx_st.app.cli import format_geometry_table

num_levels = int(os.environ.get("DOLFINX_ST_DEMO_LEVELS", "4"))
orders = [int(k) for k in os.environ.get("DOLFINX_ST_DEMO_ORDERS", "1,2,3").split(",")]
walk_level, walk_order, walk_slab = 2, 2, 8  # the slab of the walk-through below
comm = MPI.COMM_WORLD
case = load_case("kite")


def say(*args) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


def total(count) -> int:
    return comm.allreduce(int(count), op=MPI.SUM)


# -

# ## One slab, step by step
#
# Before the study, we walk through the construction of $\Theta_h$ on one slab
# $I_n = (t_{n-1}, t_n]$ in the paper's order. The mesh and the slab are those of level
# `walk_level` at order $k = q_s = q_t$ = `walk_order`.

# +
mesh = create_box_mesh(comm, *case.box, h=case.mesh_size(walk_level))
slabs = list(time_slabs(case.t_end, case.num_slabs(walk_level), walk_order))
slab = slabs[min(walk_slab, len(slabs)) - 1]
blending = SmoothBlending(width=0.1, smoothness=4)
mapping = SpaceTimeMapping(mesh, walk_order, walk_order, blending=blending)
space = mapping.space
nown = space.num_owned_cells
say(f"slab {slab.index}: t in ({slab.t_start:g}, {slab.t_end:g}], time nodes {slab.time_nodes}")
# -

# **The discrete level set** $\phi_h = \sum_i \ell_i(t)\phi_{h,i}$ (eq.
# `eq:decomp_phi_h`): {py:class}`~dolfinx_st.geometry.levelset.SpaceTimeLevelSet`
# interpolates $\phi(\cdot, t_i)$ into $W_h^{q_s}$ at the $q_t + 1$ Gauss–Lobatto time
# nodes; its vertex values are $\phi^{lin}_i = I_h^1\phi_{h,i}$ (`def:philin`).

# +
phi_h = SpaceTimeLevelSet(space, case.levelset, slab)
say("phi_h,i dofs per time node:", phi_h.nodal_values.shape)
say("phi_lin_i per cell vertex:", phi_h.vertex_values.shape)
# -

# **Cut cells** $\mathcal{T}^\Gamma_{b1}$:
# {py:func}`~dolfinx_st.geometry.reference_geometry.classify_cells` finds the cells whose
# vertex polynomials $\tau \mapsto \phi^{lin}(v, \tau)$ change sign in the slab (from
# their roots, not by sampling).

# +
cut, inside = classify_cells(phi_h)
say(f"cut cells: {total(cut[:nown].sum())}, cells meeting Omega_lin: {total(inside[:nown].sum())}")
# -

# **The blending** $b$ (eq. `eq:def_b_example`): smooth blending is 0 near the interface
# and 1 far from it; the active cells $\mathcal{T}^\Gamma_{b2}$ are those with $b < 1$ at a
# node ({py:class}`~dolfinx_st.geometry.blending.SmoothBlending`).

# +
b = blending(phi_h.nodal_values)
near = np.any(b < 1, axis=0)[: space.dof_index_map.size_local]
say(f"owned dofs with b < 1 at some time node: {total(near.sum())}")
# -

# **Search direction, distances, Oswald average and $\Theta_h$.**
# {py:meth}`~dolfinx_st.geometry.mapping.SpaceTimeMapping.update` runs the rest: the search
# direction $G_{h,i} = P_h^\Gamma\nabla\phi_{h,i}$ (`def:Ghi`, averaged with
# {py:func}`~dolfinx_st.geometry.averaging.oswald_average`), the distances $d_{h,i}$ of eq.
# `def_dhi` per active cell and node (one batched Newton on the polynomials
# $d \mapsto \mathcal{E}_T\phi_{h,i}(x + dG)$,
# {py:func}`~dolfinx_st.geometry.distance.solve_line_polynomials`), the Oswald average of
# $\Psi^\Gamma_{h,i} = x + d_{h,i}G_{h,i}$ (eq. `eq:def:ThehG`) and the extension. The
# result is one frozen {py:class}`~dolfinx_st.geometry.mapping.SlabGeometry`.

# +
geometry = mapping.update(case.levelset, slab).geometry
d = geometry.distance_values
say(f"active cells: {total(geometry.owned_active_cells.size)}; distances d_h,i: {d.shape}")
say(f"max |d_h,i|: {comm.allreduce(float(np.max(np.abs(d), initial=0.0)), op=MPI.MAX):.3e}")
D = geometry.deformation_values  # D_i = Theta_h(., t_i) - id, shape (q_t + 1, dofs, gdim)
largest = [comm.allreduce(float(np.abs(Di).max()), op=MPI.MAX) for Di in D]
say("max |D_i| per time node:", ", ".join(f"{v:.2e}" for v in largest))
say("timings [s]:", {key: round(value, 4) for key, value in geometry.timings.items()})
# -

# The Oswald average $P_h^\Gamma$ itself: averaging per-cell values that agree at shared
# dofs returns them unchanged, e.g. the dof coordinates.

# +
cells = geometry.owned_active_cells
x_cells = space.dof_coordinates[space.cell_dofs[cells]]
averaged, count = oswald_average(space.dof_index_map, space.cell_dofs[cells], x_cells)
touched = count > 0
say(
    "P_h x = x on active dofs:",
    comm.allreduce(
        float(np.max(np.abs(averaged[touched] - space.dof_coordinates[touched]), initial=0.0)),
        op=MPI.MAX,
    ),
)
# -

# **The geometry error** {py:func}`~dolfinx_st.geometry.errors.geometry_error`:
# $\max_t \mathrm{dist}^*(t) = \max_t\max_{x\in\partial\Omega^{lin}(t)}|\phi(\Theta_h(x,t),t)|$
# on this slab, against $\max|\phi|$ on $\partial\Omega^{lin}$ without the mapping.

# +
say(f"dist* on this slab: {geometry_error(mapping, case.levelset):.3e}")
identity = IdentityMapping(mesh, walk_order, walk_order, blending=blending)
identity.update(case.levelset, slab)
say(f"dist* with Theta_h = id (the P1 geometry): {geometry_error(identity, case.levelset):.3e}")
# -

# ## The convergence study
#
# For each order we run all slabs of $[0, T]$ on each level and print the table: the
# geometry error with its experimental order of convergence, $\|\Theta_h - \Psi\|_\infty$
# against the ideal mapping, and the seconds per level.

# +
for blending in (SmoothBlending(width=0.1, smoothness=4), FEBlending()):
    for k in orders:
        info = geometry_study(case, k, range(num_levels), comm=comm, blending=blending)
        if comm.rank == 0:
            print(format_geometry_table(info), flush=True)
            print(flush=True)
# -
