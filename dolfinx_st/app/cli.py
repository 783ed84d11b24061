"""Command line: ``dolfinx-st geometry`` and ``dolfinx-st project`` (convergence studies)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from mpi4py import MPI

from dolfinx_st.app.cases import load_case
from dolfinx_st.app.studies import geometry_study, make_blending, projection_study

__all__ = ["format_geometry_table", "format_projection_table", "main", "plot_projection"]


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


def format_projection_table(info: dict[str, Any]) -> str:
    """Table in the layout of the paper's ``num_res2``: err L2(T), L2(Q_h), (eoc)."""
    head = (
        f"case={info['case']} k={info['k']} blending={info['blending']}"
        + (f" wb={info['wb']} s={info['s']}" if "wb" in info else "")
        + f" gamma={info['gamma']} quadrature degree={info['quadrature_degree']}"
    )
    rows = [
        head,
        f"{'k':>2} {'i':>2} {'err L2(T)':>10} {'L2(Q_h)':>10} {'(eoc)':>6} {'ndofs':>8} {'sec':>8}",
    ]
    for r in info["levels"]:
        rate = "" if r["eoc_Q"] is None else f"({r['eoc_Q']:.1f})"
        rows.append(
            f"{info['k']:>2} {r['level']:>2} {r['err_T']:>10.2e} {r['err_Q']:>10.2e} {rate:>6} "
            f"{r['ndofs']:>8} {r['seconds']['total']:>8.2f}"
        )
    if info["levels"]:
        stages = [k for k in info["levels"][-1]["seconds"] if k != "total"]
        rows.append("seconds per stage: " + ", ".join(stages))
        for r in info["levels"]:
            rows.append(f"  i={r['level']}: " + " ".join(f"{r['seconds'][k]:.3f}" for k in stages))
    return "\n".join(rows)


def plot_projection(info: dict[str, Any], path: str) -> None:
    """Convergence plot (PNG) of err_T and err_Q against h with the slope h^(k+1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = [r["h"] for r in info["levels"]]
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.loglog(h, [r["err_T"] for r in info["levels"]], "o-", label=r"$L^2(\Omega_h(T))$")
    ax.loglog(h, [r["err_Q"] for r in info["levels"]], "s-", label=r"$L^2(Q_h)$")
    k = info["k"]
    ref = [info["levels"][-1]["err_Q"] * (x / h[-1]) ** (k + 1) for x in h]
    ax.loglog(h, ref, "k--", label=f"$h^{{{k + 1}}}$")
    ax.set_xlabel("h")
    ax.set_ylabel("error")
    ax.set_title(f"{info['case']}, k={k}, {info['blending']} blending")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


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
    proj = sub.add_parser("project", help="stabilised space-time L2 projection study")
    proj.add_argument("--case", required=True, help="kite, sphere3d, or a path to a case file")
    proj.add_argument("--k", type=int, required=True, help="order k = k_s = k_t = q_s = q_t")
    proj.add_argument("--levels", type=int, nargs="+", required=True)
    proj.add_argument("--blending", choices=["fe", "smooth"], default="fe")
    proj.add_argument("--wb", type=float, default=0.1, help="smooth blending width w_b")
    proj.add_argument("--s", type=int, default=4, help="smooth blending smoothness s")
    proj.add_argument("--gamma", type=float, default=0.05, help="ghost-penalty parameter")
    proj.add_argument("--mesh", choices=["unstructured", "structured"], default="unstructured")
    proj.add_argument("--quadrature-degree", type=int, default=None)
    proj.add_argument("--json", help="write the results to this JSON file")
    proj.add_argument("--plot", help="write a convergence plot (PNG) to this path")
    proj.add_argument("--quiet", action="store_true", help="no progress output")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``dolfinx-st``."""
    args = _parser().parse_args(argv)
    comm = MPI.COMM_WORLD
    if args.k < 1:
        raise SystemExit("dolfinx-st: --k must be >= 1")
    case = load_case(args.case)
    blending = make_blending(args.blending, args.wb, args.s)
    if args.command == "geometry":
        info = geometry_study(
            case,
            args.k,
            args.levels,
            comm=comm,
            blending=blending,
            search_direction=args.search_direction,
            mesh_kind=args.mesh,
            progress=not args.quiet,
        )
        table = format_geometry_table(info)
    else:
        info = projection_study(
            case,
            args.k,
            args.levels,
            comm=comm,
            blending=blending,
            gamma=args.gamma,
            mesh_kind=args.mesh,
            quadrature_degree=args.quadrature_degree,
            progress=not args.quiet,
        )
        table = format_projection_table(info)
    if comm.rank == 0:
        print(table, flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(info, f, indent=1)
        if args.command == "project" and args.plot:
            plot_projection(info, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
