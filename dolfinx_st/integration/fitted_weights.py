r"""The fitted weights of the cut parts: moments of a cut cell-slab onto a fixed rule.

On a cut cell :math:`T` the integral over the cut part of :math:`T \times I_n` (or of
:math:`T` at one time, or of :math:`\Gamma_h \cap T`) is computed on a *fixed* rule, the
tensor of basix's rule :math:`(\hat x_q, \hat w_q)` of twice the spatial degree and
:math:`n_t` time points :math:`\tau_j`, with weight factors :math:`W_{jq}` fitted to the
moments of the cut part:

.. math::
    \sum_{j,q} W_{jq}\,\hat w_q |\det J_T|\,\hat x_q^\alpha P_\beta(2\tau_j - 1)
    = \int_{\text{cut part}} \hat x^\alpha P_\beta(2\tau - 1),
    \qquad |\alpha| \le p,\ \beta < n_t,

the least-norm solution (:math:`P_\beta` Legendre). Pure numerics over explicit arrays:
no dolfinx objects, no state.
"""

from __future__ import annotations

import functools

from mpi4py import MPI

import numpy as np
import numpy.typing as npt

from dolfinx_st.geometry.space import derivative_multi_indices
from dolfinx_st.integration.rules import CellRule

__all__ = [
    "fit_weights_to_rule",
    "moment_exponents",
    "monomials",
    "weight_statistics",
    "weighted_moments",
    "weights_from_moments",
]


def moment_exponents(tdim: int, degree: int) -> npt.NDArray[np.int64]:
    r"""The multi-indices :math:`|\alpha| \le` ``degree`` of the fitted moments, ``(N_a, tdim)``."""
    return np.array(derivative_multi_indices(tdim, degree))


def monomials(points: npt.NDArray[np.float64], alphas: npt.NDArray[np.int64]) -> npt.NDArray:
    r"""Monomials :math:`\hat x^\alpha` at points ``(..., tdim)``, shape ``(..., len(alphas))``."""
    degree = int(alphas.max(initial=0))
    powers = np.ones((*points.shape, degree + 1))
    for p in range(1, degree + 1):
        powers[..., p] = powers[..., p - 1] * points
    out = powers[..., 0, alphas[:, 0]]
    for d in range(1, points.shape[-1]):
        out = out * powers[..., d, alphas[:, d]]
    return out


def weighted_moments(
    points: npt.NDArray[np.float64], weights: npt.NDArray[np.float64], alphas: npt.NDArray[np.int64]
) -> npt.NDArray[np.float64]:
    r"""Per block :math:`\sum_p w_p \hat x_p^\alpha`: points ``(K, p, tdim)``, weights ``(K, p)``.

    Formed from the powers of each coordinate as one contraction per dimension (no
    gather of all monomials at all points). Returns shape ``(K, len(alphas))``.
    """
    degree = int(alphas.max(initial=0))
    tdim = points.shape[-1]
    powers = np.ones((*points.shape, degree + 1))
    for p in range(1, degree + 1):
        powers[..., p] = powers[..., p - 1] * points
    px = powers[..., 0, :] * weights[..., None]  # (K, p, deg + 1)
    if tdim == 2:
        table = np.matmul(px.transpose(0, 2, 1), powers[..., 1, :])  # (K, i, j)
        return table[:, alphas[:, 0], alphas[:, 1]]
    n1 = degree + 1
    yz = (powers[..., 1, :, None] * powers[..., 2, None, :]).reshape(*points.shape[:2], n1 * n1)
    table = np.matmul(px.transpose(0, 2, 1), yz).reshape(-1, n1, n1, n1)
    return table[:, alphas[:, 0], alphas[:, 1], alphas[:, 2]]


def weights_from_moments(
    moments: npt.NDArray[np.float64],
    points: npt.NDArray[np.float64],
    reference_weights: npt.NDArray[np.float64],
    alphas: npt.NDArray[np.int64],
    tau: npt.NDArray[np.float64] | None,
) -> npt.NDArray[np.float64]:
    r"""The least-norm weight factors :math:`W_{jq}` (module doc) from the moments.

    Args:
        moments: ``(n, N_a, N_b)``: :math:`\int \hat x^\alpha P_b(2\tau - 1)` in the
            reference measure (:math:`N_b = 1` and ``tau is None`` for a spatial rule).
        points: The fixed rule's reference points :math:`\hat x_q`, ``(n_q, tdim)``.
        reference_weights: Its weights :math:`\hat w_q`, ``(n_q,)``.
        alphas: The moments' multi-indices, ``(N_a, tdim)``.
        tau: The fixed rule's times :math:`\tau_j` in [0, 1], ``(n_t,)``, or None.

    Returns:
        Shape ``(n_t, n, n_q)`` (``n_t = 1`` for a spatial rule).
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    left = _space_inverse(
        points.tobytes(),
        np.ascontiguousarray(reference_weights, dtype=np.float64).tobytes(),
        np.ascontiguousarray(alphas, dtype=np.int64).tobytes(),
        points.shape,
    )
    if tau is None:
        return (moments[:, :, 0] @ left.T)[None]
    right = _time_inverse(np.ascontiguousarray(tau, dtype=np.float64).tobytes())  # (N_b, n_t)
    # W_tcs = sum_ab left_sa M_cab right_bt, as two matrix products
    return np.einsum("cat,sa->tcs", moments @ right, left)


@functools.lru_cache(maxsize=64)
def _space_inverse(
    points: bytes, weights: bytes, alphas: bytes, shape: tuple[int, ...]
) -> npt.NDArray[np.float64]:
    """The pseudo-inverse of the fixed rule's weighted Vandermonde, ``(n_q, N_a)`` (per rule)."""
    x = np.frombuffer(points, dtype=np.float64).reshape(shape)
    w = np.frombuffer(weights, dtype=np.float64)
    a = np.frombuffer(alphas, dtype=np.int64).reshape(-1, shape[1])
    return np.linalg.pinv((monomials(x, a) * w[:, None]).T)


