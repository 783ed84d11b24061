"""Hard geometries in the geometry layer: merging and vanishing domains (distance
limiter), a domain leaving the background box, and the ideal-distance Newton check.

Every error and warning is collective: the same on every rank.
"""

from __future__ import annotations

import warnings

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.geometry.distance import DistanceNewtonError, clamp_distances
from dolfinx_st.geometry.errors import (
    IdealDistanceError,
    geometry_error,
    ideal_distance,
    mapping_errors,
)
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import TimeSlab

ALPHA = 0.5


def _two_circles(x, t):
    """Two circles of radius 0.3 moving towards each other; they touch at t = 0.375."""
    a = np.sqrt((x[0] + 0.45 - 0.4 * t) ** 2 + x[1] ** 2) - 0.3
    b = np.sqrt((x[0] - 0.45 + 0.4 * t) ** 2 + x[1] ** 2) - 0.3
    return np.minimum(a, b)


def _vanishing(x, t):
    """A circle whose radius 0.25 - 0.5 t reaches 0 at t = 0.5."""
    return np.sqrt(x[0] ** 2 + x[1] ** 2) - (0.25 - 0.5 * t)


def _circle(x, t):
    return np.sqrt((x[0] - 0.1 * t) ** 2 + x[1] ** 2) - 0.5


def _mesh(comm, h):
    return create_box_mesh(comm, [-1.0, -1.0], [1.0, 1.0], h, kind="structured")


CASES = {
    # circles 0.06 apart at t = 0.3 on a mesh of h = 0.3: |d G|/h up to 6 at the gap
    "merging": (_two_circles, 0.3, TimeSlab(0.25, 0.3, 2)),
    # the slab where they touch: a saddle of phi_h, Newton stalls (g' = 0)
    "touching": (_two_circles, 0.25, TimeSlab(0.35, 0.4, 2)),
    "vanishing": (_vanishing, 0.1, TimeSlab(0.4, 0.6, 2)),
}


def _limited(comm, phi, h, slab):
    mapping = SpaceTimeMapping(_mesh(comm, h), 2, 2, distance_limiter=ALPHA)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mapping.update(phi, slab)
    return mapping, [str(w.message) for w in caught if issubclass(w.category, UserWarning)]


# "touching" is left out of the two tests of a failing Newton: there a node sits on the
# kink of min(a, b) at a time node, and whether Newton stalls on it is a rounding event
# (on an AMD EPYC it converges, nothing fails and nothing is clamped)
FAILING = ["merging", "vanishing"]


@pytest.mark.parametrize("name", FAILING)
def test_default_raises_distance_newton_error_on_every_rank(comm, name) -> None:
    phi, h, slab = CASES[name]
    mapping = SpaceTimeMapping(_mesh(comm, h), 2, 2)
    with pytest.raises(DistanceNewtonError) as info:
        mapping.update(phi, slab)
    totals = comm.allgather(info.value.total)
    assert totals[0] > 0 and len(set(totals)) == 1
    assert not mapping.is_updated  # a failed update leaves no half-built state


@pytest.mark.parametrize("name", FAILING)
def test_limiter_clamps_counts_and_warns(comm, name) -> None:
    phi, h, slab = CASES[name]
    mapping, messages = _limited(comm, phi, h, slab)
    count = mapping.num_clamped_nodes
    assert count > 0 and len(set(comm.allgather(count))) == 1
    assert len(messages) == 1 and f"at {count} node(s)" in messages[0]
    # |D_i| <= alpha_0 h at every dof: each averaged cell value is clamped to alpha_0 h_T
    h_max = comm.allreduce(float(np.max(mapping.space.cell_diameters)), op=MPI.MAX)
    worst = comm.allreduce(
        float(np.max(np.abs(mapping.geometry.deformation_values), initial=0.0)), op=MPI.MAX
    )
    assert np.isfinite(worst) and worst <= ALPHA * h_max * (1 + 1e-12)
    assert np.all(np.isfinite(mapping.distance_values))
    assert np.isfinite(geometry_error(mapping, phi))


@pytest.mark.parametrize("name", list(CASES))
def test_limiter_mpi_equals_serial(comm, name) -> None:
    phi, h, slab = CASES[name]
    parallel, _ = _limited(comm, phi, h, slab)
    serial, _ = _limited(MPI.COMM_SELF, phi, h, slab)
    assert parallel.num_clamped_nodes == serial.num_clamped_nodes
    assert geometry_error(parallel, phi) == pytest.approx(geometry_error(serial, phi), rel=1e-12)


