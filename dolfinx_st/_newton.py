r"""One batched Newton solver for many small independent systems.

Used for the distances :math:`d_{h,i}` of eq. ``def_dhi`` (scalar polynomial equations along
the search lines, :mod:`dolfinx_st.geometry.distance`), for the ideal distance :math:`d` of
eq. ``ddef`` (:func:`dolfinx_st.geometry.errors.ideal_distance`) and for pull-backs
:math:`\Theta_h(\hat x) = y` (vector equations in reference coordinates).

Every point iterates on its own: a point leaves the active set once its Newton step is
below ``step_tolerance * scale`` (that last step is still applied, so the error is of the
order of its square), once its residual is exactly zero, or once its step is not finite
(then it is not converged).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["NewtonResult", "ResidualAndJacobian", "batched_newton"]

ResidualAndJacobian = Callable[
    [npt.NDArray[np.float64], npt.NDArray[np.intp]],
    tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]],
]
"""``evaluate(x, active) -> (residual, jacobian)`` at the iterates ``x`` of the points
``active``: for scalar unknowns ``x``, ``residual`` and ``jacobian`` have shape ``(m,)``; for
vector unknowns ``x`` has shape ``(m, n)``, ``residual`` ``(m, n)`` and ``jacobian``
``(m, n, n)`` (``jacobian[p, i, j] = d r_i / d x_j``)."""


@dataclass(frozen=True)
class NewtonResult:
    """What :func:`batched_newton` returns.

    Attributes:
        solution: Final iterates, shape ``(N,)`` or ``(N, n)``.
        converged: Shape ``(N,)``.
        residual_norm: :math:`|r|` (Euclidean over components) at the final iterate, shape
            ``(N,)``.
        residual: The residual at the final iterate, shape ``(N,)`` or ``(N, n)``.
        iterations: Newton iterations run (the maximum over the points).
    """

    solution: npt.NDArray[np.float64]
    converged: npt.NDArray[np.bool_]
    residual_norm: npt.NDArray[np.float64]
    residual: npt.NDArray[np.float64]
    iterations: int

    def __iter__(self):
        """Unpack as ``(solution, converged, residual_norm)``."""
        return iter((self.solution, self.converged, self.residual_norm))


def _norm(r: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    return np.abs(r) if r.ndim == 1 else np.linalg.norm(r, axis=-1)


def batched_newton(
    evaluate: ResidualAndJacobian,
    initial: npt.ArrayLike,
    *,
    max_iterations: int = 20,
    step_tolerance: float = 1e-10,
    scale: npt.ArrayLike | None = None,
    damping: float = 1.0,
    line_search: int = 0,
) -> NewtonResult:
    r"""Newton :math:`x \leftarrow x - \omega J(x)^{-1} r(x)` for ``N`` independent systems.

    Args:
        evaluate: ``(x, active) -> (residual, jacobian)``, see :data:`ResidualAndJacobian`.
        initial: Starting points, shape ``(N,)`` (scalar unknowns) or ``(N, n)``.
        max_iterations: Newton iterations before giving up.
        step_tolerance: A point converges once :math:`|\delta x| \le` ``step_tolerance``
            times its ``scale``.
        scale: Per-point length scale of the step test, shape ``(N,)`` (default 1: an
            absolute tolerance).
        damping: Step factor :math:`\omega \in (0, 1]`.
        line_search: Number of step halvings tried while the residual norm does not
            decrease (0: plain Newton); each halving costs one evaluation of the points
            concerned.

    Returns:
        The :class:`NewtonResult`; it unpacks as ``(solution, converged, residual_norm)``.
    """
    x = np.array(initial, dtype=np.float64)
    scalar = x.ndim == 1
    num = x.shape[0]
    tol = step_tolerance * (
        np.ones(num) if scale is None else np.broadcast_to(np.asarray(scale, np.float64), (num,))
    )
    if not 0.0 < damping <= 1.0:
        raise ValueError(f"damping must be in (0, 1], got {damping}")
    converged = np.zeros(num, dtype=bool)
    work = np.arange(num)
    iterations = 0
    for _ in range(max_iterations):
        if work.size == 0:
            break
        iterations += 1
        r, jac = evaluate(x[work], work)
        zero = _norm(r) == 0.0
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if scalar:
                step = -r / jac
                finite = np.isfinite(step)
            else:
                step = np.full_like(r, np.nan)
                ok = np.all(np.isfinite(jac), axis=(1, 2)) & (np.abs(np.linalg.det(jac)) > 0)
                if np.any(ok):
                    step[ok] = -np.linalg.solve(jac[ok], r[ok][..., None])[..., 0]
                finite = np.all(np.isfinite(step), axis=1)
        if damping != 1.0:
            step = damping * step
        step[zero] = 0.0
        finite |= zero
        if line_search:
            step = _backtrack(evaluate, x, work, step, finite & ~zero, _norm(r), line_search)
        x[work[finite]] += step[finite]
        size = _norm(step)
        done = finite & (size <= tol[work])
        converged[work[done]] = True
        work = work[finite & ~done]
    all_points = np.arange(num)
    residual, _ = evaluate(x, all_points)
    return NewtonResult(x, converged, _norm(residual), residual, iterations)


def _backtrack(
    evaluate: ResidualAndJacobian,
    x: npt.NDArray[np.float64],
    work: npt.NDArray[np.intp],
    step: npt.NDArray[np.float64],
    trial: npt.NDArray[np.bool_],
    norm: npt.NDArray[np.float64],
    halvings: int,
) -> npt.NDArray[np.float64]:
    """Halve the steps of the points ``work[trial]`` until their residual norm decreases."""
    step = step.copy()
    pending = np.flatnonzero(trial)
    for _ in range(halvings):
        if pending.size == 0:
            break
        points = work[pending]
        r, _ = evaluate(x[points] + step[pending], points)
        worse = ~(_norm(r) < norm[pending])
        pending = pending[worse]
        step[pending] *= 0.5
    return step
