"""The compiled kernels (:mod:`dolfinx_st._kernels`) against their definitions."""

from __future__ import annotations

import basix
import numpy as np
import pytest

from dolfinx_st._inverse_map import invert_deformed_maps
from dolfinx_st._kernels import cut_cell_moments, take_time_blocks
from dolfinx_st.geometry.space import derivative_multi_indices
from dolfinx_st.integration.fitted_weights import weighted_moments
from dolfinx_st.integration.rules import negative_part_simplices, simplex_rule

CELLS = {2: basix.CellType.triangle, 3: basix.CellType.tetrahedron}


@pytest.mark.parametrize("tdim", [2, 3])
@pytest.mark.parametrize("degree", [2, 3, 4])
def test_inverse_of_deformed_maps_recovers_the_preimages(tdim: int, degree: int) -> None:
    """J X + D(X) = y with y the image of known X: Newton returns X to rounding."""
    rng = np.random.default_rng(tdim * 10 + degree)
    element = basix.create_element(
        basix.ElementFamily.P, CELLS[tdim], degree, basix.LagrangeVariant.gll_warped
    )
    cells, nq, h = 50, 7, 0.1
    jac = h * (np.eye(tdim) + 0.2 * rng.standard_normal((cells, tdim, tdim)))
    dofs = 0.005 * h * rng.standard_normal((cells, element.dim, tdim))  # injective near X
    exact = rng.random((cells, nq, tdim)) / tdim  # inside the reference cell
    tab = element.tabulate(0, exact.reshape(-1, tdim))[0, :, :, 0].reshape(cells, nq, -1)
    target = np.einsum("cgt,cqt->cqg", jac, exact) + tab @ dofs
    start = exact + 0.02 * rng.standard_normal(exact.shape)
    x, done, ratio, folded = invert_deformed_maps(
        element, jac, dofs, target, start, np.full(cells, h), tolerance=1e-13, max_iterations=20
    )
    assert np.all(done) and np.all(ratio <= 1e-13)
    assert np.max(np.abs(x - exact)) <= 1e-11
    # a small displacement keeps every map's orientation: nothing folded
    assert not np.any(folded)


def test_inverse_reports_a_fold() -> None:
    """D(X) = -2 J X_0 X_0 (a map that turns over at X_0 = 1/4): det of the wrong sign there."""
    element = basix.create_element(
        basix.ElementFamily.P, basix.CellType.triangle, 2, basix.LagrangeVariant.gll_warped
    )
    jac = np.eye(2)[None]
    nodes = np.asarray(element.points)
    dofs = np.zeros((1, element.dim, 2))
    dofs[0, :, 0] = -2.0 * nodes[:, 0] ** 2  # Phi_0(X) = X_0 - 2 X_0^2, Phi_0' < 0 for X_0 > 1/4
    preimage = np.array([[[0.4, 0.1]]])  # beyond the fold
    y = preimage.copy()
    y[..., 0] = 0.4 - 2 * 0.4**2
    x, done, _, folded = invert_deformed_maps(
        element, jac, dofs, y, preimage + 0.01, np.ones(1), tolerance=1e-13, max_iterations=20
    )
    assert done.all() and np.allclose(x, preimage, atol=1e-12)
    assert folded.all()


