"""Tests for ghost_penalty: the direct facet-patch ghost penalty J_s (paper: eq. of the
direct ghost penalty on facet patches, section on the stabilised L² projection)."""

from __future__ import annotations

import warnings
from math import factorial

from mpi4py import MPI

import basix
import dolfinx
import numpy as np
import pytest
from dolfinx import fem

from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.discretisation.ghost_penalty import PatchGhostPenalty, band_facets
from dolfinx_st.discretisation.patch_matrices import (
    PatchNewtonError,
    PenaltyMatrices,
    PullBackReport,
    compute_patch_matrices,
    patch_penalty_matrices,
)
from dolfinx_st.geometry.space import BackgroundSpace

EPS = np.finfo(np.float64).eps
CELLS = {2: basix.CellType.triangle, 3: basix.CellType.tetrahedron}


def patch_matrix_reference(element, vertices: np.ndarray) -> np.ndarray:
    r"""Undeformed :math:`A_F` of one patch through transfer matrices (the test's reference).

    :math:`\mathcal{E}_2 u|_{T_1}` is a P^k polynomial on :math:`T_1`, so it equals the
    interpolant with nodal values :math:`P u_2`, :math:`P_{ab} = N_b(F_2^{-1}F_1(\xi_a))`
    (:math:`\xi_a` the reference nodes). With the reference mass matrix :math:`M`,
    :math:`A_F = |\det J_1| [I, -P]^T M [I, -P] + |\det J_2| [Q, -I]^T M [Q, -I]`,
    :math:`Q_{ab} = N_b(F_1^{-1}F_2(\xi_a))`.

    Args:
        element: basix P^k Lagrange element (its ``points`` are the nodes).
        vertices: Shape ``(2, tdim + 1, gdim)``.

    Returns:
        Shape ``(2 ndofs, 2 ndofs)``.
    """
    nodes = np.asarray(element.points, dtype=np.float64)  # type: ignore[attr-defined]
    nd = element.dim
    q_points, q_weights = basix.make_quadrature(element.cell_type, 2 * element.degree)
    basis = element.tabulate(0, np.asarray(q_points))[0, :, :, 0]
    mass = basis.T @ (np.asarray(q_weights)[:, None] * basis)
    vertices = np.asarray(vertices, dtype=np.float64)
    origin = vertices[:, 0, :]
    jac = np.swapaxes(vertices[:, 1:, :] - vertices[:, :1, :], -1, -2)
    inv_jac, det = np.linalg.inv(jac), np.abs(np.linalg.det(jac))
    blocks = []
    for j, o in ((0, 1), (1, 0)):
        x = origin[j] + nodes @ jac[j].T
        transfer = element.tabulate(0, (x - origin[o]) @ inv_jac[o].T)[0, :, :, 0]
        b = np.zeros((nd, 2 * nd))
        b[:, j * nd : (j + 1) * nd] = np.eye(nd) if j == 0 else -np.eye(nd)
        b[:, o * nd : (o + 1) * nd] = -transfer if j == 0 else transfer
        blocks.append(det[j] * b.T @ mass @ b)
    return blocks[0] + blocks[1]


DIM_DEGREES = [(2, k) for k in (1, 2, 3, 4)] + [(3, k) for k in (1, 2, 3, 4)]


def _element(dim: int, k: int):
    return basix.create_element(
        basix.ElementFamily.P, CELLS[dim], k, basix.LagrangeVariant.gll_warped
    )


def _patches(seed: int, dim: int, n: int = 4, jitter: float = 0.15):
    """Shape-regular random patches: vertices (n, 2, dim+1, dim), shared facet, unit normal.

    Two near-regular simplices on either side of a shared facet, randomly perturbed,
    rotated, translated and with random vertex order in each cell.
    """
    rng = np.random.default_rng(seed)
    if dim == 2:
        facet = np.array([[0.0, 0.0], [1.0, 0.0]])
        apex = np.array([0.5, np.sqrt(3) / 2])
    else:
        facet = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, np.sqrt(3) / 2, 0.0]])
        apex = np.array([0.5, np.sqrt(3) / 6, np.sqrt(2 / 3)])
    mirror = np.ones(dim)
    mirror[-1] = -1.0
    vertices = np.empty((n, 2, dim + 1, dim))
    facets = np.empty((n, dim, dim))
    normals = np.empty((n, dim))
    for i in range(n):
        f = facet + jitter * rng.uniform(-1, 1, facet.shape)
        t1 = np.vstack([f, apex + jitter * rng.uniform(-1, 1, dim)])
        t2 = np.vstack([f, mirror * apex + jitter * rng.uniform(-1, 1, dim)])
        rotation, _ = np.linalg.qr(rng.standard_normal((dim, dim)))
        shift = rng.uniform(-2, 2, dim)
        vertices[i, 0] = rng.permutation(t1) @ rotation.T + shift
        vertices[i, 1] = rng.permutation(t2) @ rotation.T + shift
        facets[i] = f @ rotation.T + shift
        tangents = (f[1:] - f[0]) @ rotation.T
        normal = np.linalg.svd(tangents)[2][-1]
        normals[i] = normal / np.linalg.norm(normal)
    return vertices, facets, normals


