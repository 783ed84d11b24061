r"""Where smooth blending loses accuracy: the interpolation error of the mapped space by cell class.

For the kite (ngsxfem's meshes, exported into ``--mesh-dir`` by ``ngs_mesh.py`` where
missing, or ours with ``--own``) at one level and the slab at ``--slab`` · T, this builds
:math:`\Theta_h`
(:math:`q_s = q_t = k`, limiter 0.5) for FE blending and for smooth blending of each
``--wb`` and prints, at :math:`\tau = 1/2`, the error of the nodal interpolant
:math:`\|I_h(u \circ \Theta_h) \circ \Theta_h^{-1} - u\|_{L^2}` (the approximation of the
space :math:`V_h^k \circ \Theta_h^{-1}`; rule of degree 2k + 8 on the deformed cells) over
the cut and inside cells, split into: cut cells; inside cells with :math:`\Theta_h = \mathrm{id}`;
deformed inside cells with :math:`|\phi|/w_b` (mean over the cell's nodes) in [0, 1)
(b = 0), [1, 1.5), [1.5, 2) (the ramp of eq. ``eq:def_b_example``), >= 2; and deformed
inside cells near the kite's centre r < 0.3, where :math:`\phi = r - 1` has its kink.

Example::

    PYTHONPATH=$PWD python benchmarks/blending_ramp.py --k 3 --level 3 --wb 0.1 0.25 0.5 \
        --mesh-dir build/ngs-meshes/kite
"""

from __future__ import annotations

import argparse
import warnings

from mpi4py import MPI

import basix
import numpy as np
from dg_circle_updown import load_mesh
from ngs_venv import ROOT, ensure_meshes

from dolfinx_st.app.cases import load_case
from dolfinx_st.app.solve import case_mesh
from dolfinx_st.geometry.blending import FEBlending, SmoothBlending
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import time_slabs


def cell_errors(case, mapping: SpaceTimeMapping, t: float, tau: float) -> np.ndarray:
    """Squared interpolation error per owned cell at reference time ``tau`` (time ``t``)."""
    space = mapping.space
    theta = space.dof_coordinates + mapping.deformation_values_at(tau)[0]
    points, weights = basix.make_quadrature(basix.CellType.triangle, 2 * space.degree + 8)
    table = np.asarray(space.element.tabulate(1, points))[:, :, :, 0]
    nodes = theta[space.cell_dofs[: space.num_owned_cells]]
    x = np.einsum("qn,cng->cqg", table[0], nodes)
    jac = np.stack([np.einsum("qn,cng->cqg", table[1 + j], nodes) for j in range(2)], axis=-1)
    det = jac[..., 0, 0] * jac[..., 1, 1] - jac[..., 0, 1] * jac[..., 1, 0]

    def u(p):
        flat = p.reshape(-1, 2)
        return case.solution(np.vstack([flat.T, np.zeros(len(flat))]), t).reshape(p.shape[:-1])

    return np.einsum(
        "q,cq->c", weights, det * (np.einsum("qn,cn->cq", table[0], u(nodes)) - u(x)) ** 2
    )


def main() -> None:
    """Print one line per blending and the ramp split for the smooth ones."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--k", type=int, default=3)
    p.add_argument("--level", type=int, default=3)
    p.add_argument("--wb", type=float, nargs="+", default=[0.1, 0.25, 0.5])
    p.add_argument("--s", type=int, default=4)
    p.add_argument("--slab", type=float, default=0.5, help="the slab at this fraction of T")
    p.add_argument("--mesh-dir", default=str(ROOT / "build" / "ngs-meshes" / "kite"))
    p.add_argument("--own", action="store_true", help="our gmsh mesh of the level instead")
    a = p.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    case = load_case("kite")
    comm = MPI.COMM_SELF
    if a.own:
        mesh = case_mesh(case, comm, a.level)
    else:
        mesh_dir = ensure_meshes("kite", a.mesh_dir, [a.level])
        mesh = load_mesh(comm, mesh_dir / f"kite_level{a.level}.npz")
    n = case.num_slabs(a.level, exact=False)
    slab = list(time_slabs(case.t_end, n, a.k))[min(n - 1, int(a.slab * n))]
    tau = 0.5
    t = slab.t_start + tau * (slab.t_end - slab.t_start)
    for wb in [0.0, *a.wb]:
        blending = FEBlending() if wb == 0 else SmoothBlending(wb, a.s)
        mapping = SpaceTimeMapping(mesh, a.k, a.k, blending=blending, distance_limiter=0.5)
        mapping.update(case.levelset, slab)
        space = mapping.space
        e2 = cell_errors(case, mapping, t, tau)
        owned = slice(0, space.num_owned_cells)
        cut, inside = (
            mapping.cut_cells[owned],
            mapping.inside_cells[owned] & ~mapping.cut_cells[owned],
        )
        dofs = space.cell_dofs[owned]
        deformed = np.abs(mapping.deformation_values_at(tau)[0][dofs]).max(axis=(1, 2)) > 0
        phi = case.levelset(np.vstack([space.dof_coordinates.T, np.zeros(space.num_dofs)]), t)[dofs]

        def norm(mask):
            return f"{np.sqrt(e2[mask].sum()):.2e} ({int(mask.sum())} cells)"

        name = "FE" if wb == 0 else f"smooth w_b = {wb}, s = {a.s}"
        print(
            f"k = {a.k}, level {a.level}, t = {t:.3f}, {name}: total {norm(cut | inside)};"
            f" cut {norm(cut)}; inside, Theta_h = id {norm(inside & ~deformed)};"
            f" inside, deformed {norm(inside & deformed)}"
        )
        if wb > 0:
            ratio = np.abs(phi).mean(axis=1) / wb
            bins = ((0, 1), (1, 1.5), (1.5, 2), (2, np.inf))
            split = [
                f"[{lo}, {hi}) {norm(inside & deformed & (ratio >= lo) & (ratio < hi))}"
                for lo, hi in bins
            ]
            centre = inside & deformed & (phi.mean(axis=1) + 1.0 < 0.3)
            print(
                "    deformed inside by |phi|/w_b: "
                + "; ".join(split)
                + f"; r < 0.3 {norm(centre)}"
            )


if __name__ == "__main__":
    main()
