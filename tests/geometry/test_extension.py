"""FE-blending extension E_1 into the neighbour layer: hierarchical, degree preserving."""

from mpi4py import MPI

import basix
import numpy as np
import pytest
from dolfinx import mesh as dmesh

from dolfinx_st.geometry.extension import extension_operator
from dolfinx_st.geometry.space import BackgroundSpace


def _space(tdim: int, degree: int) -> BackgroundSpace:
    if tdim == 2:
        m = dmesh.create_unit_square(MPI.COMM_SELF, 1, 1)
    else:
        m = dmesh.create_unit_cube(MPI.COMM_SELF, 1, 1, 1)
    return BackgroundSpace(m, degree)


def _closure_nodes(space: BackgroundSpace, dim: int, entity: int) -> np.ndarray:
    """Nodes on the closed sub-simplex (dim, entity) of the reference cell."""
    topology = basix.topology(space.element.cell_type)
    vertices = set(topology[dim][entity])
    fixed = np.zeros(space.reference_nodes.shape[0], dtype=bool)
    for d, entities in enumerate(space.element.entity_dofs):
        for e, dofs in enumerate(entities):
            if set(topology[d][e]) <= vertices:
                fixed[dofs] = True
    return fixed


CASES = [(2, k, 1, 0) for k in range(1, 6)] + [(3, k, 1, 2) for k in range(1, 5)]
CASES += [(3, k, 2, 1) for k in range(1, 5)]


@pytest.mark.parametrize(("tdim", "degree", "dim", "entity"), CASES)
def test_fixed_values_reproduced(tdim, degree, dim, entity) -> None:
    space = _space(tdim, degree)
    fixed = _closure_nodes(space, dim, entity)
    operator = extension_operator(space, fixed)
    assert np.allclose(operator[np.ix_(fixed, fixed)], np.eye(fixed.sum()), atol=1e-12)
    assert np.all(operator[:, ~fixed] == 0.0)


@pytest.mark.parametrize(("tdim", "degree", "dim", "entity"), [c for c in CASES if c[2] == 1])
def test_extension_vanishes_on_facets_without_the_entity(tdim, degree, dim, entity) -> None:
    space = _space(tdim, degree)
    fixed = _closure_nodes(space, dim, entity)
    operator = extension_operator(space, fixed)
    vertices = basix.topology(space.element.cell_type)[dim][entity]
    bary = space.node_barycentric
    # with zero vertex data (d_h = 0 at vertices), the extension vanishes on every facet
    # that misses one of the entity's vertices
    vertex_nodes = [dofs[0] for dofs in space.element.entity_dofs[0]]
    data = np.random.default_rng(1).standard_normal(bary.shape[0]) * fixed
    data[vertex_nodes] = 0.0
    off = np.any(np.abs(bary[:, vertices]) < 1e-14, axis=1)
    assert np.max(np.abs((operator @ data)[off]), initial=0.0) < 1e-12


@pytest.mark.parametrize("tdim", [2, 3])
@pytest.mark.parametrize("degree", [2, 3, 4, 5])
def test_degree_preserving(tdim, degree) -> None:
    # data lambda_a lambda_b (lambda_b - lambda_a)^j on the edge (a, b) = (0, 1) is a
    # polynomial of degree j + 2: its extension is that same polynomial, not a degree-k one
    if tdim == 3 and degree == 5:
        pytest.skip("P5 tetrahedra are slow and add nothing")
    space = _space(tdim, degree)
    topology = basix.topology(space.element.cell_type)
    edge = next(e for e, v in enumerate(topology[1]) if sorted(v) == [0, 1])
    fixed = _closure_nodes(space, 1, edge)
    operator = extension_operator(space, fixed)
    bary = space.node_barycentric
    for j in range(degree - 1):
        poly = bary[:, 0] * bary[:, 1] * (bary[:, 1] - bary[:, 0]) ** j
        data = np.where(fixed, poly, 0.0)
        assert np.allclose(operator @ data, poly, atol=1e-12)