def _nodes(element, vertices):
    """Physical P^k nodes of each cell: (n, 2, ndofs, dim)."""
    ref = np.asarray(element.points)
    jac = np.swapaxes(vertices[:, :, 1:] - vertices[:, :, :1], -1, -2)
    return vertices[:, :, None, 0] + np.einsum("cjgt,at->cjag", jac, ref)


def _polynomial(x, k: int, seed: int = 7):
    """A random polynomial of total degree exactly k in x (..., dim)."""
    rng = np.random.default_rng(seed)
    dim = x.shape[-1]
    a, b = rng.uniform(-1, 1, dim), rng.uniform(-1, 1, dim)
    return (0.3 + x @ a) ** k + (x @ b) ** max(k - 1, 0) - 0.7 * x[..., 0]


def _volumes(vertices):
    jac = np.swapaxes(vertices[..., 1:, :] - vertices[..., :1, :], -1, -2)
    return np.abs(np.linalg.det(jac)) / factorial(vertices.shape[-1])


def _quadratic_form(A, u):
    return np.einsum("ci,cij,cj->c", u, A, u)


@pytest.mark.parametrize(("dim", "k"), DIM_DEGREES)
def test_matches_transfer_matrix_reference(dim: int, k: int) -> None:
    element = _element(dim, k)
    vertices, _, _ = _patches(1, dim)
    A = patch_penalty_matrices(element, vertices)
    for Af, vf in zip(A, vertices, strict=True):
        ref = patch_matrix_reference(element, vf)
        assert np.max(np.abs(Af - ref)) <= 1e-12 * np.max(np.abs(ref))


@pytest.mark.parametrize(("dim", "k"), DIM_DEGREES)
def test_symmetric_positive_semidefinite(dim: int, k: int) -> None:
    element = _element(dim, k)
    vertices, _, _ = _patches(2, dim)
    A = patch_penalty_matrices(element, vertices)
    assert A.shape == (vertices.shape[0], 2 * element.dim, 2 * element.dim)
    assert np.array_equal(A, A.transpose(0, 2, 1))
    eigenvalues = np.linalg.eigvalsh(A)
    assert np.all(eigenvalues[:, 0] >= -1e-12 * eigenvalues[:, -1])


@pytest.mark.parametrize(("dim", "k"), DIM_DEGREES)
def test_vanishes_on_polynomials(dim: int, k: int) -> None:
    element = _element(dim, k)
    vertices, _, _ = _patches(3, dim)
    A = patch_penalty_matrices(element, vertices)
    u = _polynomial(_nodes(element, vertices), k).reshape(vertices.shape[0], -1)
    scale = np.linalg.norm(A, ord=2, axis=(1, 2)) * np.sum(u**2, axis=1)
    assert np.all(np.abs(_quadratic_form(A, u)) <= 1e-12 * scale)


@pytest.mark.parametrize(("dim", "k"), DIM_DEGREES)
def test_kink_and_jump_exact_values(dim: int, k: int) -> None:
    """u = |(x - x_F).n| gives J = 4 int_w g^2; u = 1 on T_1, 0 on T_2 gives J = |w_F|."""
    element = _element(dim, k)
    vertices, facets, normals = _patches(4, dim)
    A = patch_penalty_matrices(element, vertices)
    nd = element.dim
    g_nodes = np.einsum(
        "cjag,cg->cja", _nodes(element, vertices) - facets[:, None, None, 0], normals
    )
    g_vertices = np.einsum("cjvg,cg->cjv", vertices - facets[:, None, None, 0], normals)
    side = np.sign(g_vertices.sum(axis=2))  # +-1 for T_1, T_2 (apex side)
    assert np.all(side[:, 0] == -side[:, 1])
    kink = (side[:, :, None] * g_nodes).reshape(-1, 2 * nd)  # |g| on each cell (linear there)
    assert np.all(kink >= -1e-12)
    # int_T g^2 for an affine g with vertex values g_i: |T| (sum g_i^2 + (sum g_i)^2) / ((d+1)(d+2))
    int_g2 = (
        _volumes(vertices)
        * (np.sum(g_vertices**2, axis=2) + np.sum(g_vertices, axis=2) ** 2)
        / ((dim + 1) * (dim + 2))
    ).sum(axis=1)
    J_kink = _quadratic_form(A, kink)
    assert np.all(J_kink > 0)
    # rounding: the quadratic form of the 70-dof patch matrix (tetrahedra, k = 4) cancels
    # to 1.1e-12 relative on an AMD EPYC, 3e-13 elsewhere
    assert np.allclose(J_kink, 4 * int_g2, rtol=1e-11, atol=0)
    jump = np.concatenate([np.ones((len(A), nd)), np.zeros((len(A), nd))], axis=1)
    assert np.allclose(_quadratic_form(A, jump), _volumes(vertices).sum(axis=1), rtol=1e-12)


