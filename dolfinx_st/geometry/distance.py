r"""The distance kernel: per-node Newton solves for :math:`d_{h,i}` (eq. ``def_dhi``).

For an active cell :math:`T`, a time node :math:`t_i` and a P^{q_s} node :math:`x` of
:math:`T`, find the :math:`d` of smallest modulus with

.. math::
    \mathcal{E}_T\phi_{h,i}(x + d\,G_{h,i}(x))
    = (1 - b_i(x))\,\phi^{lin}_i(x) + b_i(x)\,\phi_{h,i}(x).

:math:`\mathcal{E}_T\phi_{h,i}` is a polynomial of degree :math:`q_s` in reference
coordinates, so along the search line it is the polynomial
:math:`g(d) = \sum_{m \le q_s} c_m d^m` with
:math:`c_m = \sum_{|\alpha| = m} \partial^\alpha\hat\phi(\hat x)\,\hat w^\alpha/\alpha!`,
:math:`\hat w = J_T^{-1} G`. The derivatives at the fixed reference nodes are tabulated once;
the Newton iteration then runs on scalar polynomials for all nodes at once.
"""

from __future__ import annotations

import warnings

from mpi4py import MPI

import basix
import numpy as np
import numpy.typing as npt

from dolfinx_st._newton import batched_newton
from dolfinx_st._parallel import gather_failures

__all__ = [
    "DistanceNewtonError",
    "clamp_distances",
    "line_polynomial_coefficients",
    "solve_distance_reference",
    "solve_line_polynomials",
]


class DistanceNewtonError(RuntimeError):
    """Newton for the distance :math:`d_{h,i}` did not converge within the allowed range.

    Raised on every rank. ``failures`` lists ``(global_cell, node, time_node, residual,
    distance_over_h)`` for the first failing points found on each rank.
    """

    def __init__(self, failures: list[tuple[int, int, int, float, float]], total: int):
        """Build the message from the failing points."""
        self.failures = failures
        self.total = total
        lines = [
            f"  cell {c} (global), node {j}, time node {i}: residual {r:.3e}, |d G|/h = {q:.3g}"
            for c, j, i, r, q in failures
        ]
        super().__init__(
            f"distance Newton did not converge at {total} node(s) (eq. def_dhi):\n"
            + "\n".join(lines)
            + "\nThe mesh is too coarse for the geometry (|d G| must stay below "
            "max_distance_ratio * h). Refine the mesh or the time step, or turn on the "
            "distance limiter |d G| <= alpha_0 h (ngsxfem's threshold): `--limiter 0.5` on "
            "the command line, `distance_limiter=0.5` in SpaceTimeMapping and the studies; "
            "or raise max_distance_ratio / max_newton_iterations."
        )


def line_polynomial_coefficients(
    derivatives: npt.NDArray[np.float64],
    direction: npt.NDArray[np.float64],
    alphas: npt.NDArray[np.int64],
    inverse_factorials: npt.NDArray[np.float64],
    degree: int,
) -> npt.NDArray[np.float64]:
    r"""Coefficients :math:`c_m` of :math:`d \mapsto \hat\phi(\hat x + d\hat w)`.

    Args:
        derivatives: :math:`\partial^\alpha\hat\phi(\hat x)` per point, shape ``(n, num_derivs)``
            in basix derivative order.
        direction: Reference direction :math:`\hat w`, shape ``(n, tdim)``.
        alphas: Multi-indices, shape ``(num_derivs, tdim)``.
        inverse_factorials: :math:`1/\alpha!`, shape ``(num_derivs,)``.
        degree: Polynomial degree :math:`q_s`.

    Returns:
        Shape ``(n, degree + 1)``, increasing powers of ``d``.
    """
    n, tdim = direction.shape
    powers = np.ones((tdim, degree + 1, n))
    for p in range(1, degree + 1):
        powers[:, p] = powers[:, p - 1] * direction.T
    coeffs = np.zeros((n, degree + 1))
    for a, alpha in enumerate(alphas):
        term = derivatives[:, a] * inverse_factorials[a]
        for k in range(tdim):
            if alpha[k]:
                term = term * powers[k, alpha[k]]
        coeffs[:, int(alpha.sum())] += term
    return coeffs


