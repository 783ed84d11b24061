"""Tests for the measures on Q_h: |Q_h^n|, |Omega_h(t)|, |dOmega_h(t)|.

A circle (sphere) of radius R(t) = 0.5 + 0.1 t moving with centre c(t) = (0.1 t, 0):
phi = |x - c(t)| - R(t). The isoparametric mapping of order k converges like
h^{k+1} or faster (the signed measure errors of the P2 mapping cancel to about h^4 on
these meshes); the P1 geometry (IdentityMapping) like h^2. Slabs have dt = h.
"""

from __future__ import annotations

import math

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.geometry.mapping import IdentityMapping, SpaceTimeMapping
from dolfinx_st.geometry.slab import TimeSlab, time_slabs
from dolfinx_st.integration.measures import (
    domain_measure_at,
    integrate_spacetime,
    interface_measure_at,
    spacetime_interface_measure,
    spacetime_volume,
)

T_END = 0.25
LEVELS_2D = [0.25, 0.125, 0.0625]  # dt = h: 1, 2 and 4 slabs on [0, T_END]


def _radius(t):
    return 0.5 + 0.1 * t


def _circle(x, t):
    return np.sqrt((x[0] - 0.1 * t) ** 2 + x[1] ** 2) - _radius(t)


def _sphere(x, t):
    return np.sqrt((x[0] - 0.1 * t) ** 2 + x[1] ** 2 + x[2] ** 2) - _radius(t)


def _fitted_rate(h, errors) -> float:
    """Least-squares slope of log(error) against log(h)."""
    return float(np.polyfit(np.log(h), np.log(errors), 1)[0])


def _circle_errors(comm, mapping_class, h: float, k: int) -> np.ndarray:
    """Errors of |Q_h|, int |dOmega_h(t)| dt on [0, T_END] and |dOmega_h(0)|, |Omega_h(0)|."""
    mesh = create_box_mesh(comm, [-1.0, -1.0], [1.0, 1.0], h, kind="structured")
    mapping = mapping_class(mesh, k, k)
    volume = surface = 0.0
    for n, slab in enumerate(time_slabs(T_END, round(T_END / h), k)):
        mapping.update(_circle, slab)
        volume += spacetime_volume(mapping)
        surface += spacetime_interface_measure(mapping)
        if n == 0:
            length0 = interface_measure_at(mapping, 0.0)
            area0 = domain_measure_at(mapping, 0.0)
    r0, r1 = _radius(0.0), _radius(T_END)
    exact_volume = math.pi * (r1**3 - r0**3) / 0.3  # int pi R^2 dt
    exact_surface = math.pi * (r1**2 - r0**2) / 0.1  # int 2 pi R dt
    return np.abs(
        [
            volume - exact_volume,
            surface - exact_surface,
            length0 - 2 * math.pi * r0,
            area0 - math.pi * r0**2,
        ]
    )


def test_circle_isoparametric_converges(comm) -> None:
    k = 2
    errors = np.array([_circle_errors(comm, SpaceTimeMapping, h, k) for h in LEVELS_2D])
    rates = [_fitted_rate(LEVELS_2D, errors[:, j]) for j in range(errors.shape[1])]
    # measured: 4.4, 4.1, 3.4, 3.4 (errors 5.1e-5 -> 1.1e-7 for |Q_h|)
    assert min(rates) >= k + 1 - 0.5, rates
    assert errors[-1, 0] < 1e-6


def test_circle_identity_converges(comm) -> None:
    errors = np.array([_circle_errors(comm, IdentityMapping, h, 2) for h in LEVELS_2D])
    rates = [_fitted_rate(LEVELS_2D, errors[:, j]) for j in range(errors.shape[1])]
    # measured: 2.0, 2.1, 2.1, 2.1
    assert 1.5 <= rates[0] <= 2.7, rates
    assert min(rates[1:]) >= 1.5, rates


def test_sphere_volume_isoparametric_converges(comm) -> None:
    """|Q_h| of one slab [0, h] of the moving sphere, relative error, k = 2 (gmsh meshes)."""
    k = 2
    levels = [0.25, 0.1875, 0.125]
    errors = []
    for h in levels:
        mesh = create_box_mesh(comm, [-0.75] * 3, [0.75] * 3, h, kind="unstructured")
        mapping = SpaceTimeMapping(mesh, k, k).update(_sphere, TimeSlab(0.0, h, k))
        exact = 4.0 / 3.0 * math.pi * (_radius(h) ** 4 - _radius(0.0) ** 4) / 0.4
        errors.append(abs(spacetime_volume(mapping) - exact) / exact)
    # measured: 2.9e-3, 1.2e-3, 2.3e-4 (rate 3.6); the P1 geometry gives about 2
    assert _fitted_rate(levels, errors) >= 2.3, errors


