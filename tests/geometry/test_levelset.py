"""Tests for levelset: phi_h (space-time interpolant) and phi_lin (vertex values)."""

from __future__ import annotations

import itertools

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.geometry.levelset import SpaceTimeLevelSet, evaluate_levelset
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import TimeSlab
from dolfinx_st.geometry.space import BackgroundSpace

EPS = np.finfo(np.float64).eps


def _mesh(comm, dim: int):
    if dim == 2:
        return create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], 0.25, kind="structured")
    return create_box_mesh(comm, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 0.5, kind="structured")


def _polynomial(dim: int, qs: int, qt: int, seed: int):
    """phi(x, t) = sum c_{a,k} x^a t^k, |a| <= qs, k <= qt; returns (phi, sum |c|)."""
    rng = np.random.default_rng(seed)
    terms = [
        (a, k, rng.uniform(-1, 1))
        for a in itertools.product(range(qs + 1), repeat=dim)
        if sum(a) <= qs
        for k in range(qt + 1)
    ]

    def phi(x, t):
        out = np.zeros(x.shape[1])
        for a, k, c in terms:
            out += c * np.prod([x[j] ** a[j] for j in range(dim)], axis=0) * t**k
        return out

    return phi, sum(abs(c) for _, _, c in terms)


def _random_points_in_owned_cells(space: BackgroundSpace, per_cell: int, seed: int):
    """Random reference points (barycentric) in every owned cell, and their physical points."""
    rng = np.random.default_rng(seed)
    tdim = space.tdim
    nc = space.num_owned_cells
    bary = rng.dirichlet(np.ones(tdim + 1), size=(nc, per_cell))
    ref = bary[..., 1:]
    x = space.push_forward(np.arange(nc), ref)
    return (
        np.repeat(np.arange(nc, dtype=np.int32), per_cell),
        ref.reshape(-1, tdim),
        x.reshape(-1, tdim),
    )


CASES = [(2, qs, qt) for qs in (1, 2, 3, 4) for qt in (1, 2, 3)] + [
    (3, qs, qt) for qs in (1, 2, 3) for qt in (1, 2)
]


@pytest.mark.parametrize(("dim", "qs", "qt"), CASES)
def test_phi_h_reproduces_space_time_polynomials(comm, dim: int, qs: int, qt: int) -> None:
    mesh = _mesh(comm, dim)
    space = BackgroundSpace(mesh, qs)
    slab = TimeSlab(0.1, 0.35, qt)
    phi, scale = _polynomial(dim, qs, qt, seed=100 * dim + 10 * qs + qt)
    ls = SpaceTimeLevelSet(space, phi, slab)
    assert ls.nodal_values.shape == (qt + 1, space.num_dofs)
    cells, ref, x = _random_points_in_owned_cells(space, 3, seed=qs + qt)
    x3 = np.zeros((x.shape[0], 3))
    x3[:, :dim] = x
    tab = space.element.tabulate(0, ref)[0, :, :, 0]  # (npts, ndofs)
    worst = 0.0
    for t in np.concatenate([slab.time_nodes, np.random.default_rng(1).uniform(0.1, 0.35, 3)]):
        exact = phi(x3.T, t)
        f = ls.function_at(t)
        via_eval = f.eval(x3, cells)[:, 0]
        via_tab = np.einsum("pk,pk->p", tab, f.x.array[space.cell_dofs[cells]])
        worst = max(worst, np.max(np.abs(via_eval - exact), initial=0.0))
        worst = max(worst, np.max(np.abs(via_tab - exact), initial=0.0))
    worst = comm.allreduce(worst, op=MPI.MAX)
    assert worst <= 1e-12 * scale


