"""Tests for dolfinx_st.app.meshes: box meshes, mesh size and the simplex/affine check."""

from __future__ import annotations

from mpi4py import MPI

import dolfinx
import dolfinx.fem
import dolfinx.mesh
import numpy as np
import pytest
import ufl

from dolfinx_st.app.meshes import check_simplex_affine, create_box_mesh, mesh_size

BOXES = {
    2: ((-1.6, -1.6), (2.1, 1.6)),  # kite box
    3: ((-1.0, -1.0, -1.0), (1.4, 1.0, 1.0)),  # sphere3d box
}

# Bounds on mesh_size(mesh) / h. gmsh's 2D Frontal-Delaunay keeps the longest edge
# near 1.3 h. gmsh's 3D Delaunay with MeshSizeMin = MeshSizeMax = h gives edges of mean
# length ~1.2-1.3 h and a longest edge ~2.0-2.2 h. Structured meshes have legs <= h and
# diagonals <= sqrt(d) h.
SIZE_RATIO = {
    ("unstructured", 2): (0.5, 1.6),
    ("unstructured", 3): (0.5, 2.5),
    ("structured", 2): (0.5, np.sqrt(2.0) * (1 + 1e-12)),
    ("structured", 3): (0.5, np.sqrt(3.0) * (1 + 1e-12)),
}


def _measure(mesh: dolfinx.mesh.Mesh) -> float:
    one = dolfinx.fem.Constant(mesh, dolfinx.default_scalar_type(1.0))
    local = dolfinx.fem.assemble_scalar(dolfinx.fem.form(one * ufl.dx(domain=mesh)))
    return float(mesh.comm.allreduce(local, op=MPI.SUM))


@pytest.mark.parametrize("kind", ["unstructured", "structured"])
@pytest.mark.parametrize(("dim", "h"), [(2, 0.3), (3, 0.5)])
def test_box_mesh_size_and_measure(kind: str, dim: int, h: float) -> None:
    comm = MPI.COMM_WORLD
    lower, upper = BOXES[dim]
    mesh = create_box_mesh(comm, lower, upper, h, kind=kind)
    assert mesh.topology.dim == dim
    assert mesh.geometry.dim == dim
    check_simplex_affine(mesh)

    lo_ratio, hi_ratio = SIZE_RATIO[(kind, dim)]
    hmax = mesh_size(mesh)
    assert lo_ratio * h <= hmax <= hi_ratio * h

    exact = float(np.prod(np.subtract(upper, lower)))
    assert abs(_measure(mesh) - exact) <= 1e-12 * exact

    # The mesh covers exactly the box: the bounding box of all vertices equals it.
    x = mesh.geometry.x[:, :dim]
    local_min = x.min(axis=0) if x.size else np.full(dim, np.inf)
    local_max = x.max(axis=0) if x.size else np.full(dim, -np.inf)
    xmin, xmax = np.empty(dim), np.empty(dim)
    comm.Allreduce(local_min, xmin, op=MPI.MIN)
    comm.Allreduce(local_max, xmax, op=MPI.MAX)
    np.testing.assert_allclose(xmin, lower, atol=1e-14)
    np.testing.assert_allclose(xmax, upper, atol=1e-14)


def test_structured_cell_count() -> None:
    # n_j = ceil(L_j / h): 3.7 / 0.5 -> 8, 3.2 / 0.5 -> 7; two triangles per rectangle.
    mesh = create_box_mesh(MPI.COMM_WORLD, *BOXES[2], 0.5, kind="structured")
    assert mesh.topology.index_map(2).size_global == 2 * 8 * 7
    # 3D: 2.4 / 0.5 -> 5, 2 / 0.5 -> 4; six tetrahedra per hexahedron.
    mesh = create_box_mesh(MPI.COMM_WORLD, *BOXES[3], 0.5, kind="structured")
    assert mesh.topology.index_map(3).size_global == 6 * 5 * 4 * 4


def test_unstructured_is_deterministic() -> None:
    comm = MPI.COMM_WORLD
    m1 = create_box_mesh(comm, *BOXES[2], 0.45)
    m2 = create_box_mesh(comm, *BOXES[2], 0.45)
    n1 = m1.topology.index_map(2).size_global
    assert n1 == m2.topology.index_map(2).size_global
    assert mesh_size(m1) == mesh_size(m2)


def test_ghost_mode_shared_facet() -> None:
    # With shared_facet ghosting every interior facet on a process boundary has both
    # cells present locally; in serial there are no ghosts at all.
    comm = MPI.COMM_WORLD
    mesh = create_box_mesh(comm, *BOXES[2], 0.45)
    num_ghosts = mesh.topology.index_map(2).num_ghosts
    total = comm.allreduce(num_ghosts, op=MPI.SUM)
    assert (total > 0) == (comm.size > 1)
    mesh_none = create_box_mesh(comm, *BOXES[2], 0.45, ghost_mode=dolfinx.mesh.GhostMode.none)
    assert comm.allreduce(mesh_none.topology.index_map(2).num_ghosts, op=MPI.SUM) == 0


