"""Where a whole ``dolfinx-st`` process spends its time, stage by stage, for one or two trees.

A user runs ``dolfinx-st solve --case circle_updown --k 2 --levels 4`` and waits for the
whole process: the interpreter, the imports (numpy, MPI, PETSc, numba, dolfinx, ours), the
study (mesh, forms, numba's cache, the levels), the report and the exit. This script runs
that process (``dolfinx_st.app.cli.main`` in a child interpreter, the package from each
tree's ``PYTHONPATH``), stamps it from inside, and prints one column per tree:

- ``interpreter``: from the parent's ``Popen`` to the child's first line (Python, ``site``);
- ``import <module>``: the import of each heavy package in the order ``import dolfinx_st``
  meets them (``mpi4py.MPI`` includes ``MPI_Init``), then ``dolfinx_st`` itself and the CLI
  (:data:`IMPORTS`);
- ``study: ...`` inside the study: the forms compiled by ffcx (``compile_forms`` /
  ``compile_expressions``: cache hits still hash the forms and load the modules), numba's
  first calls (``Dispatcher._compile_for_args``: the target context's set-up and each cached
  kernel's load), the mesh (the level's own ``mesh`` stage), and the level walls;
- ``report``: the CLI after the study (the stage line, the JSON, a plot if asked);
- ``exit``: from ``main``'s return to the end of the process (``MPI_Finalize``, PETSc's
  finalisation, the interpreter's teardown).

Wall and CPU seconds (user + system) of each; the runs alternate between the trees (tree 1,
tree 2, tree 1, ...) so that a change in the machine's load hits both, and the median of
``--repeat`` runs is printed (all runs go to ``--json``). No thread variable is set unless
``--threads N`` is given (as a user runs it).

    python benchmarks/cli_startup.py --tree base=/path/to/other/checkout --tree new=. \\
        --repeat 3 -- solve --case circle_updown --k 2 --levels 4

``--profile FILE`` runs one more child of the first tree under cProfile (the whole of
``main``, imports included) and writes the statistics there.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
IMPORTS = (
    "numpy",
    "mpi4py.MPI",
    "petsc4py.PETSc",
    "numba",
    "scipy",
    "ufl",
    "basix",
    "ffcx",
    "dolfinx",
    "dolfinx.fem.petsc",
    "gmsh",
    "dolfinx_st",
    "dolfinx_st.app.cli",
)
"""The imports stamped one by one, in this order (each includes what it imports first).

Only modules that ``dolfinx-st solve`` imports anyway (``scipy.sparse`` is not one, and
``scipy.linalg`` comes with numba's first compile or cache load), so that the stamps do not
add work to the process."""


class _Stamps:
    """Wall (``time.time``, comparable across processes) and CPU stamps of the child."""

    def __init__(self) -> None:
        """Start with the first stamp."""
        self.rows: list[tuple[str, float, float]] = []
        self.totals: dict[str, list[float]] = {}
        self.stamp("start")

    @staticmethod
    def cpu() -> float:
        """User + system seconds of this process so far."""
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return usage.ru_utime + usage.ru_stime

    def stamp(self, name: str) -> None:
        """Record that ``name`` ended now."""
        self.rows.append((name, time.time(), self.cpu()))

    def wrap(self, owner: Any, attr: str, total: str) -> None:
        """Accumulate the wall and CPU seconds and the calls of ``owner.attr`` in ``total``."""
        inner = getattr(owner, attr)
        acc = self.totals.setdefault(total, [0.0, 0.0, 0])

        def timed(*args: Any, **kwargs: Any) -> Any:
            wall, cpu = time.perf_counter(), self.cpu()
            try:
                return inner(*args, **kwargs)
            finally:
                acc[0] += time.perf_counter() - wall
                acc[1] += self.cpu() - cpu
                acc[2] += 1

        setattr(owner, attr, timed)


def child(stamp_file: str, cli_args: list[str], profile: str | None) -> int:
    """Run the CLI's ``main`` with stamps; write them to ``stamp_file`` (JSON)."""
    stamps = _Stamps()
    profiler = None
    if profile:
        import cProfile

        profiler = cProfile.Profile()
        profiler.enable()
    import importlib

    for name in IMPORTS:
        try:
            importlib.import_module(name)
        except ImportError:
            continue
        stamps.stamp(f"import {name}")
    import ffcx.codegeneration.jit
    import numba.core.dispatcher

    import dolfinx_st.app.cli as cli

    stamps.wrap(ffcx.codegeneration.jit, "compile_forms", "ffcx forms")
    stamps.wrap(ffcx.codegeneration.jit, "compile_expressions", "ffcx expressions")
    stamps.wrap(numba.core.dispatcher.Dispatcher, "_compile_for_args", "numba first calls")
    import dolfinx_st.app.solve

    stamps.wrap(dolfinx_st.app.solve, "convection_diffusion_study", "study")
    stamps.wrap(cli, "projection_study", "study")
    stamps.wrap(cli, "geometry_study", "study")
    stamps.stamp("main start")
    status = cli.main(cli_args)
    stamps.stamp("main end")
    if profiler is not None:
        profiler.disable()
        profiler.dump_stats(profile)
    Path(stamp_file).write_text(json.dumps({"rows": stamps.rows, "totals": stamps.totals}))
    finish = getattr(cli, "end_process", None)  # how that tree's console script ends
    if finish is not None:
        finish(status)
    return status


def run_once(tree: Path, cli_args: list[str], threads: int | None) -> dict[str, Any]:
    """One whole CLI process from ``tree``: its stamps as stages ``{name: (wall, cpu)}``."""
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env.pop("VECLIB_MAXIMUM_THREADS", None)
    if threads is not None:
        env["OMP_NUM_THREADS"] = env["OPENBLAS_NUM_THREADS"] = str(threads)
    env["PYTHONPATH"] = str(tree)
    with tempfile.TemporaryDirectory() as tmp:
        stamp_file, out = Path(tmp, "stamps.json"), Path(tmp, "out.json")
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(stamp_file)]
        cmd += ["--", *cli_args, "--quiet", "--json", str(out)]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.time()
        subprocess.run(cmd, cwd=tree, env=env, check=True, capture_output=True)
        end = time.time()
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        data = json.loads(stamp_file.read_text())
        levels = json.loads(out.read_text())["levels"]
    cpu_total = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    rows = data["rows"]
    stages: dict[str, tuple[float, float]] = {"interpreter": (rows[0][1] - start, rows[0][2])}
    for (_, t0, c0), (name, t1, c1) in itertools.pairwise(rows[:-1]):
        if name.startswith("import"):
            stages[name] = (t1 - t0, c1 - c0)
    main_start, main_end = rows[-2], rows[-1]
    study = data["totals"].get("study", [0.0, 0.0, 0])
    walls = sum(r.get("wall", 0.0) for r in levels)
    mesh = sum(r.get("seconds", {}).get("mesh", 0.0) for r in levels)
    for name in ("ffcx forms", "ffcx expressions", "numba first calls"):
        wall, cpu, calls = data["totals"].get(name, [0.0, 0.0, 0])
        stages[f"study: {name} ({calls} calls)"] = (wall, cpu)
    stages["study: mesh (in the level walls)"] = (mesh, float("nan"))
    stages["study: level walls (all of the above)"] = (walls, float("nan"))
    stages["study: outside the levels"] = (study[0] - walls, float("nan"))
    stages["study (whole)"] = (study[0], study[1])
    main_wall, main_cpu = main_end[1] - main_start[1], main_end[2] - main_start[2]
    stages["report (main after the study)"] = (main_wall - study[0], main_cpu - study[1])
    stages["exit (main's return to the end)"] = (end - main_end[1], cpu_total - main_end[2])
    stages["whole process"] = (end - start, cpu_total)
    return {"stages": stages, "levels": [r.get("wall") for r in levels]}