@pytest.mark.parametrize("mapping_class", [IdentityMapping, SpaceTimeMapping])
@pytest.mark.parametrize("dim", [2, 3])
def test_linear_levelset_measures_exact(comm, mapping_class, dim: int) -> None:
    """phi = x_0 - 0.3 - 0.2 t: Theta_h = id, and every measure is exact on [0,1]^d."""
    h = 0.25 if dim == 2 else 0.5
    mesh = create_box_mesh(comm, np.zeros(dim), np.ones(dim), h, kind="structured")
    mapping = mapping_class(mesh, 2, 1)
    slab = TimeSlab(0.1, 0.6, 1)
    mapping.update(lambda x, t: x[0] - 0.3 - 0.2 * t, slab)

    def front(t):
        return 0.3 + 0.2 * t

    assert abs(spacetime_volume(mapping) - (0.3 * 0.5 + 0.1 * (0.6**2 - 0.1**2))) < 1e-13
    assert abs(domain_measure_at(mapping, 0.4) - front(0.3)) < 1e-13
    assert abs(interface_measure_at(mapping, 0.4) - 1.0) < 1e-13
    assert abs(spacetime_interface_measure(mapping) - slab.dt) < 1e-13
    # int_I int_Omega(t) x_0 t dx dt = int t front(t)^2 / 2 dt
    g, gw = np.polynomial.legendre.leggauss(4)
    t = 0.35 + 0.25 * g
    exact = 0.25 * float(gw @ (t * front(t) ** 2 / 2))
    assert abs(integrate_spacetime(mapping, lambda x, t: x[0] * t) - exact) < 1e-13


def test_integrate_spacetime_scalar_time_fallback(comm) -> None:
    """A callable that only takes a float t gives the same integral as the vectorised one."""
    mesh = create_box_mesh(comm, [-1.0, -1.0], [1.0, 1.0], 0.25, kind="structured")
    mapping = SpaceTimeMapping(mesh, 2, 2).update(_circle, TimeSlab(0.0, 0.25, 2))

    def vectorised(x, t):
        return x[0] ** 2 * np.cos(t) + 1.0

    def scalar(x, t):
        return x[0] ** 2 * math.cos(t) + 1.0  # TypeError for an array t

    a = integrate_spacetime(mapping, vectorised)
    b = integrate_spacetime(mapping, scalar)
    assert abs(a - b) < 1e-13 * abs(a)
    assert (
        abs(
            integrate_spacetime(mapping, lambda x, t: np.ones(x.shape[1]))
            - spacetime_volume(mapping)
        )
        < 1e-13
    )


def _mapped_measures(comm, dim: int, slab_measures) -> np.ndarray:
    # The circle above keeps its leftmost point on the mesh vertex (-0.5, 0): phi_h there is
    # rounding noise (0 or 1e-16, depending on the partition's dof coordinates), so the cut
    # cells and D_i differ between partitions by O(1e-6). Shift it off the vertices.
    shift = np.array([0.0123, 0.0371, 0.0217])

    def phi(x, t):
        return (_circle if dim == 2 else _sphere)(x - shift[:, None], t)

    if dim == 2:
        mesh = create_box_mesh(comm, [-1.0, -1.0], [1.0, 1.0], 0.25, kind="structured")
    else:
        mesh = create_box_mesh(comm, [-0.75] * 3, [0.75] * 3, 0.25, kind="structured")
    mapping = SpaceTimeMapping(mesh, 2, 2).update(phi, TimeSlab(0.0, 0.2, 2))
    return slab_measures(mapping)


@pytest.mark.parametrize("dim", [2, 3])
def test_mapped_measures_mpi_equals_serial(comm, dim: int, slab_measures) -> None:
    parallel = _mapped_measures(comm, dim, slab_measures)
    serial = _mapped_measures(MPI.COMM_SELF, dim, slab_measures)
    assert np.allclose(parallel, serial, rtol=1e-12, atol=0)


def test_measure_requires_update(comm) -> None:
    mesh = create_box_mesh(comm, [0.0, 0.0], [1.0, 1.0], 0.5, kind="structured")
    with pytest.raises(RuntimeError, match="update"):
        spacetime_volume(SpaceTimeMapping(mesh, 1, 1))
