"""Fixtures shared by the integration tests."""

from __future__ import annotations

from collections.abc import Callable

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st import SpaceTimeFunctionSpace, SpaceTimeMapping, TimeSlab, create_box_mesh
from dolfinx_st.integration.measures import (
    domain_measure_at,
    integrate_spacetime,
    interface_measure_at,
    spacetime_interface_measure,
    spacetime_volume,
)


def _slab_measures(mapping) -> np.ndarray:
    """|Q_h|, ∫_{Q_h} x_0 t + x_1², |Ω_h(0.3)|, |Γ_h(0.7)| and |Γ*_h| of a mapping's slab."""
    return np.array(
        [
            spacetime_volume(mapping),
            integrate_spacetime(mapping, lambda x, t: x[0] * t + x[1] ** 2),
            domain_measure_at(mapping, 0.3),
            interface_measure_at(mapping, 0.7),
            spacetime_interface_measure(mapping),
        ]
    )


@pytest.fixture
def slab_measures() -> Callable[..., np.ndarray]:
    """The five measures of :func:`_slab_measures`, shape (5,), for the MPI = serial tests."""
    return _slab_measures


@pytest.fixture(scope="module")
def planar_front_space():
    r"""P² ⊗ P² on the planar front :math:`x < 0.3 + 0.2t` of ``test_exactness.py``, one slab.

    The unit square at h = 0.25 (structured), :math:`\Theta_h = \mathrm{id}` (q_s = 1), the
    slab [T0, T1] with one time step: the closed-form integrals of ``test_exactness.py`` and
    ``test_norms.py`` hold on it.
    """
    from test_exactness import T0, T1, _front

    mesh = create_box_mesh(MPI.COMM_WORLD, (0.0, 0.0), (1.0, 1.0), 0.25, kind="structured")
    mapping = SpaceTimeMapping(mesh, 1, 1, outside_box="ignore")
    st = SpaceTimeFunctionSpace(mapping, 2, 2)
    mapping.update(_front, TimeSlab(T0, T1, 1))
    st.update()
    return st
