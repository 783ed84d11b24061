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

# # Blending functions and deformation magnitudes on the kite
#
# This demo draws the paper's figure `fig:blending_def_examples`:
#
# - the kite level set $\phi = r - 1$, $r = \sqrt{(x - \rho)^2 + y^2}$,
#   $\rho = (1 - y^2)t$, at one time $t = 0.39$ inside a slab, with the mapping
#   $\Theta_h$ of order $k = q_s = q_t = 2$ on level $i = 3$ ($h = 0.1125$,
#   $\Delta t = 0.015625$);
# - top row: the smooth blending function $b(\phi(x, t))$ of eq. `eq:def_b_example`,
#   $$b = \begin{cases} 0 & |\phi| \le w_b,\\ \pi_s\big((|\phi| - w_b)/w_b\big) &
#     w_b < |\phi| \le 2w_b,\\ 1 & 2w_b < |\phi|,\end{cases}\qquad
#     \pi_s(x) = \begin{cases} 2^{s-1}x^s & x \le \tfrac12,\\ 1 - 2^{s-1}(1-x)^s &
#     x > \tfrac12,\end{cases}$$
#   for $w_b = 0.1$ and $w_b = 0.2$ ($s = 4$), and for the FE blending the band of active
#   (cut) cells $\mathcal{T}^\Gamma_{b1}$ on which the deformation lives ($b \equiv 0$
#   there, the extension $\mathcal{E}_1$ is zero at all other dofs);
# - bottom row: the deformation magnitude
#   $$|\Theta_h(x, t) - x| = \Big|\sum_i \ell_i(t) D_i(x)\Big|$$
#   at the $P^{q_s}$ dofs, on one colour scale for the three blendings;
# - the curves $\pi_s$ for $s = 2, 4, 10$ and a cut of $|\Theta_h - \mathrm{id}|$ along
#   the line $y = 0$.
#
# The plots use matplotlib only (no pyvista): each $P^2$ triangle is split into four
# sub-triangles through its edge midpoints, so every $P^2$ dof value is drawn. Under MPI
# the plotting data of the owned cells is gathered on rank 0. The picture goes to
# `out_blending_pictures/blending_deformation.png`. `DOLFINX_ST_DEMO_SMALL=1` uses level 2.

# +
import os
import time
from pathlib import Path

from mpi4py import MPI

import numpy as np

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
level = 2 if small else 3
t_plot = 0.39
smoothness = 4
blendings = [SmoothBlending(0.1, smoothness), SmoothBlending(0.2, smoothness), FEBlending()]
out = Path("out_blending_pictures")
if comm.rank == 0:
    out.mkdir(exist_ok=True)
# -

# The slab $I_n$ that contains $t$ on this level, and the background mesh.

# +
h, dt = case.mesh_size(level), case.time_step(level)
slab = next(s for s in time_slabs(case.t_end, case.num_slabs(level), k) if s.t_end >= t_plot)
tau = float(slab.to_reference(t_plot))
mesh = create_box_mesh(comm, *case.box, h)
if comm.rank == 0:
    print(f"level {level}: h = {h}, dt = {dt}, slab {slab.index} = [{slab.t_start}, {slab.t_end}]")
    print(f"t = {t_plot} (tau = {tau:.3f} in the slab)")
# -

# For each blending we build $\Theta_h$ on the slab and collect, per owned cell, the
# $P^2$ node coordinates, $b$, $|D(t)|$, the exact $\phi(\cdot, t)$ and the active-cell
# flag. {py:class}`~dolfinx_st.SpaceTimeMapping` keeps all arrays for owned and ghost
# cells; the owned ones come first.

# +
# P2 triangle (basix order: vertices 0, 1, 2, then the midpoints of edges (1,2), (0,2),
# (0,1)) split into four sub-triangles; P1 uses the cell itself.
SUB_TRIANGLES = {
    1: np.array([[0, 1, 2]]),
    2: np.array([[0, 5, 4], [1, 3, 5], [2, 4, 3], [3, 4, 5]]),
}


def plotting_data(mapping: SpaceTimeMapping, blending, t: float) -> dict[str, np.ndarray]:
    """Per owned cell: node coordinates and nodal values of b, |D(t)|, phi(t); cell flags."""
    space = mapping.space
    owned = np.arange(space.num_owned_cells)
    dofs = space.cell_dofs[owned]
    x = space.dof_coordinates
    phi = evaluate_levelset(case.levelset, x, t)
    if isinstance(blending, SmoothBlending):
        b = smooth_blending_function(phi, blending.width, blending.smoothness)
    else:
        b = np.ones(space.num_dofs)  # FE blending: b = 0 exactly on the active cells
    magnitude = np.linalg.norm(mapping.deformation_at(t).x.array.reshape(-1, space.gdim), axis=1)
    return {
        "x": x[dofs],
        "b": b[dofs],
        "deformation": magnitude[dofs],
        "phi": phi[dofs],
        "active": mapping.active_cells[owned].astype(np.float64),
    }


