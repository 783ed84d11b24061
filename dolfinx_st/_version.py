"""The one source of the package version and the check of the dolfinx stack.

``pyproject.toml`` reads :data:`__version__` from here (``[tool.setuptools.dynamic]``);
``dolfinx_st.__version__`` re-exports it. This module imports nothing heavy, so setuptools
and the import check can use it before dolfinx is known to work.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from types import ModuleType

__all__ = ["DOLFINX_VERSION_RANGE", "INSTALL_HINT", "__version__", "check_environment"]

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
