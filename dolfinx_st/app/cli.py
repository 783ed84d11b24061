"""Command line: ``dolfinx-st geometry``, ``project`` and ``solve`` (convergence studies).

Each level's table row is printed and the JSON (``--json``) rewritten as the level
finishes, so a study stopped at level 4 keeps levels 0-3; ``--resume`` skips the levels
already in the JSON. An exception on any rank ends every rank: the study raises it on
every rank after each level (:func:`~dolfinx_st.app.levels.collective`), and
:func:`main` prints it on the rank(s) where it happened and calls ``MPI.Abort`` under
``mpiexec`` (so no rank waits forever in a collective call).
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any, NoReturn

from mpi4py import MPI

from dolfinx_st._threads import thread_pools
from dolfinx_st.app.cases import load_case
from dolfinx_st.app.levels import failed_levels, make_blending
from dolfinx_st.app.report import (
    SOLVE_CURVES,
    format_geometry_table,
    format_projection_table,
    geometry_header,
    geometry_row,
    plot_convergence,
    plot_projection,
    projection_header,
    projection_row,
    stage_seconds,
    write_json,
)
from dolfinx_st.app.studies import geometry_study, projection_study
from dolfinx_st.discretisation.time_points import TIME_POINT_SOLVERS
from dolfinx_st.geometry.blending import PAPER_BLENDING_WIDTH

# format_geometry_table, format_projection_table and plot_projection live in
# dolfinx_st.app.report; they stay importable from here for existing scripts
__all__ = [
    "end_process",
    "format_geometry_table",
    "format_projection_table",
    "main",
    "plot_projection",
    "run",
]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dolfinx-st", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    geo = sub.add_parser("geometry", help="geometry error study over refinement levels")
    proj = sub.add_parser("project", help="stabilised space-time L2 projection study")
    dg = sub.add_parser("solve", help="unfitted space-time DG for convection-diffusion")
    for p, order in (
        (geo, "k = q_s = q_t"),
        (proj, "k = k_s = k_t = q_s = q_t"),
        (dg, "k = k_s = k_t = q_t (= q_s unless --qs)"),
    ):
        p.add_argument("--case", required=True, help="kite, sphere3d, or a path to a case file")
        p.add_argument("--k", type=int, required=True, help=f"order {order}")
        p.add_argument("--levels", type=int, nargs="+", required=True)
        p.add_argument("--blending", choices=["fe", "smooth"], default="fe")
        p.add_argument(
            "--wb",
            type=float,
            default=None,
            help="smooth blending width w_b; default: solve the case's own (kite "
            f"{load_case('kite').blending_width}), else {PAPER_BLENDING_WIDTH} (geometry, "
            "project: the paper's)",
        )
        p.add_argument("--s", type=int, default=4, help="smooth blending smoothness s")
        p.add_argument("--mesh", choices=["unstructured", "structured"], default="unstructured")
        p.add_argument("--json", help="write the results to this JSON file (after each level)")
        p.add_argument(
            "--resume", action="store_true", help="skip the levels already in the --json file"
        )
        p.add_argument("--quiet", action="store_true", help="no progress bar")
        p.add_argument(
            "--limiter",
            type=float,
            default=None,
            metavar="A0",
            help="distance limiter alpha_0: clamp |d G| <= A0 h where the distance Newton "
            "fails on a coarse level (ngsxfem's threshold); default: the case's own "
            "(circle_updown 0.5, none for the others); 0 turns it off",
        )
    geo.add_argument("--search-direction", choices=["averaged", "cellwise"], default="averaged")
    proj.add_argument("--gamma", type=float, default=0.05, help="ghost-penalty parameter")
    proj.add_argument("--quadrature-degree", type=int, default=None)
    proj.add_argument(
        "--error-degree",
        type=int,
        default=None,
        help="spatial quadrature degree of the errors (the paper: 2k)",
    )
    proj.add_argument(
        "--penalty-degree",
        type=int,
        default=None,
        help="spatial quadrature degree of the ghost penalty (the paper: 2k)",
    )
    proj.add_argument(
        "--solver",
        choices=["auto", "direct", "iterative", "mumps", "asm", "cg"],
        default="auto",
        help="slab solver: auto (by the measured crossover: direct in 2D), direct (= mumps, "
        "MUMPS Cholesky), iterative (CG with the nearest-Kronecker preconditioner), asm, cg",
    )
    for p in (proj, dg):
        p.add_argument(
            "--partition",
            choices=["balanced", "graph"],
            default="balanced",
            help="on several ranks: strips that share the moving domain at every time "
            "(balanced) or dolfinx's graph partition of the box (graph)",
        )
    for p in (proj, dg):
        p.add_argument(
            "--error-functionals",
            choices=["auto", "nonnegative", "fitted"],
            default="auto",
            help="the reported errors: nonnegative on every slab (positive rules inside, the "
            "L2 projection on each cut part) or on the fitted cut-cell rule (partly negative "
            "weights); auto (default): nonnegative in 2D, fitted in 3D (cost)",
        )
        p.add_argument(
            "--layer-extension",
            choices=["matched", "hierarchical"],
            default="hierarchical" if p is proj else "matched",
            help="FE blending's extension into the neighbour layer at q_s = 2: matched (does "
            "not fold over thin layer cells; default of solve) or hierarchical (the paper's "
            "E_1; default of project, which reproduces the paper's table)",
        )
    proj.add_argument("--plot", help="write a convergence plot (PNG) to this path")
    dg.add_argument("--gamma", type=float, default=0.05, help="ghost-penalty parameter")
    dg.add_argument("--qs", type=int, default=None, help="geometry order q_s (1: Theta_h = id)")
    dg.add_argument(
        "--levelset",
        choices=("interpolation", "projection"),
        default="interpolation",
        help="phi_h by nodal interpolation (the paper's) or averaged element-wise L2 "
        "projection (NGSolve's Set, as ngsxfem's demo)",
    )
    for flag, choices, text in (
        (
            "--solver",
            ("auto", "direct", "iterative"),
            "slab solver: auto (by the measured crossover: direct in 2D), direct (MUMPS LU), "
            "iterative (GMRES with the time-point block Gauss-Seidel preconditioner)",
        ),
        (
            "--time-point-solver",
            TIME_POINT_SOLVERS,
            "the iterative solver's spatial solves at the time points: auto (one GAMG V-cycle "
            "in 3D at k <= 2, MUMPS LU otherwise), lu, amg",
        ),
    ):
        dg.add_argument(flag, choices=list(choices), default="auto", help=text)
    dg.add_argument(
        "--iterative",
        action="store_true",
        help="GMRES with additive Schwarz / ILU(2) (ITERATIVE_PETSC_OPTIONS; overrides --solver)",
    )
    dg.add_argument("--plot", help="write a convergence plot (PNG) to this path")
    return parser


class _LevelPrinter:
    """The CLI's ``on_level``: on rank 0, each level's table row as it ends, and the JSON.

    The header comes before the first row, with the rows of resumed levels (``--resume``);
    the JSON (``--json``) is rewritten after each level.

    Args:
        comm: The study's communicator.
        json_path: The ``--json`` file, or None.
        header: ``header(info)``: title and column names.
        row: ``row(info, r)``: the line of one level.
    """

    def __init__(
        self,
        comm: MPI.Comm,
        json_path: str | None,
        header: Callable[[dict[str, Any]], str],
        row: Callable[[dict[str, Any], dict[str, Any]], str],
    ):
        """Nothing printed yet."""
        self.comm = comm
        self.json_path = json_path
        self.header = header
        self.row = row
        self.printed = False

    def __call__(self, info: dict[str, Any], row: dict[str, Any]) -> None:
        """Print ``row`` (the header first, once), rewrite the JSON."""
        if self.comm.rank != 0:
            return
        row["threads"] = thread_pools()  # rank 0's BLAS / OpenMP pools (dolfinx_st._threads)
        if not self.printed:
            print(self.header(info), flush=True)
            for old in info["levels"]:  # resumed levels first
                if old is not row:
                    print(self.row(info, old))
            self.printed = True
        print(self.row(info, row), flush=True)
        if self.json_path:
            write_json(self.json_path, info)


def _solve(args: argparse.Namespace, comm: MPI.Comm) -> int:
    """``dolfinx-st solve``: the convection-diffusion study, a row per level as it ends."""
    from dolfinx_st.app.report import solve_header, solve_row
    from dolfinx_st.app.solve import convection_diffusion_study
    from dolfinx_st.discretisation.convection_diffusion import ITERATIVE_PETSC_OPTIONS

    case = load_case(args.case)
    width = args.wb if args.wb is not None else case.blending_width or PAPER_BLENDING_WIDTH
    blending = make_blending(args.blending, width, args.s)
    options = dict(ITERATIVE_PETSC_OPTIONS) if args.iterative else None
    on_level = _LevelPrinter(comm, args.json, solve_header, lambda info, row: solve_row(row))

    info = convection_diffusion_study(
        case,
        args.k,
        args.levels,
        comm=comm,
        blending=blending,
        gamma=args.gamma,
        q_s=args.qs,
        distance_limiter=args.limiter,
        petsc_options=options,
        progress=not args.quiet,
        on_level=on_level,
        rebalance=args.partition == "balanced",
        levelset_approximation=args.levelset,
        solver=args.solver,
        time_point_solver=args.time_point_solver,
        error_functionals=args.error_functionals,
        layer_extension=args.layer_extension,
    )
    if comm.rank == 0:
        levels = [r for r in info["levels"] if not r.get("failed")]
        last = levels[-1]["seconds"] if levels else {}
        print(
            "seconds per stage (last level): " + ", ".join(f"{k} {v:.2f}" for k, v in last.items())
        )
        if args.plot:
            plot_convergence(info, args.plot, SOLVE_CURVES)
    return _exit_status(info, comm)


def _exit_status(info: dict[str, Any], comm: MPI.Comm) -> int:
    """0, or 1 after a note when some level failed (its row is a failure record)."""
    failed = failed_levels(info)
    if failed and comm.rank == 0:
        print(
            f"dolfinx-st: level(s) {', '.join(map(str, failed))} failed (under-resolved "
            "geometry, see their rows); the other levels are complete",
            file=sys.stderr,
        )
    return 1 if failed else 0


def _previous(comm: MPI.Comm, args: argparse.Namespace) -> dict[str, Any] | None:
    """The earlier results for ``--resume`` (read on rank 0, broadcast), or ``None``."""
    if not args.resume:
        return None
    if not args.json:
        raise SystemExit("dolfinx-st: --resume needs --json PATH (the results to resume)")
    data: dict[str, Any] | None = None
    error = None
    if comm.rank == 0 and os.path.exists(args.json):
        try:
            with open(args.json) as f:
                data = json.load(f)
        except (OSError, ValueError) as exc:
            error = f"dolfinx-st: cannot resume from {args.json}: {exc}; remove it or drop --resume"
    data, error = comm.bcast((data, error), root=0)
    if error:
        raise SystemExit(error)
    return data


def _run(args: argparse.Namespace, comm: MPI.Comm) -> int:
    if args.k < 1:
        raise SystemExit("dolfinx-st: --k must be >= 1")
    if args.command == "solve":
        return _solve(args, comm)
    case = load_case(args.case)
    blending = make_blending(
        args.blending, PAPER_BLENDING_WIDTH if args.wb is None else args.wb, args.s
    )
    previous = _previous(comm, args)
    geometry = args.command == "geometry"
    on_level = (
        _LevelPrinter(comm, args.json, geometry_header, lambda info, row: geometry_row(row))
        if geometry
        else _LevelPrinter(comm, args.json, projection_header, projection_row)
    )

    common = {
        "comm": comm,
        "blending": blending,
        "mesh_kind": args.mesh,
        "progress": not args.quiet,
        "on_level": on_level,
        "previous": previous,
        "distance_limiter": args.limiter,
    }
    if geometry:
        info = geometry_study(
            case, args.k, args.levels, search_direction=args.search_direction, **common
        )
    else:
        info = projection_study(
            case,
            args.k,
            args.levels,
            gamma=args.gamma,
            quadrature_degree=args.quadrature_degree,
            error_degree=args.error_degree,
            penalty_degree=args.penalty_degree,
            solver=args.solver,
            error_functionals=args.error_functionals,
            layer_extension=args.layer_extension,
            rebalance=args.partition == "balanced",
            **common,
        )
    if comm.rank == 0:
        if not on_level.printed:  # every level was resumed
            print(format_geometry_table(info) if geometry else format_projection_table(info))
        else:
            print(stage_seconds(info), flush=True)
        if args.json:
            write_json(args.json, info)
        if not geometry and args.plot:
            plot_projection(info, args.plot)
    return _exit_status(info, comm)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``dolfinx-st``.

    An exception is printed (with its traceback) on the rank(s) where it happened; with
    more than one rank the job is then ended by ``MPI.Abort(1)`` so that no rank hangs.
    """
    args = _parser().parse_args(argv)
    comm = MPI.COMM_WORLD
    try:
        return _run(args, comm)
    except SystemExit:
        raise
    except Exception as exc:
        if comm.size == 1:
            raise
        from dolfinx_st.app.levels import StudyError

        if not isinstance(exc, StudyError):  # this rank is where it happened
            # the message first: the other ranks abort the job a few seconds later
            sys.stderr.write(
                f"dolfinx-st: rank {comm.rank} of {comm.size}: {type(exc).__name__}: {exc}\n"
            )
            sys.stderr.flush()
            traceback.print_exc()
            sys.stderr.flush()
        else:  # the failing rank aborts too; leave it the time to print its traceback
            if comm.rank == 0:
                sys.stderr.write(f"dolfinx-st: {exc}\n")
                sys.stderr.flush()
            time.sleep(5.0)
        comm.Abort(1)
        return 1  # not reached


