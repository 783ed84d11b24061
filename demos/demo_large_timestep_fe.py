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

# # FE blending with a large time step: $\nabla\tilde\Psi$ against $\nabla\Theta_h$
#
# This demo reproduces the paper's figure `fig:PsiTheta_bound_exps` (section "Boundedness
# of $\nabla\Psi$ under general space-time refinements for the FE blending"):
#
# - the kite with FE blending, $q_s = 2$, $q_t = 1$, a fixed large time step
#   $\Delta t = T$ (one slab) or $\Delta t = T/2$, and spatial refinement only,
#   $h = 0.9\cdot 2^{-i}$, $i = 1, \dots, 5$;
# - the discrete mapping: $\|\nabla(\Theta_h - \mathrm{id})\|_\infty$ on the active cells
#   ({py:func}`~dolfinx_st.mapping_errors`), which decays like $h$: the distances are only
#   computed at the time nodes, where $\phi_h$ interpolates $\phi$ without a time error;
# - an approximation $\tilde\Psi$ of the ideal FE-blended mapping at the middle time
#   $t_m$ of each slab: the ideal distance $d$ of eq. `ddef`,
#   $$\phi\big(x + d(x)\nabla\phi(x, t_m), t_m\big) = \phi^{lin}(x, t_m),$$
#   is sampled at the $P^2$ nodes of the active (cut) cells $\mathcal{T}^\Gamma_{b1}$,
#   $\tilde\Psi - \mathrm{id} = d\,\nabla\phi$ is interpolated into $P^2$ there (mean at
#   shared nodes) and extended by zero ($\mathcal{E}_1$). Since $\phi^{lin}(\cdot, t_m)$ is
#   the linear-in-time interpolant, $d = O(\Delta t^2)$ does not vanish at the edge of the
#   band, and the cut-off to zero within one cell layer gives
#   $$\|\nabla(\tilde\Psi - \mathrm{id})\|_\infty \sim \Delta t^2/h \to \infty;$$
# - the stabilised space-time $L^2$ projection with $k_s = 2$, $k_t = 1$
#   ({py:class}`~dolfinx_st.discretisation.projection.SpaceTimeL2Projection`), whose error
#   $\|u - u_h\|_{L^2(Q_h)}$ stays at the level of the fixed time error.
#
# The paper needs fine meshes to see the $1/h$ growth; here it starts at $i = 3$
# ($\Delta t = T$) and $i = 4$ ($\Delta t = T/2$). The default ($i \le 5$) takes about
# 20 s on one core; `DOLFINX_ST_DEMO_LEVELS=6` adds $i = 6$ (about a minute more),
# `DOLFINX_ST_DEMO_SMALL=1` runs $i = 1, 2$. On the coarsest mesh the ghost penalty may
# warn that the deformed patch pull-back fell back to the affine one at a few points.
# Plot: `out_large_timestep_fe/grad_psi_theta.png`.

# +
import os
import time
from pathlib import Path

from mpi4py import MPI

import basix
import numpy as np

from dolfinx_st import (
    FEBlending,
    SpaceTimeMapping,
    create_box_mesh,
    eoc,
    ideal_distance,
    load_case,
    mapping_errors,
    oswald_average,
    time_slabs,
)
from dolfinx_st.discretisation.projection import SpaceTimeL2Projection
from dolfinx_st.geometry.errors import evaluate_vector_field

small = os.environ.get("DOLFINX_ST_DEMO_SMALL") == "1"
num_levels = 2 if small else int(os.environ.get("DOLFINX_ST_DEMO_LEVELS", "5"))
comm = MPI.COMM_WORLD
case = load_case("kite")
qs, qt = 2, 1  # geometry orders
ks, kt = 2, 1  # orders of the projected u_h
slab_counts = (1, 2)  # dt = T and dt = T/2
levels = range(1, num_levels + 1)
out = Path("out_large_timestep_fe")
if comm.rank == 0:
    out.mkdir(exist_ok=True)
# -

