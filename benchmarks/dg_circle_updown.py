r"""Side by side with ngsxfem: unfitted space-time DG on ``circle_updown``, the same meshes.

For each ``k`` and level ``i`` this runs, in one go,

- ngsxfem's demo (``benchmarks/ngsxfem_dg.py`` in the ngsxfem interpreter, default
  ``build/ngs-venv/bin/python``, made there if missing, one thread, JSON output), and
- ours (:func:`dolfinx_st.app.solve.convection_diffusion_study`, ``OMP_NUM_THREADS=1``,
  serially and, with ``--ranks 1 2``, under ``mpiexec -n 2``),

on the SAME background meshes: netgen's ``maxh = 0.5`` mesh refined ``i`` times, read from
``{mesh_dir}/circle_updown_level{i}.npz`` (``vertices`` (nv, 2), ``triangles`` (nt, 3);
default ``build/ngs-meshes``), which the ngsxfem run writes first (``ngsxfem_dg.py
--export-mesh DIR``). Settings as ngsxfem's demo:
:math:`k_s = k_t = q_s = q_t = k`, FE blending, :math:`\gamma_J = 0.05`, :math:`2^i` slabs of
:math:`[0, 0.5]`, distance limiter :math:`0.5h` (ngsxfem's threshold), and our
:math:`\phi_h` by the averaged element-wise :math:`L^2` projection that NGSolve's ``Set``
gives the demo (``--levelset projection``, default; ``interpolation`` is the paper's and
our library default: at k = 1 its P1 domain is biased inwards and e_T is 1.8x larger).
Our transfer of :math:`u_h^{n-1,-}` is inverse-map evaluation at the quadrature points,
ngsxfem's is ``ProjectOnUpdate`` (interpolation).

Both sides' errors are compared on accurate rules: ours of spatial degree 2k + 4 on inside
cells (the solver's default ``error_quadrature_degree``) and the fitted rule of degree 4k
on cut cells; ngsxfem's of order 2k + 4 everywhere (``e_T_accurate``, computed untimed
beside the demo's own). The demo's default order under-integrates :math:`(u - u_h)^2`; its value is
printed as "ngs demo" (the numbers of the issue's table).

It prints per level: :math:`e_T` ours / ngsxfem and their ratio, seconds ours / ngsxfem
(the whole level: mesh, setup, all slabs, errors) and the ratio; for more ranks the errors
against serial and the speed-up. Our side first runs level 0 once untimed (JIT caches).
With ``--repeat N`` both sides run N times, alternately (ngsxfem, ours on each rank count,
ngsxfem, ...), and each side's fastest run per level is kept: the load of this machine
varies by up to 3x within minutes, and alternating runs see the same load.

Beside these in-process figures, each level also runs as a user runs it, one whole process
per side (``--no-process`` skips it): ``dolfinx-st solve --case circle_updown --k K --levels
L`` (``python -m dolfinx_st.app.cli``: our gmsh mesh and the CLI's defaults, phi_h by
interpolation) and ngsxfem's demo script (``ngsxfem_dg.py --no-h1 --no-accurate``: its
netgen mesh, the demo's work only), wall and CPU seconds of each process, the fastest of the
repeats. The two meshes differ: at the same nominal h = 0.5 / 2^i, gmsh's (edges of length
about h) has 1.78 times the cells of netgen's ``maxh = 0.5`` refined i times (8 192 against
4 608 at level 4; 15 612 against 11 379 unknowns per slab at k = 2), so the CLI's level
wall is that of a larger system than the in-process columns' (issue 22: "the CLI is slower
than the benchmark says").

The ngsxfem interpreter is ``--ngs-python`` (default ``build/ngs-venv/bin/python``, made there
by :mod:`ngs_venv` when missing; pass an existing venv's python to reuse it).

Example::

    python benchmarks/dg_circle_updown.py --plan 2:0-4 3:0-3 --ranks 1 2 --json dg_bench.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ngs_venv import DEFAULT_MESH_DIR, DEFAULT_NGS_PYTHON, ensure_ngs_python

HERE = Path(__file__).resolve().parent
NGS_PYTHON = DEFAULT_NGS_PYTHON
MESH_DIR = DEFAULT_MESH_DIR


def _levels(text: str) -> list[int]:
    """``"0-4"`` or ``"0,1,2"`` -> levels."""
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(v) for v in text.split(",")]


def load_mesh(comm, path: str | Path):
    """The triangle mesh of an ``.npz`` (``vertices``, ``triangles``), built on rank 0."""
    import basix.ufl
    import dolfinx
    import numpy as np

    if comm.rank == 0:
        data = np.load(path)
        x = np.ascontiguousarray(data["vertices"][:, :2], dtype=np.float64)
        cells = np.ascontiguousarray(data["triangles"], dtype=np.int64)
    else:
        x = np.zeros((0, 2), dtype=np.float64)
        cells = np.zeros((0, 3), dtype=np.int64)
    element = basix.ufl.element("Lagrange", "triangle", 1, shape=(2,))
    partitioner = dolfinx.mesh.create_cell_partitioner(dolfinx.mesh.GhostMode.shared_facet, 2)
    return dolfinx.mesh.create_mesh(comm, cells, element, x, partitioner=partitioner)


def worker(args: argparse.Namespace) -> None:
    """Our side: the study on the npz meshes (run serially or under mpiexec)."""
    import warnings

    from mpi4py import MPI

    from dolfinx_st.app.solve import convection_diffusion_study

    comm = MPI.COMM_WORLD
    warnings.simplefilter("ignore", UserWarning)

    def mesh_factory(c, level):
        return load_mesh(c, Path(args.mesh_dir) / f"circle_updown_level{level}.npz")

    common = dict(
        comm=comm,
        gamma=0.05,
        distance_limiter=0.5,
        mesh_factory=mesh_factory,
        levelset_approximation=args.levelset,
    )
    warm = {key: value for key, value in common.items() if key != "mesh_factory"}
    convection_diffusion_study("circle_updown", args.k, [0], **warm)  # warm-up (JIT)
    info = convection_diffusion_study(
        "circle_updown", args.k, args.levels, json_path=args.json, **common
    )
    if comm.rank == 0 and args.json is None:
        print(json.dumps(info))


def _run(cmd: list[str], env: dict[str, str]) -> None:
    result = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if result.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--k", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument(
        "--plan", nargs="+", metavar="K:LEVELS", help="per k levels, e.g. 2:0-4 3:0,1,2,3"
    )
    parser.add_argument("--ranks", type=int, nargs="+", default=[1])
    parser.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="run both sides this many times, alternately, and keep each side's fastest",
    )
    parser.add_argument("--ngs-python", default=NGS_PYTHON)
    parser.add_argument("--mesh-dir", default=MESH_DIR)
    parser.add_argument("--json", help="write all results here")
    parser.add_argument(
        "--levelset",
        choices=("projection", "interpolation"),
        default="projection",
        help="our phi_h: projection (NGSolve's Set, as the demo; default) or interpolation",
    )
    parser.add_argument(
        "--no-process",
        dest="process",
        action="store_false",
        help="skip the whole-process runs (`dolfinx-st solve` and the ngsxfem demo script)",
    )
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if not args.worker:
        args.ngs_python = ensure_ngs_python(args.ngs_python)
    if args.worker:
        worker(
            argparse.Namespace(
                k=args.k[0],
                levels=args.levels,
                mesh_dir=args.mesh_dir,
                json=args.json,
                levelset=args.levelset,
            )
        )
        return
    plan = {k: list(args.levels) for k in args.k}
    if args.plan:
        plan = {int(p.split(":")[0]): _levels(p.split(":")[1]) for p in args.plan}
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([str(HERE.parent), str(HERE)]),  # this tree's package
    }
    mpiexec = Path(sys.executable).parent / "mpiexec"
    mpiexec_cmd = str(mpiexec) if mpiexec.exists() else shutil.which("mpiexec") or "mpiexec"
    results = {}
    processes: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, levels in plan.items():
            lv = [str(i) for i in levels]
            runs: list[tuple[dict, dict]] = []
            for _ in range(args.repeat):  # alternate the two sides: the same load for both
                ngs_json = os.path.join(tmp, f"ngs_k{k}.json")
                _run(
                    [
                        args.ngs_python,
                        str(HERE / "ngsxfem_dg.py"),
                        "--k",
                        str(k),
                        "--levels",
                        *lv,
                        "--json",
                        ngs_json,
                        "--export-mesh",  # the meshes our side loads: made here
                        args.mesh_dir,
                    ],
                    env,
                )
                ngs = json.load(open(ngs_json))
                ours = {}
                for ranks in args.ranks:
                    out = os.path.join(tmp, f"ours_k{k}_r{ranks}.json")
                    cmd = [
                        sys.executable,
                        str(Path(__file__).resolve()),
                        "--worker",
                        "--k",
                        str(k),
                        "--levels",
                        *lv,
                        "--mesh-dir",
                        args.mesh_dir,
                        "--json",
                        out,
                        "--levelset",
                        args.levelset,
                    ]
                    if ranks > 1:
                        cmd = [mpiexec_cmd, "-n", str(ranks), *cmd]
                    _run(cmd, env)
                    ours[ranks] = json.load(open(out))
                runs.append((ngs, ours))
                if args.process:
                    for level in levels:
                        processes.append(_processes(k, level, args.ngs_python, env, tmp))
            ngs, ours = _fastest(runs)
            results[k] = {"ngsxfem": ngs, "ours": ours, "repeats": args.repeat}
            _print_table(k, ngs, ours, args.levelset)
            if args.process:
                whole = _fastest_processes([p for p in processes if p["k"] == k])
                results[k]["processes"] = whole
                _print_processes(k, whole)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({str(k): v for k, v in results.items()}, f, indent=1)


def _timed(cmd: list[str], env: dict[str, str]) -> tuple[float, float]:
    """Wall and CPU (user + system) seconds of the whole process ``cmd``."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    _run(cmd, env)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _processes(k: int, level: int, ngs_python: str, env: dict[str, str], tmp: str) -> dict:
    """One level as a user runs it, each side a whole process: wall and CPU seconds.

    Ours: ``dolfinx-st solve --case circle_updown --k K --levels L`` (``python -m
    dolfinx_st.app.cli``, the console script's code), on its own gmsh mesh with the CLI's
    defaults (limiter 0.5, phi_h by interpolation). ngsxfem: its demo script
    (``ngsxfem_dg.py --no-h1 --no-accurate``: the demo's work, its netgen mesh). Both with
    the benchmark's environment (one thread).
    """
    out = os.path.join(tmp, f"cli_k{k}_l{level}.json")
    cli = [sys.executable, "-m", "dolfinx_st.app.cli", "solve", "--case", "circle_updown"]
    cli += ["--k", str(k), "--levels", str(level), "--quiet", "--json", out]
    ours_wall, ours_cpu = _timed(cli, env)
    row = json.load(open(out))["levels"][0]
    ngs_out = os.path.join(tmp, f"ngs_process_k{k}_l{level}.json")
    demo = [ngs_python, str(HERE / "ngsxfem_dg.py"), "--k", str(k), "--levels", str(level)]
    demo += ["--no-h1", "--no-accurate", "--json", ngs_out]
    ngs_wall, ngs_cpu = _timed(demo, env)
    ngs_row = json.load(open(ngs_out))["levels"][0]
    return {
        "k": k,
        "level": level,
        "ours": {"wall": ours_wall, "cpu": ours_cpu, "level_wall": row["wall"]},
        "ours_cells": row["n_cells"],
        "ours_dofs": row["ndofs"],
        "ngsxfem": {"wall": ngs_wall, "cpu": ngs_cpu, "level_wall": ngs_row["seconds"]["total"]},
        "ngs_cells": ngs_row["n_cells"],
        "ngs_dofs": ngs_row["ndofs_max_slab"],
    }


