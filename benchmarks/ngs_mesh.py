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


def main() -> None:
    """``python ngs_mesh.py CASE DIR LEVEL ...``: export the demo meshes of these levels.

    CASE is ``circle_updown`` (``ngsxfem_dg.py``'s mesh) or ``kite``
    (``ngsxfem_dg_kite.py``'s); the files are ``DIR/{CASE}_level{i}.npz``, as the ngsxfem
    runs' ``--export-mesh DIR`` writes them. No solve: the mesh only.
    """
    import os
    import sys

    case, directory, *levels = sys.argv[1:]
    if case == "circle_updown":
        from ngsxfem_dg import BOX, MAXH, build_mesh

        extra = {"maxh": MAXH}
    elif case == "kite":
        from ngsxfem_dg_kite import BOX, build_mesh  # type: ignore[no-redef]

        extra = {}
    else:
        raise SystemExit(f"unknown case {case!r}: circle_updown or kite")
    os.makedirs(directory, exist_ok=True)
    for level in map(int, levels):
        path = os.path.join(directory, f"{case}_level{level}.npz")
        export_mesh(build_mesh(level), path, BOX, **extra)
        print(f"[ngs] {path}")


if __name__ == "__main__":
    main()
