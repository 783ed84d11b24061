r"""The inverse of the deformed element map, :math:`\Phi^{-1}(y)`, point by point.

The deformed element map of a cell is :math:`\Phi(\hat x) = v_0 + J\hat x + D(\hat x)` with
the affine part :math:`J` and the displacement :math:`D = \Theta_h - \mathrm{id}`, a
:math:`P^{q_s}` polynomial on the cell. Three places invert it: the deformed-patch ghost
penalty (the neighbour's pull-back :math:`\Phi_o^{-1}(\Phi_j(\hat x_q))`,
:mod:`dolfinx_st.discretisation.patch_matrices`), the transfer of :math:`u_h^{n-1,-}`
between slabs (the preimage through the previous slab's map,
:mod:`dolfinx_st.integration.transfer`) and the point evaluation of :math:`u_h`
(:mod:`dolfinx_st.integration.evaluation`). This module is their one home:

- :func:`invert_deformed_maps`: Newton from a start point, all three use it. These are a
  few Newton steps on 2x2 or 3x3 systems at 10^4..10^5 points; in NumPy each step is a
  dozen array passes, so the passes, not the flops, cost. Here one compiled loop runs
  Newton to the end at each point.
- :func:`continued_pull_back`: where that Newton fails, the continuation (homotopy) from
  the affine map; the penalty uses it (the transfer keeps the cell's start point there and
  the evaluation looks in the next cell instead).

The kernel evaluates :math:`D` in monomials about the reference cell's centroid,
:math:`D(\hat x) = \sum_m a_m (\hat x - c)^{\alpha_m}`: :func:`monomial_coefficients`
converts the element dofs of each cell to the :math:`a_m` once (the conversion is checked
against basix's tabulation). :math:`D` is :math:`O(h^2)` near the interface, so the rounding of
this basis (:math:`\kappa\varepsilon|D|`) is far below the Newton tolerance
:math:`10^{-13}h`.
"""

from __future__ import annotations

from typing import Any, Protocol

import basix
import numba
import numpy as np
import numpy.typing as npt

from dolfinx_st._newton import batched_newton

__all__ = [
    "Element",
    "continued_pull_back",
    "det_small",
    "invert_deformed_maps",
    "monomial_coefficients",
    "solve_small",
    "values_and_gradients",
]


