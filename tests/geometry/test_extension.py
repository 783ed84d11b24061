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
