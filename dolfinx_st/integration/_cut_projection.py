r"""The compiled kernel of :class:`~dolfinx_st.integration.norms.SquaredNorm`'s cut parts.

For each cut cell :math:`K` it forms the Gram matrix :math:`G` and the moments :math:`b` of
the tensor basis :math:`\varphi_{ab} = S_a(\hat x)\,T_b(\tau)` on the fitted rule (time point
:math:`j`, spatial point :math:`s`, weight :math:`\mu_{js}`), using the tensor structure

.. math:: G_{(ab),(de)} = \sum_j T_b(\tau_j) T_e(\tau_j)\, \sum_s \mu_{js} S_a(\hat x_s)
   S_d(\hat x_s),

and returns :math:`\sum_K b^T G^{+} b` through a Cholesky factorisation with diagonal
pivoting that drops the pivots below a cut-off (directions of functions that live outside
the cut part). Per cell this is :math:`O(n_t n_s N_p^2 + n_t R^2 N_p^2 + N^3/6)` flops in
one compiled loop, instead of batched ``eigh`` calls on :math:`(n, N, N)` arrays (6x less
time at circle_updown k = 2 level 4, where :math:`N = 50`).
"""

from __future__ import annotations

import numba
import numpy as np
import numpy.typing as npt

__all__ = ["projected_squares"]


@numba.njit(cache=True, fastmath=True)
def _projected_squares(mu, v, space, time, cutoff):  # pragma: no cover - compiled
    n_t, n_c, n_s = mu.shape
    n_comp = v.shape[0]
    n_p = space.shape[1]
    n_r = time.shape[1]
    n = n_p * n_r
    out = np.zeros(n_c)
    gram_j = np.empty((n_t, n_p, n_p))
    moments_j = np.empty((n_t, n_comp, n_p))
    gram = np.empty((n, n))
    rhs = np.empty((n, n_comp))
    row = np.empty(n)
    for c in range(n_c):
        gram_j[:] = 0.0
        moments_j[:] = 0.0
        for j in range(n_t):
            for s in range(n_s):
                w = mu[j, c, s]
                for a in range(n_p):
                    wa = w * space[s, a]
                    for d in range(a + 1):
                        gram_j[j, a, d] += wa * space[s, d]
                    for i in range(n_comp):
                        moments_j[j, i, a] += wa * v[i, j, c, s]
            for a in range(n_p):
                for d in range(a):
                    gram_j[j, d, a] = gram_j[j, a, d]
        # G = sum_j (T_j T_j^T) (x) G_j, block (b, e) for e <= b, mirrored
        gram[:] = 0.0
        rhs[:] = 0.0
        for j in range(n_t):
            for b in range(n_r):
                for e in range(b + 1):
                    f = time[j, b] * time[j, e]
                    for a in range(n_p):
                        for d in range(n_p):
                            gram[b * n_p + a, e * n_p + d] += f * gram_j[j, a, d]
                for a in range(n_p):
                    for i in range(n_comp):
                        rhs[b * n_p + a, i] += time[j, b] * moments_j[j, i, a]
        for m in range(n):
            for o in range(m):
                gram[o, m] = gram[m, o]
        # Cholesky with diagonal pivoting (rows and columns swapped into place): b^T G^+ b
        # is the sum over the accepted pivots of (reduced rhs)^2 / pivot; it stops where the
        # largest remaining Schur-complement diagonal is below the cut-off
        total = 0.0
        for k in range(n):
            p = k
            for m in range(k + 1, n):
                if gram[m, m] > gram[p, p]:
                    p = m
            pivot = gram[p, p]
            if not pivot > cutoff[c]:
                break
            if p != k:
                row[:] = gram[k]
                gram[k] = gram[p]
                gram[p] = row
                for m in range(n):
                    x = gram[m, k]
                    gram[m, k] = gram[m, p]
                    gram[m, p] = x
                for i in range(n_comp):
                    x = rhs[k, i]
                    rhs[k, i] = rhs[p, i]
                    rhs[p, i] = x
            for i in range(n_comp):
                total += rhs[k, i] * rhs[k, i] / pivot
            for m in range(k + 1, n):
                f = gram[m, k] / pivot
                for o in range(k + 1, n):
                    gram[m, o] -= f * gram[k, o]
                for i in range(n_comp):
                    rhs[m, i] -= f * rhs[k, i]
        out[c] = total
    return out


def projected_squares(
    mu: npt.NDArray[np.float64],
    v: npt.NDArray[np.float64],
    space_basis: npt.NDArray[np.float64],
    time_basis: npt.NDArray[np.float64],
    cutoff: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    r""":math:`b^T G^{+} b = \int_K (\Pi v)^2` of each cut cell, shape ``(n,)``.

    Args:
        mu: The fitted rule's weights :math:`\mu_{js}` (measure included), ``(n_t, n, n_s)``.
        v: The values :math:`v_i = w_i\sqrt{J}` at its points, ``(n_comp, n_t, n, n_s)``.
        space_basis: :math:`S_a(\hat x_s)`, ``(n_s, N_p)``.
        time_basis: :math:`T_b(\tau_j)`, ``(n_t, R)``.
        cutoff: Per cell, the smallest Schur-complement pivot kept, ``(n,)``; below it a
            direction counts as outside the cut part.
    """
    return _projected_squares(
        np.ascontiguousarray(mu, dtype=np.float64),
        np.ascontiguousarray(v, dtype=np.float64),
        np.ascontiguousarray(space_basis, dtype=np.float64),
        np.ascontiguousarray(time_basis, dtype=np.float64),
        np.ascontiguousarray(cutoff, dtype=np.float64),
    )
