r"""Background meshes: simplicial meshes of axis-aligned boxes, mesh size and checks.

The unfitted space-time method works on a fixed, shape-regular, simplicial background
mesh :math:`\mathcal{T}_h` of a box :math:`\tilde\Omega \subset \mathbb{R}^d`,
:math:`d = 2, 3`, with an affine (P1) geometry. The isoparametric mapping
:math:`\Theta_h` is built on top of it later.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

from mpi4py import MPI

import dolfinx
import dolfinx.cpp.mesh
import dolfinx.mesh
import numpy as np
import numpy.typing as npt

# check_simplex_affine lives in the core (dolfinx_st.geometry.space); importable from here
from dolfinx_st.geometry.space import check_simplex_affine

__all__ = ["check_box", "check_simplex_affine", "create_box_mesh", "mesh_size"]

# Fixed gmsh seed so that the unstructured meshes are reproducible.
_GMSH_RANDOM_SEED = 1


def check_box(
    lower: Sequence[float] | npt.ArrayLike, upper: Sequence[float] | npt.ArrayLike
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""The corners of a box :math:`[lower, upper] \subset \mathbb{R}^d`, checked.

    Args:
        lower: Lower corner, :math:`d = 2` or 3 numbers.
        upper: Upper corner, :math:`d` numbers, ``upper > lower`` componentwise.

    Returns:
        ``(lower, upper)`` as float64 arrays of shape ``(d,)``.

    Raises:
        TypeError: The corners are not numbers.
        ValueError: Not flat and of equal length 2 or 3, not finite, or ``upper <= lower``
            in some direction.
    """
    try:
        lo = np.asarray(lower, dtype=np.float64)
        up = np.asarray(upper, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"lower and upper must be sequences of numbers; got lower={lower!r}, upper={upper!r}."
        ) from err
    if lo.ndim != 1 or up.ndim != 1 or lo.shape != up.shape:
        raise ValueError(
            f"lower and upper must be flat sequences of equal length (the dimension); got "
            f"shapes {lo.shape} and {up.shape}. Pass e.g. lower=(-1, -1), upper=(1, 1)."
        )
    d = lo.shape[0]
    if d not in (2, 3):
        raise ValueError(
            f"create_box_mesh supports dimension 2 or 3; got len(lower) = {d}. "
            "Pass 2 coordinates per corner (rectangle) or 3 (box)."
        )
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(up))):
        raise ValueError(f"box corners must be finite; got lower={lo}, upper={up}.")
    if not np.all(up > lo):
        bad = [j for j in range(d) if not up[j] > lo[j]]
        raise ValueError(
            f"the box needs upper > lower in every direction; got lower={lo.tolist()}, "
            f"upper={up.tolist()} (fails in direction(s) {bad}). Swap or fix the corners."
        )
    return lo, up


def _check_mesh_size(h: float) -> float:
    """``float(h)`` of a finite positive mesh size (see :func:`create_box_mesh`)."""
    if isinstance(h, bool) or not isinstance(h, (int, float, np.integer, np.floating)):
        raise TypeError(f"h must be a real number (the mesh size); got {type(h).__name__}.")
    hf = float(h)
    if not (math.isfinite(hf) and hf > 0.0):
        raise ValueError(f"h must be a finite positive mesh size; got h = {h}.")
    return hf


