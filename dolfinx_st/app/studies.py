r"""Convergence studies over refinement levels.

:func:`geometry_study` measures the geometry errors of the paper's figure
``fig:geom_approx_conv`` (:math:`\max_t \mathrm{dist}^*`, :math:`\|\Theta_h - \Psi\|_\infty`),
:func:`projection_study` the stabilised L² projection of table ``num_res2``. Both stream:
``on_level`` is called as each level finishes (the CLI writes the JSON and prints the row
there, so a killed study keeps its finished levels), ``previous`` resumes from an earlier
result (its levels are skipped), and each level is one collective error check: an
exception on one rank is raised on every rank (with the failing ranks and message).

A level whose geometry is under-resolved (the distance Newton fails or leaves
:math:`\alpha_0 h`, :class:`~dolfinx_st.geometry.distance.DistanceNewtonError`) does not end
the study: its row is a failure record ``{"level", "h", "failed": message}`` in the JSON and
the table, the EOC next to it is left out, and the study goes on with the finer levels,
which usually resolve the geometry (:func:`~dolfinx_st.app.levels.run_level`). The
distance limiter (``--limiter``) is the other way out; it changes the coarse level's
geometry, so it stays the user's (or the case's,
:attr:`~dolfinx_st.app.cases.Case.distance_limiter`) choice.
"""

from __future__ import annotations

import functools
import time
import warnings
from collections.abc import Sequence
from typing import Any, Literal

from mpi4py import MPI

import numpy as np

from dolfinx_st.app import levels as level_loop
from dolfinx_st.app.cases import Case
from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.app.report import ProgressBar
from dolfinx_st.geometry.blending import Blending, FEBlending
from dolfinx_st.geometry.errors import geometry_error, mapping_errors
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.partition import rebalance_mesh
from dolfinx_st.geometry.slab import time_slabs
from dolfinx_st.integration.measures import (
    domain_measure_at,
    interface_measure_at,
    spacetime_volume,
)
from dolfinx_st.integration.norms import resolve_error_functionals

__all__ = ["geometry_study", "projection_study"]

# the level loop moved to dolfinx_st.app.levels (issue 21); old names stay importable here
_MOVED_TO_LEVELS = frozenset(level_loop.__all__)


def __getattr__(name: str) -> Any:
    """The names that moved to :mod:`dolfinx_st.app.levels`, with a DeprecationWarning."""
    if name not in _MOVED_TO_LEVELS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    warnings.warn(
        f"dolfinx_st.app.studies.{name} moved to dolfinx_st.app.levels.{name}; import it "
        "from there",
        DeprecationWarning,
        stacklevel=2,
    )
    return getattr(level_loop, name)


