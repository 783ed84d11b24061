"""Where the ghost penalty's deformed pull-back has no inverse: the cells, measured.

For one slab of a DG case (default: the middle one) and the penalty's time points, every
penalty patch side (the points of T_j pulled back through the neighbour's deformed map
Phi_o = F_o + D_o) is classified by the shape of T_o (inradius / h), the reference
distance of T_j's points from T_o, |grad_x D_o| in T_o and on T_j (the polynomial
extension), min det(I + grad_x D_o) on T_j, and whether T_o lies in the neighbour layer
of the FE blending (D != 0, not active). The table gives "sides with a point without
pull-back / all sides" per bin.

    .venv/bin/python benchmarks/penalty_folds.py --case sphere3d --k 2 --level 2
    .venv/bin/python benchmarks/penalty_folds.py --case sphere3d --k 2 --level 2 --mesh structured
    .venv/bin/python benchmarks/penalty_folds.py ... --no-netgen   # gmsh Delaunay as before
    .venv/bin/python benchmarks/penalty_folds.py ... --layer-extension hierarchical  # before

Measured (sphere3d k = 2, slab 9 of 16 at level 2): gmsh Delaunay 90 of 25 044 sides fail
(893 points), all with T_j cut and T_o in the neighbour layer; the failure rate is 4.7 % for
inradius/h < 0.06, 0 for > 0.15; |grad D_o| in T_o is >= 0.3 at 81 of the 90 (254 of all
sides); min det(I + grad D_o) on T_j < 0.5 at 90 of 92 failing. With Netgen's optimiser 3
sides, on the structured mesh none.
"""

from __future__ import annotations

import argparse

from mpi4py import MPI

import basix
import numpy as np

from dolfinx_st._inverse_map import continued_pull_back, det_small
from dolfinx_st.app.cases import load_case
from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.app.solve import case_mesh
from dolfinx_st.discretisation.ghost_penalty import band_facets
from dolfinx_st.discretisation.patch_matrices import _PatchData
from dolfinx_st.geometry.blending import FEBlending
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import gauss_legendre, time_slabs


