"""Tests for slab: time slabs, the nodal Lagrange basis in time and vertex roots."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from dolfinx_st.geometry.slab import (
    TimeSlab,
    gauss_lobatto_nodes,
    roots_in_unit_interval,
    time_slabs,
)

EPS = np.finfo(np.float64).eps
DEGREES = [1, 2, 3, 4, 5]


def _slab(q: int) -> TimeSlab:
    return TimeSlab(0.3, 0.55, q, index=3)


@pytest.mark.parametrize("q", DEGREES)
def test_gauss_lobatto_nodes(q: int) -> None:
    tau = gauss_lobatto_nodes(q)
    assert tau.shape == (q + 1,)
    assert tau[0] == 0.0 and tau[-1] == 1.0
    assert np.all(np.diff(tau) > 0)
    # symmetric about 1/2, interior nodes are the roots of P_q' (mapped to [0, 1])
    np.testing.assert_allclose(tau + tau[::-1], 1.0, rtol=0, atol=10 * EPS)
    if q >= 2:
        dleg = np.polynomial.legendre.Legendre.basis(q).deriv()
        assert np.max(np.abs(dleg(2 * tau[1:-1] - 1))) <= 1e-12 * np.max(np.abs(dleg.coef))
    # Gauss-Lobatto weights w_i = int l_i integrate degree 2q-1 exactly
    slab = TimeSlab(0.0, 1.0, q)
    xg, wg = np.polynomial.legendre.leggauss(q + 2)
    weights = slab.basis(0.5 * (xg + 1)) @ (0.5 * wg)
    for p in range(2 * q):
        assert abs(weights @ tau**p - 1.0 / (p + 1)) <= 100 * EPS


@pytest.mark.parametrize("q", DEGREES)
def test_slab_nodes_contain_both_ends(q: int) -> None:
    slab = _slab(q)
    assert slab.num_nodes == q + 1
    assert slab.tau[0] == 0.0 and slab.tau[-1] == 1.0
    t = slab.time_nodes
    assert t[0] == slab.t_start
    assert abs(t[-1] - slab.t_end) <= 2 * EPS * abs(slab.t_end)
    assert slab.dt == slab.t_end - slab.t_start
    tau = np.linspace(0, 1, 7)
    np.testing.assert_allclose(slab.to_reference(slab.to_physical(tau)), tau, rtol=0, atol=10 * EPS)


@pytest.mark.parametrize("q", DEGREES)
def test_basis_is_kronecker_at_nodes(q: int) -> None:
    slab = _slab(q)
    values = slab.basis(slab.tau)
    assert values.shape == (q + 1, q + 1)
    np.testing.assert_allclose(values, np.eye(q + 1), rtol=0, atol=1e-13)
    # scalar input gives one column
    assert slab.basis(0.25).shape == (q + 1,)
    assert slab.basis_derivative(0.25).shape == (q + 1,)


@pytest.mark.parametrize("q", DEGREES)
def test_partition_of_unity(q: int) -> None:
    slab = _slab(q)
    tau = np.random.default_rng(q).uniform(-0.2, 1.2, 50)
    lam = slab.basis(tau)
    dlam = slab.basis_derivative(tau)
    scale = np.max(np.abs(lam), axis=0)
    np.testing.assert_allclose(lam.sum(axis=0), 1.0, rtol=0, atol=100 * EPS * scale.max())
    dscale = np.max(np.abs(dlam))
    assert np.max(np.abs(dlam.sum(axis=0))) <= 100 * EPS * dscale


@pytest.mark.parametrize("q", DEGREES)
def test_basis_reproduces_polynomials(q: int) -> None:
    slab = _slab(q)
    rng = np.random.default_rng(10 + q)
    tau = rng.uniform(0, 1, 40)
    t = slab.to_physical(tau)
    for p in range(q + 1):
        coef = rng.standard_normal(p + 1)
        poly = np.polynomial.Polynomial(coef)  # polynomial in physical t
        nodal = poly(slab.time_nodes)
        np.testing.assert_allclose(
            nodal @ slab.basis(tau), poly(t), rtol=0, atol=1e-12 * np.abs(coef).sum()
        )
        # derivative in physical time
        np.testing.assert_allclose(
            nodal @ slab.basis_derivative(tau),
            poly.deriv()(t),
            rtol=0,
            atol=1e-11 * np.abs(coef).sum() / slab.dt,
        )
    # degree q + 1 is *not* reproduced (the basis has degree q)
    poly = np.polynomial.Polynomial.basis(q + 1)
    assert np.max(np.abs(poly(slab.time_nodes) @ slab.basis(tau) - poly(t))) > 1e-8


@pytest.mark.parametrize("q", DEGREES)
def test_derivative_matches_finite_differences(q: int) -> None:
    slab = _slab(q)
    tau = np.linspace(0.05, 0.95, 11)
    step = 1e-5
    fd = (slab.basis(tau + step) - slab.basis(tau - step)) / (2 * step * slab.dt)
    exact = slab.basis_derivative(tau)
    # central differences: O(step^2 |l'''|) + O(eps / step); both << 1e-6 |l'|
    assert np.max(np.abs(fd - exact)) <= 1e-6 * max(1.0, np.max(np.abs(exact)))


def _values(roots_or_factors, q: int) -> np.ndarray:
    nodes = gauss_lobatto_nodes(q)
    vals = np.ones_like(nodes)
    for f in roots_or_factors:
        vals = vals * f(nodes)
    return vals


def test_roots_of_products_of_linear_factors() -> None:
    q = 3
    nodes = gauss_lobatto_nodes(q)
    polys = [
        ([0.3, 0.7, -2.0], [0.3, 0.7]),
        ([0.5, 1.5, -0.5], [0.5]),  # two roots outside (0, 1)
        ([0.1, 0.2, 0.9], [0.1, 0.2, 0.9]),
        ([-1.0, 2.0, 3.0], []),  # none inside
        ([0.0, 1.0, 0.4], [0.4]),  # roots at the ends are not in the open interval
    ]
    values = np.array([2.5 * np.prod([nodes - r for r in roots], axis=0) for roots, _ in polys])
    out = roots_in_unit_interval(values, nodes)
    assert out.shape == (len(polys), q)
    for row, (_, expected) in zip(out, polys, strict=True):
        found = row[np.isfinite(row)]
        assert found.size == len(expected), (row, expected)
        np.testing.assert_allclose(found, sorted(expected), rtol=0, atol=1e-12)
        # sorted ascending, NaNs last
        assert np.all(np.isnan(row[found.size :]))


def test_roots_degree_reduced_complex_and_degenerate() -> None:
    q = 4
    nodes = gauss_lobatto_nodes(q)
    values = np.array(
        [
            (nodes - 0.25) * (nodes - 0.6),  # degree 2 given at 5 nodes (leading coeffs 0)
            (nodes**2 - nodes + 0.5) * (nodes - 0.4) * (nodes + 3.0),  # complex pair
            np.zeros_like(nodes),  # identically zero: no roots reported
            np.full_like(nodes, -2.0),  # constant
            nodes - 0.8,  # degree 1
        ]
    )
    out = roots_in_unit_interval(values, nodes)
    expected = [[0.25, 0.6], [0.4], [], [], [0.8]]
    for row, exp in zip(out, expected, strict=True):
        found = row[np.isfinite(row)]
        assert found.size == len(exp), (row, exp)
        np.testing.assert_allclose(found, exp, rtol=0, atol=1e-12)


@pytest.mark.parametrize("q", [1, 2])
def test_roots_low_degree(q: int) -> None:
    nodes = gauss_lobatto_nodes(q)
    values = np.atleast_2d((nodes - 0.37) * (1.0 if q == 1 else (nodes + 1.0)))
    out = roots_in_unit_interval(values, nodes)
    np.testing.assert_allclose(out[0][np.isfinite(out[0])], [0.37], rtol=0, atol=1e-12)


def test_time_slabs_cover_interval() -> None:
    slabs = list(time_slabs(0.5, 4, 2, t_start=0.1))
    assert len(slabs) == 4
    assert slabs[0].t_start == 0.1 and slabs[-1].t_end == 0.5
    for a, b in itertools.pairwise(slabs):
        assert a.t_end == b.t_start
        assert b.index == a.index + 1
    assert all(s.time_degree == 2 for s in slabs)
    np.testing.assert_allclose([s.dt for s in slabs], 0.1, rtol=1e-13)


@pytest.mark.parametrize(
    "args",
    [
        (0.2, 0.2, 2),
        (0.5, 0.2, 2),
        (0.0, 1.0, 0),
        (0.0, 1.0, -1),
        (0.0, 1.0, 1.5),
        (0.0, np.nan, 1),
        (-np.inf, 1.0, 1),
    ],
)
def test_bad_slab_raises(args) -> None:
    with pytest.raises(ValueError):
        TimeSlab(*args)


def test_bad_degree_and_count_raise() -> None:
    with pytest.raises(ValueError):
        gauss_lobatto_nodes(0)
    with pytest.raises(ValueError):
        list(time_slabs(1.0, 0, 1))
