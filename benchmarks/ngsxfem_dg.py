"""Optional: ngsxfem's unfitted space-time DG demo, scriptable and timed (a reference for ours).

Needs ngsxfem (``pip install xfem ngsolve``, Python 3.11 wheels), not dolfinx; like
``benchmarks/ngsxfem_kite.py`` it runs in its own interpreter (call it with the ngsxfem
venv's python). It is ``share/ngsxfem/spacetime/spacetimeDG_unfitted.py`` of ngsxfem 2.1
with the demo's own settings, for ``--k K --levels I ...``:

- ``circle_updown``: ρ(t) = sin(2πt)/π, φ = √(x² + (y − ρ)²) − R, R = 0.5, box
  [−0.6, 0.6] x [−1, 1], T = 0.5, w = (0, ρ'(t)), α = 1, u = cos(π r/R) sin(π t), f
  manufactured, natural (zero total flux) boundary conditions on ∂Ω(t), u(0) = 0;
- level i: netgen mesh ``maxh = 0.5`` refined i times (``ngmesh.Refine()``, uniform red
  refinement), 2^i slabs, Δt = T / 2^i;
- k_s = k_t = q_s = q_t = k (nodal ``ScalarTimeFE(k)`` x ``H1(order=k)``), FE blending
  (``LevelSetMeshAdaptation_Spacetime``, threshold 0.5, discontinuous q_n), time quadrature
  order 2k, spatial quadrature ngsxfem's default;
- per slab: ∫_Q v (∂_t u − ∂_t D · ∇u) + α ∇u·∇v + v w·∇u + ∫_{Ω_h(t_{n−1}^+)} u v
  + γ h^-2 (1 + Δt/h) ∫_{I_n} Σ_F ∫_{ω_F} (u_1 − u_2)(v_1 − v_2), γ = 0.05, on the
  facets between an active (HASNEG) and a cut element = ∫_Q f v + ∫_{Ω_h(t_{n−1}^+)} u_old v;
  u_old = the top trace of the previous slab moved to the new bottom deformation by
  ``ProjectOnUpdate`` (``Set`` of ``shifted_eval(back=previous top, forth=new bottom)``).

Per level it prints e_T = ‖u(T) − u_h(T)‖_{L²(Ω_h(T))}, e_max = max over slab ends t_n of
‖u(t_n) − u_h(t_n^-)‖_{L²(Ω_h(t_n))}, e_H1 = ‖∇(u − u_h)‖_{L²(Q_h)} (spatial gradient,
space-time L² over all slabs), unknowns and seconds per stage. The errors are integrated
twice: with the demo's default order (timed, as the demo does) and, untimed, on rules of
spatial order 2k + 4 (``--error-order``; ``e_T_accurate`` etc. in the JSON). The demo's
default under-integrates (u − u_h)², a polynomial of degree 2k + 2 at leading order: at
k = 2, level 4 it reads 3.51e-05 where orders 8, 12 and 16 all give 5.076e-05.
``--no-accurate`` skips the untimed errors (the demo's work only, for a whole-process time as
``dg_circle_updown.py`` measures it). ``--json PATH`` records also the mesh hierarchy;
``--export-mesh DIR`` writes each level's mesh to ``DIR/circle_updown_level{i}.npz``
(``vertices`` (nv, 2), ``triangles`` (nt, 3), 0-based netgen order) so that another solver
can run on the identical mesh.

Example::

    python3 -m venv build/ngs-venv && build/ngs-venv/bin/pip install xfem ngsolve
    build/ngs-venv/bin/python benchmarks/ngsxfem_dg.py --k 2 --levels 0 1 2 3 \\
        --json ngs_dg_k2.json --export-mesh build/ngs-meshes
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before ngsolve loads its BLAS
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import platform
import time
from math import pi

from netgen.geom2d import SplineGeometry
from ngs_mesh import export_mesh
from ngsolve import (
    H1,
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

BOX = ((-0.6, -1.0), (0.6, 1.0))
T_END, MAXH, RADIUS, ALPHA = 0.5, 0.5, 0.5, 1.0


def build_mesh(level: int) -> Mesh:
    """The demo's mesh: ``maxh = 0.5``, refined ``level`` times."""
    geometry = SplineGeometry()
    geometry.AddRectangle(*BOX)
    ngmesh = geometry.GenerateMesh(maxh=MAXH, quad_dominated=False)
    for _ in range(level):
        ngmesh.Refine()
    return Mesh(ngmesh)


