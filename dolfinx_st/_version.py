"""The one source of the package version and the check of the dolfinx stack.

``pyproject.toml`` reads :data:`__version__` from here (``[tool.setuptools.dynamic]``);
``dolfinx_st.__version__`` re-exports it. This module imports nothing heavy, so setuptools
and the import check can use it before dolfinx is known to work.
"""

from __future__ import annotations

import importlib
import os
import shutil
import sys
import sysconfig
from collections.abc import Callable, Mapping
from pathlib import Path
from types import ModuleType

__all__ = [
    "DOLFINX_VERSION_RANGE",
    "INSTALL_HINT",
    "__version__",
    "check_environment",
    "check_jit_toolchain",
]

__version__ = "0.1.0"

DOLFINX_VERSION_RANGE = ((0, 11), (0, 12))
"""dolfinx versions supported: ``>= 0.11, < 0.12``."""

INSTALL_HINT = (
    "dolfinx_st needs dolfinx >= 0.11, < 0.12 with petsc4py and mpi4py. Install them with\n"
    "  pip install dolfinx-solver-real        (binary wheel, Linux x86_64; or: pip install "
    "'dolfinx_st[wheel]')\n"
    "or with conda-forge:\n"
    "  conda install -c conda-forge fenics-dolfinx=0.11 petsc4py mpi4py\n"
    "or use the official Docker image ghcr.io/fenics/dolfinx/dolfinx:v0.11.0 (see docker/)."
)
"""The install commands named by the ImportError of :func:`check_environment`."""


def _release(version: str) -> tuple[int, int]:
    """``(major, minor)`` of a version string such as ``"0.11.0.post0"`` or ``"0.11.1.dev0"``."""
    parts = version.split(".")
    try:
        return int(parts[0]), int("".join(ch for ch in parts[1] if ch.isdigit()) or -1)
    except (IndexError, ValueError):
        return (-1, -1)


def check_environment(
    import_module: Callable[[str], ModuleType] = importlib.import_module,
) -> str:
    """Check that mpi4py, petsc4py and a dolfinx in the supported range can be imported.

    mpi4py is imported first: it loads libmpi for the wheel stack, which dolfinx needs.

    Args:
        import_module: The importer (a parameter for testing).

    Returns:
        The dolfinx version string.

    Raises:
        ImportError: A module is missing or dolfinx is outside ``>= 0.11, < 0.12``; the
            message names the install commands (:data:`INSTALL_HINT`).
    """
    for name in ("mpi4py.MPI", "petsc4py", "dolfinx"):
        try:
            module = import_module(name)
        except ImportError as error:
            raise ImportError(
                f"dolfinx_st cannot import {name.split('.')[0]} ({error}).\n{INSTALL_HINT}"
            ) from error
    version = str(getattr(module, "__version__", "unknown"))
    low, high = DOLFINX_VERSION_RANGE
    if not low <= _release(version) < high:
        raise ImportError(f"dolfinx_st found dolfinx {version}.\n{INSTALL_HINT}")
    return version


def check_jit_toolchain(
    which: Callable[[str], str | None] = shutil.which,
    environ: Mapping[str, str] = os.environ,
    config: Mapping[str, str | None] | None = None,
) -> None:
    """Check that the ffcx JIT of dolfinx can compile: a C compiler and the Python headers.

    dolfinx compiles the C code of every form through cffi and setuptools, with the compiler
    ``$CC`` (else ``sysconfig``'s ``CC``, e.g. ``x86_64-linux-gnu-gcc`` on Debian) and the
    headers ``Python.h`` and ``pyconfig.h`` of the running Python. Without them the first form
    fails deep in cffi; this check names the package to install instead. It only looks for
    the files (no compilation) and is skipped with ``DOLFINX_ST_SKIP_TOOLCHAIN_CHECK=1``.

    Args:
        which: Finds an executable on ``PATH`` (a parameter for testing).
        environ: The environment (a parameter for testing).
        config: ``CC``, ``include`` and ``platinclude`` (a parameter for testing; default:
            :mod:`sysconfig` of the running Python).

    Raises:
        ImportError: No compiler or no headers; the one-line message names the Debian/Ubuntu
            and Fedora package.
    """
    if environ.get("DOLFINX_ST_SKIP_TOOLCHAIN_CHECK") == "1":
        return
    if config is None:
        paths = sysconfig.get_paths()
        config = {
            "CC": sysconfig.get_config_var("CC"),
            "include": paths["include"],
            "platinclude": paths["platinclude"],
        }
    command = (environ.get("CC") or config.get("CC") or "cc").split()
    compiler = command[0] if command else "cc"
    if which(compiler) is None:
        raise ImportError(
            f"dolfinx_st: no C compiler '{compiler}' on PATH, and the ffcx JIT of dolfinx "
            "compiles C: install gcc (Debian/Ubuntu: apt-get install gcc; Fedora: dnf install "
            "gcc) or set CC"
        )
    version = f"{sys.version_info[0]}.{sys.version_info[1]}"
    for header, key in (("Python.h", "include"), ("pyconfig.h", "platinclude")):
        folders = {config.get(key), config.get("include")} - {None}
        if not any((Path(str(folder)) / header).is_file() for folder in folders):
            raise ImportError(
                f"dolfinx_st: no {header} in {sorted(map(str, folders))}, and the ffcx JIT of "
                "dolfinx compiles against the Python headers: install them (Debian/Ubuntu: "
                f"apt-get install python3-dev or python{version}-dev; Fedora: dnf install "
                "python3-devel)"
            )
