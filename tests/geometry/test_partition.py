"""The balanced distribution of a mesh for a moving domain (``rebalance_mesh``).

Facts checked: the strips balance the active cells at every sample time (measured on the
new mesh, independently of the partitioner's own estimate); the new mesh has the same
cells; and a projection on it gives the errors of the given distribution to rounding.
On one rank the mesh comes back unchanged.
"""

from __future__ import annotations

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st.app.levels import make_blending
from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.discretisation.projection import SpaceTimeL2Projection
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.partition import active_cell_samples, rebalance_mesh
from dolfinx_st.geometry.slab import time_slabs

T_END = 0.5


def _updown(x, t):
    """A disc moving up and down through the box (as ngsxfem's circle_updown)."""
    return np.sqrt(x[0] ** 2 + (x[1] - 0.4 * np.sin(2 * np.pi * t)) ** 2) - 0.35


def _solution(x, t):
    return np.cos(x[0]) * np.sin(x[1] + t)


def _max_over_mean(mesh, times):
    active = active_cell_samples(mesh, _updown, times)
    loads = np.array(mesh.comm.allgather(active.sum(axis=1)))  # (ranks, samples)
    mean = loads.mean(axis=0)
    return float(np.max(loads.max(axis=0) / mean))


@pytest.fixture(scope="module")
def meshes():
    comm = MPI.COMM_WORLD
    mesh = create_box_mesh(comm, (-0.6, -1.0), (0.6, 1.0), 0.1)
    new, info = rebalance_mesh(mesh, _updown, 0.0, T_END, threshold=0.0, min_gain=1.0)
    return mesh, new, info


def test_strips_balance_every_sample_time(meshes):
    mesh, new, info = meshes
    comm = mesh.comm
    times = np.linspace(0.0, T_END, 9)
    if comm.size == 1:
        assert new is mesh and info["redistributed"] == 0.0
        assert _max_over_mean(new, times) == 1.0
        return
    assert info["redistributed"] == 1.0
    assert info["imbalance"] <= info["imbalance_before"]
    # measured on the new distribution at times between the partitioner's samples
    assert _max_over_mean(new, times) < 1.08
    cells = new.topology.index_map(2)
    assert cells.size_global == mesh.topology.index_map(2).size_global
    assert cells.num_ghosts > 0  # shared-facet ghosts for the ghost penalty


def test_projection_on_the_new_distribution_gives_the_same_errors(meshes):
    mesh, new, _ = meshes

    def errors(m):
        mapping = SpaceTimeMapping(m, 1, 1, blending=make_blending("fe"))
        projection = SpaceTimeL2Projection(mapping, 1, 1, gamma=0.05)
        total = 0.0
        for slab in time_slabs(T_END, 2, 1):
            mapping.update(_updown, slab)
            result = projection.solve(_solution)
            total += result.error_squared
        return total, result.final_error_squared

    before, after = errors(mesh), errors(new)
    assert before[0] > 0.0
    np.testing.assert_allclose(after, before, rtol=1e-10)


def test_bad_interval_raises():
    mesh = create_box_mesh(MPI.COMM_WORLD, (0.0, 0.0), (1.0, 1.0), 0.5)
    with pytest.raises(ValueError, match="t_end > t_start"):
        rebalance_mesh(mesh, _updown, 0.5, 0.5)
