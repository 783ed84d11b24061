r"""Geometry measures: dist*, the ideal mapping Psi, and the distance of Theta_h to Psi."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mpi4py import MPI

import basix
import numpy as np
import numpy.typing as npt

from dolfinx_st._newton import batched_newton
from dolfinx_st._parallel import gather_failures
from dolfinx_st._typing import SpaceTimeCallable
from dolfinx_st.geometry.blending import FEBlending
from dolfinx_st.geometry.levelset import evaluate_levelset
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.reference_geometry import interface_pieces
from dolfinx_st.geometry.slab import gauss_legendre
from dolfinx_st.geometry.space import BackgroundSpace

__all__ = [
    "IdealDistanceError",
    "SpaceTimeCallable",
    "eoc",
    "evaluate_vector_field",
    "geometry_error",
    "ideal_distance",
    "mapping_errors",
    "slab_time_samples",
]


def eoc(errors: npt.ArrayLike, sizes: npt.ArrayLike) -> npt.NDArray[np.float64]:
    r"""Experimental orders :math:`\log(e_{l-1}/e_l)/\log(h_{l-1}/h_l)`; first entry NaN."""
    e = np.asarray(errors, dtype=np.float64)
    h = np.asarray(sizes, dtype=np.float64)
    out = np.full(e.shape, np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        out[1:] = np.log(e[:-1] / e[1:]) / np.log(h[:-1] / h[1:])
    return out


def slab_time_samples(time_degree: int, num_gauss: int | None = None) -> npt.NDArray[np.float64]:
    """Reference times for maxima over a slab: both ends and Gauss–Legendre points.

    Args:
        time_degree: :math:`q_t`; ``num_gauss`` defaults to :math:`q_t + 2`.
        num_gauss: Number of interior Gauss points.

    Returns:
        Sorted reference times in [0, 1].
    """
    n = time_degree + 2 if num_gauss is None else num_gauss
    g, _ = gauss_legendre(n)
    return np.concatenate([[0.0], g, [1.0]])


def evaluate_vector_field(
    space: BackgroundSpace,
    dof_values: npt.NDArray[np.float64],
    cells: npt.NDArray[np.int32],
    reference_points: npt.NDArray[np.float64],
    *,
    gradient: bool = False,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64] | None]:
    r"""Evaluate a vector P^{q_s} field (e.g. :math:`D(t)`) at per-cell reference points.

    Args:
        space: Background space.
        dof_values: Shape ``(num_dofs, gdim)``.
        cells: Cell of each point, shape ``(m,)``.
        reference_points: Shape ``(m, tdim)``.
        gradient: Also return the physical gradient.

    Returns:
        ``(values, gradients)`` of shapes ``(m, gdim)`` and ``(m, gdim, gdim)`` (or None).
    """
    tdim = space.tdim
    tab = np.asarray(space.element.tabulate(1 if gradient else 0, reference_points))[..., 0]
    local = dof_values[space.cell_dofs[cells]]  # (m, ndofs, gdim)
    values = np.einsum("mk,mkg->mg", tab[0], local)
    if not gradient:
        return values, None
    grad_ref = np.einsum("amk,mkg->mga", tab[1 : tdim + 1], local)  # d D_g / d X_a
    grads = np.einsum("mga,mai->mgi", grad_ref, space.inverse_jacobians[cells])
    return values, grads


def _interface_rule(
    tdim: int, degree: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    cell = basix.CellType.interval if tdim == 2 else basix.CellType.triangle
    points, weights = basix.make_quadrature(cell, degree)
    return np.asarray(points), np.asarray(weights)


def _geometry_error_local(
    mapping: SpaceTimeMapping,
    levelset: SpaceTimeCallable,
    *,
    tau: npt.ArrayLike | None = None,
    quadrature_degree: int | None = None,
) -> float:
    """Rank-local part of :func:`geometry_error`."""
    space = mapping.space
    slab = mapping.current_slab()
    phi_h = mapping.levelset
    taus = slab_time_samples(slab.time_degree) if tau is None else np.atleast_1d(tau)
    rule_points, _ = _interface_rule(space.tdim, quadrature_degree or 2 * space.degree)
    owned = np.arange(space.num_owned_cells)
    candidates = owned[mapping.cut_cells[: space.num_owned_cells]]
    deformation = mapping.deformation_values_at(taus)
    vertex_values = phi_h.vertex_values_at(taus)[:, candidates]  # (m, nc, nv)
    worst = 0.0
    for k, t_ref in enumerate(taus):
        rows, pieces = interface_pieces(vertex_values[k])
        if rows.size:
            edges = pieces[:, 1:] - pieces[:, :1]  # (p, tdim-1, tdim)
            ref = pieces[:, None, 0] + np.einsum("qs,psk->pqk", rule_points, edges)
            cells = np.repeat(candidates[rows], rule_points.shape[0])
            ref = ref.reshape(-1, space.tdim)
            x = space.push_forward(cells, ref[:, None, :])[:, 0]
            disp, _ = evaluate_vector_field(space, deformation[k], cells, ref)
            t = float(slab.to_physical(t_ref))
            values = evaluate_levelset(levelset, x + disp, t)
            worst = max(worst, float(np.max(np.abs(values))))
    return worst


def _gradient(
    levelset: SpaceTimeCallable,
    gradient: SpaceTimeCallable | None,
    points: npt.NDArray[np.float64],
    t: float,
    gdim: int,
) -> npt.NDArray[np.float64]:
    if gradient is not None:
        x = np.zeros((3, points.shape[0]))
        x[:gdim] = points.T
        return np.asarray(gradient(x, t), dtype=np.float64)[:gdim].T
    step = 1e-6
    grads = np.empty_like(points)
    for k in range(gdim):
        e = np.zeros(gdim)
        e[k] = step
        grads[:, k] = (
            evaluate_levelset(levelset, points + e, t) - evaluate_levelset(levelset, points - e, t)
        ) / (2 * step)
    return grads


class IdealDistanceError(RuntimeError):
    r"""Newton for the ideal distance :math:`d` of eq. ``ddef`` did not converge.

    Raised on every rank by :func:`mapping_errors` (by :func:`ideal_distance` on the
    calling rank). ``num_failed`` is the number of failing points, ``worst_residual`` the
    largest :math:`|\phi(x + dG, t) - \text{target}|` among them.
    """

    def __init__(self, num_failed: int, worst_residual: float, t: float):
        """Build the message."""
        self.num_failed = int(num_failed)
        self.worst_residual = float(worst_residual)
        self.t = float(t)
        super().__init__(
            f"ideal distance Newton (eq. ddef) did not converge at {num_failed} point(s) "
            f"at t = {t:g} (largest residual {worst_residual:.3e}): the exact level set has "
            "a vanishing gradient or the points lie too far from the interface; pass the "
            "exact gradient, raise max_iterations, or refine the mesh"
        )


def ideal_distance(
    levelset: SpaceTimeCallable,
    gradient: SpaceTimeCallable | None,
    points: npt.NDArray[np.float64],
    t: float,
    target: npt.NDArray[np.float64],
    *,
    max_iterations: int = 30,
    tolerance: float = 1e-14,
    raise_on_failure: bool = True,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Ideal distance :math:`d(x,t)` of eq. ``ddef`` with :math:`G = \nabla\phi(x,t)`.

    Solves :math:`\phi(x + d\,G(x,t), t) = \text{target}` by
    :func:`~dolfinx_st._newton.batched_newton` from :math:`d = 0` (finite differences for
    :math:`\nabla\phi` if ``gradient`` is None), and checks its convergence.

    Args:
        levelset: Exact ``phi(x, t)``.
        gradient: Exact ``grad_phi(x, t)`` returning shape ``(gdim, n)``, or None.
        points: Shape ``(n, gdim)``.
        t: Physical time.
        target: :math:`(1-b)\phi^{lin} + b\phi`, shape ``(n,)``.
        max_iterations: Newton iterations.
        tolerance: Absolute step tolerance.
        raise_on_failure: Raise :class:`IdealDistanceError` if a point did not converge
            (else :math:`d` is NaN there).

    Returns:
        ``(d, G)`` of shapes ``(n,)`` and ``(n, gdim)``; :math:`\Psi = x + dG`.

    Raises:
        IdealDistanceError: Some point did not converge (on this rank only: it is local).
    """
    gdim = points.shape[1]
    direction = _gradient(levelset, gradient, points, t, gdim)

    def evaluate(
        d: npt.NDArray[np.float64], active: npt.NDArray[np.intp]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        y = points[active] + d[:, None] * direction[active]
        g = evaluate_levelset(levelset, y, t) - target[active]
        slope = np.einsum("ng,ng->n", _gradient(levelset, gradient, y, t, gdim), direction[active])
        return g, slope

    result = batched_newton(
        evaluate,
        np.zeros(points.shape[0]),
        max_iterations=max_iterations,
        step_tolerance=tolerance,
    )
    d = result.solution
    if not np.all(result.converged):
        failed = ~result.converged
        if raise_on_failure:
            worst = np.nanmax(np.where(failed, result.residual_norm, -np.inf))
            raise IdealDistanceError(int(failed.sum()), float(worst), t)
        d = np.where(failed, np.nan, d)
    return d, direction


def _mapping_errors_local(
    mapping: SpaceTimeMapping,
    levelset: SpaceTimeCallable,
    gradient: SpaceTimeCallable | None = None,
    *,
    tau: npt.ArrayLike | None = None,
    quadrature_degree: int | None = None,
) -> dict[str, float]:
    """Rank-local part of :func:`mapping_errors`."""
    space = mapping.space
    slab = mapping.current_slab()
    phi_h = mapping.levelset
    taus = slab_time_samples(slab.time_degree) if tau is None else np.atleast_1d(tau)
    celltype = getattr(basix.CellType, space.mesh.topology.cell_type.name)
    ref = np.asarray(basix.make_quadrature(celltype, quadrature_degree or space.degree + 1)[0])
    cells = mapping.owned_active_cells
    result = {"mapping_error": 0.0, "deformation_gradient": 0.0, "mapping_time_derivative": 0.0}
    if cells.size:
        # D_i and grad D_i at the fixed reference points of every active cell, once per slab
        tab = np.asarray(space.element.tabulate(1, ref))[..., 0]  # (1 + tdim, nq, ndofs)
        # (T, nc, ndofs, gdim)
        local = mapping.geometry.deformation_values[:, space.cell_dofs[cells]]
        values = np.einsum("qk,tckg->tcqg", tab[0], local, optimize=True)
        grad_ref = np.einsum("aqk,tckg->tcqga", tab[1:], local, optimize=True)
        grads = np.einsum(
            "tcqga,cai->tcqgi", grad_ref, space.inverse_jacobians[cells], optimize=True
        )
        basis = slab.basis(taus)  # (T, m)
        basis_dt = slab.basis_derivative(taus)
        x = space.push_forward(cells, ref).reshape(-1, space.gdim)
        bary = np.column_stack([1.0 - ref.sum(axis=1), ref])
        vertex_values = phi_h.vertex_values_at(taus)[:, cells]  # (m, nc, nv)
        for k, t_ref in enumerate(taus):
            t = float(slab.to_physical(t_ref))
            disp = np.einsum("t,tcqg->cqg", basis[:, k], values).reshape(-1, space.gdim)
            grad = np.einsum("t,tcqgi->cqgi", basis[:, k], grads)
            dtheta = np.einsum("t,tcqg->cqg", basis_dt[:, k], values)
            linear = np.einsum("qv,cv->cq", bary, vertex_values[k]).ravel()
            exact = evaluate_levelset(levelset, x, t)
            fe = isinstance(mapping.blending, FEBlending)
            b = np.zeros_like(exact) if fe else mapping.blending(exact)
            d, direction = ideal_distance(levelset, gradient, x, t, (1 - b) * linear + b * exact)
            psi_error = np.linalg.norm(disp - d[:, None] * direction, axis=-1)
            updates = {
                "mapping_error": np.max(psi_error),
                "deformation_gradient": np.max(np.sqrt(np.sum(grad**2, axis=(-2, -1)))),
                "mapping_time_derivative": np.max(np.linalg.norm(dtheta, axis=-1)),
            }
            result = {key: max(result[key], float(updates[key])) for key in result}
    return result


def _on_every_rank[T](comm: MPI.Comm, compute: Callable[[], T]) -> T:
    """Run a local computation; if it raises on one rank, raise the same error on every rank.

    Catches ``ValueError`` (non-finite level set values: the first rank's message) and
    :class:`IdealDistanceError` (failures summed over the ranks, the largest residual), and
    decides with :func:`dolfinx_st._parallel.gather_failures`; a ``ValueError`` anywhere
    comes first.
    """
    value: T | None = None
    failure: tuple[str, Any] | None = None
    try:
        value = compute()
    except ValueError as exc:
        failure = ("message", str(exc))
    except IdealDistanceError as exc:
        failure = ("ideal", (exc.num_failed, exc.worst_residual, exc.t))
    failures = [f for _, f in gather_failures(comm, failure)]
    messages = [payload for kind, payload in failures if kind == "message"]
    if messages:
        raise ValueError(messages[0])
    ideal = [payload for kind, payload in failures if kind == "ideal"]
    if ideal:
        raise IdealDistanceError(sum(f[0] for f in ideal), max(f[1] for f in ideal), ideal[0][2])
    assert value is not None
    return value


def _max_over_ranks(
    mapping: SpaceTimeMapping, local: Callable[[], dict[str, float]]
) -> dict[str, float]:
    """The maxima over the ranks of a rank-local ``local()`` (an error on every rank)."""
    comm = mapping.mesh.comm
    values = _on_every_rank(comm, local)
    return {key: float(comm.allreduce(value, op=MPI.MAX)) for key, value in values.items()}


def geometry_error(
    mapping: SpaceTimeMapping,
    levelset: SpaceTimeCallable,
    *,
    tau: npt.ArrayLike | None = None,
    quadrature_degree: int | None = None,
) -> float:
    r"""Geometry error :math:`\max_t \mathrm{dist}^*(t)` on the current slab.

    .. math::
        \mathrm{dist}^*(t) = \max_{x \in \partial\Omega^{lin}(t)} |\phi(\Theta_h(x,t), t)|.

    Interface points are the Gauss points of the P1 interface pieces of every owned cell
    cut at time ``t``; ``t`` runs over ``tau`` (default :func:`slab_time_samples`).

    Args:
        mapping: A mapping after :meth:`SpaceTimeMapping.update`.
        levelset: The exact ``phi(x, t)``.
        tau: Reference times in [0, 1].
        quadrature_degree: Degree of the interface Gauss rule (default ``2 q_s``).

    Returns:
        The maximum over all ranks (same value on every rank).

    Raises:
        ValueError: ``phi`` returned NaN/inf on some rank (raised on every rank).
    """
    return _max_over_ranks(
        mapping,
        lambda: {
            "dist": _geometry_error_local(
                mapping, levelset, tau=tau, quadrature_degree=quadrature_degree
            )
        },
    )["dist"]


def mapping_errors(
    mapping: SpaceTimeMapping,
    levelset: SpaceTimeCallable,
    gradient: SpaceTimeCallable | None = None,
    *,
    tau: npt.ArrayLike | None = None,
    quadrature_degree: int | None = None,
) -> dict[str, float]:
    r"""Distances of :math:`\Theta_h` to the ideal mapping :math:`\Psi` on the active cells.

    Theorem ``lemma_diff_Theta_h_Psi_small``: ``mapping_error``
    :math:`= \|\Theta_h - \Psi\|_\infty` (Euclidean norm pointwise),
    ``deformation_gradient`` :math:`= \|\nabla(\Theta_h - \mathrm{id})\|_\infty` (Frobenius
    norm) and ``mapping_time_derivative`` :math:`= \|\partial_t\Theta_h\|_\infty`: maxima
    over the Gauss points (degree ``q_s + 1`` by default) of the owned active cells at the
    reference times ``tau`` (default :func:`slab_time_samples`), over all ranks. :math:`\Psi`
    comes from :func:`ideal_distance` with the exact level set (and ``gradient``, or finite
    differences).

    Raises:
        ValueError: ``phi`` returned NaN/inf on some rank (raised on every rank).
        IdealDistanceError: The Newton solve for :math:`\Psi` failed on some rank (raised
            on every rank).
    """
    return _max_over_ranks(
        mapping,
        lambda: _mapping_errors_local(
            mapping, levelset, gradient, tau=tau, quadrature_degree=quadrature_degree
        ),
    )