@pytest.mark.parametrize(("dim", "qs", "qt"), [(2, 1, 1), (2, 2, 2), (2, 4, 3), (3, 3, 2)])
def test_phi_h_at_time_nodes_is_interpolant(comm, dim: int, qs: int, qt: int) -> None:
    mesh = _mesh(comm, dim)
    space = BackgroundSpace(mesh, qs)
    slab = TimeSlab(0.0, 0.2, qt)

    def phi(x, t):
        return np.sin(3 * x[0] - t) * np.cos(2 * x[1] + 5 * t) + x[dim - 1] ** 5

    ls = SpaceTimeLevelSet(space, phi, slab)
    for i, t in enumerate(slab.time_nodes):
        exact = evaluate_levelset(phi, space.dof_coordinates, t)
        assert np.array_equal(ls.nodal_values[i], exact)
        assert np.array_equal(ls.function(i).x.array, exact)
        np.testing.assert_allclose(ls.function_at(t).x.array, exact, rtol=0, atol=10 * EPS)


@pytest.mark.parametrize(
    ("dim", "qs", "qt"), [(2, 1, 1), (2, 2, 2), (2, 3, 1), (3, 2, 2), (3, 3, 3)]
)
def test_phi_lin_equals_phi_h_at_vertices(comm, dim: int, qs: int, qt: int) -> None:
    mesh = _mesh(comm, dim)
    space = BackgroundSpace(mesh, qs)
    slab = TimeSlab(0.0, 0.2, qt)

    def phi(x, t):
        return np.exp(x[0] - 0.5 * x[1]) * (1 + t) - 1.7 + x[dim - 1] ** 2 * t

    ls = SpaceTimeLevelSet(space, phi, slab)
    tdim = space.tdim
    # the first tdim + 1 cell dofs sit at the cell vertices
    np.testing.assert_allclose(
        space.dof_coordinates[space.vertex_dofs], space.cell_vertices, rtol=0, atol=10 * EPS
    )
    vv = ls.vertex_values
    assert vv.shape == (qt + 1, space.num_cells, tdim + 1)
    for i, t in enumerate(slab.time_nodes):
        assert np.array_equal(vv[i], ls.nodal_values[i][space.cell_dofs[:, : tdim + 1]])
        x = space.cell_vertices.reshape(-1, tdim)
        exact = evaluate_levelset(phi, x, t).reshape(space.num_cells, tdim + 1)
        np.testing.assert_allclose(vv[i], exact, rtol=0, atol=1e-14 * np.max(np.abs(exact)))
        # the P1 Function phi_lin_i has the same values at the vertices
        lin = ls.linear_function(i)
        p1 = lin.function_space
        lin_dofs = np.asarray(p1.dofmap.list[: space.num_cells])
        assert np.array_equal(lin.x.array[lin_dofs], vv[i])
        p1_x = p1.tabulate_dof_coordinates()[:, :tdim]
        np.testing.assert_allclose(
            lin.x.array, evaluate_levelset(phi, p1_x, t), rtol=0, atol=1e-14 * np.max(np.abs(exact))
        )
    # phi_lin(v, t) in time: nodal interpolation of the vertex values
    np.testing.assert_allclose(
        ls.vertex_values_at(slab.tau), vv, rtol=0, atol=1e-14 * np.abs(vv).max()
    )
    tau = np.array([0.13, 0.71])
    expected = np.einsum("im,icv->mcv", slab.basis(tau), vv)
    np.testing.assert_allclose(
        ls.vertex_values_at(tau), expected, rtol=0, atol=1e-14 * np.abs(vv).max()
    )


def test_phi_lin_is_linear_interpolant_inside_cells(comm) -> None:
    mesh = _mesh(comm, 2)
    space = BackgroundSpace(mesh, 3)
    slab = TimeSlab(0.0, 1.0, 1)

    def phi(x, t):
        return x[0] ** 3 - x[1] ** 2 + t

    ls = SpaceTimeLevelSet(space, phi, slab)
    cells, ref, x = _random_points_in_owned_cells(space, 2, seed=5)
    lin = ls.linear_function(1)
    x3 = np.zeros((x.shape[0], 3))
    x3[:, :2] = x
    bary = np.column_stack([1 - ref.sum(axis=1), ref])
    expected = np.einsum("pv,pv->p", bary, ls.vertex_values[1][cells])
    err = np.max(np.abs(lin.eval(x3, cells)[:, 0] - expected), initial=0.0)
    assert comm.allreduce(err, op=MPI.MAX) <= 1e-14