class Element(Protocol):
    """What is used of a basix element (``basix.create_element`` or ``V.element.basix_element``)."""

    @property
    def cell_type(self) -> basix.CellType: ...

    @property
    def degree(self) -> int: ...

    @property
    def dim(self) -> int: ...

    def tabulate(self, n: int, x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...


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


def det_small(a: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Determinants of many 2x2 or 3x3 matrices, shape ``(..., d, d)``."""
    if a.shape[-1] == 2:
        return a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    return (
        a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
        - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
        + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0])
    )


def solve_small(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Solve many 2x2 or 3x3 systems ``a x = b`` (Cramer); ``a (..., d, d)``, ``b (..., d)``."""
    a = a.copy()
    det = det_small(a)
    d = a.shape[-1]
    x = np.empty(b.shape)
    for i in range(d):
        column = a[..., :, i].copy()
        a[..., :, i] = b
        x[..., i] = det_small(a)
        a[..., :, i] = column
    return x / det[..., None]


def values_and_gradients(
    geometry_element: Element, x: npt.NDArray[np.float64], deformation: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Values :math:`D(X)` and gradients :math:`\nabla_X D(X)` at ``x (p, tdim)``.

    ``deformation`` holds the dofs per point, ``(p, ngdofs, gdim)``.
    """
    tab = geometry_element.tabulate(1, x)[..., 0]  # (1 + tdim, p, ngdofs)
    values = np.einsum("pn,png->pg", tab[0], deformation)
    gradients = np.einsum("tpn,png->pgt", tab[1:], deformation)
    return values, gradients


def continued_pull_back(
    geometry_element: Element,
    jac: npt.NDArray[np.float64],
    deformation: npt.NDArray[np.float64],
    target: npt.NDArray[np.float64],
    start: npt.NDArray[np.float64],
    h: npt.NDArray[np.float64],
    *,
    tolerance: float,
    max_steps: int = 40,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int8]]:
    r"""Pull-back :math:`\Phi_o^{-1}(y)` by continuation from the affine map, per point.

    With :math:`X_0 = F_o^{-1}(F_j(\hat x_q))` (the affine pull-back, relative to the
    origin) and :math:`D_j = y - J X_0` (the deformation of the point in :math:`T_j`), the
    homotopy

    .. math:: H(X, s) = J (X - X_0) + s\,(D_o(X) - D_j) = 0,\qquad s: 0 \to 1,

    joins the affine pull-back (:math:`s = 0`) to the deformed one (:math:`s = 1`): the
    deformation is switched on gradually. Each step predicts along the tangent
    :math:`dX/ds = -(J + s\nabla D_o)^{-1}(D_o(X) - D_j)` and corrects by Newton with line
    search (:func:`~dolfinx_st._newton.batched_newton`); a step is accepted when the
    corrector converges, :math:`\det(J + s\nabla D_o)` keeps the sign of :math:`\det J`
    and the point moves less than half a reference cell; otherwise it is shortened. The
    path ends at :math:`s = 1` with :math:`|H| \le` ``tolerance * h``, or fails where the
    step shrinks below :math:`10^{-3}`: a fold if the last rejected step crossed
    :math:`\det(J + s\nabla D_o) = 0` (the deformed map has no inverse connected to the
    affine one there), else a stall.

    Args:
        geometry_element: Element of :math:`D` (degree :math:`q_s`).
        jac: :math:`J = DF_o` per point, shape ``(p, gdim, tdim)``.
        deformation: Dofs of :math:`D_o` per point, ``(p, ngdofs, gdim)``.
        target: :math:`y - v_0`, ``(p, gdim)``.
        start: :math:`X_0`, ``(p, tdim)``.
        h: Length scale per point, ``(p,)``.
        tolerance: Final residual tolerance relative to ``h``.
        max_steps: Continuation steps before giving up.

    Returns:
        ``(X, state)``, shapes ``(p, tdim)`` and ``(p,)``; state 1 where the path reached
        :math:`s = 1`, 2 at a fold, 3 where it stalled, 0 where ``max_steps`` ran out.
    """
    num = start.shape[0]
    d_j = target - np.einsum("pgt,pt->pg", jac, start)
    orientation = np.sign(det_small(jac))
    x = start.copy()
    s = np.zeros(num)
    ds = np.full(num, 0.25)
    state = np.zeros(num, dtype=np.int8)  # 0 on the path, 1 arrived, 2 fold, 3 stalled
    for _ in range(max_steps):
        work = np.flatnonzero(state == 0)
        if work.size == 0:
            break
        s_new = np.minimum(s[work] + ds[work], 1.0)
        values, gradients = values_and_gradients(geometry_element, x[work], deformation[work])
        tangent = -solve_small(jac[work] + s[work, None, None] * gradients, values - d_j[work])
        guess = x[work] + (s_new - s[work])[:, None] * tangent

        def homotopy(
            y: npt.NDArray[np.float64],
            active: npt.NDArray[np.intp],
            work: npt.NDArray[np.intp] = work,
            s_new: npt.NDArray[np.float64] = s_new,
        ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
            points = work[active]
            val, grad = values_and_gradients(geometry_element, y, deformation[points])
            residual = np.einsum("pgt,pt->pg", jac[points], y - start[points])
            residual += s_new[active, None] * (val - d_j[points])
            return residual, jac[points] + s_new[active, None, None] * grad

        corrected = batched_newton(
            homotopy, guess, max_iterations=6, step_tolerance=1e-9, line_search=2
        )
        y = corrected.solution
        _, jac_new = homotopy(y, np.arange(work.size))
        final = s_new == 1.0
        crossed = det_small(jac_new) * orientation[work] <= 0.0
        accept = (
            corrected.converged
            & (corrected.residual_norm <= np.where(final, tolerance, 1e-8) * h[work])
            & ~crossed
            & (np.linalg.norm(y - x[work], axis=1) <= 0.5)
        )
        good, bad = work[accept], work[~accept]
        x[good], s[good] = y[accept], s_new[accept]
        state[good[final[accept]]] = 1
        ds[good] = np.minimum(2.0 * ds[good], 0.5)
        ds[bad] *= 0.25
        ended = ds[bad] < 1e-3
        state[bad[ended]] = np.where(crossed[~accept][ended], 2, 3)
    return x, state