def _gmsh_box_model(lo: npt.NDArray[np.float64], up: npt.NDArray[np.float64], h: float) -> None:
    """Build and mesh the box in the current gmsh model (rank 0 only)."""
    import gmsh

    d = lo.shape[0]
    gmsh.option.setNumber("General.Terminal", 0)
    gmsh.option.setNumber("General.NumThreads", 1)
    gmsh.option.setNumber("Mesh.RandomSeed", _GMSH_RANDOM_SEED)
    gmsh.option.setNumber("Mesh.MeshSizeMin", h)
    gmsh.option.setNumber("Mesh.MeshSizeMax", h)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.ElementOrder", 1)
    gmsh.option.setNumber("Mesh.Algorithm", 6)  # Frontal-Delaunay (2D and 3D surfaces)
    gmsh.option.setNumber("Mesh.Algorithm3D", 1)  # Delaunay (the default)
    # Netgen's optimiser after gmsh's own (3D only): it removes the slivers of the Delaunay
    # mesh (min inradius / h 0.048 -> 0.080 at h = 0.25 on the sphere3d box). On a sliver
    # in the FE blending's neighbour layer the zero-extended D has gradients ~ |D| / inradius,
    # and its polynomial extension folds over the cut neighbour: the ghost penalty's
    # pull-back has no inverse there (sphere3d k = 2: 2975 / 2878 / 14 733 such points at
    # levels 0 / 1 / 2 without, 2518 / 153 / 43 with it, 2518 / 6 / 0 with it and the
    # curvature-matched layer extension of geometry/extension.py).
    gmsh.option.setNumber("Mesh.OptimizeNetgen", 1)
    ext = up - lo
    if d == 2:
        tag = gmsh.model.occ.addRectangle(lo[0], lo[1], 0.0, ext[0], ext[1])
    else:
        tag = gmsh.model.occ.addBox(lo[0], lo[1], lo[2], ext[0], ext[1], ext[2])
    gmsh.model.occ.synchronize()
    gmsh.model.addPhysicalGroup(d, [tag], 1, name="domain")
    gmsh.model.mesh.generate(d)


def _create_unstructured(
    comm: MPI.Comm,
    lo: npt.NDArray[np.float64],
    up: npt.NDArray[np.float64],
    h: float,
    ghost_mode: dolfinx.mesh.GhostMode,
) -> dolfinx.mesh.Mesh:
    """Mesh the box with gmsh on rank 0 and distribute it with the given ghost mode."""
    try:
        import gmsh
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(
            "create_box_mesh(kind='unstructured') needs gmsh: `pip install gmsh`, "
            "or use kind='structured'."
        ) from err
    import dolfinx.io.gmsh

    d = lo.shape[0]
    root = 0
    error = ""
    started_gmsh = False
    if comm.rank == root:
        try:
            started_gmsh = not gmsh.isInitialized()
            if started_gmsh:
                gmsh.initialize(readConfigFiles=False, interruptible=False)
            gmsh.model.add("dolfinx_st_box")
            _gmsh_box_model(lo, up, h)
        except Exception as err:  # reported on every rank below
            error = f"gmsh failed to mesh the box: {type(err).__name__}: {err}"
    # Agree on failure before entering the collective model_to_mesh, so no rank hangs.
    error = comm.bcast(error, root=root)
    try:
        if error:
            raise RuntimeError(error)
        partitioner = dolfinx.mesh.create_cell_partitioner(ghost_mode, 2)
        mesh_data = dolfinx.io.gmsh.model_to_mesh(
            gmsh.model if comm.rank == root else None,
            comm,
            root,
            gdim=d,
            partitioner=partitioner,
        )
    finally:
        if comm.rank == root and gmsh.isInitialized():
            if started_gmsh:
                gmsh.finalize()
            else:
                gmsh.model.remove()
    return mesh_data.mesh


