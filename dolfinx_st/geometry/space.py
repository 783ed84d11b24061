"""Background mesh data shared by all slabs: the spatial P^{q_s} space and affine cell maps."""

from __future__ import annotations

from functools import cached_property
from math import comb, factorial

import basix
import dolfinx
import numpy as np
import numpy.typing as npt
from dolfinx import fem

__all__ = ["BackgroundSpace", "check_simplex_affine", "derivative_multi_indices"]


def derivative_multi_indices(tdim: int, max_order: int) -> list[tuple[int, ...]]:
    r"""Multi-indices alpha in basix's derivative ordering up to ``max_order``.

    Entry ``basix.index(*alpha)`` of ``tabulate(max_order, X)`` holds the derivative
    :math:`\partial^\alpha`.

    Returns:
        List of length ``comb(max_order + tdim, tdim)``.
    """
    indices: list[tuple[int, ...]] = [()] * comb(max_order + tdim, tdim)
    for order in range(max_order + 1):
        if tdim == 1:
            candidates: list[tuple[int, ...]] = [(order,)]
        elif tdim == 2:
            candidates = [(order - j, j) for j in range(order + 1)]
        else:
            candidates = [
                (order - j - k, j, k) for j in range(order + 1) for k in range(order + 1 - j)
            ]
        for alpha in candidates:
            indices[basix.index(*alpha)] = alpha
    return indices


_SIMPLEX_FOR = {
    dolfinx.mesh.CellType.quadrilateral: "triangle",
    dolfinx.mesh.CellType.hexahedron: "tetrahedron",
    dolfinx.mesh.CellType.interval: "triangle",
    dolfinx.mesh.CellType.prism: "tetrahedron",
    dolfinx.mesh.CellType.pyramid: "tetrahedron",
}
_SIMPLICES = (dolfinx.mesh.CellType.triangle, dolfinx.mesh.CellType.tetrahedron)


def check_simplex_affine(mesh: dolfinx.mesh.Mesh) -> None:
    r"""Check that ``mesh`` is simplicial with an affine (degree-1) geometry.

    dolfinx_st builds its P1 reference geometry and the mapping :math:`\Theta_h` on
    triangles / tetrahedra with straight (affine) cells. Both properties are global,
    so every rank reaches the same outcome without communication.

    Args:
        mesh: The background mesh.

    Raises:
        ValueError: If the cell type is not triangle / tetrahedron, or the coordinate
            element degree is not 1.
    """
    cell_type = mesh.topology.cell_type
    if cell_type not in _SIMPLICES:
        simplex = _SIMPLEX_FOR.get(cell_type, "triangle")
        raise ValueError(
            "dolfinx_st needs a simplicial mesh (triangles or tetrahedra); got "
            f"{cell_type.name}. Create the mesh with cell_type=CellType.{simplex}."
        )
    degree = mesh.geometry.cmaps[0].degree
    if degree != 1:
        raise ValueError(
            "dolfinx_st needs an affine mesh (coordinate element degree 1); got degree "
            f"{degree}. Create a P1 mesh (e.g. with dolfinx_st.create_box_mesh); "
            "the higher-order geometry is built by the space-time mapping."
        )


