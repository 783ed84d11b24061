r"""Compiled (numba) kernels: the per-point loops that NumPy would run as many array passes.

Three jobs, each a loop over cells and points that is cheap per point but runs at
:math:`10^4..10^5` points per slab; in NumPy each step is a dozen array passes, so the
passes, not the flops, cost. Here one compiled loop does the work at each point.

1. **The negative part of a P1 cell** (:func:`negative_part_simplices`): the simplices of
   :math:`\{\phi^{lin} < 0\}` in the reference cell from the vertex values of
   :math:`\phi^{lin}` (the kernel of
   :func:`dolfinx_st.integration.rules.negative_part_simplices`).
2. **Space-time moments of the cut cells** (:func:`cut_cell_moments`):
   :math:`\int_{Q^{lin}\cap(T\times I_n)} \hat x^\alpha P_b(2\tau - 1)`, summed over the
   time samples and the simplices of the negative part without forming the points (the
   moments that the fitted cut-cell rules of :mod:`dolfinx_st.integration.rules` match).
3. **Time blocks of the factorised assembly** (:func:`take_time_blocks`): one time
   point's spatial CSR blocks times their time factors added to the blocked matrix
   :math:`(k_t + 1)^2` values per nonzero, zeroing the spatial values on the way (one
   pass instead of a zeroing, a copy, a product and a scatter; used by
   :mod:`dolfinx_st.discretisation.assembly`).

The fourth such loop, the per-point inverse of the deformed element maps (the penalty's
pull-back and the slab transfer), is in :mod:`dolfinx_st._inverse_map`
(:func:`~dolfinx_st._inverse_map.invert_deformed_maps`; its old name here still works,
with a ``DeprecationWarning``).
"""

from __future__ import annotations

import numba
import numpy as np
import numpy.typing as npt

from dolfinx_st._deprecation import moved_names

__all__ = [
    "cut_cell_moments",
    "negative_part_simplices",
    "take_time_blocks",
]

__getattr__ = moved_names(
    __name__,
    dict.fromkeys(
        (
            "_det3",
            "_exponents",
            "_invert",
            "_padded",
            "invert_deformed_maps",
            "monomial_coefficients",
        ),
        "dolfinx_st._inverse_map",
    ),
)


@numba.njit(cache=True, inline="always")
def _det(a: npt.NDArray[np.float64]) -> float:  # pragma: no cover - compiled
    if a.shape[0] == 2:
        return a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    return (
        a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
        - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
        + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0])
    )


@numba.njit(cache=True, inline="always")
def _cut_point(v, f, a, b, out):  # pragma: no cover - compiled
    """The zero of the linear f on the edge (v_a, v_b); v_a where f_a/(f_a - f_b) is not finite."""
    s = f[a] / (f[a] - f[b])
    if not np.isfinite(s):
        s = 0.0
    for t in range(v.shape[1]):
        out[t] = v[a, t] + s * (v[b, t] - v[a, t])


@numba.njit(cache=True)
def _negative_part(values, ref, simplices):  # pragma: no cover - compiled
    """Sub-simplices of {f < 0} in the reference cell into ``simplices (K, tdim + 1, tdim)``.

    The subdivision of :func:`dolfinx_st.integration.rules.negative_part_simplices`;
    returns how many were written.
    """
    nv = values.size
    tdim = nv - 1
    v = np.empty((nv, tdim))
    f = np.empty(nv)
    count = 0
    for negative_first in (True, False):  # negative vertices first, order kept
        for i in range(nv):
            if (values[i] < 0.0) == negative_first:
                f[count] = values[i]
                v[count] = ref[i]
                count += 1
    num_neg = 0
    for i in range(nv):
        if values[i] < 0.0:
            num_neg += 1
    if num_neg == 0:
        return 0
    if num_neg == nv:
        simplices[0] = v
        return 1
    if tdim == 2:
        if num_neg == 1:
            simplices[0, 0] = v[0]
            _cut_point(v, f, 0, 1, simplices[0, 1])
            _cut_point(v, f, 0, 2, simplices[0, 2])
            return 1
        p12 = np.empty(2)
        _cut_point(v, f, 1, 2, p12)
        simplices[0, 0] = v[0]
        simplices[0, 1] = v[1]
        simplices[0, 2] = p12
        simplices[1, 0] = v[0]
        simplices[1, 1] = p12
        _cut_point(v, f, 0, 2, simplices[1, 2])
        return 2
    if num_neg == 1:
        simplices[0, 0] = v[0]
        for j in range(1, 4):
            _cut_point(v, f, 0, j, simplices[0, j])
        return 1
    # a prism with bottom a_i and top b_i joined along a_i b_i, split into 3 tetrahedra
    a = np.empty((3, 3))
    b = np.empty((3, 3))
    if num_neg == 2:
        a[0] = v[0]
        _cut_point(v, f, 0, 2, a[1])
        _cut_point(v, f, 0, 3, a[2])
        b[0] = v[1]
        _cut_point(v, f, 1, 2, b[1])
        _cut_point(v, f, 1, 3, b[2])
    else:
        a[0] = v[0]
        a[1] = v[1]
        a[2] = v[2]
        for j in range(3):
            _cut_point(v, f, j, 3, b[j])
    simplices[0, 0], simplices[0, 1], simplices[0, 2], simplices[0, 3] = a[0], a[1], a[2], b[0]
    simplices[1, 0], simplices[1, 1], simplices[1, 2], simplices[1, 3] = a[1], a[2], b[0], b[1]
    simplices[2, 0], simplices[2, 1], simplices[2, 2], simplices[2, 3] = a[2], b[0], b[1], b[2]
    return 3