def geometry_study(
    case: Case,
    degree: int,
    levels: Sequence[int],
    *,
    comm: MPI.Comm,
    blending: Blending | None = None,
    search_direction: Literal["averaged", "cellwise"] = "averaged",
    mesh_kind: Literal["unstructured", "structured"] = "unstructured",
    progress: bool = False,
    on_level: level_loop.LevelCallback | None = None,
    previous: dict[str, Any] | None = None,
    distance_limiter: float | None = None,
) -> dict[str, Any]:
    r"""Geometry error study with :math:`k = q_s = q_t` over all slabs of :math:`[0, T]`.

    Level ``i`` uses :math:`h = h_0 2^{-i}`, :math:`\Delta t = \Delta t_0 2^{-i}`. Per level
    it records :math:`\max_t \mathrm{dist}^*` (``geometry_error``),
    :math:`\|\Theta_h - \Psi\|_\infty` (``mapping_error``),
    :math:`\|\nabla(\Theta_h - \mathrm{id})\|_\infty`, :math:`\|\partial_t\Theta_h\|_\infty`,
    the measures :math:`|Q_h|` (``spacetime_volume``), :math:`|\Omega_h(T)|` (``final_area``,
    a volume in 3D) and :math:`|\partial\Omega_h(T)|` (``interface_measure_final``), seconds per
    stage and distance solves per second; ``active_cell_slabs_per_rank`` (owned active
    cells summed over the slabs, one entry per rank) measures the partition balance.

    Args:
        case: The case (level set, box, :math:`h_0`, :math:`\Delta t_0`, :math:`T`).
        degree: :math:`k = q_s = q_t`.
        levels: Refinement levels :math:`i`.
        comm: Communicator of the meshes.
        blending: FE (default) or smooth blending.
        search_direction: ``"averaged"`` (Oswald-averaged gradients) or ``"cellwise"``.
        mesh_kind: ``"unstructured"`` (gmsh) or ``"structured"``.
        progress: A progress bar over the slabs (rank 0, terminals only).
        on_level: Called after each level, see :data:`~dolfinx_st.app.levels.LevelCallback`.
        previous: An earlier result of the same study: its levels are kept and skipped.
        distance_limiter: :math:`\alpha_0` of the distance limiter
            (:func:`~dolfinx_st.app.levels.resolve_limiter`: None takes the case's own, 0
            none).

    Returns:
        A JSON-ready dict ``{"case", "k", "blending", "levels": [...]}``; a level whose
        geometry is under-resolved is a failure record (:func:`~dolfinx_st.app.levels.run_level`).

    Raises:
        ValueError: ``previous`` was made with other parameters.
    """
    blending = FEBlending() if blending is None else blending
    limiter = level_loop.resolve_limiter(distance_limiter, case.distance_limiter)
    info: dict[str, Any] = {
        "case": case.name,
        "k": degree,
        "blending": blending.name,
        "search_direction": search_direction,
        "mesh": mesh_kind,
        "distance_limiter": limiter,
    }
    info.update(level_loop.blending_parameters(blending))
    return level_loop.run_levels(
        info,
        levels,
        lambda level: _geometry_level(
            case,
            degree,
            level,
            comm,
            blending,
            search_direction,
            mesh_kind,
            progress,
            limiter,
        ),
        comm=comm,
        what="geometry study",
        failure_row=functools.partial(_failure_row, case),
        error_keys=[("geometry_error", "eoc")],
        on_level=on_level,
        previous=previous,
    )


def _geometry_level(
    case: Case,
    degree: int,
    level: int,
    comm: MPI.Comm,
    blending: Blending,
    search_direction: Literal["averaged", "cellwise"],
    mesh_kind: Literal["unstructured", "structured"],
    progress: bool,
    distance_limiter: float | None,
) -> dict[str, Any]:
    """One level of :func:`geometry_study`: its row of ``info["levels"]``."""
    h = case.mesh_size(level)
    dt = case.time_step(level)
    n_slabs = case.num_slabs(level)
    seconds: dict[str, float] = {}
    tic = time.perf_counter()
    mesh = create_box_mesh(comm, *case.box, h, kind=mesh_kind)
    seconds["mesh"] = time.perf_counter() - tic
    mapping = SpaceTimeMapping(
        mesh,
        degree,
        degree,
        blending=blending,
        search_direction=search_direction,
        distance_limiter=distance_limiter,
    )
    clamped = 0
    geom = 0.0
    measures = {
        "mapping_error": 0.0,
        "deformation_gradient": 0.0,
        "mapping_time_derivative": 0.0,
    }
    solves = 0
    active = 0
    local_active = 0  # this rank's owned active cells, summed over slabs
    volume = 0.0
    wall = time.perf_counter()
    bar = ProgressBar(n_slabs, f"level {level}", comm=comm, enabled=progress)
    for slab in time_slabs(case.t_end, n_slabs, degree):
        mapping.update(case.levelset, slab)
        for key, value in mapping.timings.items():
            seconds[key] = seconds.get(key, 0.0) + value
        solves += mapping.num_distance_solves
        clamped += mapping.geometry.num_clamped_nodes
        local_active += mapping.owned_active_cells.size
        active = max(active, comm.allreduce(mapping.owned_active_cells.size, op=MPI.SUM))
        tic = time.perf_counter()
        geom = max(geom, geometry_error(mapping, case.levelset))
        seconds["geometry_error"] = seconds.get("geometry_error", 0.0) + time.perf_counter() - tic
        tic = time.perf_counter()
        slab_measures = mapping_errors(mapping, case.levelset, case.levelset_gradient)
        measures = {key: max(measures[key], slab_measures[key]) for key in measures}
        seconds["mapping_error"] = seconds.get("mapping_error", 0.0) + time.perf_counter() - tic
        tic = time.perf_counter()
        volume += spacetime_volume(mapping)
        seconds["measures"] = seconds.get("measures", 0.0) + time.perf_counter() - tic
        bar.update()
    bar.close()
    tic = time.perf_counter()
    final_area = domain_measure_at(mapping, 1.0)
    final_interface = interface_measure_at(mapping, 1.0)
    seconds["measures"] += time.perf_counter() - tic
    seconds["total"] = time.perf_counter() - wall + seconds["mesh"]
    solves = comm.allreduce(solves, op=MPI.SUM)
    num_cells = mesh.topology.index_map(mesh.topology.dim).size_global
    active_per_rank = [int(v) for v in comm.allgather(local_active)]
    distance_seconds = comm.allreduce(seconds["distance"], op=MPI.MAX)
    return {
        "level": int(level),
        "h": h,
        "dt": dt,
        "n_slabs": n_slabs,
        "n_cells": int(num_cells),
        "n_active_cells": int(active),
        "active_cell_slabs": sum(active_per_rank),
        "active_cell_slabs_per_rank": active_per_rank,
        "geometry_error": geom,
        **measures,
        "spacetime_volume": volume,
        "final_area": final_area,
        "interface_measure_final": final_interface,
        "distance_solves": int(solves),
        "clamped_nodes": int(clamped),
        "distance_solves_per_second": solves / max(distance_seconds, 1e-300),
        "ranks": comm.size,
        "seconds": {k: comm.allreduce(v, op=MPI.MAX) for k, v in seconds.items()},
    }


