"""Fixtures shared by the integration tests."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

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