@pytest.mark.parametrize(("dim", "k"), DIM_DEGREES)
def test_null_space_is_polynomials(dim: int, k: int) -> None:
    """rank A_F = 2 ndofs - dim P^k: the kernel is exactly the global polynomials of degree k."""
    element = _element(dim, k)
    vertices, _, _ = _patches(5, dim)
    eigenvalues = np.linalg.eigvalsh(patch_penalty_matrices(element, vertices))
    rank = np.sum(eigenvalues > 1e-11 * eigenvalues[:, -1:], axis=1)
    assert np.all(rank == element.dim)


@pytest.mark.parametrize(("dim", "k"), [(2, 2), (2, 4), (3, 1), (3, 3)])
@pytest.mark.parametrize("s", [0.01, 7.0])
def test_scales_with_volume(dim: int, k: int, s: float) -> None:
    """A_F of s R x + b is s^d A_F of x (R a rotation): J is an L2(w_F) product."""
    element = _element(dim, k)
    vertices, _, _ = _patches(6, dim)
    rotation, _ = np.linalg.qr(np.random.default_rng(0).standard_normal((dim, dim)))
    moved = s * vertices @ rotation.T + 3.0
    A = patch_penalty_matrices(element, vertices)
    As = patch_penalty_matrices(element, moved)
    assert np.max(np.abs(As - s**dim * A)) <= 1e-11 * s**dim * np.max(np.abs(A))


def test_chunks_and_arguments() -> None:
    element = _element(2, 3)
    vertices, _, _ = _patches(8, 2, n=7)
    A = patch_penalty_matrices(element, vertices)
    assert np.array_equal(patch_penalty_matrices(element, vertices, chunk_size=3), A)
    assert patch_penalty_matrices(element, vertices[:0]).shape == (0, 20, 20)
    with pytest.raises(ValueError, match="shape"):
        patch_penalty_matrices(element, vertices[:, :, :, :1])
    with pytest.raises(ValueError, match="BackgroundSpace"):
        patch_penalty_matrices(element, vertices, deformation_values=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="chunk_size"):
        patch_penalty_matrices(element, vertices, chunk_size=0)


# --- band facets and assembly on a distributed mesh ------------------------------------


def _mesh(comm, dim: int, n: int = 8):
    return create_box_mesh(comm, [0.0] * dim, [1.0] * dim, 1.0 / n, kind="structured")


def _straight_cut(mesh, x0: float = 0.43) -> tuple[np.ndarray, np.ndarray]:
    """Cells cut by x_0 = x0, and cells within 0.3 of the line (band), over local cells."""
    tdim = mesh.topology.dim
    cmap = mesh.topology.index_map(tdim)
    num_cells = cmap.size_local + cmap.num_ghosts
    xs = mesh.geometry.x[mesh.geometry.dofmaps[0][:num_cells]][:, :, 0] - x0
    cut = (xs.min(axis=1) < 0) & (xs.max(axis=1) > 0)
    band = np.abs(xs).min(axis=1) < 0.3
    return cut, band


def _band_count(mesh, cut, band) -> tuple[int, np.ndarray]:
    facets, _ = band_facets(mesh, cut, band)
    tdim = mesh.topology.dim
    global_facets = mesh.topology.index_map(tdim - 1).local_to_global(facets)
    return mesh.comm.allreduce(facets.size, op=MPI.SUM), global_facets


@pytest.mark.parametrize("dim", [2, 3])
def test_band_facets_once_globally(comm, dim: int) -> None:
    mesh = _mesh(comm, dim, 8 if dim == 2 else 4)
    cut, band = _straight_cut(mesh)
    facets, pairs = band_facets(mesh, cut, band)
    tdim = mesh.topology.dim
    assert facets.dtype == np.int32 and pairs.dtype == np.int32
    assert pairs.shape == (facets.size, 2)
    assert np.all(facets < mesh.topology.index_map(tdim - 1).size_local)
    assert np.all(band[pairs]) and np.all(cut[pairs].any(axis=1))
    mesh.topology.create_connectivity(tdim, tdim - 1)
    c2f = mesh.topology.connectivity(tdim, tdim - 1)
    for f, (c1, c2) in zip(facets, pairs, strict=True):
        assert c1 != c2 and f in c2f.links(c1) and f in c2f.links(c2)
    total, global_facets = _band_count(mesh, cut, band)
    gathered = np.concatenate(comm.allgather(global_facets))
    assert gathered.size == total == np.unique(gathered).size
    serial_mesh = _mesh(MPI.COMM_SELF, dim, 8 if dim == 2 else 4)
    serial_total, _ = _band_count(serial_mesh, *_straight_cut(serial_mesh))
    assert total == serial_total


