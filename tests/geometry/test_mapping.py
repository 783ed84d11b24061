"""Tests for mapping: Theta_h = id + sum_i l_i(t) D_i for FE and smooth blending."""

from __future__ import annotations

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest
import ufl
from dolfinx import fem

from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.geometry.blending import FEBlending, SmoothBlending
from dolfinx_st.geometry.errors import geometry_error, mapping_errors
from dolfinx_st.geometry.mapping import IdentityMapping, SpaceTimeMapping
from dolfinx_st.geometry.slab import TimeSlab, time_slabs

EPS = np.finfo(np.float64).eps
BLENDINGS = [FEBlending(), SmoothBlending(0.05, 4)]
IDS = ["fe", "smooth"]


def _circle(x, t):
    return np.sqrt((x[0] - 0.48 - 0.3 * t) ** 2 + (x[1] - 0.51) ** 2) - 0.3123


def _sphere(x, t):
    return np.sqrt((x[0] - 0.48 - 0.3 * t) ** 2 + (x[1] - 0.51) ** 2 + (x[2] - 0.47) ** 2) - 0.3123


def _square(comm, h: float = 0.125):
    return create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], h, kind="structured")


def _global_max(comm, a) -> float:
    return comm.allreduce(float(np.max(np.abs(a), initial=0.0)), op=MPI.MAX)


def _touched_by(space, cells) -> np.ndarray:
    """Local dofs (ghosts included) that belong to one of ``cells`` on some rank."""
    v = dolfinx.la.vector(space.dof_index_map, bs=1)
    v.array[:] = 0.0
    np.add.at(v.array, space.cell_dofs[cells].ravel(), 1.0)
    v.scatter_reverse(dolfinx.la.InsertMode.add)
    v.scatter_forward()
    return v.array > 0


def _deformation(mapping) -> np.ndarray:
    """Dof values of all D_i, shape (T, num_dofs, gdim)."""
    g = mapping.space.gdim
    return np.stack([d.x.array.reshape(-1, g) for d in mapping.deformation])


@pytest.mark.parametrize("blending", BLENDINGS, ids=IDS)
@pytest.mark.parametrize(("dim", "qs", "qt"), [(2, 1, 1), (2, 2, 2), (2, 3, 2), (3, 2, 1)])
def test_identity_outside_active_cells(comm, blending, dim: int, qs: int, qt: int) -> None:
    if dim == 2:
        mesh, phi = _square(comm), _circle
    else:
        mesh, phi = create_box_mesh(comm, [0, 0, 0], [1, 1, 1], 0.25, kind="structured"), _sphere
    mapping = SpaceTimeMapping(mesh, qs, qt, blending=blending)
    mapping.update(phi, TimeSlab(0.0, 0.1, qt))
    space = mapping.space
    nown = space.num_owned_cells
    assert mapping.active_cells.shape == (space.num_cells,)
    assert np.array_equal(mapping.owned_active_cells, np.flatnonzero(mapping.active_cells[:nown]))
    if isinstance(blending, FEBlending):
        assert np.array_equal(mapping.active_cells, mapping.cut_cells)
    else:
        assert np.all(mapping.active_cells[mapping.cut_cells])
        b = blending(mapping.levelset.cell_values)
        assert np.array_equal(mapping.active_cells, mapping.cut_cells | np.any(b < 1, axis=(0, 2)))
    touched = _touched_by(space, mapping.owned_active_cells)
    if isinstance(blending, FEBlending):
        # E_1 extends into the cells sharing a dof with the active ones (one layer)
        layer = np.flatnonzero(np.any(touched[space.cell_dofs], axis=1))
        touched = _touched_by(space, layer[layer < nown].astype(np.int32))
    D = _deformation(mapping)
    assert D.shape == (qt + 1, space.num_dofs, dim)
    assert comm.allreduce(int(np.count_nonzero(D[:, ~touched])), op=MPI.SUM) == 0
    assert comm.allreduce(int(np.sum(~touched[: space.dof_index_map.size_local])), op=MPI.SUM) > 0
    Dt = mapping.deformation_at(0.037).x.array.reshape(-1, dim)
    assert np.all(Dt[~touched] == 0.0)
    if qs > 1:
        assert _global_max(comm, D[:, touched]) > 1e-4  # nontrivial inside the band
    else:
        assert _global_max(comm, D) <= 100 * EPS  # q_s = 1: Theta_h = id


