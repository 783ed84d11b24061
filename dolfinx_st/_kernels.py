r"""Compiled (numba) kernels: the per-point loops that NumPy would run as many array passes.

Four jobs, each a loop over cells and points that is cheap per point but runs at
:math:`10^4..10^5` points per slab; in NumPy each step is a dozen array passes, so the
passes, not the flops, cost. Here one compiled loop does the work at each point.

1. **Inverse deformed element maps** (:func:`invert_deformed_maps`, with
   :func:`monomial_coefficients`). The deformed element map of a cell is
   :math:`\Phi(\hat x) = v_0 + J\hat x + D(\hat x)` with the affine part :math:`J` and the
   displacement :math:`D = \Theta_h - \mathrm{id}`, a :math:`P^{q_s}` polynomial on the
   cell. Two places invert it point by point: the deformed-patch ghost penalty (the
   neighbour's pull-back :math:`\Phi_o^{-1}(\Phi_j(\hat x_q))`) and the transfer of
   :math:`u_h^{n-1,-}` between slabs (the preimage through the previous slab's map), both
   Newton on 2x2 or 3x3 systems run to the end at each point. The kernel evaluates
   :math:`D` in monomials about the reference cell's centroid,
   :math:`D(\hat x) = \sum_m a_m (\hat x - c)^{\alpha_m}`: :func:`monomial_coefficients`
   converts the element dofs of each cell to the :math:`a_m` once (checked against basix's
   tabulation). :math:`D` is :math:`O(h^2)` near the interface, so the rounding of this
   basis (:math:`\kappa\varepsilon|D|`) is far below the Newton tolerance :math:`10^{-13}h`.
2. **The negative part of a P1 cell** (:func:`negative_part_simplices`): the simplices of
   :math:`\{\phi^{lin} < 0\}` in the reference cell from the vertex values of
   :math:`\phi^{lin}` (the kernel of
   :func:`dolfinx_st.integration.rules.negative_part_simplices`).
3. **Space-time moments of the cut cells** (:func:`cut_cell_moments`):
   :math:`\int_{Q^{lin}\cap(T\times I_n)} \hat x^\alpha P_b(2\tau - 1)`, summed over the
   time samples and the simplices of the negative part without forming the points (the
   moments that the fitted cut-cell rules of :mod:`dolfinx_st.integration.rules` match).
4. **Time blocks of the factorised assembly** (:func:`take_time_blocks`): one time
   point's spatial CSR blocks times their time factors added to the blocked matrix
   :math:`(k_t + 1)^2` values per nonzero, zeroing the spatial values on the way (one
   pass instead of a zeroing, a copy, a product and a scatter; used by
   :mod:`dolfinx_st.discretisation.assembly`).
"""

from __future__ import annotations

from typing import Any

import basix
import numba
import numpy as np
import numpy.typing as npt

__all__ = [
    "cut_cell_moments",
    "invert_deformed_maps",
    "monomial_coefficients",
    "negative_part_simplices",
    "take_time_blocks",
]


def _exponents(tdim: int, degree: int) -> npt.NDArray[np.int64]:
    """Multi-indices of total degree <= ``degree``, shape ``(nm, tdim)``."""
    return np.array(
        [e for e in np.ndindex(*(degree + 1,) * tdim) if sum(e) <= degree], dtype=np.int64
    )