def test_band_facets_structured_count(comm) -> None:
    """n = 8, cut x = 0.43: the 16 cells of column 3, 15 facets inside it, 16 on its sides."""
    mesh = _mesh(comm, 2)
    cut, _ = _straight_cut(mesh)
    assert comm.allreduce(int(cut[: mesh.topology.index_map(2).size_local].sum())) == 16
    everything = np.ones_like(cut)
    assert _band_count(mesh, cut, everything)[0] == 31
    assert _band_count(mesh, cut, cut)[0] == 15
    assert _band_count(mesh, np.zeros_like(cut), everything)[0] == 0
    with pytest.raises(ValueError, match="masks"):
        band_facets(mesh, cut[:-1], everything)


@pytest.mark.mpi_only
def test_band_facets_needs_shared_facet_ghosts(comm) -> None:
    mesh = create_box_mesh(
        comm, [0, 0], [1, 1], 0.125, kind="structured", ghost_mode=dolfinx.mesh.GhostMode.none
    )
    cut, band = _straight_cut(mesh, 0.5)
    with pytest.raises(ValueError, match="shared_facet"):
        band_facets(mesh, np.ones_like(cut), np.ones_like(band))


def _global_penalty(comm, dim: int, k: int, f) -> tuple[float, float, float, float]:
    """J(u, u) over all interior facets via the local matrices added into one matrix
    over the local dofs and via the local matrices per patch, a rounding scale
    sum_F |A_F|_2 |u_F|^2, and max |J 1| / max |A_ij|."""
    mesh = _mesh(comm, dim, 4 if dim == 2 else 2)
    patch_space = BackgroundSpace(mesh, 1)
    V = fem.functionspace(mesh, ("Lagrange", k))
    everything = np.ones(patch_space.num_cells, dtype=np.bool_)
    _, pairs = band_facets(mesh, everything, everything)
    A = patch_penalty_matrices(V.element.basix_element, patch_space, pairs)
    nd = V.dofmap.list.shape[1]
    patch_dofs = np.asarray(V.dofmap.list)[pairs].reshape(len(pairs), 2 * nd).astype(np.int64)
    rows = np.repeat(patch_dofs, 2 * nd, axis=1).ravel()
    cols = np.tile(patch_dofs, (1, 2 * nd)).ravel()
    values = np.asarray(A).ravel()
    u = fem.Function(V)
    u.interpolate(f)
    u.x.scatter_forward()
    x = u.x.array
    Au = np.bincount(rows, weights=values * x[cols], minlength=x.size)
    A1 = np.bincount(rows, weights=values, minlength=x.size)
    u_cells = x[V.dofmap.list[pairs].reshape(len(pairs), -1)]
    scale = np.linalg.norm(A, ord=2, axis=(1, 2)) @ np.sum(u_cells**2, axis=1)
    return (
        comm.allreduce(float(x @ Au), op=MPI.SUM),
        comm.allreduce(float(np.sum(_quadratic_form(A, u_cells))), op=MPI.SUM),
        comm.allreduce(float(scale), op=MPI.SUM),
        comm.allreduce(float(np.max(np.abs(A1), initial=0.0)), op=MPI.MAX)
        / comm.allreduce(float(np.max(np.abs(values), initial=0.0)), op=MPI.MAX),
    )


@pytest.mark.parametrize(("dim", "k"), [(2, 1), (2, 3), (3, 2)])
def test_assembled_penalty(comm, dim: int, k: int) -> None:
    """Global P^k polynomials are in the kernel; J(u,u) in parallel equals the serial value."""

    def smooth(x):
        return np.sin(3 * x[0] + 1) * np.exp(x[1]) + x[2] ** 2

    def poly(x):
        return (1 + x[0] - 2 * x[1] + 0.5 * x[2]) ** k

    coo, local, scale, A1 = _global_penalty(comm, dim, k, smooth)
    assert coo > 1e-8 * scale
    assert abs(coo - local) <= 1e-13 * scale
    serial, _, _, _ = _global_penalty(MPI.COMM_SELF, dim, k, smooth)
    assert abs(coo - serial) <= 1e-13 * scale
    poly_value, _, poly_scale, _ = _global_penalty(comm, dim, k, poly)
    assert abs(poly_value) <= 1e-13 * poly_scale
    assert A1 <= 1e-12