def _all_raised(comm, func) -> tuple[int, str]:
    raised, message = 0, ""
    try:
        func()
    except ValueError as err:
        raised, message = 1, str(err)
    return comm.allreduce(raised, op=MPI.SUM), message


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_phi_raises_on_every_rank(comm, bad: float) -> None:
    mesh = create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], 0.125, kind="structured")
    space = BackgroundSpace(mesh, 2)
    slab = TimeSlab(0.0, 0.1, 2)

    def phi(x, t):
        out = x[0] + x[1] - 1.0
        out[(x[0] > 0.9) & (x[1] > 0.9) & (t > 0.05)] = bad
        return out

    # only ranks holding points with x > 0.9, y > 0.9 see the bad value
    local = int(np.any((space.dof_coordinates[:, 0] > 0.9) & (space.dof_coordinates[:, 1] > 0.9)))
    assert comm.allreduce(local, op=MPI.SUM) >= 1
    count, message = _all_raised(comm, lambda: SpaceTimeLevelSet(space, phi, slab))
    assert count == comm.size
    assert "NaN or inf" in message
    mapping = SpaceTimeMapping(mesh, 2, 2)
    count, _ = _all_raised(comm, lambda: mapping.update(phi, slab))
    assert count == comm.size


def test_levelset_wrong_shape_raises() -> None:
    pts = np.random.default_rng(0).random((5, 2))
    with pytest.raises(ValueError, match="returned 4 values for 5 points"):
        evaluate_levelset(lambda x, t: x[0, :4], pts, 0.0)
    # any shape with n entries is accepted and flattened
    out = evaluate_levelset(lambda x, t: x[0][:, None], pts, 0.0)
    assert out.shape == (5,)
    assert np.array_equal(out, pts[:, 0])


# --- level sets given as dolfinx Functions or UFL expressions -------------------------


def _kite_setup(comm, k: int = 2):
    from dolfinx_st.app.cases import load_case

    case = load_case("kite")
    mesh = create_box_mesh(comm, *case.box, h=0.45)
    return case, mesh, TimeSlab(0.25, 0.375, k)


def _max_diff(comm, a, b) -> float:
    return comm.allreduce(float(np.max(np.abs(a - b), initial=0.0)), op=MPI.MAX)


@pytest.mark.parametrize("same_space", [True, False], ids=["mapping-space", "own-space"])
def test_levelset_from_functions_equals_callable(comm, same_space) -> None:
    """phi given as one Function per time node (the kite, interpolated at t_i) gives the
    callable's phi_h and D_i to rounding."""
    from dolfinx import fem

    case, mesh, slab = _kite_setup(comm)
    reference = SpaceTimeMapping(mesh, 2, 2).update(case.levelset, slab)
    mapping = SpaceTimeMapping(mesh, 2, 2)
    space = mapping.space.scalar_space if same_space else fem.functionspace(mesh, ("Lagrange", 2))
    functions = []
    for t in slab.time_nodes:
        f = fem.Function(space)
        f.interpolate(lambda x, t=t: case.levelset(x, t))
        functions.append(f)
    mapping.update(functions, slab)
    assert _max_diff(comm, mapping.levelset.nodal_values, reference.levelset.nodal_values) <= (
        10 * EPS
    )
    assert np.array_equal(mapping.cut_cells, reference.cut_cells)
    d = _max_diff(comm, mapping.geometry.deformation_values, reference.geometry.deformation_values)
    assert d <= 1e-13