def create_box_mesh(
    comm: MPI.Comm,
    lower: Sequence[float] | npt.ArrayLike,
    upper: Sequence[float] | npt.ArrayLike,
    h: float,
    *,
    kind: Literal["unstructured", "structured"] = "unstructured",
    ghost_mode: dolfinx.mesh.GhostMode = dolfinx.mesh.GhostMode.shared_facet,
) -> dolfinx.mesh.Mesh:
    r"""Create a simplicial, affine (P1) mesh of the box :math:`[lower, upper]`.

    The dimension is ``d = len(lower)``: triangles for ``d = 2``, tetrahedra for
    ``d = 3``. This is the background mesh :math:`\mathcal{T}_h` of
    :math:`\tilde\Omega` in the paper.

    - ``kind="unstructured"``: gmsh (OpenCASCADE rectangle / box) on rank 0 with
      ``Mesh.MeshSizeMin = Mesh.MeshSizeMax = h`` and no other size sources, fixed
      random seed and one thread (reproducible), Frontal-Delaunay in 2D and Delaunay in
      3D with Netgen's optimiser (no slivers); then distributed over ``comm``. Edges are
      close to ``h``; the longest edge is typically 1.2-1.5 ``h``.
    - ``kind="structured"``: :func:`dolfinx.mesh.create_rectangle` (diagonal
      ``right``) or :func:`dolfinx.mesh.create_box` with
      ``n_j = ceil((upper_j - lower_j) / h)`` cells per direction. The legs of each
      simplex are at most ``h``; the longest edge is the diagonal, up to
      :math:`\sqrt{d}\,h`.

    Args:
        comm: MPI communicator (collective).
        lower: Lower corner, ``d`` coordinates.
        upper: Upper corner, ``d`` coordinates, ``upper > lower`` componentwise.
        h: Target mesh size (finite, positive).
        kind: ``"unstructured"`` (gmsh) or ``"structured"`` (dolfinx built-in).
        ghost_mode: Ghost mode of the distributed mesh. The default
            ``GhostMode.shared_facet`` is what the ghost-penalty facet forms need.

    Returns:
        The mesh, with ``gdim = tdim = d`` and a degree-1 coordinate element.

    Raises:
        ValueError: If ``h`` is not finite and positive, the corners do not have equal
            length 2 or 3, are not finite, or ``upper <= lower`` in some direction, or
            ``kind`` is unknown.
        TypeError: If ``h`` is not a real number or the corners are not numbers.
        RuntimeError: If gmsh fails (raised on every rank).

    Note:
        If gmsh is already initialised by the caller, a separate model is used and
        removed afterwards, but the mesh options above stay set in that gmsh session.
    """
    lo, up = check_box(lower, upper)
    hf = _check_mesh_size(h)
    if not isinstance(ghost_mode, dolfinx.mesh.GhostMode):
        raise TypeError(
            f"ghost_mode must be a dolfinx.mesh.GhostMode; got {type(ghost_mode).__name__}."
        )
    d = lo.shape[0]
    if kind == "unstructured":
        return _create_unstructured(comm, lo, up, hf, ghost_mode)
    if kind == "structured":
        ratio = (up - lo) / hf
        # ceil(L_j / h), tolerant to round-off in L_j / h (e.g. 3.7 / 0.925 = 4.000...01).
        n = [max(1, math.ceil(r * (1.0 - 1e-12))) for r in ratio]
        if d == 2:
            return dolfinx.mesh.create_rectangle(
                comm,
                [lo, up],
                n,
                cell_type=dolfinx.mesh.CellType.triangle,
                ghost_mode=ghost_mode,
                diagonal=dolfinx.mesh.DiagonalType.right,
            )
        return dolfinx.mesh.create_box(
            comm,
            [lo, up],
            n,
            cell_type=dolfinx.mesh.CellType.tetrahedron,
            ghost_mode=ghost_mode,
        )
    raise ValueError(f"kind must be 'unstructured' or 'structured'; got {kind!r}.")


def mesh_size(mesh: dolfinx.mesh.Mesh) -> float:
    r"""Global mesh size :math:`h`: the longest cell edge over all cells and ranks.

    For each owned cell the lengths of all vertex-to-vertex segments are computed (the
    diameter of a simplex is its longest edge); the maximum is reduced over
    ``mesh.comm`` with ``MPI.MAX``. Vectorised; collective.

    Args:
        mesh: A mesh (any cell type; for non-simplices this is the largest vertex
            distance, i.e. the cell diameter of convex cells).

    Returns:
        The maximum cell diameter, the same value on every rank (0.0 for an empty mesh).
    """
    tdim = mesh.topology.dim
    num_owned = mesh.topology.index_map(tdim).size_local
    num_vertices = dolfinx.cpp.mesh.cell_num_vertices(mesh.topology.cell_type)
    # Vertices come first in the geometry dofmap of any Lagrange coordinate element.
    dofs = mesh.geometry.dofmaps[0][:num_owned, :num_vertices]
    xc = mesh.geometry.x[dofs]  # (num_owned, num_vertices, 3)
    local = 0.0
    if num_owned > 0:
        i, j = np.triu_indices(num_vertices, k=1)
        lengths = np.linalg.norm(xc[:, i, :] - xc[:, j, :], axis=2)
        local = float(lengths.max())
    return float(mesh.comm.allreduce(local, op=MPI.MAX))