# ## $\tilde\Psi$ and the gradient maximum
#
# `max_gradient` takes the maximum Frobenius norm of the gradient of a vector $P^{q_s}$
# field over the Gauss points (degree $q_s + 1$, as in
# {py:func}`~dolfinx_st.mapping_errors`) of the owned cells that touch a non-zero dof:
# the active cells and their neighbours, where the extension by zero happens.

# +
reference_points, _ = basix.make_quadrature(basix.CellType.triangle, qs + 1)


def max_gradient(space, dof_values: np.ndarray, touched: np.ndarray) -> float:
    """max |grad f|_F over the Gauss points of owned cells with a touched dof (collective)."""
    owned = np.arange(space.num_owned_cells)
    cells = owned[np.any(touched[space.cell_dofs[owned]], axis=1)]
    nq = reference_points.shape[0]
    _, grads = evaluate_vector_field(
        space,
        dof_values,
        np.repeat(cells, nq),
        np.tile(reference_points, (cells.size, 1)),
        gradient=True,
    )
    local = float(np.max(np.sqrt(np.sum(grads**2, axis=(1, 2))), initial=0.0))
    return comm.allreduce(local, op=MPI.MAX)


def ideal_fe_blended_mapping(mapping: SpaceTimeMapping, tau: float = 0.5):
    r"""Dofs of Psi~ - id at reference time tau (FE blending) and max |d| (collective)."""
    space, slab = mapping.space, mapping.slab
    t = float(slab.to_physical(tau))
    cells = mapping.owned_active_cells
    nodes = space.dof_coordinates[space.cell_dofs[cells]]  # (nc, nn, gdim)
    vertex_values = mapping.levelset.vertex_values_at(tau)[0, cells]  # phi_lin(., t)
    target = np.einsum("jv,cv->cj", space.node_barycentric, vertex_values)
    d, direction = ideal_distance(
        case.levelset,
        case.levelset_gradient,
        nodes.reshape(-1, space.gdim),
        t,
        target.ravel(),
    )
    per_cell = (d[:, None] * direction).reshape(cells.size, -1, space.gdim)
    values, count = oswald_average(space.dof_index_map, space.cell_dofs[cells], per_cell)
    max_d = comm.allreduce(float(np.max(np.abs(d), initial=0.0)), op=MPI.MAX)
    return values, count > 0, max_d


# -

# ## The study
#
# For each time step and mesh: all slabs, on each the mapping, its gradient, $\tilde\Psi$
# at the middle of the slab and the projection; maxima over the slabs, the squared
# $L^2(Q_h^n)$ errors summed.

# +
studies = {}
for n_slabs in slab_counts:
    rows = []
    for i in levels:
        tic = time.perf_counter()
        h = 0.9 * 2.0**-i
        mesh = create_box_mesh(comm, *case.box, h)
        mapping = SpaceTimeMapping(mesh, qs, qt, blending=FEBlending())
        projection = SpaceTimeL2Projection(mapping, ks, kt)
        row = {"i": i, "h": h, "grad_theta": 0.0, "grad_psi": 0.0, "grad_theta_mid": 0.0}
        row.update(max_d=0.0, err_sq=0.0, active=0)
        for slab in time_slabs(case.t_end, n_slabs, qt):
            mapping.update(case.levelset, slab)
            measures = mapping_errors(mapping, case.levelset, case.levelset_gradient)
            psi, touched, max_d = ideal_fe_blended_mapping(mapping)
            theta_mid = mapping.deformation_at(float(slab.to_physical(0.5))).x.array
            theta_mid = theta_mid.reshape(-1, mapping.space.gdim)
            row["grad_theta"] = max(row["grad_theta"], measures["deformation_gradient"])
            row["grad_psi"] = max(row["grad_psi"], max_gradient(mapping.space, psi, touched))
            row["grad_theta_mid"] = max(
                row["grad_theta_mid"], max_gradient(mapping.space, theta_mid, touched)
            )
            row["max_d"] = max(row["max_d"], max_d)
            row["err_sq"] += projection.solve(case.solution).error_squared
            active = comm.allreduce(mapping.owned_active_cells.size, op=MPI.SUM)
            row["active"] = max(row["active"], active)
        row["err_Q"] = float(np.sqrt(row["err_sq"]))
        row["cells"] = mesh.topology.index_map(mesh.topology.dim).size_global
        row["seconds"] = comm.allreduce(time.perf_counter() - tic, op=MPI.MAX)
        rows.append(row)
        if comm.rank == 0:
            print(f"  dt = T/{n_slabs}, i = {i}: {row['seconds']:.1f} s", flush=True)
    studies[n_slabs] = rows
