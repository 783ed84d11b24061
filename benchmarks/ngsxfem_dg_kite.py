"""Optional: ngsxfem's unfitted space-time DG demo on the kite (our ``--case kite`` data).

Needs ngsxfem (Python 3.11 wheels), not dolfinx; it runs in its own interpreter::

    python3.11 -m venv build/ngs-venv && build/ngs-venv/bin/pip install xfem ngsolve
    build/ngs-venv/bin/python benchmarks/ngsxfem_dg_kite.py --k 2 --levels 0 1 2 3 \\
        --json ngs_kite_k2.json --export-mesh /tmp/kite-meshes

It is ``benchmarks/ngsxfem_dg.py`` (ngsxfem 2.1's ``spacetimeDG_unfitted.py``) with the data
of our DG case ``kite`` (:func:`dolfinx_st.app.cases.load_case`):
box [-1.6, 2.1] x [-1.6, 1.6], T = 0.5, ρ = (1 − y²) t, r = |(x − ρ, y)|, φ = r − 1,
w = (1 − y², 0) (div w = 0, φ transported by w: w·n = V_n), α = 1, u = cos(π r) sin(π t)
(∂_n u = 0 on r = 1: the natural zero-flux condition holds exactly), f manufactured,
u_0 = 0; level i: netgen mesh ``maxh = 0.9·2^-i`` (a new mesh per level, as our
``case_mesh``), Δt = 0.125·2^-i; k_s = k_t = q_s = q_t = k, FE blending (threshold 0.5),
γ = 0.05 with h^-2 (1 + Δt/h) on the facets between active and cut elements.

The errors e_T are integrated on rules of spatial order 2k + 4 (``e_T_accurate``) besides
the demo's default order (``e_T``). ``--export-mesh DIR`` writes each level's mesh to
``DIR/kite_level{i}.npz`` (``vertices``, ``triangles``) for our side
(``benchmarks/dg_kite.py`` runs both on the same meshes).

Ablation switches (each changes one term against the demo): ``--time-order`` (dQ and the
penalty's time rule), ``--penalty-time-order``, ``--gamma``, ``--penalty-h diameter`` (h of
the penalty scaling: the element's longest edge, ours, instead of NGSolve's
``specialcf.mesh_size``), ``--transfer-order K`` (``ProjectOnUpdate`` moves
:math:`u_h^{n-1,-}` to the new bottom deformation in H1 of order K instead of k: its
projection error, which ours does not have, shrinks to O(h^{K+1})), ``--error-order``.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before ngsolve loads its BLAS
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import platform
import time
from math import pi

import numpy as np
from netgen.geom2d import SplineGeometry
from ngs_mesh import export_mesh
from ngsolve import (
    H1,
    L2,
    VOL,
    BitArray,
    CoefficientFunction,
    GridFunction,
    InnerProduct,
    Integrate,
    LinearForm,
    Mesh,
    Parameter,
    SetNumThreads,
    TaskManager,
    cos,
    grad,
    sin,
    specialcf,
    sqrt,
    x,
    y,
)
from xfem import (
    BOTTOM,
    HASNEG,
    IF,
    INTERVAL,
    NEG,
    TOP,
    CreateTimeRestrictedGF,
    CutInfo,
    GetDofsOfElements,
    GetFacetsWithNeighborTypes,
    RestrictedBilinearForm,
    RestrictGFInTime,
    ScalarTimeFE,
    dCut,
    dFacetPatch,
    dtref,
    fix_tref,
    tref,
)
from xfem.lset_spacetime import LevelSetMeshAdaptation_Spacetime

BOX = ((-1.6, -1.6), (2.1, 1.6))
T_END, H0, DT0, ALPHA = 0.5, 0.9, 0.125, 1.0


def build_mesh(level: int) -> Mesh:
    """netgen's mesh of the box, ``maxh = 0.9 2^-level``."""
    geometry = SplineGeometry()
    geometry.AddRectangle(*BOX)
    return Mesh(geometry.GenerateMesh(maxh=H0 * 2.0**-level, quad_dominated=False))