def end_process(status: int) -> NoReturn:
    """End the process with ``status``, without the interpreter's teardown of its modules.

    What a normal exit does that matters is kept, in its usual order: stdout and stderr
    are flushed, the ``atexit`` handlers run (``logging.shutdown``, coverage, ...), then
    ``PetscFinalize`` (``-log_view`` and the like still print) and ``MPI_Finalize``, which
    petsc4py and mpi4py would call from the interpreter's C-level exit. Skipped is only
    the teardown of the module objects of numba, llvmlite, dolfinx, ufl, scipy, ...:
    measured 0.3 CPU seconds after ``import dolfinx_st`` alone and 0.5 s after a ``solve``
    level (issue 22; ``benchmarks/cli_startup.py``, stage ``exit``). It uses CPython's
    ``atexit._run_exitfuncs`` (what the interpreter's exit runs) and petsc4py's
    ``PETSc._finalize`` (its ``PetscFinalize``); where one is missing (not CPython, another
    petsc4py) it exits the ordinary way.

    Args:
        status: The exit status of the process.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    run_handlers = getattr(atexit, "_run_exitfuncs", None)
    petsc = sys.modules.get("petsc4py.PETSc")
    petsc_finalize = getattr(petsc, "_finalize", None) if petsc is not None else None
    if run_handlers is None or (petsc is not None and petsc_finalize is None):
        sys.exit(status)
    run_handlers()
    if petsc_finalize is not None and petsc is not None:
        if petsc.Sys.isInitialized() and not petsc.Sys.isFinalized():
            petsc_finalize()
    if MPI.Is_initialized() and not MPI.Is_finalized():
        MPI.Finalize()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


def run() -> NoReturn:
    """The ``dolfinx-st`` console script: :func:`main` on ``sys.argv``, then :func:`end_process`.

    :func:`main` returns its status to a caller (scripts, tests); this ends the process
    with it. An exception (or ``SystemExit``, e.g. from argparse) leaves as usual.
    """
    end_process(main())


if __name__ == "__main__":
    run()
