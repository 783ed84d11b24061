"""The one batched Newton solver (dolfinx_st._newton)."""

from __future__ import annotations

import numpy as np
import pytest

from dolfinx_st._newton import batched_newton


def test_scalar_newton_converges_quadratically_to_roots() -> None:
    # x^2 = a from x = 1: sqrt(a) to rounding, per point
    a = np.array([0.25, 2.0, 9.0, 1.0])

    def evaluate(x, active):
        return x**2 - a[active], 2 * x

    x, converged, residual = batched_newton(evaluate, np.ones(4), step_tolerance=1e-12)
    assert np.all(converged)
    assert np.max(np.abs(x - np.sqrt(a))) <= 4 * np.finfo(float).eps * np.sqrt(a).max()
    assert np.max(residual) <= 1e-14


def test_vector_newton_pulls_back_an_affine_map_in_one_step() -> None:
    rng = np.random.default_rng(0)
    jac = rng.normal(size=(5, 2, 2)) + 3 * np.eye(2)
    target = rng.normal(size=(5, 2))

    def evaluate(x, active):
        return np.einsum("pij,pj->pi", jac[active], x) - target[active], jac[active]

    result = batched_newton(evaluate, np.zeros((5, 2)), step_tolerance=1e-13)
    assert np.all(result.converged) and result.iterations == 2  # one step, one check
    expected = np.linalg.solve(jac, target[..., None])[..., 0]
    assert np.allclose(result.solution, expected, rtol=0, atol=1e-13)


def test_breakdown_is_not_converged_and_keeps_the_iterate() -> None:
    def evaluate(x, active):  # zero slope at x = 0 for the second point
        slope = np.where(active == 1, 0.0, 1.0)
        return x - 1.0 + 0.0 * active, slope

    x, converged, _ = batched_newton(evaluate, np.zeros(2))
    assert converged.tolist() == [True, False]
    assert x[1] == 0.0


def test_line_search_and_damping() -> None:
    # arctan: plain Newton from x = 2 diverges; halving the step converges to 0
    def evaluate(x, active):
        return np.arctan(x), 1.0 / (1.0 + x**2)

    x, converged, _ = batched_newton(evaluate, np.array([2.0]), max_iterations=8)
    assert not converged[0]
    x, converged, _ = batched_newton(evaluate, np.array([2.0]), line_search=10)
    assert converged[0] and abs(x[0]) <= 1e-12
    x, converged, _ = batched_newton(evaluate, np.array([0.5]), damping=0.5, max_iterations=60)
    assert converged[0] and abs(x[0]) <= 1e-8
    with pytest.raises(ValueError):
        batched_newton(evaluate, np.array([0.5]), damping=0.0)