@pytest.mark.parametrize("blending", BLENDINGS, ids=IDS)
@pytest.mark.parametrize("search", ["averaged", "cellwise"])
@pytest.mark.parametrize(("dim", "qs"), [(2, 2), (2, 3), (3, 2)])
def test_linear_levelset_is_exact(comm, blending, search, dim: int, qs: int) -> None:
    if dim == 2:
        mesh = _square(comm)

        def phi(x, t):
            return x[0] + 0.3 * x[1] - 0.4 - 0.2 * t
    else:
        mesh = create_box_mesh(comm, [0, 0, 0], [1, 1, 1], 0.25, kind="structured")

        def phi(x, t):
            return x[0] + 0.3 * x[1] - 0.2 * x[2] - 0.4 - 0.2 * t

    mapping = SpaceTimeMapping(mesh, qs, 2, blending=blending, search_direction=search)
    mapping.update(phi, TimeSlab(0.0, 0.5, 2))
    assert comm.allreduce(mapping.owned_active_cells.size, op=MPI.SUM) > 0
    assert _global_max(comm, _deformation(mapping)) <= 100 * EPS
    assert geometry_error(mapping, phi) <= 1e-13
    errs = mapping_errors(mapping, phi)
    assert errs["mapping_error"] <= 1e-12
    assert errs["deformation_gradient"] <= 1e-12
    assert errs["mapping_time_derivative"] <= 1e-12


@pytest.mark.parametrize("blending", BLENDINGS, ids=IDS)
def test_no_interface_gives_identity(comm, blending) -> None:
    def phi(x, t):
        return 5.0 + t + 0 * x[0]

    mapping = SpaceTimeMapping(_square(comm), 2, 2, blending=blending)
    mapping.update(phi, TimeSlab(0.0, 0.5, 2))
    assert not np.any(mapping.active_cells) and not np.any(mapping.cut_cells)
    assert mapping.owned_active_cells.size == 0
    assert mapping.distance_values.shape == (3, 0, 6)
    assert all(np.all(d.x.array == 0.0) for d in mapping.deformation)
    assert geometry_error(mapping, phi) == 0.0
    assert mapping_errors(mapping, phi) == {
        "mapping_error": 0.0,
        "deformation_gradient": 0.0,
        "mapping_time_derivative": 0.0,
    }


def _end_and_start(comm, blending, h: float):
    mapping = SpaceTimeMapping(_square(comm, h), 2, 2, blending=blending)
    first, second = time_slabs(0.2, 2, 2)
    mapping.update(_circle, first)
    end = mapping.deformation_at(first.t_end).x.array.copy()
    assert np.array_equal(end, mapping.deformation[-1].x.array)
    active = mapping.active_cells.copy()
    mapping.update(_circle, second)
    start = mapping.deformation_at(second.t_start).x.array.copy()
    assert np.array_equal(start, mapping.deformation[0].x.array)
    nown = mapping.space.num_owned_cells
    changed = comm.allreduce(int(np.sum(active[:nown] != mapping.active_cells[:nown])), op=MPI.SUM)
    return end, start, changed


def test_smooth_blending_is_continuous_across_slabs(comm) -> None:
    end, start, changed = _end_and_start(comm, SmoothBlending(0.05, 4), 1.0 / 16)
    assert changed > 0  # the active band moved: the check is not trivial
    assert _global_max(comm, end) > 1e-4
    assert _global_max(comm, end - start) <= 1e-13


def test_fe_blending_jump_across_slabs_is_finite(comm) -> None:
    end, start, changed = _end_and_start(comm, FEBlending(), 1.0 / 16)
    assert changed > 0
    jump = _global_max(comm, end - start)  # FE blending need not be continuous in time
    assert np.isfinite(jump)