def dg_study(k: int, level: int, args: argparse.Namespace) -> dict:
    """Errors, unknowns and seconds per stage of the demo at one level."""
    n_slabs = 2**level
    delta_t = T_END / n_slabs
    time_order = args.time_order or 2 * k
    gamma = args.gamma
    seconds = dict.fromkeys(("mesh", "mapping", "transfer", "assembly", "solve", "errors"), 0.0)
    wall = time.perf_counter()
    mesh = build_mesh(level)
    seconds["mesh"] = time.perf_counter() - wall
    mesh_file = None
    if args.export_mesh:
        os.makedirs(args.export_mesh, exist_ok=True)
        mesh_file = os.path.join(args.export_mesh, f"circle_updown_level{level}.npz")
        export_mesh(mesh, mesh_file, BOX, maxh=MAXH)

    tic = time.perf_counter()
    told = Parameter(0.0)
    t = told + delta_t * tref
    rho = (1 / pi) * sin(2 * pi * t)
    w = CoefficientFunction((0, rho.Diff(t)))
    r = sqrt(x**2 + (y - rho) ** 2)
    levelset = r - RADIUS
    u_exact = cos(pi * r / RADIUS) * sin(pi * t)
    grad_exact = CoefficientFunction((u_exact.Diff(x), u_exact.Diff(y)))
    coeff_f = (
        u_exact.Diff(t)
        - ALPHA * (u_exact.Diff(x).Diff(x) + u_exact.Diff(y).Diff(y))
        + w[0] * u_exact.Diff(x)
        + w[1] * u_exact.Diff(y)
    ).Compile()

    st_fes = ScalarTimeFE(k) * H1(mesh, order=k, dgjumps=True)
    adaptation = LevelSetMeshAdaptation_Spacetime(
        mesh, order_space=k, order_time=k, threshold=0.5, discontinuous_qn=True
    )
    gfu = GridFunction(st_fes)
    u_last = CreateTimeRestrictedGF(gfu, 1)
    u, v = st_fes.TnT()
    h = specialcf.mesh_size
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
    # the same errors on rules of degree 2k + 4 (the demo's default order under-integrates
    # (u - u_h)^2, of degree 2k + 2 at leading order: k = 2 level 4 reads 3.51e-05 there,
    # 4.49e-05 at order 4 and 5.076e-05 at orders 8, 12 and 16)
    error_order = args.error_order or 2 * k + 4
    d_new_accurate = dCut(
        lset[TOP], NEG, deformation=deform[TOP], definedonelements=active, tref=1, order=error_order
    )
    dQ_accurate = delta_t * dCut(
        lset[INTERVAL],
        NEG,
        time_order=time_order,
        order=error_order,
        deformation=deform[INTERVAL],
        definedonelements=active,
    )
    dw = delta_t * dFacetPatch(
        definedonelements=facets, time_order=time_order, deformation=deform[INTERVAL]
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
    a += h ** (-2) * (1 + delta_t / h) * gamma * (u - u.Other()) * (v - v.Other()) * dw
    f = LinearForm(st_fes)
    f += coeff_f * v * dQ
    f += u_last * v * d_old

    u_last.Set(fix_tref(u_exact, 0))
    adaptation.ProjectOnUpdate(u_last)
    seconds["setup"] = time.perf_counter() - tic

    e_max = e_t = 0.0
    e_h1_sq = 0.0
    accurate = {"e_T": 0.0, "e_max": 0.0, "e_H1_sq": 0.0}
    max_dofs = total_dofs = 0
    slab_errors = []
    for n in range(n_slabs):
        told.Set(n * delta_t)
        tic = time.perf_counter()
        adaptation.CalcDeformation(levelset, dont_project_gfs=True)
        seconds["mapping"] += time.perf_counter() - tic
        tic = time.perf_counter()
        adaptation.ProjectGFs()  # u_last: previous top deformation -> new bottom
        seconds["transfer"] += time.perf_counter() - tic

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
        RestrictGFInTime(spacetime_gf=gfu, reference_time=1.0, space_gf=u_last)
        e_t = max(float(Integrate((u_exact - u_last) ** 2 * d_new, mesh)), 0.0) ** 0.5
        e_max = max(e_max, e_t)
        slab_errors.append(e_t)
        if args.h1:
            diff = grad_exact - grad(gfu)
            e_h1_sq += float(Integrate(InnerProduct(diff, diff) * dQ, mesh))
        seconds["errors"] += time.perf_counter() - tic
        # untimed: the errors on the rules of degree 2k + 4
        untimed = time.perf_counter()
        if not args.accurate:  # the demo's work only (a whole-process time)
            accurate = {"e_T": float("nan"), "e_max": float("nan"), "e_H1_sq": float("nan")}
        else:
            accurate["e_T"] = (
                max(float(Integrate((u_exact - u_last) ** 2 * d_new_accurate, mesh)), 0.0) ** 0.5
            )
            accurate["e_max"] = max(accurate["e_max"], accurate["e_T"])
            if args.h1:
                diff = grad_exact - grad(gfu)
                accurate["e_H1_sq"] += float(
                    Integrate(InnerProduct(diff, diff) * dQ_accurate, mesh)
                )
        wall += time.perf_counter() - untimed  # not part of the demo's time
        n_free = free.NumSet()
        max_dofs = max(max_dofs, n_free)
        total_dofs += n_free
    seconds["total"] = time.perf_counter() - wall
    return {
        "level": level,
        "maxh": MAXH,
        "refinements": level,
        "h_max": MAXH * 2.0**-level,
        "dt": delta_t,
        "n_slabs": n_slabs,
        "n_cells": mesh.ne,
        "n_vertices": mesh.nv,
        "mesh_file": mesh_file,
        "e_T": e_t,
        "e_max": e_max,
        "e_H1": e_h1_sq**0.5 if args.h1 else None,
        "error_order": error_order,
        "e_T_accurate": accurate["e_T"],
        "e_max_accurate": accurate["e_max"],
        "e_H1_accurate": accurate["e_H1_sq"] ** 0.5 if args.h1 else None,
        "slab_end_errors": slab_errors,
        "ndofs_max_slab": int(max_dofs),
        "ndofs_all_slabs": int(total_dofs),
        "seconds": seconds,
    }


REFERENCE = {  # e_T of ngsxfem 2.1 for levels 0..4 (from the brief)
    1: [1.64, 0.464, 0.131, 3.33e-2, 8.47e-3],
    2: [0.318, 8.20e-2, 6.51e-3, 4.29e-4, 3.51e-5],
    3: [0.250, 2.16e-2, 8.55e-4, 4.19e-5],
}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--gamma", type=float, default=0.05)
    parser.add_argument("--time-order", type=int, default=0, help="time quadrature (0: 2k)")
    parser.add_argument(
        "--error-order",
        type=int,
        default=0,
        help="spatial order of the accurate errors (0: 2k + 4)",
    )
    parser.add_argument("--inverse", default="", help="ngsolve sparse inverse ('': umfpack)")
    parser.add_argument("--no-h1", dest="h1", action="store_false", help="skip e_H1")
    parser.add_argument(
        "--no-accurate",
        dest="accurate",
        action="store_false",
        help="skip the untimed errors of order 2k + 4 (the demo's work only: process times)",
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--export-mesh", metavar="DIR", help="write each level's mesh (.npz)")
    parser.add_argument("--json", help="write the results to this JSON file")
    args = parser.parse_args()
    SetNumThreads(args.threads)
    ref = REFERENCE.get(args.k, [])
    print(f"circle_updown space-time DG, k = {args.k}, ngsxfem with {args.threads} thread(s)")
    print(
        f"{'lvl':>3} {'cells':>6} {'dofs/slab':>9} {'e_T':>10} {'ref':>8} {'e_max':>10}"
        f" {'e_T acc':>10} {'e_H1':>10} {'mesh':>5} {'mapping':>7} {'transf':>6}"
        f" {'assem':>6} {'solve':>6}"
        f" {'errors':>6} {'total s':>7}"
    )
    results = []
    with TaskManager():
        for level in args.levels:
            r = dg_study(args.k, level, args)
            results.append(r)
            s = r["seconds"]
            rv = f"{ref[level]:8.2e}" if level < len(ref) else f"{'-':>8}"
            h1 = f"{r['e_H1']:10.3e}" if r["e_H1"] is not None else f"{'-':>10}"
            print(
                f"{level:>3} {r['n_cells']:>6} {r['ndofs_max_slab']:>9} {r['e_T']:>10.3e} {rv}"
                f" {r['e_max']:>10.3e} {r['e_T_accurate']:>10.3e} {h1} {s['mesh']:>5.2f}"
                f" {s['mapping']:>7.2f}"
                f" {s['transfer']:>6.2f} {s['assembly']:>6.2f} {s['solve']:>6.2f}"
                f" {s['errors']:>6.2f} {s['total']:>7.2f}",
                flush=True,
            )
    if args.json:
        import ngsolve
        import xfem

        info = {
            "case": "circle_updown",
            "source": "ngsxfem share/ngsxfem/spacetime/spacetimeDG_unfitted.py",
            "k": args.k,
            "k_s": args.k,
            "k_t": args.k,
            "q_s": args.k,
            "q_t": args.k,
            "gamma": args.gamma,
            "penalty": "gamma*h^-2*(1+dt/h) dFacetPatch, facets(HASNEG, IF)",
            "time_order": args.time_order or 2 * args.k,
            "spatial_quadrature": "ngsxfem default",
            "blending": "fe",
            "threshold": 0.5,
            "transfer": "ProjectOnUpdate: Set(shifted_eval(back=previous top, forth=new bottom))",
            "mesh": {
                "generator": "netgen SplineGeometry.AddRectangle + GenerateMesh(maxh) + Refine()",
                "box": BOX,
                "maxh": MAXH,
                "refinements": "level",
                "export": args.export_mesh,
            },
            "T": T_END,
            "R": RADIUS,
            "alpha": ALPHA,
            "threads": args.threads,
            "ngsolve": ngsolve.__version__,
            "xfem": getattr(xfem, "__version__", "2.1"),
            "python": platform.python_version(),
            "reference_e_T": ref,
            "levels": results,
        }
        with open(args.json, "w") as f:
            json.dump(info, f, indent=1)


if __name__ == "__main__":
    main()
