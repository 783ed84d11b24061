r"""Collective space-time integrals and measures on :math:`Q_h`.

:math:`\int_{Q_h^n} f`, :math:`|Q_h^n|`, :math:`|\Omega_h(t)|`, :math:`|\partial\Omega_h(t)|`
and the space-time interface measure, each summed over the owned cells of every rank and reduced
over the communicator.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from mpi4py import MPI

import numpy as np
import numpy.typing as npt

from dolfinx_st._typing import SpaceTimeCallable
from dolfinx_st.geometry.levelset import SpaceTimeLevelSet, evaluate_levelset

if TYPE_CHECKING:
    from dolfinx_st.geometry.mapping import SpaceTimeMapping

from dolfinx_st.integration.mapped_rules import (
    map_interface_rule,
    map_rule,
)
from dolfinx_st.integration.rules import (
    CellRule,
    cut_cell_rule,
    full_cell_rule,
    interface_rule,
    interface_rule_at,
    spatial_rule_at,
)

__all__ = [
    "domain_measure_at",
    "evaluate_at_points",
    "integrate_spacetime",
    "interface_measure_at",
    "spacetime_interface_measure",
    "spacetime_volume",
]


def evaluate_at_points(
    f: SpaceTimeCallable, points: npt.NDArray[np.float64], t: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """``f(x, t)`` at points ``(..., gdim)`` with times ``t`` of shape ``points.shape[:-1]``.

    ``t`` is first passed as an array of shape ``(n,)``; if that raises or gives the wrong
    shape, ``f`` is called once per distinct time with a float.
    """
    flat = points.reshape(-1, points.shape[-1])
    times = np.ascontiguousarray(t).ravel()
    x = np.zeros((3, flat.shape[0]))
    x[: flat.shape[1]] = flat.T
    try:
        values = np.asarray(f(x, times), dtype=np.float64)  # type: ignore[arg-type]
        if values.shape != (flat.shape[0],):
            raise ValueError("shape")
    except (TypeError, ValueError):
        values = np.empty(times.size)
        for tval in np.unique(times):
            sel = times == tval
            values[sel] = evaluate_levelset(f, flat[sel], float(tval), name="f")
    if not np.all(np.isfinite(values)):
        raise ValueError("the integrand f(x, t) returned NaN or inf; check the callable")
    return values.reshape(t.shape)


def _state(
    mapping: SpaceTimeMapping,
) -> tuple[SpaceTimeLevelSet, npt.NDArray[np.float64] | None, npt.NDArray[np.int32]]:
    """Level set, :math:`D_i` dofs ``(T, num_dofs, gdim)`` (None if zero) and owned cells."""
    geometry = mapping.geometry  # RuntimeError before the first update
    space = mapping.space
    deformation = geometry.deformation_values
    owned = np.arange(space.num_owned_cells, dtype=np.int32)
    return geometry.levelset, (deformation if np.any(deformation) else None), owned


def _basis(levelset: SpaceTimeLevelSet, rule: CellRule) -> npt.NDArray[np.float64]:
    tau = np.asarray(rule.tau)
    return levelset.slab.basis(tau.ravel()).reshape(levelset.slab.num_nodes, *tau.shape)


def integrate_spacetime(
    mapping: SpaceTimeMapping,
    f: SpaceTimeCallable | None,
    *,
    degree: int | None = None,
    time_points: int | None = None,
) -> float:
    r""":math:`\int_{I_n}\int_{\Omega_h(t)} f(y, t)\,dy\,dt` on the mapping's current slab.

    Computed as :math:`\int_{Q^{lin}} f(\Theta_h)\,|\det\nabla\Theta_h|`: cut cells with
    :func:`cut_cell_rule`, cells inside for the whole slab with :func:`full_cell_rule`,
    pushed by :func:`map_rule`; summed over owned cells and over ranks (collective).

    Args:
        mapping: A :class:`~dolfinx_st.geometry.mapping.SpaceTimeMapping` (or ``IdentityMapping``)
            after ``update``.
        f: ``f(x, t)`` with ``x`` of shape ``(3, n)`` and physical ``t`` (an array of shape
            ``(n,)``, or a float if the array call fails); None integrates 1.
        degree: Spatial degree of the rules (default :math:`2 q_s + 2`).
        time_points: Gauss–Legendre points per time piece (default
            :math:`\lfloor d\,q_t / 2\rfloor + 2`, exact for :math:`\det\nabla\Theta_h`
            of degree :math:`d\,q_t` times a cubic in time).

    Returns:
        The integral (same value on every rank).
    """
    phi, deformation, owned = _state(mapping)
    space = mapping.space
    slab = phi.slab
    degree = 2 * space.degree + 2 if degree is None else degree
    if time_points is None:
        time_points = space.gdim * slab.time_degree // 2 + 2
    nown = space.num_owned_cells
    cut = owned[mapping.cut_cells[:nown]]
    full = owned[(mapping.inside_cells & ~mapping.cut_cells)[:nown]]
    total = 0.0
    if f is None:
        # cells inside for the whole slab with Theta_h = id there: exactly dt |T|
        fixed = np.ones(full.size, dtype=np.bool_)
        if deformation is not None:
            fixed = ~np.any(deformation[:, space.cell_dofs[full]] != 0.0, axis=(0, 2, 3))
        volumes = np.abs(np.linalg.det(space.jacobians[full[fixed]])) / math.factorial(space.tdim)
        total += slab.dt * float(np.sum(volumes))
        full = full[~fixed]
    rules = [
        cut_cell_rule(phi, cut, degree=degree, time_points=time_points),
        full_cell_rule(space, full, slab.dt, degree=degree, time_points=time_points),
    ]
    for rule in rules:
        if rule.cells.size == 0:
            continue
        y, w = map_rule(space, rule, _basis(phi, rule), deformation)
        if f is None:
            total += float(np.sum(w))
        else:
            tau = np.broadcast_to(rule.tau, w.shape)
            total += float(np.sum(w * evaluate_at_points(f, y, slab.to_physical(tau))))
    return float(space.mesh.comm.allreduce(total, op=MPI.SUM))


def spacetime_volume(
    mapping: SpaceTimeMapping, *, degree: int | None = None, time_points: int | None = None
) -> float:
    r"""The space-time volume :math:`|Q_h^n| = \int_{I_n} |\Omega_h(t)|\,dt` (collective).

    See :func:`integrate_spacetime` for the arguments.
    """
    return integrate_spacetime(mapping, None, degree=degree, time_points=time_points)


def domain_measure_at(mapping: SpaceTimeMapping, tau: float, *, degree: int | None = None) -> float:
    r"""The area/volume :math:`|\Omega_h(t)|` at reference time ``tau`` in [0, 1] (collective).

    :math:`\int_{\Omega^{lin}(t)} |\det\nabla\Theta_h(x, t)|\,dx` with
    :func:`spatial_rule_at` on the owned cells that meet :math:`\Omega^{lin}` in the slab.

    Args:
        mapping: The mapping after ``update``.
        tau: Reference time; the physical time is :math:`t_{n-1} + \tau\Delta t`.
        degree: Spatial degree of the rule (default :math:`2 q_s + 2`).
    """
    phi, deformation, owned = _state(mapping)
    space = mapping.space
    degree = 2 * space.degree + 2 if degree is None else degree
    nown = space.num_owned_cells
    cells = owned[(mapping.inside_cells | mapping.cut_cells)[:nown]]
    total = 0.0
    for rule in spatial_rule_at(phi, tau, degree=degree, cells=cells):
        if rule.cells.size:
            total += float(np.sum(map_rule(space, rule, _basis(phi, rule), deformation)[1]))
    return float(space.mesh.comm.allreduce(total, op=MPI.SUM))


def interface_measure_at(
    mapping: SpaceTimeMapping, tau: float, *, degree: int | None = None
) -> float:
    r"""The length/area :math:`|\partial\Omega_h(t)|` at reference time ``tau`` (collective).

    :func:`interface_rule_at` on the owned cut cells, mapped with Nanson's formula
    (:func:`map_interface_rule`).

    Args:
        mapping: The mapping after ``update``.
        tau: Reference time in [0, 1].
        degree: Degree of the rule on each P1 piece (default :math:`2 q_s + 2`).
    """
    phi, deformation, owned = _state(mapping)
    space = mapping.space
    degree = 2 * space.degree + 2 if degree is None else degree
    cells = owned[mapping.cut_cells[: space.num_owned_cells]]
    rule = interface_rule_at(phi, tau, degree=degree, cells=cells)
    total = 0.0
    if rule.cells.size:
        total = float(np.sum(map_interface_rule(space, rule, _basis(phi, rule), deformation)[1]))
    return float(space.mesh.comm.allreduce(total, op=MPI.SUM))


def spacetime_interface_measure(
    mapping: SpaceTimeMapping, *, degree: int | None = None, time_points: int | None = None
) -> float:
    r""":math:`\int_{I_n} |\partial\Omega_h(t)|\,dt` (collective).

    :func:`interface_rule` on the owned cut cells, mapped by :func:`map_interface_rule`.
    Defaults as in :func:`integrate_spacetime`.
    """
    phi, deformation, owned = _state(mapping)
    space = mapping.space
    degree = 2 * space.degree + 2 if degree is None else degree
    if time_points is None:
        time_points = space.gdim * phi.slab.time_degree // 2 + 2
    cells = owned[mapping.cut_cells[: space.num_owned_cells]]
    rule = interface_rule(phi, cells, degree=degree, time_points=time_points)
    total = 0.0
    if rule.cells.size:
        total = float(np.sum(map_interface_rule(space, rule, _basis(phi, rule), deformation)[1]))
    return float(space.mesh.comm.allreduce(total, op=MPI.SUM))
