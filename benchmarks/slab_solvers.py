"""Direct (MUMPS) and iterative (Krylov + nearest-Kronecker) slab solvers side by side.

For each row (a study and its levels) this script runs the whole study twice, once per
solver, each in its own process (``dolfinx-st``'s study functions, ``mpiexec -n R`` where
``--ranks`` asks for it), so that the peak memory is that of one solver. Per level it prints
the unknowns per slab, the Krylov iterations (min/mean/max over the slabs), the seconds of
the solve stage and of the whole level, the peak resident memory per rank and the relative
difference of e_T (DG) or err_Q (projection) from the direct solve. It then checks the
issue's criteria: iterations grow by at most 1.5x from the coarsest to the finest level of a
row; e_T equals the direct one to 1e-8; 2 ranks give the serial e_T to 1e-8.

Rows (``--rows``, default all but the 3D level 3):

- ``dg-circle``: DG circle_updown k = 2, levels 2-5;
- ``dg-kite``: DG kite k = 3, levels 1-3;
- ``proj-kite``: projection kite k = 2, levels 2-4;
- ``dg-sphere``: DG sphere3d k = 2, levels 1-2 (``--sphere-levels 1 2 3`` for level 3).

Example::

    python benchmarks/slab_solvers.py --rows dg-kite proj-kite --ranks 1 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROWS = {
    "dg-circle": ("dg", "circle_updown", 2, [2, 3, 4, 5]),
    "dg-kite": ("dg", "kite", 3, [1, 2, 3]),
    "proj-kite": ("proj", "kite", 2, [2, 3, 4]),
    "dg-sphere": ("dg", "sphere3d", 2, [1, 2]),
}
ERROR_KEY = {"dg": "e_T", "proj": "err_Q"}


def worker(args: argparse.Namespace) -> None:
    """Run one study with one solver and write its rows (rank 0) to ``args.out``."""
    import warnings

    from mpi4py import MPI

    warnings.simplefilter("ignore", UserWarning)
    comm = MPI.COMM_WORLD
    if args.kind == "dg":
        from dolfinx_st.app.solve import convection_diffusion_study

        info = convection_diffusion_study(
            args.case, args.k, args.levels, comm=comm, solver=args.solver
        )
    else:
        from dolfinx_st.app.cases import load_case
        from dolfinx_st.app.studies import projection_study

        info = projection_study(
            load_case(args.case), args.k, args.levels, comm=comm, solver=args.solver
        )
    if comm.rank == 0:
        Path(args.out).write_text(json.dumps(info["levels"]))


def run_row(name: str, levels: list[int], solver: str, ranks: int) -> list[dict]:
    """One study in a fresh process (``mpiexec -n ranks`` for ranks > 1): its rows."""
    kind, case, k, _ = ROWS[name]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rows.json"
        cmd = [sys.executable, __file__, "--worker", "--kind", kind, "--case", case]
        cmd += ["--k", str(k), "--levels", *map(str, levels), "--solver", solver]
        cmd += ["--out", str(out)]
        if ranks > 1:
            cmd = [str(Path(sys.executable).parent / "mpiexec"), "-n", str(ranks), *cmd]
        subprocess.run(cmd, check=True)
        return json.loads(out.read_text())


def main() -> None:
    """Run the rows, print the table and the criteria."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", nargs="+", choices=sorted(ROWS), default=list(ROWS))
    parser.add_argument("--ranks", type=int, nargs="+", default=[1])
    parser.add_argument("--sphere-levels", type=int, nargs="+", default=None)
    parser.add_argument("--json", help="write all results to this file")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--kind", help=argparse.SUPPRESS)
    parser.add_argument("--case", help=argparse.SUPPRESS)
    parser.add_argument("--k", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--levels", type=int, nargs="+", help=argparse.SUPPRESS)
    parser.add_argument("--solver", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    results: dict[str, dict] = {}
    checks: list[tuple[str, bool, str]] = []
    header = (
        f"{'row':<10} {'ranks':>5} {'lvl':>3} {'unknowns':>9} {'iterations':>16} "
        f"{'solve s d/i':>14} {'level s d/i':>14} {'MB d/i':>13} {'rel. diff':>9}"
    )
    print(header, flush=True)
    for name in args.rows:
        levels = ROWS[name][3]
        if name == "dg-sphere" and args.sphere_levels:
            levels = args.sphere_levels
        key = ERROR_KEY[ROWS[name][0]]
        for ranks in args.ranks:
            direct = run_row(name, levels, "direct", ranks)
            iterative = run_row(name, levels, "iterative", ranks)
            results[f"{name}/{ranks}"] = {"direct": direct, "iterative": iterative}
            for d, i in zip(direct, iterative, strict=True):
                its = i["iterations"]
                diff = abs(i[key] - d[key]) / abs(d[key])
                wall_d = d.get("wall", d["seconds"].get("total", 0.0))
                wall_i = i.get("wall", i["seconds"].get("total", 0.0))
                print(
                    f"{name:<10} {ranks:>5} {d['level']:>3} {d['ndofs']:>9} "
                    f"{its['min']:>4}/{its['mean']:>5.1f}/{its['max']:>4} "
                    f"{d['seconds']['solve']:>6.2f}/{i['seconds']['solve']:<7.2f} "
                    f"{wall_d:>6.2f}/{wall_i:<7.2f} "
                    f"{d['peak_rss_mb']:>5.0f}/{i['peak_rss_mb']:<7.0f} {diff:>9.1e}",
                    flush=True,
                )
                checks.append(
                    (
                        f"{name} {ranks} rank(s) level {d['level']}: {key} to 1e-8",
                        diff <= 1e-8,
                        f"{diff:.1e}",
                    )
                )
            maxima = [r["iterations"]["max"] for r in iterative]
            growth = maxima[-1] / max(maxima[0], 1)
            checks.append(
                (
                    f"{name} {ranks} rank(s): iterations grow <= 1.5x",
                    growth <= 1.5,
                    f"{maxima[0]} -> {maxima[-1]} ({growth:.2f}x)",
                )
            )
        if 1 in args.ranks and 2 in args.ranks:
            serial = results[f"{name}/1"]["iterative"]
            parallel = results[f"{name}/2"]["iterative"]
            worst = max(
                abs(p[key] - s[key]) / abs(s[key]) for s, p in zip(serial, parallel, strict=True)
            )
            checks.append((f"{name}: 2 ranks = serial to 1e-8", worst <= 1e-8, f"{worst:.1e}"))
    print()
    for what, ok, detail in checks:
        print(f"{'PASS' if ok else 'FAIL'}  {what}  ({detail})")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": results, "checks": checks}, indent=1))
    print(f"\nthreads: {os.environ.get('OMP_NUM_THREADS', 'unset')} (OMP_NUM_THREADS)")


if __name__ == "__main__":
    main()