@numba.njit(cache=True)
def _negative_parts(values):  # pragma: no cover - compiled; tested through the rules
    n, nv = values.shape
    tdim = nv - 1
    ref = np.zeros((nv, tdim))
    for t in range(tdim):
        ref[t + 1, t] = 1.0
    simplices = np.zeros((n, 2 if tdim == 2 else 3, nv, tdim))
    volumes = np.zeros((n, simplices.shape[1]))
    edges = np.empty((tdim, tdim))
    factorial = 2.0 if tdim == 2 else 6.0
    for c in range(n):
        for k in range(_negative_part(values[c], ref, simplices[c])):
            for r in range(tdim):
                for t in range(tdim):
                    edges[r, t] = simplices[c, k, r + 1, t] - simplices[c, k, 0, t]
            volumes[c, k] = abs(_det(edges)) / factorial
    return simplices, volumes


def negative_part_simplices(
    vertex_values: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The kernel of :func:`dolfinx_st.integration.rules.negative_part_simplices` (same shapes)."""
    values = np.ascontiguousarray(vertex_values, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] not in (3, 4):
        raise ValueError(f"vertex_values must have shape (n, 3) or (n, 4), got {values.shape}")
    return _negative_parts(values)


@numba.njit(cache=True)
def _cut_moments(
    values, time_weights, tau, points, weights, alphas, num_time
):  # pragma: no cover - compiled; tested through cut_cell_moments
    n, m, nv = values.shape
    tdim = nv - 1
    num_alpha = alphas.shape[0]
    degree = 0
    for i in range(num_alpha):
        for t in range(tdim):
            degree = max(degree, alphas[i, t])
    ref = np.zeros((nv, tdim))
    for t in range(tdim):
        ref[t + 1, t] = 1.0
    simplices = np.empty((3, nv, tdim))
    edges = np.empty((tdim, tdim))
    x = np.empty(tdim)
    power = np.empty((tdim, degree + 1))
    spatial = np.empty(num_alpha)
    legendre = np.empty(num_time)
    moments = np.zeros((n, num_alpha, num_time))
    factorial = 2.0 if tdim == 2 else 6.0
    weight_sum = weights.sum()
    for c in range(n):
        for j in range(m):
            if time_weights[c, j] == 0.0:
                continue
            count = _negative_part(values[c, j], ref, simplices)
            if count == 0:
                continue
            spatial[:] = 0.0
            for k in range(count):
                for r in range(tdim):
                    for t in range(tdim):
                        edges[r, t] = simplices[k, r + 1, t] - simplices[k, 0, t]
                volume = abs(_det(edges)) / factorial
                if volume == 0.0:
                    continue
                scale = volume / weight_sum * time_weights[c, j]
                for q in range(weights.size):
                    for t in range(tdim):
                        s = simplices[k, 0, t]
                        for r in range(tdim):
                            s += points[q, r] * edges[r, t]
                        x[t] = s
                        power[t, 0] = 1.0
                        for p in range(1, degree + 1):
                            power[t, p] = power[t, p - 1] * s
                    w = scale * weights[q]
                    for i in range(num_alpha):
                        term = w
                        for t in range(tdim):
                            term *= power[t, alphas[i, t]]
                        spatial[i] += term
            # Legendre P_b(2 tau - 1) by the three-term recurrence
            z = 2.0 * tau[c, j] - 1.0
            legendre[0] = 1.0
            if num_time > 1:
                legendre[1] = z
            for b in range(2, num_time):
                legendre[b] = ((2 * b - 1) * z * legendre[b - 1] - (b - 1) * legendre[b - 2]) / b
            for i in range(num_alpha):
                for b in range(num_time):
                    moments[c, i, b] += spatial[i] * legendre[b]
    return moments


def cut_cell_moments(
    vertex_values: npt.NDArray[np.float64],
    time_weights: npt.NDArray[np.float64],
    tau: npt.NDArray[np.float64],
    points: npt.NDArray[np.float64],
    weights: npt.NDArray[np.float64],
    alphas: npt.NDArray[np.int64],
    num_time: int,
) -> npt.NDArray[np.float64]:
    r"""Space-time moments :math:`\int_{Q^{lin}\cap(T\times I_n)} \hat x^\alpha P_b(2\tau - 1)`.

    At each time sample :math:`\tau_{cj}` (weight :math:`\omega_{cj}`) the part
    :math:`\{\phi^{lin} < 0\}` of the reference cell is subdivided into simplices, the
    reference rule ``(points, weights)`` is pushed to each, and
    :math:`\sum_j \omega_{cj} \sum_q w_q \hat x_q^\alpha P_b(2\tau_{cj} - 1)` is summed
    without forming the points (reference measure, no :math:`|\det J_T|`).

    Args:
        vertex_values: :math:`\phi^{lin}` at the cell vertices per sample ``(n, m, tdim + 1)``.
        time_weights: :math:`\omega_{cj}`, ``(n, m)`` (0 skips a sample).
        tau: Reference times :math:`\tau_{cj}`, ``(n, m)``.
        points: Rule on the reference simplex, ``(nq, tdim)``.
        weights: Its weights, ``(nq,)``.
        alphas: Multi-indices :math:`\alpha`, ``(N_a, tdim)``.
        num_time: Number of Legendre polynomials :math:`P_0..P_{N_b - 1}`.

    Returns:
        Shape ``(n, N_a, N_b)``.
    """
    n, m, nv = vertex_values.shape
    if nv not in (3, 4):
        raise ValueError(f"vertex_values must have 3 or 4 vertices per cell, got {nv}")
    if n == 0 or m == 0:
        return np.zeros((n, alphas.shape[0], int(num_time)))
    return _cut_moments(
        np.ascontiguousarray(vertex_values, dtype=np.float64),
        np.ascontiguousarray(time_weights, dtype=np.float64),
        np.ascontiguousarray(tau, dtype=np.float64),
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(weights, dtype=np.float64),
        np.ascontiguousarray(alphas, dtype=np.int64),
        int(num_time),
    )


@numba.njit(cache=True)
def _take_time_blocks(data, block, entries, columns, weights, out):  # pragma: no cover
    n_entries = entries.shape[0]
    n_columns = columns.shape[0]
    n_out = weights.shape[1]
    for i in range(n_entries):
        e = entries[i]
        base = e * block
        for c in range(n_columns):
            value = data[base + columns[c]]
            if value != 0.0:
                for t in range(n_out):
                    out[e, t] += value * weights[c, t]
        for c in range(block):
            data[base + c] = 0.0


def take_time_blocks(
    data: npt.NDArray[np.float64],
    block: int,
    entries: npt.NDArray[np.int64],
    columns: npt.NDArray[np.int64],
    weights: npt.NDArray[np.float64],
    out: npt.NDArray[np.float64],
) -> None:
    r"""Add one time point's spatial blocks, times their time factors, to the time blocks.

    ``data`` holds the CSR values of the factorised form, ``block`` values per nonzero (its
    argument blocks, row-major); for each nonzero position ``e`` in ``entries`` (distinct)
    and used column ``c`` of the block, :math:`S_{ec}\, w_c` (``weights[c]``:
    :math:`g^q_j\otimes f^p_j` flattened, ``(n_columns, (k_t + 1)^2)``) is added to the time
    block ``out[e]`` (``out``: the blocked matrix's values, ``(nnz, (k_t + 1)^2)``), and the
    entry's values are set to zero for the next assembly: one pass instead of a zeroing, a
    copy, a product and a scatter.
    """
    _take_time_blocks(
        data,
        int(block),
        np.ascontiguousarray(entries, dtype=np.int64),
        np.ascontiguousarray(columns, dtype=np.int64),
        np.ascontiguousarray(weights, dtype=np.float64),
        out,
    )
