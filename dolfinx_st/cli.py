"""Command line: ``dolfinx-st geometry ...`` (convergence study of the geometry error)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from mpi4py import MPI

from dolfinx_st.cases import load_case
from dolfinx_st.studies import geometry_study, make_blending

__all__ = ["format_geometry_table", "main"]


def format_geometry_table(info: dict[str, Any]) -> str:
    """Plain-text table of a geometry study (one row per level, with EOCs)."""
    head = (
        f"case={info['case']} k={info['k']} blending={info['blending']}"
        + (f" wb={info['wb']} s={info['s']}" if "wb" in info else "")
        + f" search={info['search_direction']} mesh={info['mesh']}"
    )
    rows = [
        head,
        f"{'i':>2} {'h':>9} {'dt':>9} {'slabs':>5} {'cells':>8} {'active':>7} "
        f"{'dist*':>10} {'eoc':>5} {'|Th-Psi|':>10} {'|grad D|':>9} {'|dtTh|':>9} "
        f"{'solves/s':>9} {'sec':>7}",
    ]
    for r in info["levels"]:
        rate = "" if r["eoc"] is None else f"{r['eoc']:.2f}"
        rows.append(
            f"{r['level']:>2} {r['h']:>9.3e} {r['dt']:>9.3e} {r['n_slabs']:>5} {r['n_cells']:>8} "
            f"{r['n_active_cells']:>7} {r['geometry_error']:>10.3e} {rate:>5} "
            f"{r['mapping_error']:>10.3e} {r['deformation_gradient']:>9.3e} "
            f"{r['mapping_time_derivative']:>9.3e} {r['distance_solves_per_second']:>9.2e} "
            f"{r['seconds']['total']:>7.2f}"
        )
    stages = [k for k in info["levels"][-1]["seconds"] if k != "total"] if info["levels"] else []
    rows.append("seconds per stage: " + ", ".join(stages))
    for r in info["levels"]:
        rows.append(f"  i={r['level']}: " + " ".join(f"{r['seconds'][k]:.3f}" for k in stages))
    return "\n".join(rows)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dolfinx-st", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    geo = sub.add_parser("geometry", help="geometry error study over refinement levels")
    geo.add_argument("--case", required=True, help="kite, sphere3d, or a path to a case file")
    geo.add_argument("--k", type=int, required=True, help="order k = q_s = q_t")
    geo.add_argument("--levels", type=int, nargs="+", required=True)
    geo.add_argument("--blending", choices=["fe", "smooth"], default="fe")
    geo.add_argument("--wb", type=float, default=0.1, help="smooth blending width w_b")
    geo.add_argument("--s", type=int, default=4, help="smooth blending smoothness s")
    geo.add_argument("--search-direction", choices=["averaged", "cellwise"], default="averaged")
    geo.add_argument("--mesh", choices=["unstructured", "structured"], default="unstructured")
    geo.add_argument("--json", help="write the results to this JSON file")
    geo.add_argument("--quiet", action="store_true", help="no progress output")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``dolfinx-st``."""
    args = _parser().parse_args(argv)
    comm = MPI.COMM_WORLD
    if args.k < 1:
        raise SystemExit("dolfinx-st: --k must be >= 1")
    case = load_case(args.case)
    info = geometry_study(
        case,
        args.k,
        args.levels,
        comm=comm,
        blending=make_blending(args.blending, args.wb, args.s),
        search_direction=args.search_direction,
        mesh_kind=args.mesh,
        progress=not args.quiet,
    )
    if comm.rank == 0:
        print(format_geometry_table(info), flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(info, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
