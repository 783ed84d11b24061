"""Tests for dolfinx_st.geometry.errors: geometry error rates, eoc, and the ideal distance."""

from __future__ import annotations

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st.app.cases import load_case
from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.geometry.blending import FEBlending, SmoothBlending
from dolfinx_st.geometry.errors import eoc, geometry_error, ideal_distance, mapping_errors
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import time_slabs

LEVELS = (1, 2, 3)


def _kite_errors(comm, k: int, blending) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """max over the first two slabs of dist* and ||Theta_h - Psi||, at levels 1..3."""
    case = load_case("kite")
    dist, mapping_error, sizes = [], [], []
    for level in LEVELS:
        h = case.mesh_size(level)
        dt = case.t_end * 2.0 ** (-level - 2)
        mesh = create_box_mesh(comm, *case.box, h, kind="unstructured")
        mapping = SpaceTimeMapping(mesh, k, k, blending=blending)
        e, m = 0.0, 0.0
        for slab in time_slabs(2 * dt, 2, k):
            mapping.update(case.levelset, slab)
            e = max(e, geometry_error(mapping, case.levelset))
            m = max(
                m, mapping_errors(mapping, case.levelset, case.levelset_gradient)["mapping_error"]
            )
        # the maxima are reduced over ranks: every rank has the same value
        assert comm.allreduce(e, op=MPI.MAX) == comm.allreduce(e, op=MPI.MIN)
        dist.append(e)
        mapping_error.append(m)
        sizes.append(h)
    return np.array(dist), np.array(mapping_error), np.array(sizes)


def _fitted_rate(errors: np.ndarray, sizes: np.ndarray) -> float:
    return float(np.polyfit(np.log(sizes), np.log(errors), 1)[0])


@pytest.mark.parametrize(
    ("k", "blending", "min_rate"),
    [
        (1, SmoothBlending(0.1, 4), 1.7),
        (2, SmoothBlending(0.1, 4), 2.7),
        (2, FEBlending(), 2.7),
    ],
    ids=["k1-smooth", "k2-smooth", "k2-fe"],
)
def test_kite_geometry_error_converges(comm, k: int, blending, min_rate: float) -> None:
    dist, mapping_error, sizes = _kite_errors(comm, k, blending)
    assert np.all(dist > 0) and np.all(np.diff(dist) < 0), dist
    assert _fitted_rate(dist, sizes) >= min_rate, (dist, eoc(dist, sizes))
    assert np.all(np.diff(mapping_error) < 0), mapping_error
    if isinstance(blending, FEBlending):
        # theorem lemma_diff_Theta_h_Psi_small: ||Theta_h - Psi||_inf = O(h^{q+1})
        assert _fitted_rate(mapping_error, sizes) >= k + 1 - 0.3


def test_eoc() -> None:
    h = np.array([0.9, 0.45, 0.3, 0.1, 0.07])
    for p in (1.0, 2.0, 3.3):
        e = 2.5 * h**p
        out = eoc(e, h)
        assert out.shape == h.shape and np.isnan(out[0])
        np.testing.assert_allclose(out[1:], p, rtol=0, atol=1e-12)
    e = np.array([1.0, 0.25, 0.05])
    out = eoc(e, [1.0, 0.5, 0.25])
    np.testing.assert_allclose(out[1:], [2.0, np.log(5.0) / np.log(2.0)], rtol=0, atol=1e-14)
    # a zero error gives inf, not an exception
    assert np.isinf(eoc([1.0, 0.0], [1.0, 0.5])[1])


def _annulus_points(n: int, seed: int, dim: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    direction = rng.standard_normal((n, dim))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return direction * rng.uniform(0.5, 1.5, (n, 1))


R = 0.8


def _dist(x, t):
    return np.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2) - R


def _dist_grad(x, t):
    return x / np.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2)


def _quadratic(x, t):
    return x[0] ** 2 + x[1] ** 2 + x[2] ** 2 - R**2


def _quadratic_grad(x, t):
    return 2 * x


@pytest.mark.parametrize("dim", [2, 3])
def test_ideal_distance_of_a_circle(dim: int) -> None:
    x = _annulus_points(200, dim, dim)
    r = np.linalg.norm(x, axis=1)
    # phi = |x| - R, G = x/|x|: d = R - |x| and Psi = R x / |x|
    d, G = ideal_distance(_dist, _dist_grad, x, 0.0, np.zeros(x.shape[0]))
    np.testing.assert_allclose(G, x / r[:, None], rtol=0, atol=1e-15)
    np.testing.assert_allclose(d, R - r, rtol=0, atol=1e-12)
    np.testing.assert_allclose(x + d[:, None] * G, R * x / r[:, None], rtol=0, atol=1e-12)
    # nonzero target c: Psi lands on the level set {|x| = R + c}
    c = 0.05 * np.sin(7 * x[:, 0])
    d, G = ideal_distance(_dist, _dist_grad, x, 0.0, c)
    np.testing.assert_allclose(
        x + d[:, None] * G, (R + c)[:, None] * x / r[:, None], rtol=0, atol=1e-12
    )
    # phi = |x|^2 - R^2, G = 2x (not unit): the same closest point R x / |x|
    d, G = ideal_distance(_quadratic, _quadratic_grad, x, 0.0, np.zeros(x.shape[0]))
    np.testing.assert_allclose(x + d[:, None] * G, R * x / r[:, None], rtol=0, atol=1e-12)
    # without the gradient: central differences, step 1e-6 -> error ~ 1e-12 / |x|^2 and rounding
    d, G = ideal_distance(_dist, None, x, 0.0, np.zeros(x.shape[0]))
    np.testing.assert_allclose(x + d[:, None] * G, R * x / r[:, None], rtol=0, atol=1e-8)