# --- deformed patches -----------------------------------------------------------------


def _deformed_setup(comm, dim: int, qs: int):
    mesh = _mesh(comm, dim, 4 if dim == 2 else 2)
    space = BackgroundSpace(mesh, qs)
    everything = np.ones(space.num_cells, dtype=np.bool_)
    _, pairs = band_facets(mesh, everything, everything)
    return space, pairs


def _cell_nodes(space, element, pairs):
    return _nodes(element, space.cell_vertices[pairs])


DEFORMED = [(2, 1, 2), (2, 2, 3), (2, 3, 2), (3, 2, 2)]  # (dim, q_s, k)


@pytest.mark.parametrize(("dim", "qs", "k"), DEFORMED)
def test_zero_deformation_is_undeformed(comm, dim: int, qs: int, k: int) -> None:
    space, pairs = _deformed_setup(comm, dim, qs)
    element = _element(dim, k)
    A = patch_penalty_matrices(element, space, pairs, quadrature_degree=2 * k + 1)
    zero = np.zeros((space.num_dofs, dim))
    Az = patch_penalty_matrices(
        element, space, pairs, quadrature_degree=2 * k + 1, deformation_values=zero
    )
    assert np.max(np.abs(Az - A), initial=0.0) <= 1e-14 * np.max(np.abs(A), initial=1.0)


@pytest.mark.parametrize(("dim", "qs", "k"), DEFORMED)
def test_affine_deformation_scales_by_determinant(comm, dim: int, qs: int, k: int) -> None:
    """y = M x + b: the deformed maps are M F_j + b, so J on M w_F + b is |det M| J on w_F."""
    space, pairs = _deformed_setup(comm, dim, qs)
    element = _element(dim, k)
    M = np.eye(dim) + 0.15 * np.arange(dim * dim).reshape(dim, dim) / dim**2
    M[0, -1] -= 0.2
    D = space.dof_coordinates @ (M - np.eye(dim)).T + 0.3
    A = patch_penalty_matrices(element, space, pairs)
    Ad = patch_penalty_matrices(element, space, pairs, deformation_values=D)
    scale = np.max(np.abs(A), initial=1.0)
    assert np.max(np.abs(Ad - abs(np.linalg.det(M)) * A), initial=0.0) <= 1e-11 * scale


def _quadratic_deformation(x):
    D = np.zeros_like(x)
    D[:, 0] = 0.05 * (x[:, 0] ** 2 - x[:, 0] * x[:, 1])
    D[:, 1] = 0.05 * (x[:, 1] ** 2 + x[:, 0])
    if x.shape[1] == 3:
        D[:, 2] = 0.05 * x[:, 2] * x[:, 0]
    return D


@pytest.mark.parametrize(("dim", "qs", "k"), [(2, 2, 1), (2, 2, 3), (2, 3, 2), (3, 2, 2)])
def test_global_polynomial_deformation_keeps_kernel(comm, dim: int, qs: int, k: int) -> None:
    """D a global polynomial of degree <= q_s: Phi_j = Phi o F_j, so E_2 u(y) = p(Phi^{-1} y).

    Then u = p at the undeformed nodes (p of degree k) is in the kernel, and the kernel is
    still dim P^k.
    """
    space, pairs = _deformed_setup(comm, dim, qs)
    element = _element(dim, k)
    D = _quadratic_deformation(space.dof_coordinates)
    A = patch_penalty_matrices(element, space, pairs, deformation_values=D)
    u = _polynomial(_cell_nodes(space, element, pairs), k).reshape(len(pairs), -1)
    scale = np.linalg.norm(A, ord=2, axis=(1, 2)) * np.sum(u**2, axis=1)
    assert np.all(np.abs(_quadratic_form(A, u)) <= 1e-12 * scale)
    eigenvalues = np.linalg.eigvalsh(A)
    assert np.all(eigenvalues[:, 0] >= -1e-12 * eigenvalues[:, -1])
    assert np.all(np.sum(eigenvalues > 1e-10 * eigenvalues[:, -1:], axis=1) == element.dim)


@pytest.mark.parametrize(("dim", "qs"), [(2, 2), (3, 2)])
def test_newton_start_exact_for_global_polynomial_deformation(comm, dim: int, qs: int) -> None:
    """D one polynomial on both cells: Phi_o^{-1}(Phi_j(X)) = F_o^{-1}(F_j(X)), the start.

    So zero Newton steps give the same matrices as the converged pull-back.
    """
    space, pairs = _deformed_setup(comm, dim, qs)
    element = _element(dim, 2)
    D = _quadratic_deformation(space.dof_coordinates)
    A = patch_penalty_matrices(element, space, pairs, deformation_values=D)
    A0 = patch_penalty_matrices(
        element, space, pairs, deformation_values=D, max_newton_iterations=0
    )
    assert np.max(np.abs(A - A0), initial=0.0) <= 1e-13 * np.max(np.abs(A), initial=1.0)


