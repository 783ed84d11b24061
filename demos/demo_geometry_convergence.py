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

# +
import os

from mpi4py import MPI

from dolfinx_st import FEBlending, SmoothBlending, geometry_study, load_case
from dolfinx_st.app.cli import format_geometry_table

num_levels = int(os.environ.get("DOLFINX_ST_DEMO_LEVELS", "4"))
orders = [int(k) for k in os.environ.get("DOLFINX_ST_DEMO_ORDERS", "1,2,3").split(",")]
comm = MPI.COMM_WORLD
case = load_case("kite")
# -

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