def test_quadratic_data_has_no_higher_derivatives() -> None:
    # Lagrange-zero extension of lambda_a lambda_b in P4 has a nonzero 4th derivative,
    # the hierarchical one none: compare the top-degree content via basix tabulation
    space = _space(2, 4)
    topology = basix.topology(space.element.cell_type)
    edge = next(e for e, v in enumerate(topology[1]) if sorted(v) == [0, 1])
    fixed = _closure_nodes(space, 1, edge)
    bary = space.node_barycentric
    data = np.where(fixed, bary[:, 0] * bary[:, 1], 0.0)
    points = np.array([[0.2, 0.3]])
    tab = space.element.tabulate(4, points)[:, 0, :, 0]
    fourth = [basix.index(4 - j, j) for j in range(5)]
    hierarchical = tab[fourth] @ (extension_operator(space, fixed) @ data)
    lagrange_zero = tab[fourth] @ data
    assert np.max(np.abs(hierarchical)) < 1e-9
    assert np.max(np.abs(lagrange_zero)) > 1.0


@pytest.mark.parametrize("degree", [2, 3, 4])
def test_face_extension_restricted_to_other_faces_depends_on_shared_edge_only(degree) -> None:
    # continuity between two neighbour cells: on a face that is not fixed, the extension
    # from a fixed face equals the extension from just their common edge
    space = _space(3, degree)
    topology = basix.topology(space.element.cell_type)
    fixed_face = 1
    fixed = _closure_nodes(space, 2, fixed_face)
    operator = extension_operator(space, fixed)
    data = np.random.default_rng(2).standard_normal(fixed.size) * fixed
    full = operator @ data
    bary = space.node_barycentric
    face_vertices = set(topology[2][fixed_face])
    for other, vertices in enumerate(topology[2]):
        if other == fixed_face:
            continue
        common = sorted(face_vertices & set(vertices))
        edge = next(e for e, v in enumerate(topology[1]) if sorted(v) == common)
        edge_fixed = _closure_nodes(space, 1, edge)
        from_edge = extension_operator(space, edge_fixed) @ (data * edge_fixed)
        missing = next(v for v in range(4) if v not in vertices)
        on_face = np.abs(bary[:, missing]) < 1e-14
        assert np.allclose(full[on_face], from_edge[on_face], atol=1e-12)


def _quadratic(x: np.ndarray) -> np.ndarray:
    """A vector quadratic field P(x), shape (n, gdim), with a full Hessian."""
    gdim = x.shape[1]
    rng = np.random.default_rng(7)
    hessian = rng.standard_normal((gdim, gdim, gdim))
    hessian = hessian + hessian.transpose(0, 2, 1)
    gradient = rng.standard_normal((gdim, gdim))
    return 0.1 * (0.5 * np.einsum("ni,cij,nj->nc", x, hessian, x) + x @ gradient.T + 0.3)


