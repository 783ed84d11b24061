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

# # A moving, deforming sphere in 3D
#
# This demo runs the two studies of the kite demos on the 3D case `sphere3d`:
#
# - the sphere of radius $0.7$ that deforms like the kite,
#   $$\phi = r - 0.7,\quad r = \sqrt{(x - \rho)^2 + y^2 + z^2},\quad
#     \rho = \tfrac12(1 - y^2 - z^2)\,t,$$
#   on the box $[-1, 1.4]\times[-1, 1]^2$, $T = 0.5$
#   ({py:func}`~dolfinx_st.load_case`\ `("sphere3d")`), meshed by unstructured
#   tetrahedra with $h = 0.5\cdot 2^{-i}$ and slabs $\Delta t = 0.125\cdot 2^{-i}$;
# - the geometry error of the mapping $\Theta_h$ of order $k = q_s = q_t$ (FE blending),
#   $$\max_t \mathrm{dist}^*(t) = \max_t \max_{x \in \partial\Omega^{lin}(t)}
#     |\phi(\Theta_h(x, t), t)| = O(h^{k+1}),$$
#   with {py:func}`~dolfinx_st.geometry_study` and the table of
#   {py:func}`~dolfinx_st.app.cli.format_geometry_table` (EOC, $\|\Theta_h - \Psi\|_\infty$,
#   $\|\nabla(\Theta_h - \mathrm{id})\|_\infty$, seconds per stage);
# - the stabilised space-time $L^2$ projection of $u$ with $k = k_s = k_t$,
#   $$(u_h, v_h)_{Q_h^n} + J(u_h, v_h) = (u, v_h)_{Q_h^n}\quad\forall v_h,$$
#   with {py:func}`~dolfinx_st.app.studies.projection_study` and
#   {py:func}`~dolfinx_st.app.cli.format_projection_table`.
#
# Default: geometry $k = 2$, levels 0–2; projection $k = 2$, levels 0–1 (a few minutes
# on one core). `DOLFINX_ST_DEMO_SMALL=1`: geometry $k = 1$, levels 0–1; projection
# $k = 1$, level 0. `DOLFINX_ST_DEMO_LEVELS` sets the number of geometry levels
# (the projection runs one level fewer).

# +
import os
import time
import warnings

from mpi4py import MPI

from dolfinx_st import FEBlending, geometry_study, load_case

try:  # the table formatters move from app.cli to app.report
    from dolfinx_st.app.report import format_geometry_table, format_projection_table
except ImportError:
    from dolfinx_st.app.cli import format_geometry_table, format_projection_table
from dolfinx_st.app.studies import projection_study

small = os.environ.get("DOLFINX_ST_DEMO_SMALL") == "1"
comm = MPI.COMM_WORLD
case = load_case("sphere3d")
if small:
    k_geometry, geometry_levels = 1, range(2)
    k_projection, projection_levels = 1, range(1)
else:
    num_levels = int(os.environ.get("DOLFINX_ST_DEMO_LEVELS", "3"))
    k_geometry, geometry_levels = 2, range(num_levels)
    k_projection, projection_levels = 2, range(max(1, num_levels - 1))
blending = FEBlending()
if comm.rank == 0:
    print(f"case {case.name}: box {case.box}, T = {case.t_end}, {comm.size} rank(s)")
# -

# ## Geometry error
#
# All slabs of $[0, T]$ per level; expect EOCs near $k + 1$ once the mesh resolves the
# sphere.

# +
tic = time.perf_counter()
info = geometry_study(case, k_geometry, geometry_levels, comm=comm, blending=blending)
if comm.rank == 0:
    print(format_geometry_table(info))
    print(f"({time.perf_counter() - tic:.1f} s)\n", flush=True)
# -

# ## $L^2$ projection
#
# The space-time cut-cell quadrature of the tetrahedra and the ghost penalty make this
# the expensive part; errors $\|u - u_h\|_{L^2(\Omega_h(T))}$ and
# $\|u - u_h\|_{L^2(Q_h)}$ per level. Warnings of the library (e.g. from the pull-back
# of the deformed ghost-penalty patches) are collected and summarised instead of
# printed once per slab.

# +
tic = time.perf_counter()
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    info = projection_study(case, k_projection, projection_levels, comm=comm, blending=blending)
if comm.rank == 0:
    print(format_projection_table(info))
    print(f"({time.perf_counter() - tic:.1f} s)", flush=True)
    if caught:
        print(f"{len(caught)} warning(s) during the projection study; the first:")
        print(f"  {caught[0].category.__name__}: {caught[0].message}")
# -