# -

# The tables: the rates of $\nabla\Theta_h$ tend to $1$, those of $\nabla\tilde\Psi$ to
# $-1$ (growth like $1/h$), while the $L^2(Q_h)$ error stays put. The column
# `|grad Th|mid` is $\nabla(\Theta_h - \mathrm{id})$ at $t_m$ measured like
# $\tilde\Psi$ (active cells and neighbours), for a like-for-like comparison.

# +
if comm.rank == 0:
    for n_slabs, rows in studies.items():
        h = [r["h"] for r in rows]
        rate_theta = eoc([r["grad_theta"] for r in rows], h)
        rate_psi = eoc([r["grad_psi"] for r in rows], h)
        dt = case.t_end / n_slabs
        print(f"\nkite, FE blending, q_s = {qs}, q_t = {qt}, dt = T/{n_slabs} = {dt}")
        print(
            f"{'i':>2} {'h':>9} {'cells':>7} {'active':>6} {'|grad Th|':>10} {'eoc':>5} "
            f"{'|grad Th|mid':>12} {'|grad Psi~|':>11} {'eoc':>5} {'max|d|':>9} "
            f"{'L2(Q_h)':>9} {'sec':>6}"
        )
        for r, a, b in zip(rows, rate_theta, rate_psi, strict=True):
            ea = "" if np.isnan(a) else f"{a:.2f}"
            eb = "" if np.isnan(b) else f"{b:.2f}"
            print(
                f"{r['i']:>2} {r['h']:>9.3e} {r['cells']:>7} {r['active']:>6} "
                f"{r['grad_theta']:>10.3e} {ea:>5} {r['grad_theta_mid']:>12.3e} "
                f"{r['grad_psi']:>11.3e} {eb:>5} {r['max_d']:>9.2e} {r['err_Q']:>9.3e} "
                f"{r['seconds']:>6.1f}"
            )
# -

# The plot in the layout of the paper: one panel per time step, semilogarithmic over $i$,
# with the slopes $O(h)$ and $O(1/h)$.

# +
if comm.rank == 0:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(studies), figsize=(5.2 * len(studies), 4.2), sharey=True)
    for ax, (n_slabs, rows) in zip(np.atleast_1d(axes), studies.items(), strict=True):
        i = np.array([r["i"] for r in rows])
        psi = np.array([r["grad_psi"] for r in rows])
        theta = np.array([r["grad_theta"] for r in rows])
        ax.semilogy(i, psi, "o-", label=r"$\|\nabla(\tilde\Psi - \mathrm{id})\|_\infty$")
        ax.semilogy(i, theta, "s-", label=r"$\|\nabla(\Theta_h - \mathrm{id})\|_\infty$")
        ax.semilogy(i, [r["err_Q"] for r in rows], "^-", label=r"interp. err. $L^2(Q_h)$")
        ax.semilogy(i, theta[-1] * 2.0 ** (i[-1] - i), "k--", lw=0.8, label="$O(h)$")
        tail = i[-3:]  # the asymptotic part
        ax.semilogy(tail, psi[-1] * 2.0 ** (tail - i[-1]), "k:", lw=0.8, label="$O(1/h)$")
        ax.set_xlabel("$i$  ($h = 0.9 \\cdot 2^{-i}$)")
        ax.set_xticks(i)
        ax.set_title(rf"$\Delta t = T/{n_slabs}$" if n_slabs > 1 else r"$\Delta t = T$")
        ax.grid(True, which="both", alpha=0.3)
    np.atleast_1d(axes)[0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"kite, FE blending, $q_s = {qs}$, $q_t = {qt}$, $k_s = {ks}$, $k_t = {kt}$")
    fig.tight_layout()
    path = out / "grad_psi_theta.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"\nplot: {path}")
# -