@pytest.mark.parametrize(("dim", "qs", "k"), [(2, 2, 2), (2, 3, 3), (3, 2, 2)])
def test_general_deformation_psd_and_constants(comm, dim: int, qs: int, k: int) -> None:
    """A non-polynomial continuous D: A_F stays symmetric PSD, constants stay in the kernel."""
    space, pairs = _deformed_setup(comm, dim, qs)
    element = _element(dim, k)
    x = space.dof_coordinates
    D = 0.03 * np.sin(4 * x[:, ::-1] + 1.0)
    A = patch_penalty_matrices(element, space, pairs, deformation_values=D)
    A0 = patch_penalty_matrices(element, space, pairs)
    assert np.array_equal(A, A.transpose(0, 2, 1))
    eigenvalues = np.linalg.eigvalsh(A)
    assert np.all(eigenvalues[:, 0] >= -1e-12 * eigenvalues[:, -1])
    ones = np.ones((len(pairs), 2 * element.dim))
    assert np.all(np.abs(_quadratic_form(A, ones)) <= 1e-12 * eigenvalues[:, -1])
    if len(pairs):
        assert np.max(np.abs(A - A0)) > 1e-6 * np.max(np.abs(A0))


def _bumps(space, amplitude: float):
    """A piecewise (not global) polynomial perturbation of the nodal values."""
    x = space.dof_coordinates
    return amplitude * np.sin(37.0 * x[:, ::-1] + 11.0 * x[:, :2])


def test_continuation_recovers_where_newton_is_cut_short(comm) -> None:
    """No Newton step allowed: the continuation from the affine map finds the same
    pull-back Phi_o^{-1}(Phi_j(X)) as Newton does (unique near the affine one), so the
    matrices agree to rounding, and every such point is counted as recovered."""
    space, pairs = _deformed_setup(comm, 2, 2)
    element = _element(2, 2)
    D = _quadratic_deformation(space.dof_coordinates) + _bumps(space, 1e-3)
    A = patch_penalty_matrices(element, space, pairs, deformation_values=D)
    A0 = patch_penalty_matrices(
        element, space, pairs, deformation_values=D, max_newton_iterations=0
    )
    assert isinstance(A0, PenaltyMatrices)
    assert A.failed_points == A.recovered_points == A.folded_points == 0
    assert A0.failed_points == 0 and A0.max_residual_over_h == 0.0
    nq = len(basix.make_quadrature(CELLS[2], 2 * 2 + 2 * (2 - 1))[1])  # 2k + d(q_s - 1)
    assert A0.recovered_points == comm.allreduce(len(pairs), op=MPI.SUM) * 2 * nq
    assert np.max(np.abs(A - A0), initial=0.0) <= 1e-12 * np.max(np.abs(A), initial=1.0)


def test_fold_is_counted_warned_and_raised_everywhere(comm) -> None:
    """A deformation that folds the neighbour's map (|grad D| ~ 1 at a high frequency):
    no inverse there; "affine" warns on every rank, the result carries the global count
    and the largest residual |Phi_o(X) - y| / h of the affine point used, "raise" raises
    PatchNewtonError with that count on every rank; the count is the serial one."""
    space, pairs = _deformed_setup(comm, 2, 2)
    element = _element(2, 2)
    D = _bumps(space, 0.05)
    with pytest.warns(UserWarning) as record:
        A = patch_penalty_matrices(
            element, space, pairs, deformation_values=D, on_newton_failure="affine"
        )
    messages = [str(w.message) for w in record]
    assert any(f"no inverse at {A.failed_points} quadrature" in m for m in messages)
    assert any(f"at {A.folded_points} quadrature point(s) Newton converged" in m for m in messages)
    assert A.failed_points > 0 and A.folded_points > 0
    assert A.max_residual_over_h > 1e-3
    assert isinstance(A.report, PullBackReport)
    assert A.report.failed_points == A.failed_points
    assert A.report.max_residual_over_h == A.max_residual_over_h
    assert comm.allgather(A.failed_points) == [A.failed_points] * comm.size
    assert A[:1].failed_points == A.failed_points  # views carry the report
    eigenvalues = np.linalg.eigvalsh(A)
    assert np.all(eigenvalues[:, 0] >= -1e-12 * eigenvalues[:, -1])
    with pytest.raises(PatchNewtonError) as info:
        patch_penalty_matrices(element, space, pairs, deformation_values=D)
    assert info.value.total == A.failed_points
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the caller reports: no warning, the same counts
        quiet, quiet_report = compute_patch_matrices(element, space, pairs, deformation_values=D)
    assert np.array_equal(quiet, A) and quiet_report == A.report
    with pytest.warns(DeprecationWarning, match="compute_patch_matrices"):
        report: dict[str, float] = {}
        old = patch_penalty_matrices(
            element,
            space,
            pairs,
            deformation_values=D,
            on_newton_failure="affine_quiet",
            report=report,
        )
    assert np.array_equal(old, A) and report == A.report.as_dict()
    serial_space, serial_pairs = _deformed_setup(MPI.COMM_SELF, 2, 2)
    with pytest.warns(UserWarning):
        serial = patch_penalty_matrices(
            element,
            serial_space,
            serial_pairs,
            deformation_values=_bumps(serial_space, 0.05),
            on_newton_failure="affine",
        )
    assert serial.failed_points == A.failed_points
    assert serial.max_residual_over_h == pytest.approx(A.max_residual_over_h, rel=1e-10)