@pytest.mark.parametrize("tdim", [2, 3])
def test_matched_extension_continues_the_active_polynomial(tdim) -> None:
    """At q_s = 2, with D = P quadratic on the active cells: vertex_hessians is grad^2 P at
    their vertices, and on a layer cell whose fixed nodes are one facet F (shared with an
    active cell) the matched extension is P - P(v) lambda_v (v the vertex opposite F), while
    the hierarchical one is not (it has the Hessian of the homogeneous modes)."""
    from dolfinx_st.geometry.extension import extend_into_neighbour_layer, vertex_hessians

    if tdim == 2:
        m = dmesh.create_unit_square(MPI.COMM_SELF, 4, 4)
    else:
        m = dmesh.create_unit_cube(MPI.COMM_SELF, 3, 3, 3)
    space = BackgroundSpace(m, 2)
    x = space.dof_coordinates
    active = space.cell_vertices.mean(axis=1).sum(axis=1) < 0.45 * tdim
    owned_active = np.flatnonzero(active).astype(np.int32)
    fixed = np.zeros(space.num_dofs, dtype=np.bool_)
    fixed[space.cell_dofs[active].ravel()] = True
    P = _quadratic(x)
    values = np.where(fixed[:, None], P, 0.0)
    hessians, count = vertex_hessians(space, values, owned_active)
    vertices = np.unique(space.vertex_dofs[active])
    # the Hessian of P in physical coordinates: P is quadratic, finite differences are exact
    probe = np.zeros((1, tdim))
    second = np.empty((tdim, tdim, tdim))
    step = 0.5
    for i in range(tdim):
        for j in range(tdim):
            ei, ej = np.eye(tdim)[i] * step, np.eye(tdim)[j] * step
            second[:, i, j] = (
                _quadratic(probe + ei + ej)
                - _quadratic(probe + ei)
                - _quadratic(probe + ej)
                + _quadratic(probe)
            )[0] / step**2
    assert np.all(count[vertices] > 0)
    assert np.allclose(hessians[vertices], second[None], atol=1e-10)
    matched = extend_into_neighbour_layer(space, values, fixed, active, (hessians, count))
    hierarchical = extend_into_neighbour_layer(space, values, fixed, active)
    bary = space.node_barycentric
    checked = 0
    for c in np.flatnonzero(~active):
        pattern = fixed[space.cell_dofs[c]]
        free_vertices = np.flatnonzero(~pattern[: tdim + 1])
        if free_vertices.size != 1:
            continue
        v = free_vertices[0]
        on_facet = np.abs(bary[:, v]) < 1e-14
        if not np.array_equal(pattern, on_facet):
            continue  # more than the facet opposite v is fixed
        dofs = space.cell_dofs[c]
        expected = P[dofs] - P[dofs[v]][None, :] * bary[:, v][:, None]
        assert np.allclose(matched[dofs], expected, atol=1e-12)
        assert not np.allclose(hierarchical[dofs], expected, atol=1e-6)
        checked += 1
    assert checked > 0
    # active dofs unchanged, and nothing beyond the layer
    assert np.array_equal(matched[fixed], values[fixed])
    layer = ~active & fixed[space.cell_dofs].any(axis=1)
    beyond = np.ones(space.num_dofs, dtype=np.bool_)
    beyond[space.cell_dofs[layer | active].ravel()] = False
    assert np.all(matched[beyond] == 0.0)


def _sliver_pair() -> BackgroundSpace:
    """Two tetrahedra sharing the face F = (0, e_x, e_y): T_j below F, regular, and T_o a
    sliver above it (inradius / h = 0.011), its apex at height 0.05 beside F."""
    from basix.ufl import element

    x = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.3, 0.3, -0.8], [0.8, 0.8, 0.05]])
    cells = np.array([[0, 1, 2, 3], [0, 1, 2, 4]], dtype=np.int64)
    coordinates = element("Lagrange", "tetrahedron", 1, shape=(3,))
    return BackgroundSpace(dmesh.create_mesh(MPI.COMM_SELF, cells, coordinates, x.astype(float)), 2)


