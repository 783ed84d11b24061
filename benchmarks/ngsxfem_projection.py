"""Optional: the paper's stabilised space-time L² projection (table ``num_res2``) in ngsxfem.

Needs ngsxfem (``pip install xfem ngsolve``, Python 3.11 wheels), not dolfinx; like
``benchmarks/ngsxfem_kite.py`` it runs in its own interpreter (call it with the ngsxfem
venv's python). Same case as ``dolfinx-st project --case kite``: box
[-1.6, 2.1] x [-1.6, 1.6], φ = |(x - (1 - y²) t, y)| - 1, u = cos(π r) sin(π t), T = 0.5,
level i: h = 0.9·2^-i (netgen ``maxh``, a fresh mesh per level as in ``ngsxfem_kite.py``),
Δt = 0.125·2^-i, k = k_s = k_t = q_s = q_t. Per slab (DG in time, slabs independent):
``LevelSetMeshAdaptation_Spacetime.CalcDeformation`` (FE blending, or smooth blending
``LevelSet_SmoothBlending(BLEND_FIXED_WIDTH, w_b, s)``), active cells = elements that have
a negative part of φ_lin somewhere in the slab, unknowns P^k x P^k(time) on them, and

    (u_h, v_h)_{Q_h^n} + γ (1 + Δt/h) h^{-2p} ∫_{I_n} Σ_F ∫_{ω_F} (u_1 - u_2)(v_1 - v_2)
        = (u, v_h)_{Q_h^n}

with the direct (patch) ghost penalty ``dFacetPatch`` on the deformed patch, on the facets
between an active and a cut element; p = 0 by default (the paper: "J as in HLP2022 but
without the 1/h² scaling"; dolfinx_st's ``penalty_h_power`` default), ``--penalty-h-power 1``
gives the h^-2 of the convection-diffusion demo. Errors: err_Q = ‖u - u_h‖_{L²(Q_h)} (all
slabs), err_T = ‖u(T) - u_h(T)‖_{L²(Ω_h(T))} (top of the last slab). Quadrature: spatial
order 2k + 2 (dolfinx_st's default degree), time order 2k (the ngsxfem demos'); solver
``sparsecholesky`` (the system is SPD; umfpack gives the same errors, 5-30x slower).
Seconds per stage: mesh, setup (spaces, forms), mapping (``CalcDeformation``), assembly
(cut info, facets, ``Assemble``), solve (factorisation + solve), errors; single thread.
``--export-mesh DIR`` writes each level's mesh to ``DIR/kite_level{i}.npz`` (``vertices``
(nv, 2), ``triangles`` (nt, 3), 0-based netgen order).

Example::

    python3 -m venv build/ngs-venv && build/ngs-venv/bin/pip install xfem ngsolve
    build/ngs-venv/bin/python benchmarks/ngsxfem_projection.py --k 2 --levels 0 1 2 3 4 \\
        --json ngs_proj_k2.json
    build/ngs-venv/bin/python benchmarks/ngsxfem_projection.py --k 2 --blending smooth --wb 0.1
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
from ngsolve import (
    H1,
    VOL,
    BitArray,
    GridFunction,
    Integrate,
    LinearForm,
    Mesh,
    Parameter,
    SetNumThreads,
    TaskManager,
    cos,
    sin,
    specialcf,
    sqrt,
    x,
    y,
)
from xfem import (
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
    tref,
)
from xfem.lset_smoothblend import BLEND_FIXED_WIDTH, LevelSet_SmoothBlending
from xfem.lset_spacetime import LevelSetMeshAdaptation_Spacetime

BOX = ((-1.6, -1.6), (2.1, 1.6))
T_END, H0, DT0 = 0.5, 0.9, 0.125
PAPER = os.path.join(os.path.dirname(__file__), "..", "tests", "data", "paper_results.json")


def projection_study(k: int, level: int, args: argparse.Namespace) -> dict:
    """Errors, dofs and seconds per stage of the kite L² projection at one level."""
    h_mesh, dt = H0 * 2.0**-level, DT0 * 2.0**-level
    n_slabs = round(T_END / dt)
    time_order = args.time_order or 2 * k
    order = args.order or 2 * k + 2
    spatial = {} if order < 0 else {"order": order}  # order < 0: ngsxfem's default
    seconds = dict.fromkeys(("mesh", "mapping", "assembly", "solve", "errors"), 0.0)
    wall = time.perf_counter()

    geometry = SplineGeometry()
    geometry.AddRectangle(*BOX)
    mesh = Mesh(geometry.GenerateMesh(maxh=h_mesh, quad_dominated=False))
    seconds["mesh"] = time.perf_counter() - wall
    mesh_file = None
    if args.export_mesh:
        os.makedirs(args.export_mesh, exist_ok=True)
        mesh_file = os.path.join(args.export_mesh, f"kite_level{level}.npz")
        vertices = np.array([p.point for p in mesh.vertices], dtype=np.float64)
        triangles = np.array([[p.nr for p in el.vertices] for el in mesh.Elements(VOL)])
        np.savez(mesh_file, vertices=vertices, triangles=triangles, maxh=h_mesh, box=np.array(BOX))

    tic = time.perf_counter()
    t_old = Parameter(0.0)
    t = t_old + dt * tref
    r = sqrt((x - (1 - y * y) * t) ** 2 + y * y)
    levelset = r - 1.0
    u_exact = cos(pi * r) * sin(pi * t)
    blend = None
    if args.blending == "smooth":
        blend = LevelSet_SmoothBlending(
            BLEND_FIXED_WIDTH, {"lset": levelset, "order": args.s, "width": args.wb}
        ).CF
    adaptation = LevelSetMeshAdaptation_Spacetime(
        mesh,
        order_space=k,
        order_time=k,
        threshold=args.threshold,
        discontinuous_qn=True,
        smooth_blend=blend,
    )
    st_fes = ScalarTimeFE(k) * H1(mesh, order=k, dgjumps=True)
    gfu = GridFunction(st_fes)
    u_top = CreateTimeRestrictedGF(gfu, 1.0)
    u, v = st_fes.TnT()
    h = specialcf.mesh_size
    ci = CutInfo(mesh, time_order=0)
    facets = BitArray(mesh.nfacet)
    active = ci.GetElementsOfType(HASNEG)
    lset, deform = adaptation.levelsetp1, adaptation.deformation
    dQ = dt * dCut(
        lset[INTERVAL],
        NEG,
        time_order=time_order,
        deformation=deform[INTERVAL],
        definedonelements=active,
        **spatial,
    )
    d_top = dCut(
        lset[TOP], NEG, deformation=deform[TOP], definedonelements=active, tref=1, **spatial
    )
    dw = dt * dFacetPatch(
        definedonelements=facets,
        time_order=args.penalty_time_order or time_order,
        deformation=deform[INTERVAL],
    )
    a = RestrictedBilinearForm(
        st_fes, "a", check_unused=False, element_restriction=active, facet_restriction=facets
    )
    a += u * v * dQ
    a += (
        args.gamma
        * (1 + dt / h)
        * h ** (-2 * args.penalty_h_power)
        * (u - u.Other())
        * (v - v.Other())
        * dw
    )
    f = LinearForm(st_fes)
    f += u_exact * v * dQ
    seconds["setup"] = time.perf_counter() - tic

    err_q2 = 0.0
    err_t2 = 0.0
    max_dofs = 0
    active_slabs = 0
    for n in range(n_slabs):
        t_old.Set(n * dt)
        tic = time.perf_counter()
        adaptation.CalcDeformation(levelset)
        seconds["mapping"] += time.perf_counter() - tic

        tic = time.perf_counter()
        ci.Update(lset[INTERVAL], time_order=0)
        facets[:] = GetFacetsWithNeighborTypes(mesh, a=active, b=ci.GetElementsOfType(IF))
        free = GetDofsOfElements(st_fes, active)
        a.Assemble(reallocate=True)
        f.Assemble()
        seconds["assembly"] += time.perf_counter() - tic

        tic = time.perf_counter()
        inverse = a.mat.Inverse(free, inverse=args.inverse)
        gfu.vec.data = inverse * f.vec
        seconds["solve"] += time.perf_counter() - tic

        tic = time.perf_counter()
        err_q2 += Integrate((u_exact - gfu) ** 2 * dQ, mesh)
        if n == n_slabs - 1:
            RestrictGFInTime(spacetime_gf=gfu, reference_time=1.0, space_gf=u_top)
            err_t2 = Integrate((u_exact - u_top) ** 2 * d_top, mesh)
        seconds["errors"] += time.perf_counter() - tic
        max_dofs = max(max_dofs, free.NumSet())
        active_slabs += active.NumSet()
    seconds["total"] = time.perf_counter() - wall
    return {
        "level": level,
        "h": h_mesh,
        "dt": dt,
        "n_slabs": n_slabs,
        "n_cells": mesh.ne,
        "n_vertices": mesh.nv,
        "mesh_file": mesh_file,
        "err_T": max(float(err_t2), 0.0) ** 0.5,
        "err_Q": max(float(err_q2), 0.0) ** 0.5,
        "ndofs": int(max_dofs),
        "active_cell_slabs": int(active_slabs),
        "seconds": seconds,
    }


def paper_values(k: int, blending: str, wb: float, s: int) -> dict:
    try:
        with open(PAPER) as f:
            table = json.load(f)["l2_projection"]
    except (OSError, KeyError):
        return {}
    key = "fe" if blending == "fe" else f"smooth_wb{wb:g}_s{s}"
    return table.get(key, {}).get(str(k), {})


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--blending", choices=("fe", "smooth"), default="fe")
    parser.add_argument("--wb", type=float, default=0.1, help="smooth blending width w_b")
    parser.add_argument("--s", type=int, default=4, help="smooth blending smoothness s")
    parser.add_argument("--gamma", type=float, default=0.05)
    parser.add_argument("--penalty-h-power", type=float, default=0.0, help="p of h^-2p in J")
    parser.add_argument("--threshold", type=float, default=0.5, help="max d/h of the mapping")
    parser.add_argument("--order", type=int, default=0, help="spatial quadrature (0: 2k+2)")
    parser.add_argument("--time-order", type=int, default=0, help="time quadrature (0: 2k)")
    parser.add_argument("--penalty-time-order", type=int, default=0, help="0: as --time-order")
    parser.add_argument("--inverse", default="sparsecholesky", help="ngsolve sparse inverse")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--export-mesh", metavar="DIR", help="write each level's mesh (.npz)")
    parser.add_argument("--json", help="write the results to this JSON file")
    args = parser.parse_args()
    SetNumThreads(args.threads)
    paper = paper_values(args.k, args.blending, args.wb, args.s)
    print(
        f"kite L2 projection, {args.blending} blending, k = {args.k}, gamma = {args.gamma}, "
        f"ngsxfem with {args.threads} thread(s)"
    )
    print(
        f"{'lvl':>3} {'cells':>6} {'ndofs':>6} {'err L2(Q_h)':>11} {'paper':>9} {'err L2(T)':>10}"
        f" {'paper':>9} {'mesh':>6} {'mapping':>7} {'assem':>6} {'solve':>6} {'errors':>6}"
        f" {'total s':>7}"
    )
    results = []
    with TaskManager():
        for level in args.levels:
            r = projection_study(args.k, level, args)
            results.append(r)
            s = r["seconds"]
            ref_q = paper.get("err_Q", [])
            ref_t = paper.get("err_T", [])
            pq = f"{ref_q[level]:9.2e}" if level < len(ref_q) else f"{'-':>9}"
            pt = f"{ref_t[level]:9.2e}" if level < len(ref_t) else f"{'-':>9}"
            print(
                f"{level:>3} {r['n_cells']:>6} {r['ndofs']:>6} {r['err_Q']:>11.3e} {pq}"
                f" {r['err_T']:>10.3e} {pt} {s['mesh']:>6.2f} {s['mapping']:>7.2f}"
                f" {s['assembly']:>6.2f} {s['solve']:>6.2f} {s['errors']:>6.2f} {s['total']:>7.2f}",
                flush=True,
            )
    if args.json:
        import ngsolve
        import xfem

        info = {
            "case": "kite",
            "k": args.k,
            "blending": args.blending,
            "wb": args.wb if args.blending == "smooth" else None,
            "s": args.s if args.blending == "smooth" else None,
            "gamma": args.gamma,
            "penalty": "gamma*(1+dt/h)*h^(-2p) dFacetPatch, facets(HASNEG, IF)",
            "penalty_h_power": args.penalty_h_power,
            "threshold": args.threshold,
            "quadrature_order": args.order or 2 * args.k + 2,
            "time_order": args.time_order or 2 * args.k,
            "mesh": {
                "generator": "netgen SplineGeometry.AddRectangle",
                "box": BOX,
                "maxh": "0.9*2^-level",
                "refinements": 0,
                "export": args.export_mesh,
            },
            "threads": args.threads,
            "ngsolve": ngsolve.__version__,
            "xfem": getattr(xfem, "__version__", "2.1"),
            "python": platform.python_version(),
            "paper": paper,
            "levels": results,
        }
        with open(args.json, "w") as f:
            json.dump(info, f, indent=1)


if __name__ == "__main__":
    main()