class BackgroundSpace:
    r"""The fixed background mesh :math:`\mathcal{T}_h` with the space :math:`W_h^{q_s}`.

    Holds what every slab reuses: the scalar and vector Lagrange spaces of degree
    :math:`q_s`, the P^{q_s} dof coordinates (ghosts included), the affine cell maps
    :math:`F_T(\hat x) = v_0 + J_T \hat x`, and basix tabulations at the reference nodes.

    Args:
        mesh: Affine simplicial mesh (triangles or tetrahedra, P1 geometry, gdim = tdim).
        degree: Spatial geometry order :math:`q_s \ge 1`.

    Raises:
        ValueError: Non-simplex or curved mesh, ``gdim != tdim``, or ``degree < 1``.
    """

    def __init__(self, mesh: dolfinx.mesh.Mesh, degree: int):
        """Build spaces and per-cell affine data on all local cells (owned and ghost)."""
        if int(degree) != degree or degree < 1:
            raise ValueError(f"spatial degree q_s must be an integer >= 1, got {degree}")
        check_simplex_affine(mesh)
        tdim = mesh.topology.dim
        gdim = mesh.geometry.dim
        if gdim != tdim:
            raise ValueError(
                f"dolfinx_st needs a volume mesh with gdim == tdim; got gdim={gdim}, tdim={tdim}"
            )
        self.mesh = mesh
        self.degree = int(degree)
        self.tdim = tdim
        self.gdim = gdim
        self.scalar_space = fem.functionspace(mesh, ("Lagrange", self.degree))
        self.vector_space = fem.functionspace(mesh, ("Lagrange", self.degree, (gdim,)))
        self.element = self.scalar_space.element.basix_element
        cell_map = mesh.topology.index_map(tdim)
        self.num_owned_cells = cell_map.size_local
        self.num_cells = cell_map.size_local + cell_map.num_ghosts
        self.dof_index_map = self.scalar_space.dofmap.index_map
        self.num_dofs = self.dof_index_map.size_local + self.dof_index_map.num_ghosts
        self.cell_dofs = np.asarray(self.scalar_space.dofmap.list[: self.num_cells])
        self.vertex_dofs = self.cell_dofs[:, : tdim + 1]
        self.reference_nodes = np.asarray(self.element.points, dtype=np.float64)
        self.dof_coordinates = np.ascontiguousarray(
            self.scalar_space.tabulate_dof_coordinates()[:, :gdim]
        )
        geometry_dofs = mesh.geometry.dofmaps[0][: self.num_cells]
        self.cell_vertices = mesh.geometry.x[geometry_dofs][:, :, :gdim].copy()
        # vertex dofs take the mesh coordinates themselves: the pushed-forward reference
        # vertices carry rounding noise that depends on the partition
        self.dof_coordinates[self.vertex_dofs.ravel()] = self.cell_vertices.reshape(-1, gdim)
        self.jacobians = np.swapaxes(self.cell_vertices[:, 1:] - self.cell_vertices[:, :1], 1, 2)
        self.inverse_jacobians = np.linalg.inv(self.jacobians)
        # h_T: the largest vertex distance, dolfinx's cell size (dolfinx.mesh.h in C++)
        self.cell_diameters = dolfinx.cpp.mesh.h(
            mesh._cpp_object, tdim, np.arange(self.num_cells, dtype=np.int32)
        )
        self.node_barycentric = np.column_stack(
            [1.0 - self.reference_nodes.sum(axis=1), self.reference_nodes]
        )

    @cached_property
    def linear_space(self) -> fem.FunctionSpace:
        r"""The P1 space of the mesh (for :math:`\phi^{lin}`), created once."""
        return fem.functionspace(self.mesh, ("Lagrange", 1))

    @cached_property
    def node_derivatives(self) -> npt.NDArray[np.float64]:
        r"""All reference derivatives of the basis at the reference nodes.

        ``node_derivatives[a, j, k]`` is :math:`\partial^{\alpha_a} N_k(\hat x_j)` for the
        multi-indices of :func:`derivative_multi_indices` up to order :math:`q_s`. Shape
        ``(comb(q_s + tdim, tdim), num_nodes, num_dofs)``.
        """
        return np.asarray(self.element.tabulate(self.degree, self.reference_nodes))[..., 0]

    @cached_property
    def taylor_weights(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        r"""Multi-indices and :math:`1/\alpha!` for the Taylor expansion of a P^{q_s} polynomial.

        Returns:
            ``(alphas, inverse_factorials)`` of shapes ``(num_derivs, tdim)`` and
            ``(num_derivs,)``, in basix derivative order.
        """
        alphas = np.array(derivative_multi_indices(self.tdim, self.degree), dtype=np.int64)
        inv_fact = np.array([1.0 / np.prod([factorial(a) for a in alpha]) for alpha in alphas])
        return alphas, inv_fact

    def push_forward(
        self, cells: npt.NDArray[np.int32], reference_points: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.float64]:
        r"""Physical points :math:`F_T(\hat x)` for per-cell reference points.

        Args:
            cells: Local cell indices, shape ``(n,)``.
            reference_points: Shape ``(n, m, tdim)`` or ``(m, tdim)`` (same for all cells).

        Returns:
            Physical points of shape ``(n, m, gdim)``.
        """
        ref = np.asarray(reference_points, dtype=np.float64)
        if ref.ndim == 2:
            return self.cell_vertices[cells, None, 0, :] + np.matmul(
                ref, self.jacobians[cells].transpose(0, 2, 1)
            )
        return self.cell_vertices[cells, None, 0, :] + np.einsum(
            "cgt,cmt->cmg", self.jacobians[cells], ref
        )
