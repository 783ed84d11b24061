r"""Side by side with ngsxfem: unfitted space-time DG on the kite, the same meshes (issue 25).

For each ``k`` this runs, in one go,

- ngsxfem's demo with our kite data (``benchmarks/ngsxfem_dg_kite.py`` in the ngsxfem
  interpreter, ``--ngs-python``, default ``build/ngs-venv/bin/python``, which the script
  makes where it is missing: ``python3.11 -m venv``, ``pip install xfem ngsolve``),
  which also writes its netgen meshes (``maxh = 0.9·2^-i``) to a temporary folder, and
- ours (:func:`dolfinx_st.app.solve.convection_diffusion_study`, ``OMP_NUM_THREADS=1``) on
  those meshes with FE blending and with smooth blending (``--wb``, default the kite's own
  :attr:`~dolfinx_st.app.cases.Case.blending_width`, 0.3), and with
  FE blending on our own gmsh mesh (``case_mesh``, what ``dolfinx-st solve --case kite``
  runs).

Settings as the issue: :math:`k_s = k_t = q_s = q_t = k`, :math:`\gamma_J = 0.05`,
threshold / distance limiter 0.5, Δt = 0.125·2^-i. Both sides' :math:`e_T` are on accurate
rules (ours: degree 2k + 4 inside, the fitted rule on cut cells, which agrees with the exact
integral of the cut parts' L² projection to 4 digits; ngsxfem: ``dCut(..., order=2k+4)``,
the same to 4 digits for every order from 6 to 16 at k = 2). The column "ngs demo" is
ngsxfem's :math:`e_T` with the demo's default integration order: it under-integrates
:math:`(u - u_h)^2` (k = 2, level 3: 1.744e-4 against the converged 3.595e-4) and was the
ngsxfem column of the issue's table.

The worker runs with ``PYTHONPATH`` set to this tree, so that it measures this checkout's
``dolfinx_st`` and not another one installed in the interpreter.

Example::

    OMP_NUM_THREADS=1 python benchmarks/dg_kite.py --k 2 3 --levels 0 1 2 3 --json kite.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from ngs_venv import DEFAULT_NGS_PYTHON, ensure_ngs_python

HERE = Path(__file__).resolve().parent
NGS_PYTHON = DEFAULT_NGS_PYTHON


def worker(args: argparse.Namespace) -> None:
    """Our side: one study (one blending, one mesh source), JSON to ``args.json``."""
    import warnings

    from mpi4py import MPI

    from dg_circle_updown import load_mesh

    from dolfinx_st.app.solve import convection_diffusion_study
    from dolfinx_st.geometry.blending import FEBlending, SmoothBlending

    warnings.simplefilter("ignore", UserWarning)
    comm = MPI.COMM_WORLD
    mesh_factory = None
    if args.mesh_dir:

        def mesh_factory(c, level):
            return load_mesh(c, Path(args.mesh_dir) / f"kite_level{level}.npz")

    blending = FEBlending() if args.blending == "fe" else SmoothBlending(width=args.wb)
    convection_diffusion_study(
        "kite",
        args.k[0],
        args.levels,
        comm=comm,
        blending=blending,
        gamma=0.05,
        distance_limiter=0.5,
        mesh_factory=mesh_factory,
        json_path=args.json,
    )


def _run(cmd: list[str], env: dict[str, str]) -> None:
    result = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if result.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}")


def _eoc(rows: list[dict], key: str) -> list[float | None]:
    out: list[float | None] = [None]
    for a, b in itertools.pairwise(rows):
        out.append(math.log2(a[key] / b[key]) if b["level"] == a["level"] + 1 else None)
    return out


def _print_table(k: int, ngs: dict, ours: dict[str, dict], wb: float) -> None:
    g = ngs["levels"]
    fe, smooth, own = (ours[v]["levels"] for v in ("fe", "smooth", "own"))
    print(
        f"\nkite, k = k_s = k_t = q_s = q_t = {k}, gamma = 0.05, threshold 0.5; e_T on accurate"
        f" rules (ngs demo: ngsxfem's default order); ngsxfem: FE blending; smooth: w_b = {wb},"
        " s = 4; same netgen mesh unless 'own mesh'"
    )
    print(
        f"{'lvl':>3} {'cells':>6} {'dofs ours/ngs':>13} {'ours FE':>10} {'ngsxfem':>10}"
        f" {'ratio':>6} {'ours smooth':>11} {'ratio':>6} {'ngs demo':>10} {'own mesh':>10}"
        f" {'cells':>6} {'eoc FE':>6} {'eoc sm':>6} {'eoc ngs':>7}"
    )
    eocs = [_eoc(rows, "e_T") for rows in (fe, smooth, g)]

    def fmt(value: float | None, width: int) -> str:
        return f"{'' if value is None else f'{value:.2f}':>{width}}"

    for i, (r, n, s, o) in enumerate(zip(fe, g, smooth, own, strict=True)):
        print(
            f"{r['level']:>3} {r['n_cells']:>6} {r['ndofs']:>6}/{n['ndofs_max_slab']:<6}"
            f" {r['e_T']:10.3e} {n['e_T']:10.3e} {r['e_T'] / n['e_T']:6.3f} {s['e_T']:11.3e}"
            f" {s['e_T'] / n['e_T']:6.3f} {n['e_T_demo_order']:10.3e} {o['e_T']:10.3e}"
            f" {o['n_cells']:>6} {fmt(eocs[0][i], 6)} {fmt(eocs[1][i], 6)} {fmt(eocs[2][i], 7)}"
        )
    sys.stdout.flush()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--k", type=int, nargs="+", default=[2, 3])
    parser.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--ngs-python", default=NGS_PYTHON)
    parser.add_argument("--json", help="write all results here")
    parser.add_argument(
        "--wb",
        type=float,
        default=None,
        help="w_b of our smooth blending (s = 4; default: the kite's own, 0.25, what"
        " `dolfinx-st solve --case kite --blending smooth` uses; the paper's 0.1 gives"
        " 5.6e-5 at k = 3 level 3, 7.9x FE's)",
    )
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--blending", default="fe", help=argparse.SUPPRESS)
    parser.add_argument("--mesh-dir", default="", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.wb is None:
        from dolfinx_st.app.cases import load_case

        args.wb = load_case("kite").blending_width
    if not args.worker:
        args.ngs_python = ensure_ngs_python(args.ngs_python)
    if args.worker:
        args.json = args.out
        worker(args)
        return
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([str(HERE.parent), str(HERE)]),
    }
    lv = [str(i) for i in args.levels]
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        meshes = os.path.join(tmp, "meshes")
        for k in args.k:
            ngs_json = os.path.join(tmp, f"ngs_k{k}.json")
            _run(
                [
                    args.ngs_python,
                    str(HERE / "ngsxfem_dg_kite.py"),
                    *("--k", str(k), "--levels", *lv),
                    *("--json", ngs_json, "--export-mesh", meshes),
                ],
                env,
            )
            ngs = json.load(open(ngs_json))
            ours = {}
            for variant, blending, mesh_dir in (
                ("fe", "fe", meshes),
                ("smooth", "smooth", meshes),
                ("own", "fe", ""),
            ):
                out = os.path.join(tmp, f"ours_k{k}_{variant}.json")
                cmd = [sys.executable, str(Path(__file__).resolve()), "--worker"]
                cmd += ["--k", str(k), "--levels", *lv, "--blending", blending, "--out", out]
                cmd += ["--wb", str(args.wb)]
                if mesh_dir:
                    cmd += ["--mesh-dir", mesh_dir]
                _run(cmd, env)
                ours[variant] = json.load(open(out))
            results[k] = {"ngsxfem": ngs, "ours": ours}
            _print_table(k, ngs, ours, args.wb)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({str(k): v for k, v in results.items()}, f, indent=1)


if __name__ == "__main__":
    main()