def _fastest_processes(rows: list[dict]) -> list[dict]:
    """Per level the fastest whole process of each side over the repeats."""
    best: dict[int, dict] = {}
    for row in rows:
        old = best.setdefault(row["level"], row)
        for side in ("ours", "ngsxfem"):
            if row[side]["wall"] < old[side]["wall"]:
                old[side] = row[side]
    return [best[level] for level in sorted(best)]


def _print_processes(k: int, rows: list[dict]) -> None:
    print(
        f"\nwhole processes, k = {k}: `dolfinx-st solve --case circle_updown --k {k} --levels L`"
        " (our gmsh mesh, CLI defaults) and ngsxfem's demo script (its netgen mesh); wall s"
    )
    print(
        f"{'lvl':>3} {'cells ours':>10} {'cells ngs':>9} {'dofs ours':>9} {'dofs ngs':>8}"
        f" {'level ours':>10} {'level ngs':>9} {'proc ours':>9} {'proc ngs':>8} {'ratio':>6}"
        f" {'cpu ours':>8} {'cpu ngs':>7}"
    )
    for r in rows:
        o, g = r["ours"], r["ngsxfem"]
        print(
            f"{r['level']:>3} {r['ours_cells']:>10} {r['ngs_cells']:>9} {r['ours_dofs']:>9}"
            f" {r['ngs_dofs']:>8} {o['level_wall']:10.2f} {g['level_wall']:9.2f}"
            f" {o['wall']:9.2f} {g['wall']:8.2f} {o['wall'] / g['wall']:6.3f}"
            f" {o['cpu']:8.2f} {g['cpu']:7.2f}"
        )
    sys.stdout.flush()