def monomial_coefficients(
    element: Any, dofs: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Monomial coefficients :math:`a_m` of :math:`D` on each cell.

    Args:
        element: The basix P^{q_s} element of :math:`D` (triangle or tetrahedron).
        dofs: Its dofs of :math:`D` per cell, shape ``(c, nd, gdim)``.

    Returns:
        ``(exponents, centroid, coefficients)``: ``(nm, tdim)``, ``(tdim,)`` and
        ``(c, nm, gdim)`` with :math:`D(\hat x) = \sum_m a_m (\hat x - c)^{\alpha_m}`.
    """
    cell, degree = element.cell_type, int(element.degree)
    tdim = {basix.CellType.triangle: 2, basix.CellType.tetrahedron: 3}[cell]
    exponents = _exponents(tdim, degree)
    centroid = np.full(tdim, 1.0 / (tdim + 1))
    # least squares on more points than dofs; exact, as both span P^degree
    points = np.asarray(basix.make_quadrature(cell, 2 * degree + 2)[0])
    monomials = np.prod((points - centroid)[:, None, :] ** exponents[None], axis=-1)
    values = element.tabulate(0, points)[0, :, :, 0]
    conversion = np.linalg.lstsq(monomials, values, rcond=None)[0]  # (nm, nd)
    error = np.max(np.abs(monomials @ conversion - values))
    if error > 1e-11:  # pragma: no cover - only an element that is not P^degree gets here
        raise ValueError(f"the geometry element is not a full P{degree} (fit error {error:.1e})")
    return exponents, centroid, np.matmul(conversion, dofs)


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
def _det3(a00, a01, a02, a10, a11, a12, a20, a21, a22):  # pragma: no cover - compiled
    return (
        a00 * (a11 * a22 - a12 * a21)
        - a01 * (a10 * a22 - a12 * a20)
        + a02 * (a10 * a21 - a11 * a20)
    )


@numba.njit(cache=True)
def _invert(
    exponents, centroid, coefficients, jac, target, start, h, tolerance, max_iterations
):  # pragma: no cover - compiled; tested through invert_deformed_maps
    # 2D comes padded to 3D (a third coordinate with J = 1, D = 0, target 0): one code
    # path whose state lives in scalars (registers), not in arrays that might alias
    c, nq = start.shape[:2]
    degree = 0
    for m in range(exponents.shape[0]):
        degree = max(degree, exponents[m, 0] + exponents[m, 1] + exponents[m, 2])
    x_out = start.copy()
    ratio = np.zeros((c, nq))
    done = np.zeros((c, nq), dtype=np.bool_)
    folded = np.zeros((c, nq), dtype=np.bool_)
    p0 = np.empty(degree + 1)
    p1 = np.empty(degree + 1)
    p2 = np.empty(degree + 1)
    for cell in range(c):
        j00, j01, j02 = jac[cell, 0, 0], jac[cell, 0, 1], jac[cell, 0, 2]
        j10, j11, j12 = jac[cell, 1, 0], jac[cell, 1, 1], jac[cell, 1, 2]
        j20, j21, j22 = jac[cell, 2, 0], jac[cell, 2, 1], jac[cell, 2, 2]
        orientation = 1.0 if _det3(j00, j01, j02, j10, j11, j12, j20, j21, j22) > 0.0 else -1.0
        for q in range(nq):
            x0, x1, x2 = start[cell, q, 0], start[cell, q, 1], start[cell, q, 2]
            a00 = a01 = a02 = a10 = a11 = a12 = a20 = a21 = a22 = 0.0
            for iteration in range(max_iterations + 1):
                z0, z1, z2 = x0 - centroid[0], x1 - centroid[1], x2 - centroid[2]
                p0[0] = p1[0] = p2[0] = 1.0
                for p in range(1, degree + 1):
                    p0[p] = p0[p - 1] * z0
                    p1[p] = p1[p - 1] * z1
                    p2[p] = p2[p - 1] * z2
                v0 = v1 = v2 = 0.0
                g00 = g01 = g02 = g10 = g11 = g12 = g20 = g21 = g22 = 0.0
                for m in range(exponents.shape[0]):
                    e0, e1, e2 = exponents[m, 0], exponents[m, 1], exponents[m, 2]
                    q0, q1, q2 = p0[e0], p1[e1], p2[e2]
                    term = q0 * q1 * q2
                    d0 = e0 * p0[e0 - 1] * q1 * q2 if e0 > 0 else 0.0
                    d1 = e1 * p1[e1 - 1] * q0 * q2 if e1 > 0 else 0.0
                    d2 = e2 * p2[e2 - 1] * q0 * q1 if e2 > 0 else 0.0
                    c0, c1, c2 = (
                        coefficients[cell, m, 0],
                        coefficients[cell, m, 1],
                        coefficients[cell, m, 2],
                    )
                    v0 += c0 * term
                    v1 += c1 * term
                    v2 += c2 * term
                    g00 += c0 * d0
                    g01 += c0 * d1
                    g02 += c0 * d2
                    g10 += c1 * d0
                    g11 += c1 * d1
                    g12 += c1 * d2
                    g20 += c2 * d0
                    g21 += c2 * d1
                    g22 += c2 * d2
                r0 = j00 * x0 + j01 * x1 + j02 * x2 + v0 - target[cell, q, 0]
                r1 = j10 * x0 + j11 * x1 + j12 * x2 + v1 - target[cell, q, 1]
                r2 = j20 * x0 + j21 * x1 + j22 * x2 + v2 - target[cell, q, 2]
                norm = np.sqrt(r0 * r0 + r1 * r1 + r2 * r2) / h[cell]
                ratio[cell, q] = norm
                a00, a01, a02 = j00 + g00, j01 + g01, j02 + g02
                a10, a11, a12 = j10 + g10, j11 + g11, j12 + g12
                a20, a21, a22 = j20 + g20, j21 + g21, j22 + g22
                if norm <= tolerance:
                    done[cell, q] = True
                    break
                if iteration == max_iterations:
                    break
                # Cramer's rule, as the NumPy path: a singular step gives NaN (not converged)
                det = _det3(a00, a01, a02, a10, a11, a12, a20, a21, a22)
                x0 -= _det3(r0, a01, a02, r1, a11, a12, r2, a21, a22) / det
                x1 -= _det3(a00, r0, a02, a10, r1, a12, a20, r2, a22) / det
                x2 -= _det3(a00, a01, r0, a10, a11, r1, a20, a21, r2) / det
            x_out[cell, q, 0], x_out[cell, q, 1], x_out[cell, q, 2] = x0, x1, x2
            if done[cell, q]:
                det = _det3(a00, a01, a02, a10, a11, a12, a20, a21, a22)
                folded[cell, q] = det * orientation <= 0.0
    return x_out, done, ratio, folded


def _padded(array: npt.NDArray[Any], axes: tuple[int, ...]) -> npt.NDArray:
    """``array`` grown to length 3 along ``axes`` (2D data as 3D), C-contiguous float64."""
    shape = list(array.shape)
    for axis in axes:
        shape[axis] = 3
    out = np.zeros(shape, dtype=np.float64)
    out[tuple(slice(0, n) for n in array.shape)] = array
    return out


def invert_deformed_maps(
    element: Any,
    jac: npt.NDArray[np.float64],
    deformation: npt.NDArray[np.float64],
    target: npt.NDArray[np.float64],
    start: npt.NDArray[np.float64],
    h: npt.NDArray[np.float64],
    *,
    tolerance: float,
    max_iterations: int,
) -> tuple[
    npt.NDArray[np.float64], npt.NDArray[np.bool_], npt.NDArray[np.float64], npt.NDArray[np.bool_]
]:
    r"""Newton for :math:`J\hat x + D(\hat x) = y - v_0` at every point of every cell.

    Args:
        element: The basix P^{q_s} element of :math:`D`.
        jac: Affine Jacobians :math:`J`, shape ``(c, gdim, tdim)``.
        deformation: Lagrange dofs of :math:`D` per cell, ``(c, nd, gdim)``.
        target: :math:`y - v_0`, ``(c, nq, gdim)`` (physical, relative to the origin).
        start: Initial reference points, ``(c, nq, tdim)``.
        h: Length scale per cell, ``(c,)``.
        tolerance: A point is done when :math:`|J\hat x + D(\hat x) - (y - v_0)| \le`
            ``tolerance * h``.
        max_iterations: Newton steps at most.

    Returns:
        ``(X, done, residual_over_h, folded)``, shapes ``(c, nq, tdim)``, ``(c, nq)``,
        ``(c, nq)``, ``(c, nq)``; ``folded`` marks converged points where
        :math:`\det(J + \nabla D)` has the opposite sign of :math:`\det J`.
    """
    exponents, centroid, coefficients = monomial_coefficients(element, deformation)
    c, nq = start.shape[:2]
    if c == 0 or nq == 0:
        return (
            start.copy(),
            np.zeros((c, nq), dtype=np.bool_),
            np.zeros((c, nq)),
            np.zeros((c, nq), dtype=np.bool_),
        )
    gdim = jac.shape[1]
    if gdim == 3:
        x, done, ratio, folded = _invert(
            exponents,
            centroid,
            np.ascontiguousarray(coefficients, dtype=np.float64),
            np.ascontiguousarray(jac, dtype=np.float64),
            np.ascontiguousarray(target, dtype=np.float64),
            np.ascontiguousarray(start, dtype=np.float64),
            np.ascontiguousarray(h, dtype=np.float64),
            float(tolerance),
            int(max_iterations),
        )
        return x, done, ratio, folded
    jac3 = _padded(jac, (1, 2))
    jac3[:, 2, 2] = 1.0
    x, done, ratio, folded = _invert(
        _padded(exponents, (1,)).astype(np.int64),
        _padded(centroid, (0,)),
        _padded(coefficients, (2,)),
        jac3,
        _padded(target, (2,)),
        _padded(start, (2,)),
        np.ascontiguousarray(h, dtype=np.float64),
        float(tolerance),
        int(max_iterations),
    )
    return np.ascontiguousarray(x[..., :2]), done, ratio, folded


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