def projection_study(
    case: Case,
    degree: int,
    levels: Sequence[int],
    *,
    comm: MPI.Comm,
    blending: Blending | None = None,
    gamma: float = 0.05,
    mesh_kind: Literal["unstructured", "structured"] = "unstructured",
    quadrature_degree: int | None = None,
    error_degree: int | None = None,
    penalty_degree: int | None = None,
    progress: bool = False,
    solver: Literal["mumps", "direct", "iterative", "auto", "asm", "cg"] = "mumps",
    on_level: level_loop.LevelCallback | None = None,
    previous: dict[str, Any] | None = None,
    rebalance: bool = True,
    distance_limiter: float | None = None,
    error_functionals: Literal["auto", "nonnegative", "fitted"] = "auto",
    layer_extension: Literal["matched", "hierarchical"] = "hierarchical",
) -> dict[str, Any]:
    r"""Stabilised space-time L² projection study (paper table ``num_res2``).

    :math:`k = k_s = k_t = q_s = q_t`; per level the errors
    :math:`\|u - u_h\|_{L^2(\Omega_h(T))}` (``err_T``) and :math:`\|u - u_h\|_{L^2(Q_h)}`
    (``err_Q``), the number of space-time unknowns of the last slab and seconds per stage.
    ``solver`` is that of :class:`~dolfinx_st.discretisation.projection.SpaceTimeL2Projection`;
    ``active_cell_slabs_per_rank`` and ``cut_cell_slabs_per_rank`` (owned band and cut cells
    summed over the slabs, one entry per rank) measure the partition balance.
    ``penalty_affine_points`` counts the ghost-penalty quadrature points where the
    deformed pull-back does not exist and the affine one was used (all slabs),
    ``penalty_max_residual`` the largest :math:`|\Phi_o(\hat x) - y| / h` there;
    ``penalty_one_sided_points`` those without a pull-back whose half of the patch was left
    out instead (the patch integrated over the neighbour only).

    Args:
        case: The case; it must define the solution :math:`u(x, t)`.
        degree: :math:`k = k_s = k_t = q_s = q_t`.
        levels: Refinement levels :math:`i`.
        comm: Communicator of the meshes.
        blending: FE (default) or smooth blending.
        gamma: Ghost-penalty parameter :math:`\gamma` (paper: 0.05).
        mesh_kind: ``"unstructured"`` (gmsh) or ``"structured"``.
        solver: ``"mumps"`` (= ``"direct"``), ``"iterative"``, ``"auto"``, ``"asm"`` or
            ``"cg"`` (:class:`~dolfinx_st.discretisation.projection.SpaceTimeL2Projection`);
            the row records the Krylov iterations (``iterations``: min, mean, max over
            the slabs) and the peak memory (``peak_rss_mb``).
        quadrature_degree: Spatial degree of the assembly rule (default :math:`2k + 2`).
        error_degree: Spatial degree of the rule of the errors (the paper measured with
            :math:`2k`; default: ``quadrature_degree``).
        penalty_degree: Spatial degree of the ghost-penalty rule (the paper's :math:`2k`;
            default: that of
            :func:`~dolfinx_st.discretisation.ghost_penalty.patch_penalty_matrices`).
        progress: A progress bar over the slabs (rank 0, terminals only).
        on_level: Called after each level, see :data:`~dolfinx_st.app.levels.LevelCallback`.
        previous: An earlier result of the same study: its levels are kept and skipped.
        rebalance: On several ranks, redistribute each mesh so that the ranks share the
            moving domain at every time
            (:func:`~dolfinx_st.geometry.partition.rebalance_mesh`; the row's
            ``imbalance`` has the time-averaged imbalance before and after).
        distance_limiter: :math:`\alpha_0` of the distance limiter
            (:func:`~dolfinx_st.app.levels.resolve_limiter`: None takes the case's own, 0
            none).
        error_functionals: ``"auto"`` (default: by the dimension,
            :func:`~dolfinx_st.integration.norms.resolve_error_functionals`; the info
            records the route taken), ``"nonnegative"`` (the errors by
            :class:`~dolfinx_st.integration.norms.SquaredNorm`, nonnegative on every slab)
            or ``"fitted"`` (the fitted cut-cell rule, partly negative weights).
        layer_extension: FE blending's extension into the neighbour layer
            (:class:`~dolfinx_st.geometry.mapping.SpaceTimeMapping`): ``"hierarchical"``
            (default here: the paper's :math:`E_1`, zero on the layer's free dofs at
            :math:`q_s \le 2`, which the paper's table was made with) or ``"matched"``
            (the library's default elsewhere: does not fold over thin layer cells; at
            k = 2 it lowers the kite's errors by 10–20 % from level 2 on).

    Returns:
        A JSON-ready dict ``{"case", "k", "blending", "levels": [...]}``; a level whose
        geometry is under-resolved is a failure record (:func:`~dolfinx_st.app.levels.run_level`).

    Raises:
        ValueError: No solution in the case, or ``previous`` made with other parameters.
    """
    if case.solution is None:
        raise ValueError(f"case {case.name!r} defines no solution u(x, t) to project")
    blending = FEBlending() if blending is None else blending
    info: dict[str, Any] = {
        "case": case.name,
        "k": degree,
        "blending": blending.name,
        "gamma": gamma,
        "mesh": mesh_kind,
        "quadrature_degree": quadrature_degree or 2 * degree + 2,
        "error_degree": error_degree,
        "penalty_degree": penalty_degree,
        "solver": solver,
        "distance_limiter": level_loop.resolve_limiter(distance_limiter, case.distance_limiter),
        "error_functionals": resolve_error_functionals(error_functionals, len(case.box[0])),
        "layer_extension": layer_extension,
    }
    info.update(level_loop.blending_parameters(blending))
    options: dict[str, Any] = {
        "quadrature_degree": quadrature_degree,
        "error_degree": error_degree,
        "penalty_degree": penalty_degree,
        "solver": solver,
        "error_functionals": error_functionals,
        "layer_extension": layer_extension,
        "rebalance": rebalance,
        "distance_limiter": info["distance_limiter"],
    }
    return level_loop.run_levels(
        info,
        levels,
        lambda level: _projection_level(
            case, degree, level, comm, blending, gamma, mesh_kind, options, progress
        ),
        comm=comm,
        what="projection study",
        failure_row=functools.partial(_failure_row, case),
        error_keys=[("err_T", "eoc_T"), ("err_Q", "eoc_Q")],
        on_level=on_level,
        previous=previous,
    )