def _checksums(comm, blending, search: str, ghost_mode) -> np.ndarray:
    mesh = create_box_mesh(
        comm, [0.0, 0.0], [1.0, 1.0], 0.125, kind="structured", ghost_mode=ghost_mode
    )
    mapping = SpaceTimeMapping(mesh, 2, 2, blending=blending, search_direction=search)
    mapping.update(_circle, TimeSlab(0.0, 0.1, 2))
    space = mapping.space
    nloc = space.dof_index_map.size_local
    D = _deformation(mapping)[:, :nloc]
    x = space.dof_coordinates[:nloc]
    w = 1.0 + x[:, 0] ** 2 + 0.5 * x[:, 1]
    local = np.concatenate(
        [
            np.sum(D**2, axis=(1, 2)),
            np.einsum("tdg,dg->t", D, x),
            np.einsum("tdg,d->t", D[..., :1], w),
        ]
    )
    return comm.allreduce(local, op=MPI.SUM), mapping


@pytest.mark.parametrize("blending", BLENDINGS, ids=IDS)
@pytest.mark.parametrize("search", ["averaged", "cellwise"])
@pytest.mark.parametrize(
    "ghost_mode",
    [dolfinx.mesh.GhostMode.shared_facet, dolfinx.mesh.GhostMode.none],
    ids=["facet", "none"],
)
def test_parallel_equals_serial(comm, blending, search: str, ghost_mode) -> None:
    total, mapping = _checksums(comm, blending, search, ghost_mode)
    expected, serial = _checksums(MPI.COMM_SELF, blending, search, ghost_mode)
    assert np.all(np.abs(expected[:3]) > 1e-6)
    np.testing.assert_allclose(total, expected, rtol=1e-12, atol=1e-15)
    # pointwise, ghosts included, by dof coordinates
    xs = serial.space.dof_coordinates
    x = mapping.space.dof_coordinates
    dist = np.linalg.norm(x[:, None, :] - xs[None, :, :], axis=2)
    match = np.argmin(dist, axis=1)
    assert np.max(dist[np.arange(x.shape[0]), match]) <= 1e-14
    np.testing.assert_allclose(
        _deformation(mapping), _deformation(serial)[:, match], rtol=0, atol=1e-14
    )


@pytest.mark.parametrize("blending", BLENDINGS, ids=IDS)
@pytest.mark.parametrize("qs", [2, 3])
def test_deformed_mesh(comm, blending, qs: int) -> None:
    mesh = _square(comm)
    slab = TimeSlab(0.0, 0.1, 2)
    mapping = SpaceTimeMapping(mesh, qs, 2, blending=blending)
    mapping.update(_circle, slab)
    t = 0.063
    moved = mapping.deformed_mesh(t)
    assert moved.geometry.cmaps[0].degree == qs
    D = mapping.deformation_at(t)
    # geometry nodes = undeformed P^qs geometry nodes + D evaluated there (by point evaluation)
    cmap = fem.coordinate_element(
        mesh.topology.cell_type, qs, int(mapping.space.element.lagrange_variant)
    )
    undeformed = fem.interpolate_geometry(mesh, cmap)
    nc = mapping.space.num_cells
    gdofs = np.asarray(moved.geometry.dofmaps[0][:nc])
    assert np.array_equal(gdofs, np.asarray(undeformed.geometry.dofmaps[0][:nc]))
    X = undeformed.geometry.x[gdofs.ravel()]
    cells = np.repeat(np.arange(nc, dtype=np.int32), gdofs.shape[1])
    expected = X[:, :2] + D.eval(X, cells)
    np.testing.assert_allclose(moved.geometry.x[gdofs.ravel(), :2], expected, rtol=0, atol=1e-14)
    # same through the P^qs dofs
    theta = mapping.mapping_at(t).x.array.reshape(-1, 2)
    np.testing.assert_allclose(
        moved.geometry.x[gdofs.ravel(), :2],
        theta[mapping.space.cell_dofs.ravel()],
        rtol=0,
        atol=1e-15,
    )
    assert _global_max(comm, D.x.array) > 1e-4
    # Theta_h fixes the boundary of the box, so the deformed mesh has the box area; each
    # deformed cell keeps a positive area close to the undeformed one
    one = fem.Constant(moved, 1.0)
    area = comm.allreduce(fem.assemble_scalar(fem.form(one * ufl.dx(domain=moved))), op=MPI.SUM)
    assert abs(area - 1.0) <= 1e-12
    V0 = fem.functionspace(moved, ("DG", 0))
    cell_area = fem.assemble_vector(fem.form(ufl.TestFunction(V0) * ufl.dx)).array
    nown = mapping.space.num_owned_cells
    h = 0.125
    assert np.all(cell_area[:nown] > 0)
    assert np.max(np.abs(cell_area[:nown] - h * h / 2), initial=0.0) <= 2 * h**3