def main() -> None:
    """Parse, run the trees alternately, print the medians."""
    argv = sys.argv[1:]
    cli_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--tree",
        action="append",
        metavar="NAME=PATH",
        help="a checkout whose dolfinx_st to run (repeatable; default: this one)",
    )
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1, help="untimed runs per tree first")
    parser.add_argument(
        "--threads", type=int, help="OMP/OPENBLAS_NUM_THREADS (default: none set, as a user)"
    )
    parser.add_argument("--json", help="every run's stages")
    parser.add_argument("--profile", help="cProfile statistics of one more run of the first tree")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if not cli_args:
        cli_args = ["solve", "--case", "circle_updown", "--k", "2", "--levels", "4"]
    if args.child:
        sys.exit(child(args.child, cli_args, os.environ.get("CLI_STARTUP_PROFILE")))
    trees = dict(t.split("=", 1) for t in (args.tree or [f"this={ROOT}"]))
    paths = {name: Path(p).resolve() for name, p in trees.items()}
    for _ in range(args.warmup):  # JIT and numba caches, not counted
        for path in paths.values():
            run_once(path, cli_args, args.threads)
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in paths}
    for _ in range(args.repeat):
        for name, path in paths.items():
            runs[name].append(run_once(path, cli_args, args.threads))
    _print(runs, cli_args, args.threads)
    if args.json:
        Path(args.json).write_text(json.dumps({"args": cli_args, "runs": runs}, indent=1))
    if args.profile:
        env = {**os.environ, "CLI_STARTUP_PROFILE": str(Path(args.profile).resolve())}
        env["PYTHONPATH"] = str(next(iter(paths.values())))
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, str(Path(__file__).resolve()), "--child", f"{tmp}/s.json"]
            cmd += ["--", *cli_args, "--quiet", "--json", f"{tmp}/out.json"]
            subprocess.run(cmd, env=env, check=True, capture_output=True)


def _print(runs: dict[str, list[dict[str, Any]]], cli_args: list[str], threads: int | None) -> None:
    """The median wall / CPU seconds of each stage, a column pair per tree."""
    names = list(runs)
    print(f"dolfinx-st {' '.join(cli_args)}; threads: {threads or 'none set'}; medians of")
    print(f"{len(runs[names[0]])} alternating runs, wall / CPU seconds (a shared machine)")
    print(f"{'stage':44s}" + "".join(f" {n + ' wall':>11s} {n + ' cpu':>10s}" for n in names))
    for stage in runs[names[0]][0]["stages"]:
        line = f"{stage:44s}"
        for name in names:
            wall = statistics.median(r["stages"][stage][0] for r in runs[name])
            cpu = statistics.median(r["stages"][stage][1] for r in runs[name])
            line += f" {wall:11.3f} {cpu:10.3f}"
        print(line)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