@pytest.mark.parametrize("h", [0.0, -0.1, np.inf, np.nan])
def test_bad_h(h: float) -> None:
    with pytest.raises(ValueError, match="h must be a finite positive"):
        create_box_mesh(MPI.COMM_WORLD, (0.0, 0.0), (1.0, 1.0), h)


@pytest.mark.parametrize(
    ("lower", "upper", "match"),
    [
        ((0.0, 1.0), (1.0, 1.0), "upper > lower"),
        ((0.0, 0.0, 2.0), (1.0, 1.0, 1.0), "upper > lower"),
        ((0.0,), (1.0,), "dimension 2 or 3"),
        ((0.0, 0.0, 0.0, 0.0), (1.0, 1.0, 1.0, 1.0), "dimension 2 or 3"),
        ((0.0, 0.0), (1.0, 1.0, 1.0), "equal length"),
        ((0.0, -np.inf), (1.0, 1.0), "finite"),
    ],
)
def test_bad_box(lower: tuple, upper: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        create_box_mesh(MPI.COMM_WORLD, lower, upper, 0.5)


def test_bad_kind() -> None:
    with pytest.raises(ValueError, match="kind"):
        create_box_mesh(MPI.COMM_WORLD, (0.0, 0.0), (1.0, 1.0), 0.5, kind="hex")  # type: ignore[arg-type]


def test_mesh_size_unit_square() -> None:
    # Right-diagonal unit square with n x n cells: longest edge = sqrt(2) / n.
    mesh = dolfinx.mesh.create_unit_square(MPI.COMM_WORLD, 4, 4)
    assert abs(mesh_size(mesh) - np.sqrt(2.0) / 4) < 1e-14


@pytest.mark.parametrize(
    ("cell_type", "simplex"),
    [
        (dolfinx.mesh.CellType.quadrilateral, "triangle"),
        (dolfinx.mesh.CellType.hexahedron, "tetrahedron"),
    ],
)
def test_check_simplex_rejects_non_simplex(cell_type: dolfinx.mesh.CellType, simplex: str) -> None:
    comm = MPI.COMM_WORLD
    if cell_type == dolfinx.mesh.CellType.quadrilateral:
        mesh = dolfinx.mesh.create_unit_square(comm, 2, 2, cell_type=cell_type)
    else:
        mesh = dolfinx.mesh.create_unit_cube(comm, 2, 2, 2, cell_type=cell_type)
    with pytest.raises(ValueError, match="simplicial") as info:
        check_simplex_affine(mesh)
    assert f"cell_type=CellType.{simplex}" in str(info.value)
    assert cell_type.name in str(info.value)


def test_check_simplex_rejects_curved_geometry() -> None:
    mesh = dolfinx.mesh.create_unit_square(MPI.COMM_WORLD, 2, 2)
    p2 = dolfinx.fem.coordinate_element(dolfinx.mesh.CellType.triangle, 2)
    curved = dolfinx.fem.interpolate_geometry(mesh, p2)
    with pytest.raises(ValueError, match="degree 2"):
        check_simplex_affine(curved)


@pytest.mark.parametrize("h", [0.5, 0.25])
def test_unstructured_3d_mesh_has_no_slivers(h: float) -> None:
    """Netgen's optimiser after gmsh's Delaunay: inradius / h_T >= 0.065 on every cell.

    Without it the sphere3d box has slivers (min inradius / h_T 0.052 at h = 0.5, 0.048 at
    0.25), whose zero-extended deformation in the FE blending's neighbour layer folds the
    ghost penalty's deformed patches (benchmarks/penalty_folds.py); with it 0.070, 0.080.
    """
    mesh = create_box_mesh(MPI.COMM_WORLD, *BOXES[3], h)
    num = mesh.topology.index_map(3).size_local
    x = mesh.geometry.x[mesh.geometry.dofmaps[0][:num]]  # (num, 4, 3)
    volume = np.abs(np.linalg.det(x[:, 1:] - x[:, :1])) / 6.0
    faces = [(1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2)]
    area = sum(
        0.5 * np.linalg.norm(np.cross(x[:, b] - x[:, a], x[:, c] - x[:, a]), axis=1)
        for a, b, c in faces
    )
    diameter = np.max(np.linalg.norm(x[:, :, None] - x[:, None], axis=-1), axis=(1, 2))
    quality = 3.0 * volume / area / diameter
    worst = MPI.COMM_WORLD.allreduce(float(quality.min(initial=1.0)), op=MPI.MIN)
    assert worst >= 0.065