def test_time_derivative_and_values_at(comm) -> None:
    mapping = SpaceTimeMapping(_square(comm), 2, 2, blending=SmoothBlending(0.05, 4))
    slab = TimeSlab(0.1, 0.2, 2)
    mapping.update(_circle, slab)
    t, step = 0.137, 1e-6
    fd = (mapping.deformation_at(t + step).x.array - mapping.deformation_at(t - step).x.array) / (
        2 * step
    )
    dt = mapping.deformation_time_derivative_at(t).x.array
    assert np.max(np.abs(fd - dt), initial=0.0) <= 1e-7 * max(1.0, np.max(np.abs(dt), initial=0.0))
    values = mapping.deformation_values_at(slab.to_reference([t]))[0]
    np.testing.assert_allclose(
        values.ravel(), mapping.deformation_at(t).x.array, rtol=0, atol=1e-15
    )
    for i, ti in enumerate(slab.time_nodes):
        np.testing.assert_allclose(
            mapping.deformation_at(ti).x.array, mapping.deformation[i].x.array, rtol=0, atol=1e-15
        )


def test_identity_mapping(comm) -> None:
    mesh = _square(comm)
    ident = IdentityMapping(mesh, 2, 2).update(_circle, TimeSlab(0.0, 0.1, 2))
    assert all(np.all(d.x.array == 0.0) for d in ident.deformation)
    lin_error = geometry_error(ident, _circle)
    mapped_error = geometry_error(
        SpaceTimeMapping(mesh, 2, 2).update(_circle, TimeSlab(0.0, 0.1, 2)), _circle
    )
    h = 0.125 * np.sqrt(2)
    assert 0 < lin_error <= h**2
    assert mapped_error < 0.2 * lin_error


@pytest.mark.parametrize("blending", BLENDINGS, ids=IDS)
def test_integer_valued_float_time_degree(comm, blending) -> None:
    # TimeSlab accepts time_degree=2.0 (it only checks int(q) == q), so the slab must work
    slab = TimeSlab(0.0, 0.1, 2.0)
    assert slab.num_nodes == 3 and isinstance(slab.num_nodes, int)
    reference = SpaceTimeMapping(_square(comm), 2, 2, blending=blending).update(
        _circle, TimeSlab(0.0, 0.1, 2)
    )
    mapping = SpaceTimeMapping(_square(comm), 2, 2, blending=blending).update(_circle, slab)
    for a, b in zip(mapping.deformation, reference.deformation, strict=True):
        assert np.array_equal(a.x.array, b.x.array)


def test_update_before_use_raises(comm) -> None:
    mapping = SpaceTimeMapping(_square(comm), 2, 2)
    assert not mapping.is_updated
    with pytest.raises(RuntimeError, match=r"call mapping.update\(levelset, slab\) first"):
        mapping.deformation_at(0.0)
    for name in (
        "geometry",
        "slab",
        "levelset",
        "cut_cells",
        "inside_cells",
        "active_cells",
        "owned_active_cells",
        "deformation",
        "timings",
        "num_distance_solves",
    ):
        with pytest.raises(RuntimeError, match="update"):
            getattr(mapping, name)
    for method in ("current_slab", "deformation_values_at", "deformed_mesh", "mapping_at"):
        with pytest.raises(RuntimeError, match="update"):
            getattr(mapping, method)(*([] if method == "current_slab" else [0.0]))