def test_levelset_from_static_function(comm) -> None:
    from dolfinx import fem

    def phi(x, t):
        return np.sqrt((x[0] - 0.5) ** 2 + (x[1] - 0.5) ** 2) - 0.3 + 0 * t

    mesh = _mesh(comm, 2)
    slab = TimeSlab(0.0, 0.1, 2)
    space = BackgroundSpace(mesh, 2)
    f = fem.Function(space.scalar_space)
    f.interpolate(lambda x: phi(x, 0.0))
    from_function = SpaceTimeLevelSet(space, f, slab)
    from_callable = SpaceTimeLevelSet(space, phi, slab)
    assert _max_diff(comm, from_function.nodal_values, from_callable.nodal_values) <= 10 * EPS
    # static: the same phi_h,i at every time node
    assert np.array_equal(from_function.nodal_values[0], from_function.nodal_values[-1])


@pytest.mark.parametrize("explicit_time", [True, False])
def test_levelset_from_ufl_expression_equals_callable(comm, explicit_time) -> None:
    """The kite as a UFL expression in SpatialCoordinate and a Constant t."""
    import ufl
    from dolfinx import fem

    case, mesh, slab = _kite_setup(comm)
    x = ufl.SpatialCoordinate(mesh)
    t = fem.Constant(mesh, 0.0)
    rho = (1.0 - x[1] ** 2) * t
    expr = ufl.sqrt((x[0] - rho) ** 2 + x[1] ** 2) - 1.0
    reference = SpaceTimeMapping(mesh, 2, 2).update(case.levelset, slab)
    mapping = SpaceTimeMapping(mesh, 2, 2)
    mapping.update(expr, slab, time=t if explicit_time else None)
    assert _max_diff(comm, mapping.levelset.nodal_values, reference.levelset.nodal_values) <= (
        10 * EPS
    )
    d = _max_diff(comm, mapping.geometry.deformation_values, reference.geometry.deformation_values)
    assert d <= 1e-13
    assert float(t.value) == slab.t_end


def test_levelset_input_errors(comm) -> None:
    import ufl
    from dolfinx import fem

    mesh = _mesh(comm, 2)
    space = BackgroundSpace(mesh, 2)
    slab = TimeSlab(0.0, 0.1, 2)
    f = fem.Function(space.scalar_space)
    with pytest.raises(ValueError, match="q_t \\+ 1 = 3"):
        SpaceTimeLevelSet(space, [f, f], slab)
    x = ufl.SpatialCoordinate(mesh)
    with pytest.raises(ValueError, match="time=t"):
        SpaceTimeLevelSet(space, x[0] - 0.5, slab)
    f.x.array[:] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        SpaceTimeLevelSet(space, f, slab)
    other = create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], 0.5, kind="structured")
    g = fem.Function(fem.functionspace(other, ("Lagrange", 2)))
    with pytest.raises(ValueError, match="background mesh"):
        SpaceTimeLevelSet(space, g, slab)


@pytest.mark.parametrize(("dim", "qs", "qt"), [(2, 1, 1), (2, 2, 2), (2, 4, 1), (3, 2, 1)])
def test_projection_reproduces_polynomials_of_degree_qs(comm, dim: int, qs: int, qt: int) -> None:
    """Pi_T of a P^{q_s} polynomial is the polynomial, so the average equals the interpolant."""
    space = BackgroundSpace(_mesh(comm, dim), qs)
    slab = TimeSlab(0.1, 0.35, qt)
    phi, scale = _polynomial(dim, qs, qt, seed=7 * qs + qt)
    interpolated = SpaceTimeLevelSet(space, phi, slab)
    projected = SpaceTimeLevelSet(space, phi, slab, approximation="projection")
    d = np.max(np.abs(projected.nodal_values - interpolated.nodal_values), initial=0.0)
    assert comm.allreduce(d, op=MPI.MAX) <= 1e-12 * scale


def _p1_area(ls: SpaceTimeLevelSet, comm) -> float:
    """|{phi_lin < 0}| at the first time node, from the exact cut of each P1 triangle."""
    from dolfinx_st.integration.rules import negative_part_simplices

    space = ls.space
    owned = space.num_owned_cells
    _, volumes = negative_part_simplices(ls.vertex_values[0, :owned])
    det = np.abs(np.linalg.det(space.jacobians[:owned]))
    return comm.allreduce(float(volumes.sum(axis=1) @ det), op=MPI.SUM)


