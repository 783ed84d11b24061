"""Tests for dolfinx_st.geometry.averaging: the MPI-aware Oswald average (sum and count)."""

from __future__ import annotations

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest
from dolfinx import fem

from dolfinx_st.geometry.averaging import oswald_average
from dolfinx_st.geometry.space import BackgroundSpace

EPS = np.finfo(np.float64).eps


def _mesh(comm, dim: int = 2):
    if dim == 2:
        return dolfinx.mesh.create_unit_square(comm, 4, 4)
    return dolfinx.mesh.create_unit_cube(comm, 2, 2, 2)


def _owned(space: BackgroundSpace) -> np.ndarray:
    return np.arange(space.num_owned_cells)


@pytest.mark.parametrize(("dim", "qs"), [(2, 1), (2, 2), (2, 3), (3, 2)])
def test_reproduces_continuous_field(comm, dim: int, qs: int) -> None:
    space = BackgroundSpace(_mesh(comm, dim), qs)
    f = fem.Function(space.scalar_space)
    f.interpolate(lambda x: np.sin(2 * x[0] + 1) * np.cos(3 * x[1]) + x[2] ** 2 + 2.0)
    g = fem.Function(space.scalar_space)
    g.interpolate(lambda x: x[0] ** 2 - 5 * x[1])
    cells = _owned(space)
    cell_dofs = space.cell_dofs[cells]
    values = np.stack(
        [f.x.array[cell_dofs], -3 * f.x.array[cell_dofs], g.x.array[cell_dofs]], axis=-1
    )
    averaged, count = oswald_average(space.dof_index_map, cell_dofs, values)
    assert averaged.shape == (space.num_dofs, 3) and count.shape == (space.num_dofs,)
    scale = np.max(np.abs(values), initial=1.0)
    # every dof, ghosts included
    np.testing.assert_allclose(averaged[:, 0], f.x.array, rtol=0, atol=1e-14 * scale)
    np.testing.assert_allclose(averaged[:, 1], -3 * f.x.array, rtol=0, atol=1e-14 * scale)
    np.testing.assert_allclose(averaged[:, 2], g.x.array, rtol=0, atol=1e-14 * scale)
    # count = number of cells (on all ranks) holding the dof; sum over owned dofs is nc * nn
    assert np.all(count >= 1) and np.all(count == np.round(count))
    nloc = space.dof_index_map.size_local
    total = comm.allreduce(float(count[:nloc].sum()), op=MPI.SUM)
    num_cells = space.mesh.topology.index_map(dim).size_global
    assert total == num_cells * space.cell_dofs.shape[1]


def test_subset_leaves_untouched_dofs_zero(comm) -> None:
    qs = 2
    space = BackgroundSpace(_mesh(comm), qs)
    midpoints = space.cell_vertices[: space.num_owned_cells].mean(axis=1)
    cells = np.flatnonzero(midpoints[:, 0] < 0.5)  # the cells in [0, 1/2] x [0, 1]
    cell_dofs = space.cell_dofs[cells]
    f = fem.Function(space.scalar_space)
    f.interpolate(lambda x: 1.0 + x[0] + x[1] ** 2)
    averaged, count = oswald_average(
        space.dof_index_map, cell_dofs, f.x.array[cell_dofs][..., None]
    )
    x = space.dof_coordinates
    touched = x[:, 0] <= 0.5 + 1e-12
    assert np.array_equal(count > 0, touched)
    assert np.all(averaged[~touched] == 0.0) and np.all(count[~touched] == 0.0)
    np.testing.assert_allclose(averaged[touched, 0], f.x.array[touched], rtol=0, atol=1e-14 * 3)
    # each selected cell contributes one count per node
    nloc = space.dof_index_map.size_local
    num_left = comm.allreduce(cells.size, op=MPI.SUM)
    assert num_left == 16
    assert comm.allreduce(float(count[:nloc].sum()), op=MPI.SUM) == num_left * 6
    # an empty subset gives zero everywhere
    averaged, count = oswald_average(space.dof_index_map, cell_dofs[:0], np.zeros((0, 6, 2)))
    assert averaged.shape == (space.num_dofs, 2)
    assert np.all(averaged == 0.0) and np.all(count == 0.0)


def _discontinuous_values(space: BackgroundSpace, cells: np.ndarray) -> np.ndarray:
    """Per-cell nodal values from the cell midpoint and the node: rank independent."""
    mid = space.cell_vertices[cells].mean(axis=1)  # (n, 2)
    xn = space.dof_coordinates[space.cell_dofs[cells]]  # (n, nn, 2)
    a = np.sin(3 * mid[:, 0] + 5 * mid[:, 1])[:, None]
    b = np.cos(7 * mid[:, 0] - 2 * mid[:, 1])[:, None]
    v0 = a * (1 + xn[..., 0] ** 2) + b * xn[..., 1]
    v1 = b - a * xn[..., 0] * xn[..., 1]
    return np.stack([v0, v1], axis=-1)


def _averaged_discontinuous(comm, qs: int, subset: bool):
    space = BackgroundSpace(dolfinx.mesh.create_unit_square(comm, 5, 4), qs)
    cells = _owned(space)
    if subset:
        mid = space.cell_vertices[cells].mean(axis=1)
        cells = cells[np.hypot(mid[:, 0] - 0.45, mid[:, 1] - 0.55) < 0.3]
    values = _discontinuous_values(space, cells)
    averaged, count = oswald_average(space.dof_index_map, space.cell_dofs[cells], values)
    jump = float(np.max(np.abs(values - averaged[space.cell_dofs[cells]]), initial=0.0))
    return space, averaged, count, jump


@pytest.mark.parametrize("qs", [1, 2, 3])
@pytest.mark.parametrize("subset", [False, True])
def test_parallel_equals_serial(comm, qs: int, subset: bool) -> None:
    space, averaged, count, _ = _averaged_discontinuous(comm, qs, subset)
    serial_space, serial, serial_count, jump = _averaged_discontinuous(MPI.COMM_SELF, qs, subset)
    # the field really is discontinuous: the average differs from the cell values
    assert jump > 1e-2
    # global checksum over owned dofs against the serial one
    nloc = space.dof_index_map.size_local
    x = space.dof_coordinates[:nloc]
    w = 1.0 + x[:, 0] + 2 * x[:, 1] ** 2
    local = np.array([w @ averaged[:nloc, 0], w @ averaged[:nloc, 1], count[:nloc].sum()])
    total = comm.allreduce(local, op=MPI.SUM)
    xs = serial_space.dof_coordinates
    ws = 1.0 + xs[:, 0] + 2 * xs[:, 1] ** 2
    expected = np.array([ws @ serial[:, 0], ws @ serial[:, 1], serial_count.sum()])
    np.testing.assert_allclose(total, expected, rtol=1e-12, atol=1e-14)
    # pointwise on every local dof (ghosts included), matched by coordinates
    dist = np.linalg.norm(space.dof_coordinates[:, None, :] - xs[None, :, :], axis=2)
    match = np.argmin(dist, axis=1)
    assert np.max(dist[np.arange(dist.shape[0]), match]) <= 1e-14
    np.testing.assert_allclose(averaged, serial[match], rtol=0, atol=1e-13)
    assert np.array_equal(count, serial_count[match])