def _projection_level(
    case: Case,
    degree: int,
    level: int,
    comm: MPI.Comm,
    blending: Blending,
    gamma: float,
    mesh_kind: Literal["unstructured", "structured"],
    options: dict[str, Any],
    progress: bool,
) -> dict[str, Any]:
    """One level of :func:`projection_study`: its row of ``info["levels"]``."""
    from dolfinx_st.app.solve import iteration_summary, peak_memory_mb
    from dolfinx_st.discretisation.projection import SpaceTimeL2Projection

    assert case.solution is not None
    h = case.mesh_size(level)
    n_slabs = case.num_slabs(level)
    seconds: dict[str, float] = {}
    wall = time.perf_counter()
    mesh = create_box_mesh(comm, *case.box, h, kind=mesh_kind)
    balance: dict[str, float] = {}
    if options["rebalance"] and comm.size > 1:
        mesh, balance = rebalance_mesh(mesh, case.levelset, 0.0, case.t_end)
    seconds["mesh"] = time.perf_counter() - wall
    mapping = SpaceTimeMapping(
        mesh,
        degree,
        degree,
        blending=blending,
        distance_limiter=options["distance_limiter"],
        layer_extension=options["layer_extension"],
    )
    projection = SpaceTimeL2Projection(
        mapping,
        degree,
        degree,
        gamma=gamma,
        **{
            key: value
            for key, value in options.items()
            if key not in ("rebalance", "distance_limiter", "layer_extension")
        },
    )
    clamped = 0
    iterations: list[int] = []
    err_q = 0.0
    max_dofs = 0
    affine_points = one_sided = guarded = 0
    worst = 0.0  # largest residual / h of the affine pull-back where it is used
    local_band = local_cut = 0  # this rank's owned band / cut cells, summed over slabs
    bar = ProgressBar(n_slabs, f"level {level}", comm=comm, enabled=progress)
    for slab in time_slabs(case.t_end, n_slabs, degree):
        tic = time.perf_counter()
        mapping.update(case.levelset, slab)
        seconds["mapping"] = seconds.get("mapping", 0.0) + time.perf_counter() - tic
        result = projection.solve(case.solution)
        for key, value in result.seconds.items():
            seconds[key] = seconds.get(key, 0.0) + value
        err_q += result.error_squared
        max_dofs = max(max_dofs, result.num_dofs)
        affine_points += result.penalty_affine_points
        one_sided += int(getattr(result, "penalty_one_sided_points", 0))
        guarded += int(result.guarded_error)
        clamped += mapping.geometry.num_clamped_nodes
        iterations.append(projection.problem.iterations)
        worst = max(worst, float(getattr(result, "penalty_max_residual", 0.0)))
        owned = mapping.space.num_owned_cells
        band = (mapping.cut_cells | mapping.inside_cells)[:owned]
        local_band += int(band.sum())
        local_cut += int(mapping.cut_cells[:owned].sum())
        bar.update()
    bar.close()
    seconds["total"] = time.perf_counter() - wall
    band_per_rank = [int(v) for v in comm.allgather(local_band)]
    if affine_points and comm.rank == 0:
        warnings.warn(
            f"level {level}: the deformed-patch pull-back of the ghost penalty did not "
            f"converge at {affine_points} quadrature point(s) over all slabs; the affine "
            f"pull-back was used there, residual / h up to {worst:.2e} (coarse mesh, large "
            "deformation)",
            stacklevel=3,
        )
    return {
        "level": int(level),
        "h": h,
        "dt": case.time_step(level),
        "n_slabs": n_slabs,
        "n_cells": int(mesh.topology.index_map(mesh.topology.dim).size_global),
        "err_T": float(np.sqrt(result.final_error_squared)),
        "err_Q": float(np.sqrt(err_q)),
        "ndofs": int(max_dofs),
        "active_cell_slabs": sum(band_per_rank),
        "active_cell_slabs_per_rank": band_per_rank,
        "cut_cell_slabs_per_rank": [int(v) for v in comm.allgather(local_cut)],
        "penalty_affine_points": int(affine_points),
        "penalty_one_sided_points": int(one_sided),
        "guarded_error_slabs": int(guarded),
        "penalty_max_residual": worst,
        "clamped_nodes": int(clamped),
        "iterations": iteration_summary(iterations),
        "iterative_fallbacks": int(projection.problem.iterative_fallbacks),
        "peak_rss_mb": peak_memory_mb(comm),
        "ranks": comm.size,
        "imbalance": balance,
        "seconds": {k: comm.allreduce(v, op=MPI.MAX) for k, v in seconds.items()},
    }


def _failure_row(case: Case, level: int) -> dict[str, Any]:
    """The fields of a level's failure record that need no computation."""
    return {
        "level": level,
        "h": case.mesh_size(level),
        "dt": case.time_step(level),
        "n_slabs": case.num_slabs(level),
    }
