"""A netgen mesh to ``.npz`` for our side of the ngsxfem comparisons (runs in the ngsxfem venv).

``benchmarks/dg_circle_updown.py`` and ``benchmarks/dg_kite.py`` load the files with
``load_mesh``, so that both codes solve on the same triangles.
"""

from typing import Any

import numpy as np


def export_mesh(mesh: Any, path: str, box: tuple, **extra: Any) -> None:
    """Vertices and triangles of an NGSolve ``mesh`` (netgen numbering, 0-based) to ``path``.

    ``box`` (lower and upper corner) and ``extra`` (e.g. ``maxh``) are stored beside them.
    """
    from ngsolve import VOL

    vertices = np.array([v.point for v in mesh.vertices], dtype=np.float64)
    triangles = np.array([[v.nr for v in el.vertices] for el in mesh.Elements(VOL)], dtype=np.int64)
    np.savez(path, vertices=vertices, triangles=triangles, box=np.array(box), **extra)
