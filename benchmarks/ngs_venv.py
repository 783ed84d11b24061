"""The ngsxfem interpreter of the side-by-side benchmarks, made where it is missing.

ngsxfem (``xfem``, ``ngsolve``) has Python 3.11 wheels and needs no dolfinx, so it lives in a
venv of its own: :func:`ensure_ngs_python` returns the interpreter at the given path and, if
there is none, makes the venv with a Python 3.11 found on PATH or under pyenv and installs
``xfem ngsolve`` into it (network needed once, a few minutes).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_NGS_PYTHON = str(ROOT / "build" / "ngs-venv" / "bin" / "python")
"""Where the benchmarks make (and find) the ngsxfem venv unless told otherwise."""
DEFAULT_MESH_DIR = str(ROOT / "build" / "ngs-meshes")
"""Where ngsxfem's circle_updown meshes are exported for our side to load."""


def _python311() -> str:
    found = shutil.which("python3.11")
    if found:
        return found
    pyenv = shutil.which("pyenv")
    if pyenv:
        root = subprocess.run([pyenv, "root"], capture_output=True, text=True).stdout.strip()
        candidates = sorted(Path(root, "versions").glob("3.11.*/bin/python3"))
        if candidates:
            return str(candidates[-1])
    raise SystemExit("no Python 3.11 found for the ngsxfem venv: install one or pass --ngs-python")


def ensure_ngs_python(python: str) -> str:
    """``python`` if it runs ``import xfem``; else the venv around it, made and filled."""
    exe = Path(python)
    if (
        exe.exists()
        and subprocess.run([python, "-c", "import xfem"], capture_output=True).returncode == 0
    ):
        return python
    venv = exe.parent.parent
    print(f"[ngs] making the ngsxfem venv {venv} (python3.11 -m venv; pip install xfem ngsolve)")
    subprocess.run([_python311(), "-m", "venv", str(venv)], check=True)
    subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "xfem", "ngsolve"], check=True)
    return str(venv / "bin" / "python")


def ensure_meshes(
    case: str, mesh_dir: str | Path, levels, ngs_python: str = DEFAULT_NGS_PYTHON, comm=None
) -> Path:
    """``mesh_dir`` with ngsxfem's ``{case}_level{i}.npz`` for every level, exported if missing.

    ``case`` is ``circle_updown`` or ``kite``. A missing file is made by ``ngs_mesh.py`` in
    the ngsxfem interpreter (:func:`ensure_ngs_python`: the venv is made on first use), the
    mesh alone, no solve; files already there are kept. Under MPI pass ``comm``: rank 0
    makes them, the others wait (collective).
    """
    directory = Path(mesh_dir)
    missing = [int(i) for i in levels if not (directory / f"{case}_level{int(i)}.npz").exists()]
    if comm is not None and comm.size > 1:
        failed = None
        if comm.rank == 0:
            try:
                ensure_meshes(case, directory, missing, ngs_python)
            except (OSError, subprocess.CalledProcessError, SystemExit) as error:
                failed = f"{type(error).__name__}: {error}"
        failed = comm.bcast(failed, root=0)
        if failed is not None:
            raise SystemExit(f"making the ngsxfem meshes failed on rank 0: {failed}")
        return directory
    if missing:
        python = ensure_ngs_python(ngs_python)
        script = Path(__file__).resolve().parent / "ngs_mesh.py"
        subprocess.run(
            [python, str(script), case, str(directory), *map(str, missing)],
            check=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
    return directory
