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

# # The moving deformed mesh in ParaView (VTX)
#
# This demo writes the discrete space-time geometry of the kite as a time series that
# ParaView opens directly:
#
# - the kite level set $\phi = r - 1$, $r = \sqrt{(x - \rho)^2 + y^2}$,
#   $\rho = (1 - y^2)t$ on $[0, T] = [0, 0.5]$, with the mapping $\Theta_h$ of order
#   $k = q_s = q_t = 2$ and smooth blending ($w_b = 0.1$, $s = 4$; FE blending works
#   the same), slab by slab;
# - at the output times $t = t_{n-1} + \tau\Delta t$, $\tau \in \{0, \tfrac12\}$ in every
#   slab (and $t = T$), the background mesh moved by
#   $$\Theta_h(x, t) = x + \sum_{i=0}^{q_t} \ell_i(t)\,D_i(x),$$
#   a $P^2$ mesh with the topology of the background mesh;
# - $P^2$ fields on that mesh: the discrete level set $\phi_h(\cdot, t)$, the
#   blending function $b(\phi_h(\cdot, t))$, the displacement $D(t) = \Theta_h(\cdot,t) -
#   \mathrm{id}$ and the kite's $u(\cdot, t)$ as an example user field, written by
#   {py:class}`~dolfinx_st.io.MovingDomainWriter` (`dolfinx.io.VTXWriter`, ADIOS2 BP
#   format, the geometry is re-written at every step).
#
# The writer creates ONE $P^2$ mesh; for each output time it moves the geometry nodes in
# place to $\Theta_h(\cdot, t)$ and copies the field values, then writes. The level set
# $\phi_h \circ \Theta_h^{-1}$ on the moved mesh has its zero contour on the discrete
# interface $\partial\Omega_h(t) = \Theta_h(\partial\Omega^{lin}(t), t)$.
#
# Level 2 ($h = 0.225$, 16 slabs); `DOLFINX_ST_DEMO_SMALL=1` uses level 1 and 4 slabs.
# Output: `out_moving_geometry_vtx/kite.bp`.

# ## Parameters

# +
import os
from pathlib import Path

from mpi4py import MPI

import numpy as np
from dolfinx import fem

from dolfinx_st import SmoothBlending, SpaceTimeMapping, create_box_mesh, load_case, time_slabs
from dolfinx_st.io import MovingDomainWriter

small = os.environ.get("DOLFINX_ST_DEMO_SMALL") == "1"
k = 2
level = 1 if small else 2
blending = SmoothBlending(0.1, 4)  # or FEBlending()
output_taus = (0.0, 0.5)
out = Path("out_moving_geometry_vtx")
comm = MPI.COMM_WORLD
case = load_case("kite")
slabs = list(time_slabs(case.t_end, case.num_slabs(level), k))
if small:
    slabs = slabs[:4]
# -

# The mapping, a user field $u(\cdot, t)$ given as a callable `t -> Function` on the
# background mesh, and the writer.

# +
mesh = create_box_mesh(comm, *case.box, case.mesh_size(level))
mapping = SpaceTimeMapping(mesh, k, k, blending=blending)
U = fem.functionspace(mesh, ("Lagrange", k))


def u_at(t: float) -> fem.Function:
    u = fem.Function(U, name="u")
    u.interpolate(lambda x: case.solution(x, t))
    return u


path = out / "kite.bp"
writer = MovingDomainWriter(comm, path, mapping, fields={"u": u_at})
if comm.rank == 0:
    print(f"level {level}: h = {case.mesh_size(level)}, {len(slabs)} slabs, k = {k}")
# -

# Loop over the slabs; on each, rebuild $\Theta_h$ and write the output times. As a check,
# the geometry moved in place is compared with a freshly built
# `mapping.deformed_mesh(t)` at the first output time of every slab.

# +
max_geometry_mismatch = 0.0
for slab in slabs:
    mapping.update(case.levelset, slab)
    taus = output_taus + ((1.0,) if slab is slabs[-1] else ())
    for tau in taus:
        t = float(slab.to_physical(tau))
        writer.write(t)
        if tau == output_taus[0]:
            fresh = mapping.deformed_mesh(t).geometry.x
            mismatch = np.max(np.abs(fresh - writer.mesh.geometry.x), initial=0.0)
            max_geometry_mismatch = max(max_geometry_mismatch, float(mismatch))
writer.close()
max_geometry_mismatch = comm.allreduce(max_geometry_mismatch, op=MPI.MAX)
comm.barrier()
# -

# What was written: the BP directory with its data and metadata files.

# +
if comm.rank == 0:
    files = sorted(p for p in path.iterdir() if p.is_file())
    assert files, f"{path} is empty"
    size = sum(p.stat().st_size for p in files)
    print(f"{writer.num_writes} steps, t = 0 ... {slabs[-1].t_end}")
    print(f"in-place geometry vs deformed_mesh(t): max difference {max_geometry_mismatch:.1e}")
    print(f"wrote {path}/ ({len(files)} files, {size / 1024:.0f} KiB)")
    print(
        f"Open in ParaView: File > Open > {path.resolve()} (reader 'ADIOS2VTXReader'), then\n"
        "Apply; colour by phi_h, blending, deformation or u, use the time controls to play\n"
        "the motion, and Contour phi_h = 0 to see the discrete interface. For the curved P2\n"
        "cells set 'Nonlinear Subdivision Level' (Display, advanced) to 2 or more."
    )
    assert max_geometry_mismatch < 1e-12
# -