def longest_edge(mesh: Mesh) -> GridFunction:
    """The element's longest edge as a piecewise constant (our penalty's h)."""
    h = GridFunction(L2(mesh, order=0))
    points = np.array([v.point for v in mesh.vertices])
    for el in mesh.Elements(VOL):
        p = points[[v.nr for v in el.vertices]]
        h.vec[el.nr] = max(np.linalg.norm(p[i] - p[j]) for i, j in ((0, 1), (1, 2), (0, 2)))
    return h


def dg_study(k: int, level: int, args: argparse.Namespace) -> dict:
    """Errors and unknowns of the demo on the kite at one level."""
    delta_t = DT0 * 2.0**-level
    n_slabs = round(T_END / delta_t)
    time_order = args.time_order or 2 * k
    error_order = args.error_order or 2 * k + 4
    wall = time.perf_counter()
    mesh = build_mesh(level)
    mesh_file = None
    if args.export_mesh:
        os.makedirs(args.export_mesh, exist_ok=True)
        mesh_file = os.path.join(args.export_mesh, f"kite_level{level}.npz")
        export_mesh(mesh, mesh_file, BOX)

    told = Parameter(0.0)
    t = told + delta_t * tref
    rho = (1 - y * y) * t
    w = CoefficientFunction((1 - y * y, 0))
    r = sqrt((x - rho) ** 2 + y * y)
    levelset = r - 1.0
    u_exact = cos(pi * r) * sin(pi * t)
    coeff_f = (
        u_exact.Diff(t)
        - ALPHA * (u_exact.Diff(x).Diff(x) + u_exact.Diff(y).Diff(y))
        + w[0] * u_exact.Diff(x)
        + w[1] * u_exact.Diff(y)
    ).Compile()

    st_fes = ScalarTimeFE(k) * H1(mesh, order=k, dgjumps=True)
    adaptation = LevelSetMeshAdaptation_Spacetime(
        mesh, order_space=k, order_time=k, threshold=args.threshold, discontinuous_qn=True
    )
    gfu = GridFunction(st_fes)
    u_top = CreateTimeRestrictedGF(gfu, 1)  # u_h(t_n^-) on the top deformation
    # u_h^{n-1,-} moved to the new bottom deformation by ProjectOnUpdate (Set: element-wise
    # L2 projection + averaging) into H1 of order k (the demo) or k + m (--transfer-order)
    u_last = GridFunction(H1(mesh, order=args.transfer_order or k))
    u, v = st_fes.TnT()
    h = specialcf.mesh_size if args.penalty_h == "mesh_size" else longest_edge(mesh)
    facets = BitArray(mesh.nfacet)
    ci = CutInfo(mesh, time_order=0)
    active = ci.GetElementsOfType(HASNEG)
    lset, deform = adaptation.levelsetp1, adaptation.deformation
    dQ = delta_t * dCut(
        lset[INTERVAL],
        NEG,
        time_order=time_order,
        deformation=deform[INTERVAL],
        definedonelements=active,
    )
    d_old = dCut(lset[BOTTOM], NEG, deformation=deform[BOTTOM], definedonelements=active, tref=0)
    d_new = dCut(lset[TOP], NEG, deformation=deform[TOP], definedonelements=active, tref=1)
    d_new_accurate = dCut(
        lset[TOP], NEG, deformation=deform[TOP], definedonelements=active, tref=1, order=error_order
    )
    dw = delta_t * dFacetPatch(
        definedonelements=facets,
        time_order=args.penalty_time_order or time_order,
        deformation=deform[INTERVAL],
    )

    def dt(f):
        return 1.0 / delta_t * dtref(f)

    a = RestrictedBilinearForm(
        st_fes, "a", check_unused=False, element_restriction=active, facet_restriction=facets
    )
    a += v * (dt(u) - dt(adaptation.deform) * grad(u)) * dQ
    a += ALPHA * InnerProduct(grad(u), grad(v)) * dQ
    a += v * InnerProduct(w, grad(u)) * dQ
    a += u * v * d_old
    a += h ** (-2) * (1 + delta_t / h) * args.gamma * (u - u.Other()) * (v - v.Other()) * dw
    f = LinearForm(st_fes)
    f += coeff_f * v * dQ
    f += u_last * v * d_old

    u_last.Set(fix_tref(u_exact, 0))
    adaptation.ProjectOnUpdate(u_last)

    e_t = e_t_acc = e_max_acc = 0.0
    max_dofs = 0
    slab_errors = []
    for n in range(n_slabs):
        told.Set(n * delta_t)
        adaptation.CalcDeformation(levelset, dont_project_gfs=True)
        adaptation.ProjectGFs()  # u_last: previous top deformation -> new bottom
        ci.Update(lset[INTERVAL], time_order=0)
        facets[:] = GetFacetsWithNeighborTypes(mesh, a=active, b=ci.GetElementsOfType(IF))
        free = GetDofsOfElements(st_fes, active)
        a.Assemble(reallocate=True)
        f.Assemble()
        gfu.vec.data = a.mat.Inverse(free, inverse=args.inverse) * f.vec
        RestrictGFInTime(spacetime_gf=gfu, reference_time=1.0, space_gf=u_top)
        u_last.Set(u_top)  # exact: order k lies in the transfer space
        e_t = max(float(Integrate((u_exact - u_top) ** 2 * d_new, mesh)), 0.0) ** 0.5
        e_t_acc = max(float(Integrate((u_exact - u_top) ** 2 * d_new_accurate, mesh)), 0.0) ** 0.5
        e_max_acc = max(e_max_acc, e_t_acc)
        slab_errors.append(e_t_acc)
        max_dofs = max(max_dofs, free.NumSet())
    return {
        "level": level,
        "h": H0 * 2.0**-level,
        "dt": delta_t,
        "n_slabs": n_slabs,
        "n_cells": mesh.ne,
        "n_vertices": mesh.nv,
        "mesh_file": mesh_file,
        "e_T_demo_order": e_t,
        "e_T": e_t_acc,
        "e_max": e_max_acc,
        "error_order": error_order,
        "slab_end_errors": slab_errors,
        "ndofs_max_slab": int(max_dofs),
        "seconds": time.perf_counter() - wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--gamma", type=float, default=0.05)
    parser.add_argument("--threshold", type=float, default=0.5)
    parser.add_argument("--time-order", type=int, default=0, help="time quadrature (0: 2k)")
    parser.add_argument("--penalty-time-order", type=int, default=0, help="(0: --time-order)")
    parser.add_argument("--error-order", type=int, default=0, help="(0: 2k + 4)")
    parser.add_argument("--penalty-h", choices=("mesh_size", "diameter"), default="mesh_size")
    parser.add_argument(
        "--transfer-order",
        type=int,
        default=0,
        help="H1 order of the space ProjectOnUpdate projects u_h^{n-1,-} into (0: k, the demo)",
    )
    parser.add_argument("--inverse", default="", help="ngsolve sparse inverse ('': umfpack)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--export-mesh", metavar="DIR", help="write each level's mesh (.npz)")
    parser.add_argument("--json", help="write the results to this JSON file")
    args = parser.parse_args()
    SetNumThreads(args.threads)
    print(f"kite space-time DG, k = {args.k}, ngsxfem, {vars(args)}")
    print(f"{'lvl':>3} {'cells':>6} {'dofs/slab':>9} {'e_T':>10} {'e_T demo':>10} {'s':>6}")
    results = []
    with TaskManager():
        for level in args.levels:
            r = dg_study(args.k, level, args)
            results.append(r)
            print(
                f"{level:>3} {r['n_cells']:>6} {r['ndofs_max_slab']:>9} {r['e_T']:>10.3e}"
                f" {r['e_T_demo_order']:>10.3e} {r['seconds']:6.1f}",
                flush=True,
            )
    if args.json:
        import ngsolve

        with open(args.json, "w") as f:
            json.dump(
                {
                    "case": "kite",
                    "settings": vars(args),
                    "ngsolve": ngsolve.__version__,
                    "python": platform.python_version(),
                    "levels": results,
                },
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