def gather(data: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """Concatenate the per-cell arrays of all ranks on rank 0 (collective)."""
    gathered = {key: comm.gather(value, root=0) for key, value in data.items()}
    if comm.rank != 0:
        return None
    return {key: np.concatenate(parts) for key, parts in gathered.items()}


results = []
for blending in blendings:
    tic = time.perf_counter()
    mapping = SpaceTimeMapping(mesh, k, k, blending=blending)
    mapping.update(case.levelset, slab)
    n_active = comm.allreduce(mapping.owned_active_cells.size, op=MPI.SUM)
    local = plotting_data(mapping, blending, t_plot)
    max_d = comm.allreduce(float(np.max(local["deformation"], initial=0.0)), op=MPI.MAX)
    data = gather(local)
    if comm.rank == 0:
        if isinstance(blending, SmoothBlending):
            name = f"smooth w_b = {blending.width:g}, s = {blending.smoothness}"
            label = f"smooth $w_b = {blending.width:g}$, $s = {blending.smoothness}$"
        else:
            name = label = "FE blending"
        results.append({"label": label, "fe": isinstance(blending, FEBlending), **data})
        print(
            f"{name:>22}: {n_active:5d} active cells, max |D(t)| = {max_d:.3e}, "
            f"{time.perf_counter() - tic:.2f} s"
        )
# -

# On rank 0: one triangulation with shared nodes (merged by coordinates) for all
# panels, then the $2 \times 4$ figure. Note that $\Theta_h$ fixes the mesh vertices:
# there $\phi^{lin} = \phi_h$, so $d_{h,i} = 0$ and $|D| = 0$; the deformation lives on
# the edge-midpoint dofs, which gives the dotted look of the bottom row (a plot of the
# vertex values alone would be blank).

# +
if comm.rank == 0:
    import matplotlib.pyplot as plt
    from matplotlib.tri import LinearTriInterpolator, Triangulation

    first = results[0]
    num_cells, nodes_per_cell, _ = first["x"].shape
    local_sub = SUB_TRIANGLES[k]
    all_x = first["x"].reshape(-1, 2)
    points, node = np.unique(np.round(all_x, 12), axis=0, return_inverse=True)
    node = node.reshape(num_cells, nodes_per_cell)
    tri = Triangulation(points[:, 0], points[:, 1], node[:, local_sub].reshape(-1, 3))
    edges = Triangulation(points[:, 0], points[:, 1], node[:, :3])  # the P1 cells

    def nodal(values: np.ndarray) -> np.ndarray:
        """Per-cell nodal values to values at the merged points."""
        f = np.zeros(points.shape[0])
        f[node.ravel()] = values.ravel()
        return f

    phi = nodal(first["phi"])
    vmax = max(np.max(r["deformation"]) for r in results)
    fig, axes = plt.subplots(
        2, 4, figsize=(17, 7.2), layout="constrained", gridspec_kw={"width_ratios": [1, 1, 1, 0.95]}
    )
    for col, r in enumerate(results):
        top, bottom = axes[0, col], axes[1, col]
        if r["fe"]:
            cell_b = np.repeat(1.0 - r["active"], local_sub.shape[0])
            im_b = top.tripcolor(tri, facecolors=cell_b, cmap="viridis", vmin=0, vmax=1)
        else:
            im_b = top.tripcolor(
                tri, nodal(r["b"]), shading="gouraud", cmap="viridis", vmin=0, vmax=1
            )
        im_d = bottom.tripcolor(
            tri, nodal(r["deformation"]), shading="gouraud", cmap="magma", vmin=0, vmax=vmax
        )
        for ax in (top, bottom):
            ax.triplot(edges, color="white", lw=0.15, alpha=0.5)
            ax.tricontour(tri, phi, levels=[0.0], colors="red", linewidths=0.9)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
        top.set_title(("active cells (b = 0), " if r["fe"] else "b, ") + r["label"], fontsize=10)
        bottom.set_title(r"$|\Theta_h - \mathrm{id}|$, " + r["label"], fontsize=10)
    fig.colorbar(im_b, ax=axes[0, :3], label="b")
    fig.colorbar(im_d, ax=axes[1, :3], label=r"$|D(t)|$")

    s_axis = axes[0, 3]
    xs = np.linspace(0.0, 1.0, 201)
    for s in (2, 4, 10):
        c = 2.0 ** (s - 1)
        s_axis.plot(
            xs, np.where(xs <= 0.5, c * xs**s, 1.0 - c * (1.0 - xs) ** s), label=rf"$\pi_{{{s}}}$"
        )
    s_axis.set_xlabel("x")
    s_axis.set_title(r"$\pi_s(x)$", fontsize=10)
    s_axis.legend(loc="lower right")
    s_axis.set_box_aspect(1)

    cut = axes[1, 3]
    xs = np.linspace(case.box[0][0], case.box[1][0], 1500)
    for r in results:
        profile = LinearTriInterpolator(tri, nodal(r["deformation"]))(xs, np.zeros_like(xs))
        cut.plot(xs, profile, label=r["label"])
    for x_interface in (t_plot - 1.0, t_plot + 1.0):  # phi(x, 0, t) = 0 at x = rho -+ 1
        cut.axvline(x_interface, color="red", lw=0.7, ls=":")
    cut.set_xlabel("x (y = 0)")
    cut.set_title(r"$|\Theta_h - \mathrm{id}|$ along $y = 0$", fontsize=10)
    cut.legend(fontsize=7)
    cut.set_box_aspect(1)
    fig.suptitle(f"kite, k = {k}, level {level} (h = {h:g}, dt = {dt:g}), t = {t_plot}")
    path = out / "blending_deformation.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"picture: {path}")
# -
