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
# - three $P^2$ fields on that mesh: the discrete level set $\phi_h(\cdot, t)$, the
#   blending function $b(\phi(\cdot, t))$ and the displacement $D(t) = \Theta_h(\cdot,t) -
#   \mathrm{id}$, written with `dolfinx.io.VTXWriter` (ADIOS2 BP format, the geometry is
#   re-written at every step).
#
# ONE deformed mesh is created; for each output time its geometry nodes are overwritten
# in place and the field values copied, then `writer.write(t)`. The level set
# $\phi_h \circ \Theta_h^{-1}$ on the moved mesh has its zero contour on the discrete
# interface $\partial\Omega_h(t) = \Theta_h(\partial\Omega^{lin}(t), t)$.
#
# Level 2 ($h = 0.225$, 16 slabs); `DOLFINX_ST_DEMO_SMALL=1` uses level 1 and 4 slabs.
# Output: `out_moving_geometry_vtx/kite.bp`.

# +
import os
from pathlib import Path

from mpi4py import MPI

import dolfinx
import numpy as np
from dolfinx import fem

from dolfinx_st import (
    FEBlending,
    SmoothBlending,
    SpaceTimeMapping,
    create_box_mesh,
    load_case,
    smooth_blending_function,
    time_slabs,
)
from dolfinx_st.geometry.levelset import evaluate_levelset

small = os.environ.get("DOLFINX_ST_DEMO_SMALL") == "1"
comm = MPI.COMM_WORLD
case = load_case("kite")
k = 2
level = 1 if small else 2
blending = SmoothBlending(0.1, 4)  # or FEBlending()
output_taus = (0.0, 0.5)
slabs = list(time_slabs(case.t_end, case.num_slabs(level), k))
if small:
    slabs = slabs[:4]
out = Path("out_moving_geometry_vtx")
if comm.rank == 0:
    out.mkdir(exist_ok=True)
comm.barrier()
# -

# The background mesh, the mapping on the first slab, and the one deformed mesh that all
# output steps reuse. {py:meth}`~dolfinx_st.SpaceTimeMapping.deformed_mesh` builds the
# $P^{q_s}$ geometry with `fem.interpolate_geometry`; we keep the map from geometry nodes
# to $P^{q_s}$ dofs that it uses: geometry node `geometry_dofs[c, j]` of cell `c` sits at
# the dof `space.cell_dofs[c, j]`.

# +
mesh = create_box_mesh(comm, *case.box, case.mesh_size(level))
mapping = SpaceTimeMapping(mesh, k, k, blending=blending)
mapping.update(case.levelset, slabs[0])
space = mapping.space
gdim = space.gdim
moved = mapping.deformed_mesh(slabs[0].t_start)
geometry_dofs = np.asarray(moved.geometry.dofmaps[0][: space.num_cells])
# -

# The fields live on the moved mesh. Same topology and same element, so the dofmaps
# should agree with those of the background spaces; we check, and otherwise map the dofs
# cell by cell.

# +
V = fem.functionspace(moved, ("Lagrange", k))
W = fem.functionspace(moved, ("Lagrange", k, (gdim,)))
phi_out = fem.Function(V, name="phi_h")
b_out = fem.Function(V, name="blending")
d_out = fem.Function(W, name="displacement")

moved_dofs = np.asarray(V.dofmap.list[: space.num_cells])
same_layout = np.array_equal(moved_dofs, space.cell_dofs)
same_layout = bool(comm.allreduce(int(same_layout), op=MPI.MIN))
to_moved = np.arange(space.num_dofs)  # background dof -> dof on the moved mesh
if not same_layout:
    to_moved[space.cell_dofs.ravel()] = moved_dofs.ravel()
if comm.rank == 0:
    print(f"level {level}: h = {case.mesh_size(level)}, {len(slabs)} slabs, k = {k}")
    print(f"dofmap of V on the moved mesh equals the background dofmap: {same_layout}")


def write_fields(t: float) -> None:
    """Move the geometry to Theta_h(., t) and copy phi_h, b and D into the output fields."""
    displacement = mapping.deformation_at(t).x.array.reshape(-1, gdim)
    theta = space.dof_coordinates + displacement
    moved.geometry.x[geometry_dofs.ravel(), :gdim] = theta[space.cell_dofs.ravel()]
    if isinstance(blending, FEBlending):
        b = np.ones(space.num_dofs)  # b = 0 on the dofs of the active cells
        b[space.cell_dofs[mapping.active_cells]] = 0.0
    else:
        phi = evaluate_levelset(case.levelset, space.dof_coordinates, t)
        b = smooth_blending_function(phi, blending.width, blending.smoothness)
    phi_out.x.array[to_moved] = mapping.levelset.function_at(t).x.array
    b_out.x.array[to_moved] = b
    d_out.x.array.reshape(-1, gdim)[to_moved] = displacement


# -

# Loop over the slabs; on each, rebuild $\Theta_h$ and write the output times. As a check,
# the geometry moved in place is compared with a freshly built
# `mapping.deformed_mesh(t)` at the first output time of every slab.

# +
path = out / "kite.bp"
writer = dolfinx.io.VTXWriter(comm, path, [phi_out, b_out, d_out], engine="BPFile")
num_steps = 0
max_geometry_mismatch = 0.0
max_displacement = 0.0
for slab in slabs:
    mapping.update(case.levelset, slab)
    taus = output_taus + ((1.0,) if slab is slabs[-1] else ())
    for tau in taus:
        t = float(slab.to_physical(tau))
        write_fields(t)
        if tau == output_taus[0]:
            fresh = mapping.deformed_mesh(t).geometry.x
            mismatch = np.max(np.abs(fresh - moved.geometry.x), initial=0.0)
            max_geometry_mismatch = max(max_geometry_mismatch, float(mismatch))
        max_displacement = max(max_displacement, float(np.max(np.abs(d_out.x.array), initial=0.0)))
        writer.write(t)
        num_steps += 1
writer.close()
max_geometry_mismatch = comm.allreduce(max_geometry_mismatch, op=MPI.MAX)
max_displacement = comm.allreduce(max_displacement, op=MPI.MAX)
# -

# What was written: the BP directory with its data and metadata files.

# +
if comm.rank == 0:
    files = sorted(p for p in path.iterdir() if p.is_file())
    assert files, f"{path} is empty"
    size = sum(p.stat().st_size for p in files)
    num_nodes = mesh.topology.index_map(0).size_global
    print(f"{num_steps} steps, t = 0 ... {slabs[-1].t_end}; max |D| = {max_displacement:.3e}")
    print(f"in-place geometry vs deformed_mesh(t): max difference {max_geometry_mismatch:.1e}")
    print(f"wrote {path}/ ({len(files)} files, {size / 1024:.0f} KiB):")
    for p in files:
        print(f"  {p.name:10s} {p.stat().st_size:>10d} bytes")
    print(f"({num_nodes} mesh vertices)")
    print(
        f"Open in ParaView: File > Open > {path.resolve()} (reader 'ADIOS2VTXReader'), then\n"
        "Apply; colour by phi_h, blending or displacement, use the time controls to play the\n"
        "motion, and Contour phi_h = 0 to see the discrete interface. For the curved P2\n"
        "cells set 'Nonlinear Subdivision Level' (Display, advanced) to 2 or more."
    )
    assert max_geometry_mismatch < 1e-12
# -
