"""Wall time of whole ``dolfinx-st`` processes: this tree against another commit, side by side.

For a refactoring that must not change speed (issue 21: "the DG and projection benchmarks
within 5 % of the code before the redesign, in the same run"). The other commit is checked
out as a git worktree under ``build/compare-trees/``; both run with this venv's Python, the
package imported from their own tree (``PYTHONPATH``), with no thread variables set (as a
user runs it). The runs alternate (base, new, base, new, ...), so that a change in the
machine's speed hits both; the table gives the median wall time of each and the ratio
new / base (and the ratio of the fastest runs), and the results (every run) go to ``--json``.

    .venv/bin/python benchmarks/compare_trees.py --base a9e5b7f --repeat 3
    .venv/bin/python benchmarks/compare_trees.py --base-tree ../other-checkout --only "dg ..."

Run it alone: another job on the 2 cores shifts the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUNS = {
    "dg circle_updown k=2 L4": ["solve", "--case", "circle_updown", "--k", "2", "--levels", "4"],
    "dg circle_updown k=3 L3": ["solve", "--case", "circle_updown", "--k", "3", "--levels", "3"],
    "projection kite k=2 L4": ["project", "--case", "kite", "--k", "2", "--levels", "4"],
    "projection kite k=4 L3": ["project", "--case", "kite", "--k", "4", "--levels", "3"],
}


def checkout(ref: str) -> Path:
    """A worktree of ``ref`` under build/ (made once, reused while it is at ``ref``)."""
    target = ROOT / "build" / "compare-trees" / ref
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(target), ref],
            check=True,
            capture_output=True,
        )
    return target


def run(tree: Path, args: list[str], out: Path, threads: int | None) -> tuple[float, float]:
    """Wall and CPU (user + system) seconds of one whole CLI process from ``tree``.

    ``threads``: None as a user runs it (no thread variable), else OMP/OPENBLAS set to it.
    """
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    if threads is not None:
        env["OMP_NUM_THREADS"] = env["OPENBLAS_NUM_THREADS"] = str(threads)
    env["PYTHONPATH"] = str(tree)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(
        # as that tree's console script runs it (its __main__: main, and its way to exit)
        [sys.executable, "-m", "dolfinx_st.app.cli", *args, "--quiet", "--json", str(out)],
        cwd=tree,
        env=env,
        check=True,
        capture_output=True,
    )
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    base = parser.add_mutually_exclusive_group(required=True)
    base.add_argument("--base", help="the commit to compare against (a worktree under build/)")
    base.add_argument("--base-tree", help="or a checkout to compare against, as it is")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--only", nargs="+", choices=list(RUNS), help="a subset of the runs")
    parser.add_argument("--json", default="build/compare-trees/results.json")
    parser.add_argument(
        "--threads",
        type=int,
        help="set OMP/OPENBLAS_NUM_THREADS (steadier figures; default: none set, as a user)",
    )
    args = parser.parse_args()
    trees = {"base": Path(args.base_tree) if args.base_tree else checkout(args.base), "new": ROOT}
    scratch = ROOT / "build" / "compare-trees" / "out"
    scratch.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, dict[str, list[float]]]] = {}
    for name in args.only or RUNS:
        times: dict[str, list[float]] = {"base": [], "new": []}
        cpu: dict[str, list[float]] = {"base": [], "new": []}
        # one warm-up each (JIT caches), not counted
        for side, tree in trees.items():
            run(tree, RUNS[name], scratch / f"{side}.json", args.threads)
        for _ in range(args.repeat):
            for side, tree in trees.items():
                wall, seconds = run(tree, RUNS[name], scratch / f"{side}.json", args.threads)
                times[side].append(wall)
                cpu[side].append(seconds)
        results[name] = {"wall": times, "cpu": cpu}  # type: ignore[dict-item]
        base, new = (statistics.median(times[s]) for s in ("base", "new"))
        fastest = min(times["new"]) / min(times["base"])
        cpu_ratio = statistics.median(cpu["new"]) / statistics.median(cpu["base"])
        print(
            f"{name:28s} base {base:7.2f} s  new {new:7.2f} s  new/base {new / base:5.3f} "
            f"(fastest runs {fastest:5.3f}; CPU seconds, medians {cpu_ratio:5.3f})"
        )
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(
        json.dumps({"base": args.base or args.base_tree, "runs": results}, indent=1)
    )


if __name__ == "__main__":
    main()