def test_matched_extension_does_not_fold_over_the_cut_neighbour() -> None:
    """The sphere3d fold in miniature: D quadratic on the active T_j, extended into the
    sliver T_o. Theta_h is valid on T_o with both extensions (det(I + grad D_o) > 1), but the
    polynomial extension of the hierarchical D_o folds over T_j (det < 0 there): the ghost
    penalty's pull-back Phi_o^{-1}(Phi_j(x_q)) has no solution at some points. The matched
    D_o = D_j - D_j(v) lambda_v differs from D_j by a linear term: no fold, every point has
    its pull-back."""
    from dolfinx_st._inverse_map import det_small
    from dolfinx_st.discretisation.patch_matrices import compute_patch_matrices
    from dolfinx_st.geometry.extension import extend_into_neighbour_layer, vertex_hessians

    space = _sliver_pair()
    j = int(np.argmin(space.cell_vertices[:, :, 2].min(axis=1)))  # the cell below F
    o = 1 - j
    active = np.arange(2) == j
    fixed = np.zeros(space.num_dofs, dtype=np.bool_)
    fixed[space.cell_dofs[j]] = True
    x = space.dof_coordinates
    P = -0.01 * np.stack(
        [
            0.3 * x[:, 0] * x[:, 1],
            -0.2 * x[:, 1] ** 2,
            x[:, 0] ** 2 + x[:, 1] ** 2 + 0.5 * x[:, 0] * x[:, 2],
        ],
        axis=1,
    )
    values = np.where(fixed[:, None], P, 0.0)
    hessians = vertex_hessians(space, values, np.array([j], dtype=np.int32))
    points = np.asarray(basix.make_quadrature(basix.CellType.tetrahedron, 6)[0])
    on_j = space.cell_vertices[j, 0] + points @ space.jacobians[j].T
    element = basix.create_element(
        basix.ElementFamily.P, basix.CellType.tetrahedron, 2, basix.LagrangeVariant.gll_warped
    )
    minimum = {}
    failed = {}
    for name, extra in (("hierarchical", None), ("matched", hessians)):
        D = extend_into_neighbour_layer(space, values, fixed, active, extra)
        dofs_o = D[space.cell_dofs[o]]
        for where, physical in (("T_o", None), ("T_j", on_j)):
            X = (
                points
                if physical is None
                else ((physical - space.cell_vertices[o, 0]) @ space.inverse_jacobians[o].T)
            )
            tab = space.element.tabulate(1, X)[1:, :, :, 0]
            grad = np.einsum("tqn,ng->qgt", tab, dofs_o) @ space.inverse_jacobians[o]
            minimum[name, where] = det_small(np.eye(3) + grad).min()
        pairs = np.array([[0, 1]], dtype=np.int32)
        _, report = compute_patch_matrices(element, space, pairs, deformation_values=D)
        failed[name] = report.failed_points
    assert minimum["hierarchical", "T_o"] > 1.0 and minimum["matched", "T_o"] > 1.0
    assert minimum["hierarchical", "T_j"] < 0.0 < 1.0 < minimum["matched", "T_j"]
    assert failed["hierarchical"] > 0
    assert failed["matched"] == 0


@pytest.mark.parametrize(
    ("extension", "expect_folds"), [("hierarchical", True), ("matched", False)]
)
def test_sphere3d_slab_has_no_fold_points_with_the_matched_extension(
    comm, extension, expect_folds
) -> None:
    """sphere3d k = 2, level 1, structured mesh, slab 7 of 8: the deformed-patch penalty's
    pull-back has no solution at 48 points (penalty time points summed) with the
    hierarchical layer extension and at none with the matched one (all slabs: 131 -> 0;
    the counts are global, the same on any number of ranks)."""
    from dolfinx_st.app.cases import load_case
    from dolfinx_st.app.meshes import create_box_mesh
    from dolfinx_st.discretisation.ghost_penalty import band_facets
    from dolfinx_st.discretisation.patch_matrices import compute_patch_matrices
    from dolfinx_st.geometry.mapping import SpaceTimeMapping
    from dolfinx_st.geometry.slab import gauss_legendre, time_slabs

    case = load_case("sphere3d")
    mesh = create_box_mesh(comm, *case.box, case.mesh_size(1), kind="structured")
    mapping = SpaceTimeMapping(mesh, 2, 2, blending="fe", layer_extension=extension)
    slab = list(time_slabs(case.t_end, case.num_slabs(1, exact=False), 2))[6]
    mapping.update(case.phi, slab)
    space = mapping.space
    _, pairs = band_facets(mesh, mapping.cut_cells, mapping.cut_cells | mapping.inside_cells)
    element = basix.create_element(
        basix.ElementFamily.P, basix.CellType.tetrahedron, 2, basix.LagrangeVariant.gll_warped
    )
    deformation = mapping.geometry.deformation_values
    times, _ = gauss_legendre(3)
    failed = 0
    for weights in slab.basis(times).T:
        d = np.einsum("t,tdg->dg", weights, deformation)
        _, report = compute_patch_matrices(element, space, pairs, deformation_values=d)
        failed += report.failed_points
    if expect_folds:
        assert failed == 48
    else:
        assert failed == 0