@pytest.mark.parametrize("blending", BLENDINGS, ids=IDS)
def test_slab_geometry_is_one_frozen_state(comm, blending) -> None:
    """update() builds one SlabGeometry; the public attributes read it; a new update replaces it."""
    import dataclasses

    from dolfinx_st.geometry.mapping import SlabGeometry

    mapping = SpaceTimeMapping(_square(comm), 2, 2, blending=blending)
    slab = TimeSlab(0.0, 0.1, 2)
    assert mapping.update(_circle, slab) is mapping
    state = mapping.geometry
    assert isinstance(state, SlabGeometry)
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.slab = slab  # type: ignore[misc]
    assert mapping.slab is slab and mapping.levelset is state.levelset
    assert mapping.cut_cells is state.cut_cells and mapping.active_cells is state.active_cells
    assert all(d is e for d, e in zip(mapping.deformation, state.deformation, strict=True))
    # the stacked dof values are the Functions' values, bit for bit, and read-only
    assert np.array_equal(state.deformation_values, _deformation(mapping))
    assert not state.deformation_values.flags.writeable
    assert state.num_clamped_nodes == 0
    assert state.num_distance_solves == 3 * state.owned_active_cells.size * 6
    assert set(state.timings) == {
        "levelset",
        "active_cells",
        "search_direction",
        "distance",
        "averaging",
    }
    assert not hasattr(mapping, "search_direction_values")
    mapping.update(_circle, TimeSlab(0.1, 0.2, 2))
    assert mapping.geometry is not state and state.slab is slab  # the old state is untouched


def test_bad_input_raises(comm) -> None:
    mesh = _square(comm)
    with pytest.raises(ValueError):
        SpaceTimeMapping(mesh, 0, 2)
    with pytest.raises(ValueError):
        SpaceTimeMapping(mesh, 2, 0)
    with pytest.raises(ValueError):
        SpaceTimeMapping(mesh, 2, 2, search_direction="foo")
    with pytest.raises(ValueError):
        SpaceTimeMapping(mesh, 2, 2, max_distance_ratio=0.0)
    quads = dolfinx.mesh.create_unit_square(
        comm, 4, 4, cell_type=dolfinx.mesh.CellType.quadrilateral
    )
    with pytest.raises(ValueError):
        SpaceTimeMapping(quads, 2, 2)
    mapping = SpaceTimeMapping(mesh, 2, 2)
    with pytest.raises(ValueError):
        mapping.update(_circle, TimeSlab(0.0, 0.1, 3))
    with pytest.raises(ValueError):
        SmoothBlending(0.0, 4)
    with pytest.raises(ValueError):
        SmoothBlending(0.1, 0)


def test_blending_by_name_is_the_blending_object():
    """``blending="fe"`` / ``"smooth"`` give the same Θ_h as the objects; others raise."""
    from dolfinx_st.geometry.slab import TimeSlab

    mesh = create_box_mesh(MPI.COMM_WORLD, (-1.0, -1.0), (1.0, 1.0), 0.5)

    def phi(x, t):
        return x[0] ** 2 + x[1] ** 2 - 0.5 + 0.1 * t

    slab = TimeSlab(0.0, 0.1, 2)
    for name, obj in (("fe", FEBlending()), ("smooth", SmoothBlending())):
        by_name = SpaceTimeMapping(mesh, 2, 2, blending=name)
        by_object = SpaceTimeMapping(mesh, 2, 2, blending=obj)
        by_name.update(phi, slab)
        by_object.update(phi, slab)
        for a, b in zip(by_name.deformation, by_object.deformation, strict=True):
            assert np.any(a.x.array != 0.0)
            np.testing.assert_array_equal(a.x.array, b.x.array)
    with pytest.raises(ValueError, match="blending must be 'fe', 'smooth'"):
        SpaceTimeMapping(mesh, 2, 2, blending="linear")
    with pytest.raises(TypeError, match="blending must be"):
        SpaceTimeMapping(mesh, 2, 2, blending=0.1)