def test_vanishing_domain_is_empty_at_the_slab_end(comm) -> None:
    phi, h, slab = CASES["vanishing"]
    mapping, _ = _limited(comm, phi, h, slab)
    # phi_lin > 0 at every vertex at t_n: nothing is inside at the end of the slab
    end = mapping.levelset.vertex_values[-1]
    assert comm.allreduce(int(np.count_nonzero(end <= 0)), op=MPI.SUM) == 0
    assert comm.allreduce(int(mapping.cut_cells.sum()), op=MPI.SUM) > 0


def test_limiter_does_nothing_where_no_node_needs_it(comm) -> None:
    slab = TimeSlab(0.0, 0.1, 2)
    plain = SpaceTimeMapping(_mesh(comm, 0.2), 2, 2).update(_circle, slab)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        limited = SpaceTimeMapping(_mesh(comm, 0.2), 2, 2, distance_limiter=ALPHA)
        limited.update(_circle, slab)
    assert limited.num_clamped_nodes == 0
    assert np.array_equal(plain.geometry.deformation_values, limited.geometry.deformation_values)


def test_clamp_distances_is_the_projection_onto_the_ball() -> None:
    rng = np.random.default_rng(1)
    d = rng.normal(size=(2, 5, 6))
    g = rng.uniform(0.5, 2.0, size=d.shape)
    h = rng.uniform(0.1, 0.3, size=(1, 5, 1))
    converged = np.ones(d.shape, dtype=bool)
    converged[0, 0, 0] = False
    d[1, 1, 1] = np.nan
    converged[1, 1, 1] = False
    with pytest.warns(UserWarning, match="clamped"):
        out, count = clamp_distances(MPI.COMM_SELF, d, converged, g, h, ALPHA)
    limit = ALPHA * h / g
    assert np.all(np.abs(out) * g <= ALPHA * h * (1 + 1e-15))
    inside = (np.abs(d) <= limit) & converged
    assert np.array_equal(out[inside], d[inside])  # untouched where it converged within range
    assert out[1, 1, 1] == 0.0  # no finite iterate: d = 0
    assert count == int(np.count_nonzero(~inside))


@pytest.mark.parametrize("policy", ["raise", "warn", "ignore"])
def test_domain_leaving_the_box(comm, policy) -> None:
    def drifting(x, t):  # a circle of radius 0.3 whose centre crosses x = 1 at t = 0.5
        return np.sqrt((x[0] - 0.6 - 0.8 * t) ** 2 + x[1] ** 2) - 0.3

    mesh = _mesh(comm, 0.2)
    mapping = SpaceTimeMapping(mesh, 2, 2, outside_box=policy)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mapping.update(drifting, TimeSlab(0.0, 0.05, 2))  # inside the box: silent
    slab = TimeSlab(0.1, 0.2, 2)  # the circle reaches x = 1 at t = 0.125
    if policy == "raise":
        with pytest.raises(ValueError, match="leaves the background mesh") as info:
            mapping.update(drifting, slab)
        assert "t = 0.15" in str(info.value) and "outside_box='ignore'" in str(info.value)
    elif policy == "warn":
        with pytest.warns(UserWarning, match="leaves the background mesh"):
            mapping.update(drifting, slab)
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            mapping.update(drifting, slab)


def test_ideal_distance_reports_non_convergence() -> None:
    # grad phi = 0 at the centre of phi = |x|^2 - 0.25: no Newton step is possible there
    def phi(x, t):
        return x[0] ** 2 + x[1] ** 2 - 0.25

    def grad(x, t):
        return np.array([2 * x[0], 2 * x[1]])

    points = np.array([[0.4, 0.0], [0.0, 0.0], [0.1, 0.2]])
    target = np.zeros(3)
    with pytest.raises(IdealDistanceError, match="did not converge at 1 point") as info:
        ideal_distance(phi, grad, points, 0.0, target)
    assert info.value.num_failed == 1
    d, direction = ideal_distance(phi, grad, points, 0.0, target, raise_on_failure=False)
    psi = points + d[:, None] * direction
    assert abs(phi(psi[[0, 2]].T, 0.0)).max() <= 1e-14  # the others converged
    assert np.isnan(d[1])


def test_mapping_errors_raise_ideal_distance_error_on_every_rank(comm) -> None:
    mapping = SpaceTimeMapping(_mesh(comm, 0.2), 2, 2).update(_circle, TimeSlab(0.0, 0.1, 2))

    def zero_gradient(x, t):
        return np.zeros((2, x.shape[1]))

    with pytest.raises(IdealDistanceError) as info:
        mapping_errors(mapping, _circle, zero_gradient)
    assert len(set(comm.allgather(info.value.num_failed))) == 1