def _inradius_over_h(space) -> np.ndarray:
    vertices, tdim = space.cell_vertices, space.tdim
    volume = np.abs(np.linalg.det(space.jacobians)) / (2 if tdim == 2 else 6)
    facets = []
    for f in basix.topology(space.element.cell_type)[tdim - 1]:
        p = vertices[:, f]
        if tdim == 3:
            facets.append(
                0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
            )
        else:
            facets.append(np.linalg.norm(p[:, 1] - p[:, 0], axis=1))
    return tdim * volume / np.sum(facets, axis=0) / space.cell_diameters


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default="sphere3d")
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--level", type=int, default=1)
    parser.add_argument("--slab", type=int, default=None)
    parser.add_argument("--mesh", choices=["unstructured", "structured"], default="unstructured")
    parser.add_argument("--no-netgen", action="store_true", help="gmsh without Netgen's optimiser")
    parser.add_argument(
        "--layer-extension",
        choices=["matched", "hierarchical"],
        default="matched",
        help="FE blending's extension into the neighbour layer at q_s = 2 (the former: "
        "hierarchical)",
    )
    args = parser.parse_args()
    case = load_case(args.case)
    comm = MPI.COMM_SELF
    if args.no_netgen:
        import gmsh

        generate = gmsh.model.mesh.generate

        def without_netgen(dim: int = 3) -> None:
            gmsh.option.setNumber("Mesh.OptimizeNetgen", 0)
            generate(dim)

        gmsh.model.mesh.generate = without_netgen
    if args.mesh == "structured":
        mesh = create_box_mesh(comm, *case.box, case.mesh_size(args.level), kind="structured")
    else:
        mesh = case_mesh(case, comm, args.level)
    k = args.k
    mapping = SpaceTimeMapping(
        mesh,
        k,
        k,
        blending=FEBlending(),
        distance_limiter=case.distance_limiter,
        layer_extension=args.layer_extension,
    )
    space = mapping.space
    tdim, ge = space.tdim, space.element
    quality = _inradius_over_h(space)
    slabs = list(time_slabs(case.t_end, case.num_slabs(args.level), k))
    slab = slabs[(args.slab or len(slabs) // 2 + 1) - 1]
    mapping.update(case.phi, slab)
    cut, inside, active = mapping.cut_cells, mapping.inside_cells, mapping.active_cells
    _, pairs = band_facets(mesh, cut, cut | inside)
    deformation = np.stack([d.x.array.reshape(-1, space.gdim) for d in mapping.deformation])
    deformed = np.zeros(space.num_cells, dtype=np.bool_)
    for d in deformation:
        deformed |= np.any(d[space.cell_dofs] != 0, axis=(1, 2))
    layer = deformed & ~active
    g, _ = gauss_legendre(k + 1)
    basis = slab.basis(g)
    element = basix.create_element(
        basix.ElementFamily.P, ge.cell_type, k, basix.LagrangeVariant.gll_warped
    )
    rows = []
    for q in range(g.size):
        d_q = np.einsum("t,tdg->dg", basis[:, q], deformation)
        data = _PatchData.create(element, space, pairs, d_q)
        data.set_rule(None, None)
        n, points = pairs.shape[0], data.points
        failed = np.zeros((n, 2), dtype=np.int64)
        chunk = data.chunk_size()
        for s in range(0, n, chunk):
            _, f, _ = data.matrices(slice(s, min(s + chunk, n)))
            if f and f["sides"].size:
                _, state = continued_pull_back(
                    ge,
                    f["jac"],
                    f["deformation"],
                    f["target"],
                    f["start"],
                    f["h"],
                    tolerance=1e-13,
                )
                np.add.at(failed, (f["sides"] // 2 + s, f["sides"] % 2), state != 1)
        cell_dofs = d_q[space.cell_dofs]
        tab_in = ge.tabulate(1, points)[1:, :, :, 0]
        for j in (0, 1):
            o, cj = pairs[:, 1 - j], pairs[:, j]
            x = space.cell_vertices[cj, None, 0] + np.einsum(
                "qt,cgt->cqg", points, space.jacobians[cj]
            )
            X = np.einsum(
                "cgk,cqk->cqg", space.inverse_jacobians[o], x - space.cell_vertices[o, None, 0]
            )
            lam = np.concatenate([1 - X.sum(-1, keepdims=True), X], -1)
            tab = ge.tabulate(1, X.reshape(-1, tdim))[1:, :, :, 0].reshape(
                tdim, n, points.shape[0], -1
            )
            grad = np.einsum("tcqm,cmg->cqgt", tab, cell_dofs[o])
            grad = np.einsum("cqgt,ctk->cqgk", grad, space.inverse_jacobians[o])
            inner = np.einsum("tqm,cmg->cqgt", tab_in, cell_dofs[o])
            inner = np.einsum("cqgt,ctk->cqgk", inner, space.inverse_jacobians[o])
            rows.append(
                np.column_stack(
                    [
                        failed[:, j],
                        quality[o],
                        -lam.min(axis=(1, 2)),
                        np.linalg.norm(inner, 2, axis=(2, 3)).max(-1),
                        np.linalg.norm(grad, 2, axis=(2, 3)).max(-1),
                        det_small(np.eye(tdim) + grad).min(-1),
                        layer[o],
                        cut[cj],
                    ]
                )
            )
    table = np.concatenate(rows)
    fail = table[:, 0] > 0
    print(
        f"{args.case} k={k} level {args.level} {args.mesh}: slab {slab.index}, "
        f"{table.shape[0]} patch sides, {int(fail.sum())} with points without pull-back "
        f"({int(table[:, 0].sum())} points); inradius/h min {quality.min():.3f}"
    )
    bins = {
        "inradius/h of T_o": (1, [0, 0.06, 0.08, 0.1, 0.12, 0.15, 1]),
        "reference distance of T_j from T_o": (2, [0, 0.5, 1, 1.5, 2, 3, 1e9]),
        "|grad D_o| in T_o": (3, [0, 0.1, 0.2, 0.3, 0.5, 0.8, 1e9]),
        "|grad D_o| on T_j": (4, [0, 0.2, 0.5, 0.8, 1, 1.5, 3, 1e9]),
        "min det(I + grad D_o) on T_j": (5, [-1e9, 0, 0.2, 0.5, 0.8, 1e9]),
    }
    for name, (column, edges) in bins.items():
        every, _ = np.histogram(table[:, column], edges)
        failing, _ = np.histogram(table[fail, column], edges)
        cells = "  ".join(
            f"[{edges[i]:.3g}, {edges[i + 1]:.3g}): {failing[i]}/{every[i]}"
            for i in range(len(edges) - 1)
        )
        print(f"  {name}: {cells}")
    print(
        f"  T_o in the neighbour layer: {int(table[fail, 6].sum())}/{int(fail.sum())} failing "
        f"({int(table[:, 6].sum())}/{table.shape[0]} all); T_j cut: {int(table[fail, 7].sum())}"
    )


if __name__ == "__main__":
    main()