@functools.lru_cache(maxsize=64)
def _time_inverse(tau: bytes) -> npt.NDArray[np.float64]:
    """The inverse of the Legendre Vandermonde at the fixed times, ``(N_b, n_t)``."""
    t = np.frombuffer(tau, dtype=np.float64)
    return np.asarray(
        np.linalg.pinv(np.polynomial.legendre.legvander(2 * t - 1, t.size - 1)), dtype=np.float64
    )


def fit_weights_to_rule(
    rule: CellRule,
    det: npt.NDArray[np.float64],
    tau: npt.NDArray[np.float64] | None,
    points: npt.NDArray[np.float64],
    reference_weights: npt.NDArray[np.float64],
    alphas: npt.NDArray[np.int64],
) -> npt.NDArray[np.float64]:
    r"""Weight factors on the fixed rule, fitted to the moments of the point rule ``rule``.

    Args:
        rule: Points and weights on the ``n`` cells (reference coordinates), in blocks of
            points that share one time.
        det: :math:`|\det J_T|` of the cells, ``(n,)``.
        tau: The fixed rule's times, ``(n_t,)``, or None for a spatial rule.
        points: The fixed rule's reference points, ``(n_q, tdim)``.
        reference_weights: Its weights, ``(n_q,)``.
        alphas: The moments' multi-indices, ``(N_a, tdim)``.

    Returns:
        Shape ``(n_t, n, n_q)``: the factors that multiply dolfinx's
        :math:`\hat w_q |\det J_T|`.
    """
    nt = 1 if tau is None else tau.size
    n = det.size
    if n == 0:
        return np.zeros((nt, 0, points.shape[0]))
    # the rule comes in blocks of points sharing one time; skip the padding blocks
    ppt = rule.points_per_time or 1
    num_blocks = rule.weights.shape[1] // ppt
    w_blocks = rule.weights.reshape(n * num_blocks, ppt)
    keep = np.flatnonzero(np.any(w_blocks != 0.0, axis=1))
    cell_of = keep // num_blocks
    pts = rule.points.reshape(n * num_blocks, ppt, -1)[keep]
    spatial = weighted_moments(pts, w_blocks[keep], alphas)  # (K, N_a)
    counts = np.bincount(cell_of, minlength=n)
    filled = np.flatnonzero(counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[filled]
    if tau is None:
        moments = np.zeros((n, alphas.shape[0], 1))
        moments[filled, :, 0] = np.add.reduceat(spatial, starts, axis=0)
        return weights_from_moments(
            moments / det[:, None, None], points, reference_weights, alphas, None
        )
    block_tau = rule.tau.reshape(n * num_blocks, ppt)[keep, 0]
    time_b = np.polynomial.legendre.legvander(2 * block_tau - 1, nt - 1)  # (K, N_b)
    moments = np.zeros((n, alphas.shape[0], nt))
    moments[filled] = np.add.reduceat(spatial[:, :, None] * time_b[:, None, :], starts, axis=0)
    return weights_from_moments(
        moments / det[:, None, None], points, reference_weights, alphas, tau
    )


def weight_statistics(comm: MPI.Comm, weights: list[npt.NDArray[np.float64]]) -> dict[str, float]:
    r"""Number of weight factors :math:`W_{jq}`, how many are negative, the extremes (all ranks).

    ``weights``: this rank's arrays of factors (any shapes). Collective.
    """
    values = [w.ravel() for w in weights if w.size]
    allw = np.concatenate(values) if values else np.zeros(0)
    local = np.array(
        [
            allw.size,
            np.count_nonzero(allw < 0),
            -np.min(allw, initial=0.0),
            np.max(allw, initial=0.0),
        ]
    )
    total = np.zeros(2)
    extremes = np.zeros(2)
    comm.Allreduce(np.ascontiguousarray(local[:2]), total, op=MPI.SUM)
    comm.Allreduce(np.ascontiguousarray(local[2:]), extremes, op=MPI.MAX)
    return {
        "num_weights": float(total[0]),
        "num_negative": float(total[1]),
        "most_negative": float(-extremes[0]),
        "largest": float(extremes[1]),
    }
