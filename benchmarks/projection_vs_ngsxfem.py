"""The kite L² projection (paper table ``num_res2``), dolfinx_st and ngsxfem side by side.

Both run in one invocation of this script, one after the other on the same machine, single
threaded: ngsxfem's version (``benchmarks/ngsxfem_projection.py``, in its own Python 3.11
venv, ``--ngsxfem-python``) and ``dolfinx-st project`` (this venv, ``--ranks 1 2`` for
``mpiexec``). Printed per level: the errors of both, and the seconds by stage, with the
system-building stages of ours (quadrature, sparsity, assembly, ghost penalty, PETSc matrix)
summed against ngsxfem's assembly.

Example::

    python benchmarks/projection_vs_ngsxfem.py --k 2 --levels 3 4 --ranks 1 2
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from ngs_venv import DEFAULT_NGS_PYTHON, ensure_ngs_python

ROOT = Path(__file__).resolve().parents[1]
BUILD = ("quadrature", "sparsity", "assembly", "ghost_penalty", "petsc_matrix")


def _run(cmd: list[str], env: dict[str, str]) -> None:
    result = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(
            f"failed: {' '.join(cmd)}\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--levels", type=int, nargs="+", default=[3, 4])
    parser.add_argument("--blending", choices=("fe", "smooth"), default="fe")
    parser.add_argument("--wb", type=float, default=0.1)
    parser.add_argument("--ranks", type=int, nargs="+", default=[1])
    parser.add_argument("--ngsxfem-python", default=DEFAULT_NGS_PYTHON)
    parser.add_argument("--json", help="write both results to this file")
    args = parser.parse_args()
    args.ngsxfem_python = ensure_ngs_python(args.ngsxfem_python)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    levels = [str(i) for i in args.levels]
    common = ["--k", str(args.k), "--levels", *levels, "--blending", args.blending]
    common += ["--wb", str(args.wb)] if args.blending == "smooth" else []
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        ngs_json = str(Path(tmp) / "ngs.json")
        _run(
            [
                args.ngsxfem_python,
                str(ROOT / "benchmarks/ngsxfem_projection.py"),
                *common,
                "--json",
                ngs_json,
            ],
            env,
        )
        results["ngsxfem"] = json.loads(Path(ngs_json).read_text())
        for ranks in args.ranks:
            ours_json = str(Path(tmp) / f"ours{ranks}.json")
            cmd = [
                sys.executable,
                "-m",
                "dolfinx_st.app.cli",
                "project",
                "--case",
                "kite",
                *common,
                "--json",
                ours_json,
                "--quiet",
            ]
            if ranks > 1:
                local = Path(sys.executable).parent / "mpiexec"
                mpiexec = str(local) if local.exists() else shutil.which("mpiexec")
                cmd = [str(mpiexec), "-n", str(ranks), *cmd]
            _run(cmd, env)
            results[f"ours_{ranks}"] = json.loads(Path(ours_json).read_text())
    ngs = {r["level"]: r for r in results["ngsxfem"]["levels"]}
    print(f"kite, k = {args.k}, {args.blending} blending; seconds, single thread per rank")
    for ranks in args.ranks:
        ours = {r["level"]: r for r in results[f"ours_{ranks}"]["levels"]}
        print(f"\n-- dolfinx_st on {ranks} rank(s) vs ngsxfem (serial) --")
        print(
            "level | err_Q ours / ngs | mapping ours / ngs | build ours / ngs assembly (ratio) |"
            " solve ours / ngs | errors ours / ngs | total ours / ngs (ratio)"
        )
        for level in args.levels:
            o, n = ours[level], ngs[level]
            so, sn = o["seconds"], n["seconds"]
            build = sum(so.get(key, 0.0) for key in BUILD)
            print(
                f"{level} | {o['err_Q']:.3e} / {n['err_Q']:.3e} | "
                f"{so.get('mapping', 0):.2f} / {sn.get('mapping', 0):.2f} | "
                f"{build:.2f} / {sn.get('assembly', 0):.2f} ({build / sn['assembly']:.2f}) | "
                f"{so.get('solve', 0):.2f} / {sn.get('solve', 0):.2f} | "
                f"{so.get('errors', 0):.2f} / {sn.get('errors', 0):.2f} | "
                f"{so['total']:.2f} / {sn['total']:.2f} ({so['total'] / sn['total']:.2f})"
            )
        print(
            "ours by stage (last level):",
            {k: round(v, 2) for k, v in ours[args.levels[-1]]["seconds"].items()},
        )
    if len(args.ranks) > 1:
        base = {
            r["level"]: r["seconds"]["total"] for r in results[f"ours_{args.ranks[0]}"]["levels"]
        }
        for ranks in args.ranks[1:]:
            for r in results[f"ours_{ranks}"]["levels"]:
                print(
                    f"speed-up {args.ranks[0]} -> {ranks} ranks, level {r['level']}: "
                    f"{base[r['level']] / r['seconds']['total']:.2f}"
                )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