def solve_line_polynomials(
    coefficients: npt.NDArray[np.float64],
    target: npt.NDArray[np.float64],
    length_scale: npt.NDArray[np.float64],
    *,
    max_iterations: int = 20,
    step_tolerance: float = 1e-10,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_], npt.NDArray[np.float64]]:
    r"""Newton from :math:`d = 0` for :math:`g(d) = \sum_m c_m d^m = \text{target}` (``def_dhi``).

    Runs :func:`~dolfinx_st._newton.batched_newton` on all points at once, with Horner
    evaluation of :math:`g` and :math:`g'`. A point has converged once its Newton step is
    below ``step_tolerance * length_scale`` (that step is still applied, so the final error
    is of the order of its square), or once its residual is at the rounding level of
    :math:`g` (a root of the polynomial to machine precision, also where a nearly
    tangential search direction keeps the steps large).

    Args:
        coefficients: Shape ``(n, q + 1)``, increasing powers.
        target: Right-hand side, shape ``(n,)``.
        length_scale: Per-point scale for the step test (the search direction times the
            cell size), shape ``(n,)``.
        max_iterations: Newton iterations before giving up.
        step_tolerance: Relative step size that counts as converged.

    Returns:
        ``(d, converged, residual)``, each of shape ``(n,)`` (signed residual
        :math:`g(d) - \text{target}`).
    """
    q1 = coefficients.shape[1]

    def evaluate(
        d: npt.NDArray[np.float64], points: npt.NDArray[np.intp]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        c = coefficients[points]
        value = c[:, q1 - 1].copy()
        slope = np.zeros(points.size)
        for m in range(q1 - 2, -1, -1):
            slope = slope * d + value
            value = value * d + c[:, m]
        return value - target[points], slope

    result = batched_newton(
        evaluate,
        np.zeros(coefficients.shape[0]),
        max_iterations=max_iterations,
        step_tolerance=step_tolerance,
        scale=length_scale,
    )
    converged = result.converged | _residual_at_rounding(
        coefficients, target, result.solution, result.residual
    )
    return result.solution, converged, result.residual


def _residual_at_rounding(
    coefficients: npt.NDArray[np.float64],
    target: npt.NDArray[np.float64],
    d: npt.NDArray[np.float64],
    residual: npt.NDArray[np.float64],
) -> npt.NDArray[np.bool_]:
    r"""Points whose residual :math:`g(d) - \text{target}` is at the rounding level.

    The bound is :math:`64\,\varepsilon\,(\sum_m |c_m|\,|d|^m + |\text{target}|)`, a small
    multiple of the rounding error of Horner's evaluation of :math:`g(d)` (a backward-error
    test). A point there has solved eq. ``def_dhi`` to machine precision even where its
    Newton step test failed (a search direction nearly tangent to the level line makes
    :math:`g'(d)` tiny and the last step large).
    """
    magnitude = np.abs(target).astype(np.float64)
    power = np.ones_like(magnitude)
    finite_d = np.where(np.isfinite(d), np.abs(d), np.inf)
    for m in range(coefficients.shape[1]):
        with np.errstate(over="ignore", invalid="ignore"):
            magnitude = magnitude + np.abs(coefficients[:, m]) * power
            power = power * finite_d
    bound = 64.0 * np.finfo(np.float64).eps * magnitude
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (np.abs(residual) <= bound)


def solve_distance_reference(
    element: basix.finite_element.FiniteElement,
    dof_values: npt.NDArray[np.float64],
    reference_point: npt.NDArray[np.float64],
    reference_direction: npt.NDArray[np.float64],
    target: float,
    *,
    max_iterations: int = 50,
    tolerance: float = 1e-14,
) -> float:
    r"""Scalar reference twin of the kernel, for testing only.

    Newton on :math:`\hat\phi(\hat x + d\hat w) - \text{target}` with basix tabulation at
    every iterate (no Taylor expansion).

    Args:
        element: The P^{q_s} basix element.
        dof_values: Cell dofs of :math:`\phi_{h,i}`, shape ``(num_dofs,)``.
        reference_point: :math:`\hat x`, shape ``(tdim,)``.
        reference_direction: :math:`\hat w = J^{-1}G`, shape ``(tdim,)``.
        target: Right-hand side of eq. ``def_dhi``.
        max_iterations: Iteration limit.
        tolerance: Absolute step tolerance.

    Returns:
        The distance :math:`d`.
    """
    d = 0.0
    tdim = reference_point.size
    for _ in range(max_iterations):
        tab = np.asarray(element.tabulate(1, (reference_point + d * reference_direction)[None, :]))[
            :, 0, :, 0
        ]
        g = float(tab[0] @ dof_values) - target
        slope = float(sum(reference_direction[k] * (tab[1 + k] @ dof_values) for k in range(tdim)))
        step = -g / slope
        d += step
        if abs(step) < tolerance:
            break
    return d


def raise_on_failure(
    comm: MPI.Comm,
    failed: npt.NDArray[np.bool_],
    global_cells: npt.NDArray[np.int64],
    residual: npt.NDArray[np.float64],
    ratio: npt.NDArray[np.float64],
) -> None:
    """Raise :class:`DistanceNewtonError` on every rank if any rank has a failed point.

    The ranks agree with :func:`dolfinx_st._parallel.gather_failures`: the error counts the
    failed points of all ranks and lists the first three of each rank (six at most).

    Args:
        comm: Communicator of the mesh.
        failed: Shape ``(T, nc, nn)``.
        global_cells: Global indices of the ``nc`` cells.
        residual: Residuals, shape ``(T, nc, nn)``.
        ratio: :math:`|d G|/h`, shape ``(T, nc, nn)``.
    """
    local = int(failed.sum())
    entries = [
        (int(global_cells[c]), int(j), int(i), float(residual[i, c, j]), float(ratio[i, c, j]))
        for i, c, j in np.argwhere(failed)[:3]
    ]
    failures = [f for _, f in gather_failures(comm, (local, entries) if local else None)]
    if failures:
        points = [e for _, rank_entries in failures for e in rank_entries]
        raise DistanceNewtonError(points[:6], sum(count for count, _ in failures))


def clamp_distances(
    comm: MPI.Comm,
    distances: npt.NDArray[np.float64],
    converged: npt.NDArray[np.bool_],
    search_norm: npt.NDArray[np.float64],
    cell_size: npt.NDArray[np.float64],
    alpha: float,
) -> tuple[npt.NDArray[np.float64], int]:
    r"""Distance limiter: clamp :math:`|d_{h,i} G_{h,i}| \le \alpha_0 h_T` (``def_dhi``).

    Like ngsxfem's ``threshold``: where the Newton solve converged to a distance with
    :math:`|d\,G| > \alpha_0 h_T`, :math:`d` is scaled back to
    :math:`\operatorname{sign}(d)\,\alpha_0 h_T / |G|`; where it did not converge, the last
    iterate is clamped the same way (0 if it is not finite). Collective: the returned count
    is summed over ``comm``, and every rank warns (``UserWarning``) when it is positive.

    Args:
        comm: Communicator of the mesh.
        distances: :math:`d_{h,i}`, shape ``(T, nc, nn)``.
        converged: Newton convergence, shape ``(T, nc, nn)``.
        search_norm: :math:`|G_{h,i}|`, shape ``(T, nc, nn)``.
        cell_size: :math:`h_T`, broadcastable to ``(T, nc, nn)``.
        alpha: :math:`\alpha_0 > 0`.

    Returns:
        ``(clamped distances, number of clamped nodes over all ranks)``.
    """
    d = np.where(np.isfinite(distances), distances, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        limit = np.where(search_norm > 0, alpha * cell_size / search_norm, 0.0)
    too_far = ~(np.abs(d) <= limit)
    clamp = too_far | ~converged
    d = np.where(clamp, np.clip(d, -limit, limit), d)
    total = int(comm.allreduce(int(np.count_nonzero(clamp)), op=MPI.SUM))
    if total > 0:
        warnings.warn(
            f"distance limiter clamped |d G| to alpha_0 h = {alpha:g} h at {total} node(s) "
            f"({int(comm.allreduce(int(np.count_nonzero(~converged)), op=MPI.SUM))} of them "
            "without Newton convergence); the geometry is under-resolved there: refine the "
            "mesh or the time step for full accuracy",
            UserWarning,
            stacklevel=4,
        )
    return d, total