def test_reject_folded_moves_folded_points_to_the_failures(comm) -> None:
    """reject_folded: a converged preimage on a folded sheet counts as failed (continued,
    else affine); patches without such points keep the same matrices."""
    space, pairs = _deformed_setup(comm, 2, 2)
    element = _element(2, 2)
    D = _bumps(space, 0.05)
    with pytest.warns(UserWarning):
        A = patch_penalty_matrices(
            element, space, pairs, deformation_values=D, on_newton_failure="affine"
        )
    with pytest.warns(UserWarning, match="no inverse"):
        R = patch_penalty_matrices(
            element,
            space,
            pairs,
            deformation_values=D,
            on_newton_failure="affine",
            reject_folded=True,
        )
    assert R.folded_points == 0
    assert R.failed_points + R.recovered_points == (
        A.failed_points + A.recovered_points + A.folded_points
    )
    same = np.all(np.isclose(A, R, rtol=0, atol=0), axis=(1, 2))
    assert comm.allreduce(int(np.sum(~same)), op=MPI.SUM) > 0  # the folded patches changed
    smooth = _quadratic_deformation(space.dof_coordinates)
    B = patch_penalty_matrices(element, space, pairs, deformation_values=smooth)
    Br = patch_penalty_matrices(
        element, space, pairs, deformation_values=smooth, reject_folded=True
    )
    assert np.array_equal(B, Br)


def test_penalty_degree(comm) -> None:
    """penalty_degree is the spatial degree of the rule: 2k is exact on the undeformed
    patch (any higher degree gives the same matrices); it is the old quadrature_degree."""
    space, pairs = _deformed_setup(comm, 2, 2)
    element = _element(2, 3)
    A = patch_penalty_matrices(element, space, pairs)
    A6 = patch_penalty_matrices(element, space, pairs, penalty_degree=6)
    A9 = patch_penalty_matrices(element, space, pairs, penalty_degree=9)
    scale = np.max(np.abs(A), initial=1.0)
    assert np.max(np.abs(A6 - A), initial=0.0) <= 1e-13 * scale
    assert np.max(np.abs(A9 - A), initial=0.0) <= 1e-12 * scale
    D = _quadratic_deformation(space.dof_coordinates)
    Ad = patch_penalty_matrices(element, space, pairs, deformation_values=D, penalty_degree=6)
    Aq = patch_penalty_matrices(element, space, pairs, deformation_values=D, quadrature_degree=6)
    assert np.array_equal(Ad, Aq)
    with pytest.raises(ValueError, match="only penalty_degree"):
        patch_penalty_matrices(element, space, pairs, penalty_degree=6, quadrature_degree=8)
    with pytest.raises(ValueError, match="penalty_degree must be >= 0"):
        patch_penalty_matrices(element, space, pairs, penalty_degree=-1)


def test_newton_failure_raises_everywhere(comm) -> None:
    space, pairs = _deformed_setup(comm, 2, 2)
    element = _element(2, 2)
    D = _quadratic_deformation(space.dof_coordinates)
    with pytest.raises(ValueError, match="deformation_values"):
        patch_penalty_matrices(element, space, pairs, deformation_values=D[:-1])
    with pytest.raises(ValueError, match="on_newton_failure"):
        patch_penalty_matrices(
            element, space, pairs, deformation_values=D, on_newton_failure="ignore"
        )


