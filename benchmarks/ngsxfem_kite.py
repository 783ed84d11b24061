"""Optional: the kite geometry study in ngsxfem, timed, for a side-by-side ratio.

Needs ngsxfem (``pip install xfem``, Python 3.11 wheels), not dolfinx; it runs in its own
interpreter. Same case as ``dolfinx-st geometry --case kite`` (box [-1.6, 2.1] x [-1.6, 1.6],
φ = |(x - (1 - y²) t, y)| - 1, T = 0.5, h = 0.9·2^-i, Δt = 0.125·2^-i, FE blending):
per slab the space-time deformation (``LevelSetMeshAdaptation_Spacetime.CalcDeformation``)
and max dist* (``CalcMaxDistance`` on the deformed mesh). With ``--dolfinx-json`` (the
``--json`` output of ``dolfinx-st geometry``) it prints our seconds and the ratio too
(ngsxfem seconds over ours, for the same work: mesh, mapping, max dist*).

Example::

    python3.11 -m venv /tmp/ngs && /tmp/ngs/bin/pip install xfem
    /tmp/ngs/bin/python benchmarks/ngsxfem_kite.py --k 2 --levels 2 3 4
    dolfinx-st geometry --case kite --k 2 --levels 2 3 4 --json ours.json
    /tmp/ngs/bin/python benchmarks/ngsxfem_kite.py --k 2 --levels 2 3 4 --dolfinx-json ours.json
"""

import argparse
import json
import time

from netgen.geom2d import SplineGeometry
from ngsolve import Mesh, Parameter, SetNumThreads, TaskManager, sqrt, x, y
from xfem import ReferenceTimeVariable
from xfem.lset_spacetime import LevelSetMeshAdaptation_Spacetime

SAME_WORK = (
    "mesh",
    "levelset",
    "active_cells",
    "search_direction",
    "distance",
    "averaging",
    "geometry_error",
)


def kite_study(k: int, level: int) -> dict:
    """Seconds (mesh, deformation, distance) and max dist* of the kite at one level."""
    h, dt = 0.9 * 2.0**-level, 0.125 * 2.0**-level
    tic = time.perf_counter()
    geometry = SplineGeometry()
    geometry.AddRectangle((-1.6, -1.6), (2.1, 1.6))
    mesh = Mesh(geometry.GenerateMesh(maxh=h, quad_dominated=False))
    seconds = {"mesh": time.perf_counter() - tic, "deformation": 0.0, "distance": 0.0}
    t_old = Parameter(0.0)
    t = t_old + dt * ReferenceTimeVariable()
    levelset = sqrt((x - (1 - y * y) * t) ** 2 + y * y) - 1.0
    adaptation = LevelSetMeshAdaptation_Spacetime(
        mesh, order_space=k, order_time=k, threshold=0.5, discontinuous_qn=True
    )
    worst = 0.0
    for n in range(round(0.5 / dt)):
        t_old.Set(n * dt)
        tic = time.perf_counter()
        deformation = adaptation.CalcDeformation(levelset)
        seconds["deformation"] += time.perf_counter() - tic
        tic = time.perf_counter()
        mesh.SetDeformation(deformation)
        worst = max(worst, adaptation.CalcMaxDistance(levelset))
        mesh.UnsetDeformation()
        seconds["distance"] += time.perf_counter() - tic
    seconds["total"] = sum(seconds.values())
    return {"level": level, "n_cells": mesh.ne, "max_dist": worst, "seconds": seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--levels", type=int, nargs="+", default=[2, 3])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--dolfinx-json", help="JSON of `dolfinx-st geometry --json` to compare")
    args = parser.parse_args()
    ours = {}
    if args.dolfinx_json:
        with open(args.dolfinx_json) as f:
            ours = {r["level"]: r for r in json.load(f)["levels"]}
    SetNumThreads(args.threads)
    print(f"kite, FE blending, k = {args.k}, ngsxfem with {args.threads} thread(s)")
    print(
        f"{'level':>5} {'cells':>7} {'max dist*':>10} {'deform s':>9} {'dist s':>8} {'total s':>8}"
        f"{'  dolfinx_st s':>14} {'ratio':>6}"
    )
    with TaskManager():
        for level in args.levels:
            r = kite_study(args.k, level)
            s = r["seconds"]
            line = (
                f"{level:>5} {r['n_cells']:>7} {r['max_dist']:>10.3e} {s['deformation']:>9.2f}"
                f" {s['distance']:>8.2f} {s['total']:>8.2f}"
            )
            if level in ours:
                # the same work: mesh, Theta_h (all mapping stages) and max dist*; our JSON
                # also times the verification measures (|Q_h|, Psi), left out here
                mine = sum(ours[level]["seconds"].get(key, 0.0) for key in SAME_WORK)
                line += f" {mine:>13.2f} {s['total'] / mine:>6.1f}"
            print(line, flush=True)


if __name__ == "__main__":
    main()