@pytest.mark.parametrize("tdim", [2, 3])
def test_cut_moments_equal_the_subdivision_rule(tdim: int) -> None:
    """Compiled moments = the subdivision, its pushed rule and the monomial sums in NumPy."""
    rng = np.random.default_rng(tdim)
    n, m, degree, num_time = 40, 6, 4, 4
    values = rng.standard_normal((n, m, tdim + 1))
    values[0, 0] = -1.0  # whole cell inside
    values[1, 0] = 1.0  # empty
    values[2, 0, 0] = 0.0  # a zero vertex counts as positive
    time_weights = rng.random((n, m))
    time_weights[3] = 0.0  # an unused sample
    tau = rng.random((n, m))
    points, weights = simplex_rule(tdim, degree)
    alphas = np.array(derivative_multi_indices(tdim, degree))
    moments = cut_cell_moments(values, time_weights, tau, points, weights, alphas, num_time)

    simplices, volumes = negative_part_simplices(values.reshape(n * m, tdim + 1))
    edges = simplices[:, :, 1:] - simplices[:, :, :1]
    mapped = simplices[:, :, None, 0] + np.matmul(points, edges)  # (nm, K, nq, tdim)
    w = (volumes / weights.sum())[:, :, None] * weights * time_weights.reshape(-1, 1, 1)
    k = simplices.shape[1]
    spatial = weighted_moments(
        mapped.reshape(n * m, k * points.shape[0], tdim), w.reshape(n * m, -1), alphas
    ).reshape(n, m, -1)
    legendre = np.polynomial.legendre.legvander(2 * tau - 1, num_time - 1)  # (n, m, N_b)
    expected = np.einsum("cma,cmb->cab", spatial, legendre)
    assert np.max(np.abs(moments - expected)) <= 1e-14 * np.max(np.abs(expected))
    # the whole cell: |T_ref| = 1/tdim! times the time weight; the empty one: 0
    volume = 0.5 if tdim == 2 else 1.0 / 6.0
    assert moments[0, 0, 0] - expected[0, 0, 0] == pytest.approx(0.0, abs=1e-15)
    assert expected[0, 0, 0] > volume * time_weights[0, 0] - 1e-12  # sample 0 among others
    assert not np.any(moments[3])


def test_cut_moments_of_a_straight_cut_are_exact() -> None:
    """{x < 1/2} in the reference triangle: area 3/8, first moment int x = 1/12."""
    values = np.array([[[-0.5, 0.5, -0.5]]])  # f = x - 1/2 at (0, 0), (1, 0), (0, 1)
    points, weights = simplex_rule(2, 2)
    alphas = np.array([[0, 0], [1, 0], [0, 1]])
    moments = cut_cell_moments(
        values, np.ones((1, 1)), np.full((1, 1), 0.5), points, weights, alphas, 2
    )
    # int y over it: int_0^{1/2} (1 - x)^2 / 2 dx = 7/48; P_1(2 tau - 1) = 0 at tau = 1/2
    assert np.allclose(moments[0, :, 0], [3 / 8, 1 / 12, 7 / 48], rtol=1e-14, atol=0)
    assert np.allclose(moments[0, :, 1], 0.0, atol=1e-16)


@pytest.mark.parametrize("block, columns", [(1, [0]), (4, [0, 1]), (4, [0, 1, 2, 3])])
def test_time_blocks_are_the_weighted_sum_and_the_entries_are_cleared(block, columns) -> None:
    """out[e] += sum_c S[e, c] w_c on the given entries only; their S values become zero."""
    rng = np.random.default_rng(block + len(columns))
    nnz, nt2 = 40, 9
    data = rng.standard_normal(nnz * block)
    data[::7] = 0.0  # zeros are skipped, not mishandled
    entries = np.sort(rng.choice(nnz, 25, replace=False)).astype(np.int64)
    weights = rng.standard_normal((len(columns), nt2))
    out = rng.standard_normal((nnz, nt2))
    expected = out.copy()
    expected[entries] += data.reshape(nnz, block)[entries][:, columns] @ weights
    untouched = np.setdiff1d(np.arange(nnz), entries)
    before = data.reshape(nnz, block)[untouched].copy()
    take_time_blocks(data, block, entries, np.asarray(columns), weights, out)
    np.testing.assert_allclose(out, expected, rtol=1e-14, atol=1e-14)
    assert np.all(data.reshape(nnz, block)[entries] == 0.0)
    assert np.array_equal(data.reshape(nnz, block)[untouched], before)