def _layer_fold_setup(comm, amplitude: float = 0.02):
    """The 3D fold of the sphere3d runs in miniature: D a smooth field on the dofs of the
    "active" cells (x < 1/2), zero on all other dofs (the FE blending's zero extension), so
    that on the neighbour layer D_o is a bubble with gradient ~ |D| / inradius whose
    polynomial extension folds over the active neighbour."""
    space = BackgroundSpace(_mesh(comm, 3, 4), 2)
    x = space.dof_coordinates
    active = space.cell_vertices.mean(axis=1)[:, 0] < 0.5
    on_active = np.zeros(space.num_dofs, dtype=np.bool_)
    on_active[space.cell_dofs[active].ravel()] = True
    D = np.where(on_active[:, None], amplitude * np.sin(9.0 * x[:, ::-1] + 1.0), 0.0)
    everything = np.ones(space.num_cells, dtype=np.bool_)
    _, pairs = band_facets(space.mesh, everything, everything)
    return space, pairs, D


def test_fold_in_the_layer_integrates_the_patch_one_sided(comm) -> None:
    """Where the neighbour's deformed map folds (no pull-back), the patch is integrated
    over the other cell only, scaled to the patch: A_F = (|T_1| + |T_2|) / |T_o| *
    sum_q w_q |det DPhi_o| d d^T with d = N(x_q) - N(Phi_j^{-1}(Phi_o(x_q))). Checked
    against that sum computed here; symmetric PSD, constants in the kernel; patches
    without a fold are those of on_fold="affine"; no affine pull-back is used."""
    from dolfinx_st._inverse_map import invert_deformed_maps
    from dolfinx_st.discretisation.patch_matrices import _positive_quadrature

    space, pairs, D = _layer_fold_setup(comm)
    element = _element(3, 2)
    A, report = compute_patch_matrices(element, space, pairs, deformation_values=D)
    B, report_affine = compute_patch_matrices(
        element, space, pairs, deformation_values=D, on_fold="affine"
    )
    assert report.failed_points == report_affine.failed_points > 0
    assert report.one_sided_points == report.failed_points and report.affine_points == 0
    assert report_affine.one_sided_points == 0
    assert report_affine.affine_points == report_affine.failed_points
    assert np.array_equal(A, A.transpose(0, 2, 1))
    eigenvalues = np.linalg.eigvalsh(A)
    assert np.all(eigenvalues[:, 0] >= -1e-12 * eigenvalues[:, -1])
    ones = np.ones(2 * element.dim)
    assert np.all(np.abs(A @ ones).max(axis=1) <= 1e-12 * eigenvalues[:, -1])
    changed = np.flatnonzero(np.any(A != B, axis=(1, 2)))
    assert comm.allreduce(changed.size, op=MPI.SUM) > 0
    # the one-sided patches by hand: which half is kept is the one whose points all have
    # a pull-back, so try both and require that one of them reproduces A_F
    points, weights = _positive_quadrature(basix.CellType.tetrahedron, 2 * 2 + 3)
    gtab = space.element.tabulate(1, points)[..., 0]
    basis = element.tabulate(0, points)[0, :, :, 0]
    rng = np.random.default_rng(3)
    for p in changed[:6]:
        cells = pairs[p]
        maps = []
        for c in cells:
            dofs = D[space.cell_dofs[c]]
            grad = np.stack([gtab[1 + t] @ dofs for t in range(3)], axis=-1)
            jac = space.jacobians[c]
            y = space.cell_vertices[c, 0] + points @ jac.T + gtab[0] @ dofs
            maps.append((jac, dofs, y, weights * np.abs(np.linalg.det(jac + grad))))
        u = rng.standard_normal(2 * element.dim)
        halves = []
        for o in (0, 1):  # the kept half: points of T_o pulled back into T_j
            j = 1 - o
            jac_j, dofs_j, _, _ = maps[j]
            _, _, y_o, w_o = maps[o]
            start = (y_o - space.cell_vertices[cells[j], 0]) @ np.linalg.inv(jac_j).T
            X, done, _, _ = invert_deformed_maps(
                space.element,
                jac_j[None],
                dofs_j[None],
                (y_o - space.cell_vertices[cells[j], 0])[None],
                start[None],
                np.array([space.cell_diameters[cells[j]]]),
                tolerance=1e-13,
                max_iterations=40,
            )
            if not done.all():
                halves.append(None)
                continue
            other = element.tabulate(0, X[0])[0, :, :, 0]
            u_o, u_j = np.split(u, 2) if o == 0 else np.split(u, 2)[::-1]
            diff = basis @ u_o - other @ u_j
            scale = (maps[0][3].sum() + maps[1][3].sum()) / w_o.sum()
            halves.append(scale * np.sum(w_o * diff**2))
        value = u @ A[p] @ u
        assert any(h is not None and h == pytest.approx(value, rel=1e-9) for h in halves)


def test_penalty_on_fold_is_validated() -> None:
    """``PatchGhostPenalty(on_fold=...)`` takes the two fold rules of the patch matrices only."""
    with pytest.raises(ValueError, match="on_fold"):
        PatchGhostPenalty(None, 0.05, on_fold="nearest")  # type: ignore[arg-type]
