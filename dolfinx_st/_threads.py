"""One thread per MPI rank by default: BLAS, OpenMP and numba pools under ``mpiexec``.

Several ranks on one node each start a BLAS (OpenBLAS), OpenMP and numba pool of as many
threads as the node has cores, so ``mpiexec -n 2`` on 2 cores runs 4 or more busy threads.
On this project's 2-core machines that made 2-rank runs slower than serial ones (issue 22:
the ghost-penalty stage took about 2.5 times as long as with ``OMP_NUM_THREADS=1``).

:func:`limit_threads_under_mpi` is called by ``import dolfinx_st`` before anything loads a
BLAS. When the process was started by an MPI launcher with more than one rank and the user
has set none of :data:`THREAD_VARIABLES`, it sets them all to ``"1"`` and asks every OpenBLAS
and OpenMP runtime that is already loaded (numpy, basix and PETSc each bring an OpenBLAS,
PETSc's libraries libgomp) for one thread: a script may import numpy first. A user who
sets any of them has taken control, and nothing is changed:
an explicit setting wins.
:func:`thread_pools` reports what a rank runs with; the studies' JSON records it.
"""

from __future__ import annotations

import ctypes
import os
import sys
from typing import Any

__all__ = ["THREAD_VARIABLES", "launched_ranks", "limit_threads_under_mpi", "thread_pools"]

THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "NUMBA_NUM_THREADS",
)
"""The environment variables that size the thread pools of BLAS, OpenMP and numba."""

# set by the launchers: MPICH / Intel MPI (hydra, PMI), Open MPI, PMIx, Slurm's srun
_SIZE_VARIABLES = ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "PMIX_SIZE", "SLURM_NTASKS")

_BLAS_SYMBOLS = (
    ("openblas_get_num_threads", "openblas_set_num_threads"),
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
)

# what limit_threads_under_mpi did in this process (thread_pools reports it)
_DONE: dict[str, Any] = {"ranks": 1, "set": [], "user": []}


def launched_ranks(environ: dict[str, str] | os._Environ[str] | None = None) -> int:
    """The number of ranks the MPI launcher started (1 outside a launcher).

    Read from the launcher's environment (``PMI_SIZE``, ``OMPI_COMM_WORLD_SIZE``,
    ``PMIX_SIZE``, ``SLURM_NTASKS``), so it is known before MPI or any BLAS is loaded.
    """
    env = os.environ if environ is None else environ
    for name in _SIZE_VARIABLES:
        value = env.get(name, "")
        if value.strip().isdigit():
            return max(int(value), 1)
    return 1


_OPENMP_SYMBOLS = (("omp_get_max_threads", "omp_set_num_threads"),)
_OPENMP_NAMES = ("libgomp", "libomp", "libiomp")


def _loaded_openblas() -> list[tuple[str, Any, Any]]:
    """``(path, get, set)`` of every OpenBLAS mapped into this process (Linux)."""
    return _loaded_pools(("openblas",), _BLAS_SYMBOLS)


def _loaded_openmp() -> list[tuple[str, Any, Any]]:
    """``(path, omp_get_max_threads, omp_set_num_threads)`` of every OpenMP runtime loaded."""
    return _loaded_pools(_OPENMP_NAMES, _OPENMP_SYMBOLS)


def _loaded_pools(
    names: tuple[str, ...], symbols: tuple[tuple[str, str], ...]
) -> list[tuple[str, Any, Any]]:
    """``(path, get, set)`` of the mapped libraries whose file name has one of ``names``."""
    try:
        with open("/proc/self/maps") as maps:
            paths = {
                line.split()[-1]
                for line in maps
                if any(n in os.path.basename(line.split()[-1]).lower() for n in names)
            }
    except OSError:
        return []
    found = []
    for path in sorted(p for p in paths if ".so" in p and os.path.isfile(p)):
        try:
            lib = ctypes.CDLL(path, mode=getattr(os, "RTLD_NOLOAD", 0) | os.RTLD_LOCAL)
        except OSError:
            continue
        for get_name, set_name in symbols:
            getter = getattr(lib, get_name, None)
            setter = getattr(lib, set_name, None)
            if getter is not None and setter is not None:
                getter.restype = ctypes.c_int
                setter.argtypes = [ctypes.c_int]
                found.append((path, getter, setter))
                break
    return found


def limit_threads_under_mpi(environ: dict[str, str] | os._Environ[str] | None = None) -> list[str]:
    """Limit BLAS, OpenMP and numba to one thread per rank when several ranks run.

    With more than one launched rank (:func:`launched_ranks`) and none of
    :data:`THREAD_VARIABLES` set, each of them gets ``"1"`` and every loaded OpenBLAS and
    OpenMP runtime is asked for one thread. Serial runs, and runs where the user set any
    of them, are left alone.

    Args:
        environ: The environment to read and change (default ``os.environ``).

    Returns:
        The variables it set (empty when serial or when the user set one).
    """
    env = os.environ if environ is None else environ
    ranks = launched_ranks(env)
    user = [name for name in THREAD_VARIABLES if env.get(name)]
    changed = [] if ranks <= 1 or user else list(THREAD_VARIABLES)
    for name in changed:
        env[name] = "1"
    if environ is None:  # this process: record it, and limit the BLAS already loaded
        _DONE.update(ranks=ranks, set=changed, user=user)
        if changed:  # the pools of libraries loaded before this call read no variable now
            for _, _, setter in _loaded_openblas() + _loaded_openmp():
                setter(1)
    return changed


def thread_pools() -> dict[str, Any]:
    """The thread pools of this rank, for a study's JSON.

    Returns:
        ``{"launched_ranks", "set_by_dolfinx_st", "set_by_user", "variables", "openblas",
        "openmp", "numba"}``: the variables this module set and those the user had set, the
        current value of each of :data:`THREAD_VARIABLES` (None: unset), the threads of
        each loaded OpenBLAS and the ``omp_get_max_threads()`` of each loaded OpenMP
        runtime (keyed by file name), and the size of numba's pool
        (``numba.config.NUMBA_NUM_THREADS``; None before numba is imported).
    """
    numba = sys.modules.get("numba")
    numba_threads = getattr(getattr(numba, "config", None), "NUMBA_NUM_THREADS", None)
    return {
        "launched_ranks": _DONE["ranks"],
        "set_by_dolfinx_st": list(_DONE["set"]),
        "set_by_user": list(_DONE["user"]),
        "variables": {name: os.environ.get(name) for name in THREAD_VARIABLES},
        "openblas": {os.path.basename(p): int(get()) for p, get, _ in _loaded_openblas()},
        "openmp": {os.path.basename(p): int(get()) for p, get, _ in _loaded_openmp()},
        "numba": None if numba_threads is None else int(numba_threads),
    }
