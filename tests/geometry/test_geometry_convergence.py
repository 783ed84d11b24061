"""Slow tier: fitted convergence rates of the geometry error (paper fig. geom_approx_conv)."""

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st import FEBlending, SmoothBlending, geometry_study, load_case


def fitted_rate(info: dict) -> float:
    """Least-squares slope of log(dist*) against log(h) over the given levels."""
    h = np.array([r["h"] for r in info["levels"]])
    e = np.array([r["geometry_error"] for r in info["levels"]])
    return float(np.polyfit(np.log(h), np.log(e), 1)[0])


@pytest.mark.slow
@pytest.mark.parametrize("blending", [SmoothBlending(0.1, 4), FEBlending()], ids=["smooth", "fe"])
@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_kite_geometry_rate(k: int, blending) -> None:
    info = geometry_study(load_case("kite"), k, [2, 3, 4], comm=MPI.COMM_WORLD, blending=blending)
    rate = fitted_rate(info)
    assert rate >= k + 1 - 0.3, (rate, [r["geometry_error"] for r in info["levels"]])


@pytest.mark.slow
def test_sphere3d_geometry_rate() -> None:
    info = geometry_study(load_case("sphere3d"), 2, [0, 1, 2], comm=MPI.COMM_WORLD)
    rate = fitted_rate(info)
    assert rate >= 3 - 0.3, (rate, [r["geometry_error"] for r in info["levels"]])
