"""Studies stream their levels, resume from their JSON, and fail on every rank together.

The geometry study is the paper's figure ``fig:geom_approx_conv`` (max_t dist*), the
projection study its table ``num_res2``; here on the kite at k = 1, levels 0-1.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import dolfinx_st.app.studies as studies
from dolfinx_st.app import cli
from dolfinx_st.app.cases import load_case
from dolfinx_st.app.levels import StudyError, collective
from dolfinx_st.app.studies import geometry_study, projection_study

ROOT = Path(__file__).resolve().parents[2]
MPIEXEC = Path(sys.executable).parent / "mpiexec"
EXACT = ("geometry_error", "mapping_error", "spacetime_volume", "final_area")


def test_levels_are_streamed_and_equal_the_whole_study(comm) -> None:
    """on_level sees each level as it finishes, with the EOCs of the levels so far; the
    streamed rows are the rows of the returned study."""
    case = load_case("kite")
    seen = []
    info = geometry_study(
        case, 1, [0, 1], comm=comm, on_level=lambda i, r: seen.append((len(i["levels"]), r))
    )
    assert [(n, r["level"]) for n, r in seen] == [(1, 0), (2, 1)]
    assert seen[0][1]["eoc"] is None and seen[1][1]["eoc"] == info["levels"][1]["eoc"]
    assert [r for _, r in seen] == info["levels"]


def test_resume_skips_done_levels_and_gives_the_same_numbers(comm) -> None:
    case = load_case("kite")
    whole = geometry_study(case, 1, [0, 1], comm=comm)
    first = geometry_study(case, 1, [0], comm=comm)
    computed = []
    resumed = geometry_study(
        case, 1, [0, 1], comm=comm, previous=first, on_level=lambda i, r: computed.append(r)
    )
    assert [r["level"] for r in computed] == [1]  # level 0 taken from `previous`
    assert resumed["levels"][0] == first["levels"][0]
    for key in EXACT:  # deterministic: the same numbers as one study over both levels
        assert [r[key] for r in resumed["levels"]] == [r[key] for r in whole["levels"]]
    assert resumed["levels"][1]["eoc"] == whole["levels"][1]["eoc"]
    with pytest.raises(ValueError, match=r"cannot resume.*k: 1 there, 2 now"):
        geometry_study(case, 2, [0, 1], comm=comm, previous=first)


def test_collective_raises_on_every_rank(comm) -> None:
    """An exception on the last rank only: that rank re-raises it, the others raise
    StudyError naming the rank and the message; without an error the value comes back."""
    assert collective(comm, lambda: comm.rank + 1, "sum") == comm.rank + 1
    last = comm.size - 1

    def work() -> int:
        if comm.rank == last:
            raise ZeroDivisionError("only on the last rank")
        return 1

    expected = ZeroDivisionError if comm.rank == last else StudyError
    with pytest.raises(expected, match="only on the last rank") as info:
        collective(comm, work, "the test")
    if comm.rank != last:
        assert f"the test failed on rank(s) {last}" in str(info.value)


@pytest.mark.skip_in_parallel
def test_cli_writes_each_level_and_resumes(tmp_path, monkeypatch, capsys) -> None:
    """A study that dies at level 1 keeps level 0 in its JSON; --resume then computes only
    level 1, and the file equals that of an uninterrupted run (but the timings)."""
    path = tmp_path / "geo.json"
    args = ["geometry", "--case", "kite", "--k", "1", "--levels", "0", "1", "--json", str(path)]
    original = studies._geometry_level

    def dies_at_level_1(case, degree, level, *rest):
        if level == 1:
            raise KeyboardInterrupt("killed at level 1")
        return original(case, degree, level, *rest)

    monkeypatch.setattr(studies, "_geometry_level", dies_at_level_1)
    with pytest.raises(KeyboardInterrupt):
        cli.main(args)
    kept = json.loads(path.read_text())
    assert [r["level"] for r in kept["levels"]] == [0]
    out = capsys.readouterr().out
    assert "dist*" in out and out.strip().splitlines()[-1].split()[0] == "0"  # row printed

    calls = []

    def counted(case, degree, level, *rest):
        calls.append(level)
        return original(case, degree, level, *rest)

    monkeypatch.setattr(studies, "_geometry_level", counted)
    assert cli.main([*args, "--resume"]) == 0
    assert calls == [1]
    resumed = json.loads(path.read_text())
    assert resumed["levels"][0] == kept["levels"][0]
    whole_path = tmp_path / "whole.json"
    cli.main([*args[:-1], str(whole_path)])
    whole = json.loads(whole_path.read_text())
    for key in EXACT:
        assert [r[key] for r in resumed["levels"]] == [r[key] for r in whole["levels"]]
    with pytest.raises(SystemExit, match="--resume needs --json"):
        cli.main([*args[:-2], "--resume"])


@pytest.mark.skip_in_parallel
def test_cli_error_on_one_rank_ends_every_rank(tmp_path) -> None:
    """phi raises on rank 1 only (inside the mapping update, while rank 0 goes on into
    collective calls): the job ends within the timeout, nonzero, with the message."""
    case = tmp_path / "failing_case.py"
    case.write_text(
        textwrap.dedent(
            """
            import numpy as np
            from mpi4py import MPI
            GDIM = 2
            BOX = ((-1.0, -1.0), (1.0, 1.0))
            T_END = 0.5
            H0 = 0.5
            DT0 = 0.25

            def phi(x, t):
                if MPI.COMM_WORLD.rank == 1:
                    raise RuntimeError("phi fails on rank one only")
                return np.sqrt(x[0] ** 2 + x[1] ** 2) - 0.5
            """
        )
    )
    cmd = [str(MPIEXEC), "-n", "2", sys.executable, "-m", "dolfinx_st.app.cli", "geometry"]
    cmd += ["--case", str(case), "--k", "1", "--levels", "0", "--quiet"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert done.returncode != 0
    assert "phi fails on rank one only" in done.stdout + done.stderr
    assert "rank 1 of 2" in done.stdout + done.stderr


def test_projection_study_streams_and_takes_degrees(comm) -> None:
    """The projection study streams like the geometry study; error_degree and
    penalty_degree are recorded and passed on: the error rule of the assembly degree
    (2k + 2) gives the default errors exactly, another penalty rule another solution."""
    case = load_case("kite")
    rows = []
    info = projection_study(case, 1, [0], comm=comm, on_level=lambda i, r: rows.append(r))
    assert rows == info["levels"] and info["error_degree"] is None
    same = projection_study(case, 1, [0], comm=comm, error_degree=4)
    assert same["error_degree"] == 4
    assert same["levels"][0]["err_Q"] == info["levels"][0]["err_Q"]
    assert same["levels"][0]["err_T"] == info["levels"][0]["err_T"]
    other = projection_study(case, 1, [0], comm=comm, penalty_degree=2, error_degree=2)
    assert other["penalty_degree"] == 2
    assert other["levels"][0]["err_Q"] != info["levels"][0]["err_Q"]


@pytest.mark.skip_in_parallel
def test_cli_solve_levelset_projection(tmp_path) -> None:
    """``dolfinx-st solve --levelset projection``: the study records it, and at k = 1 the
    unbiased P1 domain gives the smaller e_T (circle_updown level 2, measured 0.130 against
    0.196 with the interpolant, whose P1 disc is too small by O(h^2))."""
    rows = {}
    for approximation in ("interpolation", "projection"):
        path = tmp_path / f"{approximation}.json"
        args = ["solve", "--case", "circle_updown", "--k", "1", "--levels", "2"]
        args += ["--limiter", "0.5", "--quiet", "--levelset", approximation, "--json", str(path)]
        assert cli.main(args) == 0
        info = json.loads(path.read_text())
        assert info["levelset_approximation"] == approximation
        rows[approximation] = info["levels"][0]
    assert rows["projection"]["e_T"] < 0.8 * rows["interpolation"]["e_T"]


def _cli_threads(tmp_path, env_extra: dict[str, str]) -> dict:
    """Rank 0's thread pools in the JSON of a 2-rank ``dolfinx-st geometry`` job."""
    from dolfinx_st._threads import THREAD_VARIABLES

    path = tmp_path / f"threads{len(env_extra)}.json"
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}
    env.update(env_extra)
    cmd = [str(MPIEXEC), "-n", "2", sys.executable, "-m", "dolfinx_st.app.cli", "geometry"]
    cmd += ["--case", "kite", "--k", "1", "--levels", "0", "--quiet", "--json", str(path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return json.loads(path.read_text())["levels"][0]["threads"]


@pytest.mark.skip_in_parallel
@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="a pool of 2 threads needs 2 cores")
def test_cli_on_two_ranks_runs_one_thread_per_rank(tmp_path) -> None:
    """With no thread variable set, a 2-rank job limits every BLAS, OpenMP and numba pool
    to one thread per rank (each would start one thread per core, 2 here); a user's
    explicit setting wins, and the variables the user left unset stay unset."""
    from dolfinx_st._threads import THREAD_VARIABLES

    default = _cli_threads(tmp_path, {})
    assert default["launched_ranks"] == 2
    assert default["set_by_dolfinx_st"] == list(THREAD_VARIABLES)
    assert all(value == "1" for value in default["variables"].values())
    assert default["openblas"] and set(default["openblas"].values()) == {1}
    assert set(default["openmp"].values()) <= {1}  # PETSc's libgomp here, where loaded
    assert default["numba"] == 1
    user = {"OPENBLAS_NUM_THREADS": "2", "OMP_NUM_THREADS": "2", "NUMBA_NUM_THREADS": "2"}
    explicit = _cli_threads(tmp_path, user)
    assert explicit["set_by_dolfinx_st"] == []
    assert explicit["set_by_user"] == [name for name in THREAD_VARIABLES if name in user]
    assert explicit["variables"]["MKL_NUM_THREADS"] is None  # not filled in
    assert max(explicit["openblas"].values()) == 2  # numpy's OpenBLAS keeps the user's 2
    assert set(explicit["openmp"].values()) <= {2}
    assert explicit["numba"] == 2


def test_thread_limit_only_under_a_launcher_and_only_unset() -> None:
    """limit_threads_under_mpi: serial environments and user settings are left alone."""
    from dolfinx_st._threads import THREAD_VARIABLES, launched_ranks, limit_threads_under_mpi

    assert launched_ranks({}) == 1 and launched_ranks({"PMI_SIZE": "4"}) == 4
    serial: dict[str, str] = {}
    assert limit_threads_under_mpi(serial) == [] and serial == {}
    launched = {"OMPI_COMM_WORLD_SIZE": "2"}
    assert limit_threads_under_mpi(launched) == list(THREAD_VARIABLES)
    assert all(launched[name] == "1" for name in THREAD_VARIABLES)
    user = {"PMI_SIZE": "2", "OMP_NUM_THREADS": "3"}
    assert limit_threads_under_mpi(user) == [] and user == {"PMI_SIZE": "2", "OMP_NUM_THREADS": "3"}