def _fastest(runs: list[tuple[dict, dict]]) -> tuple[dict, dict]:
    """Per level and side the fastest of the repeated runs (errors are the same in each)."""
    ngs, ours = runs[0]
    for other_ngs, other_ours in runs[1:]:
        for row, other in zip(ngs["levels"], other_ngs["levels"], strict=True):
            if other["seconds"]["total"] < row["seconds"]["total"]:
                row["seconds"] = other["seconds"]
        for ranks, info in ours.items():
            for row, other in zip(info["levels"], other_ours[ranks]["levels"], strict=True):
                if other["wall"] < row["wall"]:
                    row["wall"], row["seconds"] = other["wall"], other["seconds"]
    return ngs, ours


def _print_table(k: int, ngs: dict, ours: dict, levelset: str) -> None:
    serial = ours[min(ours)]["levels"]
    ngs_levels = {r["level"]: r for r in ngs["levels"]}
    print(
        f"\ncircle_updown, k = k_s = k_t = q_s = q_t = {k}, FE blending, gamma = 0.05, our phi_h"
        f" by {levelset}; accurate error rules (ngs demo: ngsxfem's default order)"
    )
    print(
        f"{'lvl':>3} {'cells':>6} {'e_T ours':>10} {'e_T ngs':>10} {'ratio':>6} {'ngs demo':>10}"
        f" {'e_H1 ours':>10} {'e_H1 ngs':>10} {'s ours':>7} {'s ngs':>7} {'ratio':>6}"
    )
    for r in serial:
        g = ngs_levels[r["level"]]
        e_t = g["e_T_accurate"]
        eh1 = g.get("e_H1_accurate") or float("nan")
        print(
            f"{r['level']:>3} {r['n_cells']:>6} {r['e_T']:10.3e} {e_t:10.3e}"
            f" {r['e_T'] / e_t:6.3f} {g['e_T']:10.3e} {r['e_H1']:10.3e} {eh1:10.3e}"
            f" {r['wall']:7.2f} {g['seconds']['total']:7.2f}"
            f" {r['wall'] / g['seconds']['total']:6.3f}"
        )
    for ranks, info in ours.items():
        if ranks == min(ours):
            continue
        print(f"  {ranks} ranks against serial:")
        print(f"  {'lvl':>3} {'e_T':>10} {'rel diff':>9} {'s':>7} {'speed-up':>8}")
        for r, s in zip(info["levels"], serial, strict=True):
            rel = abs(r["e_T"] - s["e_T"]) / s["e_T"]
            print(
                f"  {r['level']:>3} {r['e_T']:10.3e} {rel:9.1e} {r['wall']:7.2f}"
                f" {s['wall'] / r['wall']:8.2f}"
            )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
