r"""Convergence studies over refinement levels: the geometry study (``fig:geom_approx_conv``)."""

from __future__ import annotations

import sys
import time
import warnings
from collections.abc import Sequence
from typing import Any, Literal

from mpi4py import MPI

import numpy as np

from dolfinx_st.app.cases import Case
from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.geometry.blending import Blending, FEBlending, SmoothBlending
from dolfinx_st.geometry.errors import eoc, geometry_error, mapping_errors
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import time_slabs
from dolfinx_st.integration.measures import (
    domain_measure_at,
    interface_measure_at,
    spacetime_volume,
)

__all__ = ["geometry_study", "make_blending", "projection_study"]


def make_blending(name: str, width: float = 0.1, smoothness: int = 4) -> Blending:
    """Blending object from its CLI name ``"fe"`` or ``"smooth"``."""
    if name == "fe":
        return FEBlending()
    if name == "smooth":
        return SmoothBlending(width, smoothness)
    raise ValueError(f"blending must be 'fe' or 'smooth', got {name!r}")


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

    Returns:
        A JSON-ready dict ``{"case", "k", "blending", "levels": [...]}``.
    """
    blending = FEBlending() if blending is None else blending
    results: list[dict[str, Any]] = []
    for level in levels:
        h = case.mesh_size(level)
        dt = case.time_step(level)
        n_slabs = case.num_slabs(level)
        seconds: dict[str, float] = {}
        tic = time.perf_counter()
        mesh = create_box_mesh(comm, *case.box, h, kind=mesh_kind)
        seconds["mesh"] = time.perf_counter() - tic
        mapping = SpaceTimeMapping(
            mesh, degree, degree, blending=blending, search_direction=search_direction
        )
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
        for slab in time_slabs(case.t_end, n_slabs, degree):
            mapping.update(case.levelset, slab)
            for key, value in mapping.timings.items():
                seconds[key] = seconds.get(key, 0.0) + value
            solves += mapping.num_distance_solves
            local_active += mapping.owned_active_cells.size
            active = max(active, comm.allreduce(mapping.owned_active_cells.size, op=MPI.SUM))
            tic = time.perf_counter()
            geom = max(geom, geometry_error(mapping, case.levelset))
            seconds["geometry_error"] = (
                seconds.get("geometry_error", 0.0) + time.perf_counter() - tic
            )
            tic = time.perf_counter()
            slab_measures = mapping_errors(mapping, case.levelset, case.levelset_gradient)
            measures = {key: max(measures[key], slab_measures[key]) for key in measures}
            seconds["mapping_error"] = seconds.get("mapping_error", 0.0) + time.perf_counter() - tic
            tic = time.perf_counter()
            volume += spacetime_volume(mapping)
            seconds["measures"] = seconds.get("measures", 0.0) + time.perf_counter() - tic
            if progress and comm.rank == 0 and n_slabs >= 32 and slab.index % (n_slabs // 4) == 0:
                print(f"  level {level}: slab {slab.index}/{n_slabs}", file=sys.stderr, flush=True)
        tic = time.perf_counter()
        final_area = domain_measure_at(mapping, 1.0)
        final_interface = interface_measure_at(mapping, 1.0)
        seconds["measures"] += time.perf_counter() - tic
        seconds["total"] = time.perf_counter() - wall + seconds["mesh"]
        solves = comm.allreduce(solves, op=MPI.SUM)
        num_cells = mesh.topology.index_map(mesh.topology.dim).size_global
        active_per_rank = [int(v) for v in comm.allgather(local_active)]
        distance_seconds = comm.allreduce(seconds["distance"], op=MPI.MAX)
        results.append(
            {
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
                "distance_solves_per_second": solves / max(distance_seconds, 1e-300),
                "ranks": comm.size,
                "seconds": {k: comm.allreduce(v, op=MPI.MAX) for k, v in seconds.items()},
            }
        )
    errors = [r["geometry_error"] for r in results]
    sizes = [r["h"] for r in results]
    for r, rate in zip(results, eoc(errors, sizes), strict=True):
        r["eoc"] = None if np.isnan(rate) else float(rate)
    info: dict[str, Any] = {
        "case": case.name,
        "k": degree,
        "blending": blending.name,
        "search_direction": search_direction,
        "mesh": mesh_kind,
        "levels": results,
    }
    if isinstance(blending, SmoothBlending):
        info["wb"] = blending.width
        info["s"] = blending.smoothness
    return info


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
    progress: bool = False,
    solver: Literal["mumps", "asm", "cg"] = "mumps",
) -> dict[str, Any]:
    r"""Stabilised space-time L² projection study (paper table ``num_res2``).

    :math:`k = k_s = k_t = q_s = q_t`; per level the errors
    :math:`\|u - u_h\|_{L^2(\Omega_h(T))}` (``err_T``) and :math:`\|u - u_h\|_{L^2(Q_h)}`
    (``err_Q``), the number of space-time unknowns of the last slab and seconds per stage.
    ``solver`` is that of :class:`~dolfinx_st.discretisation.projection.SpaceTimeL2Projection`;
    ``active_cell_slabs_per_rank`` and ``cut_cell_slabs_per_rank`` (owned band and cut cells
    summed over the slabs, one entry per rank) measure the partition balance.

    Returns:
        A JSON-ready dict ``{"case", "k", "blending", "levels": [...]}``.
    """
    from dolfinx_st.discretisation.projection import SpaceTimeL2Projection

    if case.solution is None:
        raise ValueError(f"case {case.name!r} defines no solution u(x, t) to project")
    blending = FEBlending() if blending is None else blending
    results: list[dict[str, Any]] = []
    for level in levels:
        h = case.mesh_size(level)
        n_slabs = case.num_slabs(level)
        seconds: dict[str, float] = {}
        wall = time.perf_counter()
        mesh = create_box_mesh(comm, *case.box, h, kind=mesh_kind)
        seconds["mesh"] = time.perf_counter() - wall
        mapping = SpaceTimeMapping(mesh, degree, degree, blending=blending)
        projection = SpaceTimeL2Projection(
            mapping,
            degree,
            degree,
            gamma=gamma,
            quadrature_degree=quadrature_degree,
            solver=solver,
        )
        err_q = 0.0
        max_dofs = 0
        affine_points = 0
        local_band = local_cut = 0  # this rank's owned band / cut cells, summed over slabs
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
            owned = mapping.space.num_owned_cells
            band = (mapping.cut_cells | mapping.inside_cells)[:owned]
            local_band += int(band.sum())
            local_cut += int(mapping.cut_cells[:owned].sum())
            if progress and comm.rank == 0 and n_slabs >= 32 and slab.index % (n_slabs // 4) == 0:
                print(f"  level {level}: slab {slab.index}/{n_slabs}", file=sys.stderr, flush=True)
        seconds["total"] = time.perf_counter() - wall
        band_per_rank = [int(v) for v in comm.allgather(local_band)]
        if affine_points and comm.rank == 0:
            warnings.warn(
                f"level {level}: the deformed-patch pull-back of the ghost penalty did not "
                f"converge at {affine_points} quadrature point(s) over all slabs; the affine "
                "pull-back was used there (coarse mesh, large deformation)",
                stacklevel=2,
            )
        results.append(
            {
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
                "ranks": comm.size,
                "seconds": {k: comm.allreduce(v, op=MPI.MAX) for k, v in seconds.items()},
            }
        )
    sizes = [r["h"] for r in results]
    for key in ("err_T", "err_Q"):
        for r, rate in zip(results, eoc([r[key] for r in results], sizes), strict=True):
            r[f"eoc_{key[4:]}"] = None if np.isnan(rate) else float(rate)
    info: dict[str, Any] = {
        "case": case.name,
        "k": degree,
        "blending": blending.name,
        "gamma": gamma,
        "mesh": mesh_kind,
        "quadrature_degree": quadrature_degree or 2 * degree + 2,
        "levels": results,
    }
    if isinstance(blending, SmoothBlending):
        info["wb"] = blending.width
        info["s"] = blending.smoothness
    return info