@pytest.mark.parametrize("level", [0, 1])
def test_projection_removes_the_interpolants_area_bias(comm, level: int) -> None:
    """P1 domain of the circle's distance function: the interpolant of the convex r - R lies
    above it, so {phi_lin < 0} is too small by O(h^2); the averaged projection is not biased.
    """
    h = 0.1 / 2**level
    mesh = create_box_mesh(comm, [-1.0, -1.0], [1.0, 1.0], h, kind="structured")
    space = BackgroundSpace(mesh, 1)
    slab = TimeSlab(0.0, 0.1, 1)

    def phi(x, t):
        return np.hypot(x[0] - 0.01, x[1] + 0.02) - 0.6

    areas = {
        a: _p1_area(SpaceTimeLevelSet(space, phi, slab, approximation=a), comm)
        for a in ("interpolation", "projection")
    }
    exact = np.pi * 0.6**2
    err_interp = exact - areas["interpolation"]
    err_proj = abs(exact - areas["projection"])
    assert err_interp > 0.1 * h**2  # inwards, O(h^2)
    assert err_proj < 0.1 * err_interp


def test_projection_input_errors(comm) -> None:
    from dolfinx import fem

    space = BackgroundSpace(_mesh(comm, 2), 2)
    slab = TimeSlab(0.0, 0.1, 2)
    with pytest.raises(ValueError, match="'interpolation' or 'projection'"):
        SpaceTimeLevelSet(space, lambda x, t: x[0], slab, approximation="nodal")
    with pytest.raises(ValueError, match="needs the level set as a callable"):
        SpaceTimeLevelSet(space, fem.Function(space.scalar_space), slab, approximation="projection")
    with pytest.raises(ValueError, match="levelset_approximation"):
        SpaceTimeMapping(space.mesh, 2, 2, levelset_approximation="exact")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="NaN"):
        SpaceTimeLevelSet(space, lambda x, t: x[0] / 0.0 * 0.0, slab, approximation="projection")


def test_projection_with_a_rank_that_owns_no_cells(comm) -> None:
    """Every cell on rank 0: the other ranks take part in the collective calls with no
    cells, and the projection of a P^2 level set is still its interpolant."""
    import basix.ufl
    import dolfinx

    if comm.size == 1:
        pytest.skip("needs several ranks")
    if comm.rank == 0:
        x = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
        cells = np.array([[0, 1, 2], [1, 3, 2]], dtype=np.int64)
    else:
        x = np.zeros((0, 2))
        cells = np.zeros((0, 3), dtype=np.int64)

    def to_rank_0(comm_, nparts, graph, ghosting):
        return dolfinx.graph.adjacencylist(np.zeros((graph.num_nodes, 1), np.int32))._cpp_object

    partitioner = dolfinx.mesh.create_cell_partitioner(to_rank_0, dolfinx.mesh.GhostMode.none, 2)
    element = basix.ufl.element("Lagrange", "triangle", 1, shape=(2,))
    mesh = dolfinx.mesh.create_mesh(comm, cells, element, x, partitioner=partitioner)
    space = BackgroundSpace(mesh, 2)
    assert comm.allreduce(space.num_owned_cells, op=MPI.SUM) == 2
    assert (space.num_owned_cells == 0) == (comm.rank != 0)
    slab = TimeSlab(0.0, 0.1, 1)

    def phi(x, t):
        return x[0] ** 2 + x[1] - 0.5 + t

    projected = SpaceTimeLevelSet(space, phi, slab, approximation="projection")
    interpolated = SpaceTimeLevelSet(space, phi, slab)
    d = np.max(np.abs(projected.nodal_values - interpolated.nodal_values), initial=0.0)
    assert comm.allreduce(d, op=MPI.MAX) <= 1e-12
