r"""Convergence study of the unfitted space-time DG method (Heimann, Lehrenfeld & Preuß 2023).

:func:`convection_diffusion_study` runs
:class:`~dolfinx_st.discretisation.convection_diffusion.SpaceTimeConvectionDiffusion` on all
slabs :math:`I_n = (t_{n-1}, t_n]` of :math:`[0, T]` at each level :math:`i`
(:math:`h = h_0 2^{-i}`, :math:`\Delta t = \Delta t_0 2^{-i}`) and records per level

- :math:`e_T = \|u(T) - u_h(T^-)\|_{L^2(\Omega_h(T))}` (``e_T``),
- :math:`e_{\max} = \max_n \|u(t_n) - u_h(t_n^-)\|_{L^2(\Omega_h(t_n))}` (``e_max``),
- :math:`e_{H^1} = (\int_{Q_h} |\nabla(u - u_h)|^2)^{1/2}` (``e_H1``), with their EOCs,
- the total mass :math:`M(T) = \int_{\Omega_h(T)} u_h(T^-)` and its drift
  :math:`|M(T) - M(0)|`, :math:`M(0) = \int_{\Omega_h(0)} u_0` (the conserved quantity for
  :math:`f = 0`),
- the active space-time dofs of :math:`V_h^n` (max over slabs), the slab-end mismatch
  :math:`\max_n \|\Theta_h^{n-1}(\cdot, t_{n-1}) - \Theta_h^n(\cdot, t_{n-1})\|_\infty`
  (rounding level for smooth blending, :math:`O(h^{q_s+1})` for FE blending), the
  transfer's Newton failures, seconds per stage (summed over slabs, max over ranks) and
  the wall time.

The space :math:`V_h^n = P^{k_s}_c(\mathcal{T}^n)\otimes P^{k_t}(I_n)` has
:math:`k_s = k_t = k`; the geometry :math:`\Theta_h` has :math:`q_t = k` and
:math:`q_s = k` by default. ``q_s=1`` is :math:`\Theta_h = \mathrm{id}` (the P1
geometry :math:`Q^{lin}`: with :math:`\phi_h = \phi^{lin}` all distances
:math:`d_{h,i}` vanish), whose geometry error :math:`O(h^2)` limits :math:`e_T`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from typing import Any

from mpi4py import MPI

import dolfinx
import numpy as np

from dolfinx_st.app import report
from dolfinx_st.app.cases import Case, load_case
from dolfinx_st.app.levels import (
    LevelCallback,
    blending_parameters,
    resolve_limiter,
    run_levels,
)
from dolfinx_st.app.meshes import create_box_mesh, mesh_size
from dolfinx_st.app.report import ProgressBar
from dolfinx_st.discretisation.convection_diffusion import UFL, SpaceTimeConvectionDiffusion
from dolfinx_st.geometry.blending import Blending, FEBlending
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.partition import rebalance_mesh
from dolfinx_st.geometry.slab import time_slabs
from dolfinx_st.integration.compiled import CompiledSpaceTimeForm, assemble_scalar
from dolfinx_st.integration.norms import resolve_error_functionals

__all__ = [
    "MeshFactory",
    "case_mesh",
    "convection_diffusion_study",
    "iteration_summary",
    "peak_memory_mb",
    "write_json",
]

MeshFactory = Callable[[MPI.Comm, int], dolfinx.mesh.Mesh]
"""``mesh_factory(comm, level)``: the background mesh :math:`\\mathcal{T}_h` of a level."""

ERROR_KEYS = (("e_T", "eoc_T"), ("e_max", "eoc_max"), ("e_H1", "eoc_H1"))


def case_mesh(case: Case, comm: MPI.Comm, level: int) -> dolfinx.mesh.Mesh:
    r"""The background mesh :math:`\mathcal{T}_h` of ``level`` for ``case``.

    ``case.refine``: the level-0 gmsh mesh (:math:`h_0`) refined ``level`` times uniformly
    (as ngsxfem's demo refines its netgen mesh); otherwise a new gmsh mesh of size
    :math:`h_0 2^{-i}`.
    """
    if not case.refine:
        return create_box_mesh(comm, *case.box, case.mesh_size(level))
    mesh = create_box_mesh(comm, *case.box, case.h0)
    for _ in range(int(level)):
        mesh.topology.create_entities(1)
        mesh = dolfinx.mesh.refine(mesh)[0]
    return mesh


def iteration_summary(iterations: Sequence[int]) -> dict[str, float]:
    """``{"min", "mean", "max"}`` of the Krylov iterations over a level's slabs."""
    values = np.asarray(iterations, dtype=np.float64)
    if values.size == 0:
        return {"min": 0, "mean": 0.0, "max": 0}
    return {"min": int(values.min()), "mean": float(values.mean()), "max": int(values.max())}


def peak_memory_mb(comm: MPI.Comm) -> float:
    """The largest peak resident set size of a rank of ``comm`` so far, in MB (collective)."""
    import resource

    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KB on Linux
    return float(comm.allreduce(peak_kb, op=MPI.MAX)) / 1024.0


def write_json(path: str | os.PathLike, info: dict[str, Any], comm: MPI.Comm) -> None:
    """Write ``info`` to ``path`` on rank 0, atomically (:func:`report.write_json`)."""
    if comm.rank == 0:
        report.write_json(path, info)
    comm.barrier()


def convection_diffusion_study(
    case: Case | str,
    k: int,
    levels: Sequence[int],
    *,
    comm: MPI.Comm,
    blending: Blending | None = None,
    gamma: float = 0.05,
    q_s: int | None = None,
    distance_limiter: float | None = None,
    petsc_options: dict[str, Any] | None = None,
    json_path: str | os.PathLike | None = None,
    progress: bool = False,
    mesh_factory: MeshFactory | None = None,
    on_level: LevelCallback | None = None,
    rebalance: bool = True,
    levelset_approximation: str = "interpolation",
    solver: str = "auto",
    time_point_solver: str = "auto",
    error_functionals: str = "auto",
    layer_extension: str = "matched",
) -> dict[str, Any]:
    r"""Errors, mass, dofs and timings of the space-time DG method at each level.

    Per slab :math:`I_n` the solver finds :math:`u_h\in V_h^n` with
    :math:`k_s = k_t = k` (the space-time form on :math:`Q_h^n`, the upwind
    term on :math:`\Omega_h^n(t_{n-1})` with :math:`u_h^{0,-} = u_0`, the ghost penalty
    :math:`J_n` with :math:`\gamma_J`). The geometry :math:`\Theta_h^n` has
    :math:`q_t = k` and :math:`q_s` (default :math:`k`).

    Args:
        case: A :class:`~dolfinx_st.app.cases.Case` with the convection–diffusion data
            (``velocity``, ``alpha``), or a name / case file for
            :func:`~dolfinx_st.app.cases.load_case`.
        k: :math:`k = k_s = k_t` (and :math:`q_t`).
        levels: Refinement levels :math:`i`.
        comm: Communicator of the meshes (collective).
        blending: :class:`FEBlending` (default; :math:`u_h^{n-1,-}` is transferred by the
            inverse of :math:`\Theta_h^{n-1}(\cdot, t_{n-1})`) or :class:`SmoothBlending`.
        gamma: Ghost-penalty :math:`\gamma_J` (default 0.05).
        q_s: Spatial geometry order :math:`q_s` (default :math:`k`; 1 gives
            :math:`\Theta_h = \mathrm{id}`).
        distance_limiter: :math:`\alpha_0` of the mapping's distance limiter (ngsxfem's
            threshold 0.5 on coarse meshes); None: the case's own
            (:attr:`~dolfinx_st.app.cases.Case.distance_limiter`, 0.5 for circle_updown, none
            for the others); 0: no limiter.
        petsc_options: KSP options of the slab systems (they override ``solver``).
        solver: ``"direct"``, ``"iterative"`` or ``"auto"`` (default) for the slab systems
            (:class:`~dolfinx_st.discretisation.assembly.SpaceTimeLinearProblem`); the row
            records what each slab got (``solver_used``) and the Krylov iterations
            (``iterations``: min, mean, max over the slabs).
        time_point_solver: The spatial solves at the time points of the iterative DG
            solve (:func:`~dolfinx_st.discretisation.time_points.time_point_options`):
            ``"auto"`` (default: one GAMG V-cycle in 3D at :math:`k_s \le 2`, MUMPS LU
            otherwise), ``"lu"`` or ``"amg"``.
        json_path: Write the study (all finished levels) to this JSON file after each level.
        progress: A progress bar over the slabs (rank 0, terminals only).
        mesh_factory: ``mesh_factory(comm, level)`` instead of :func:`case_mesh`.
        on_level: Called as ``on_level(info, row)`` after each level.
        rebalance: On several ranks, redistribute each mesh so that the ranks share the
            moving domain at every time
            (:func:`~dolfinx_st.geometry.partition.rebalance_mesh`); the row records the
            time-averaged imbalance before and after (``imbalance``).
        levelset_approximation: :math:`\phi_{h,i}` by ``"interpolation"`` (the paper's,
            default) or ``"projection"`` (NGSolve's ``Set``, as ngsxfem's demo; see
            :class:`~dolfinx_st.geometry.levelset.SpaceTimeLevelSet`).
        error_functionals: How :math:`e_T` and :math:`e_{H^1}` are integrated: ``"auto"``
            (default: by the dimension,
            :func:`~dolfinx_st.integration.norms.resolve_error_functionals`; the info
            records the route taken), ``"nonnegative"`` (nonnegative on every slab, see
            :class:`~dolfinx_st.discretisation.convection_diffusion.SpaceTimeConvectionDiffusion`)
            or ``"fitted"``.
        layer_extension: FE blending's extension into the neighbour layer at :math:`q_s = 2`
            (:class:`~dolfinx_st.geometry.mapping.SpaceTimeMapping`): ``"matched"``
            (default) or ``"hierarchical"`` (the paper's :math:`E_1`).

    Returns:
        ``{"case", "k", "k_s", "k_t", "q_s", "q_t", "blending", "gamma", ..., "levels": [row,
        ...]}``, each row with ``e_T``, ``e_max``, ``e_H1``, ``eoc_T``, ``eoc_max``,
        ``eoc_H1``, ``mass_0``, ``mass_T``, ``mass_drift``, ``ndofs``,
        ``slab_end_mismatch``, ``transfer_failures``, ``solver_used``, ``iterations``,
        ``time_point_solver`` (``"lu"`` / ``"amg"``, what an iterative slab used),
        ``peak_rss_mb`` (the largest peak resident memory of a rank so far, MB),
        ``seconds`` and ``wall``; a level
        whose geometry is under-resolved is a failure record ``{"level", "h", "failed"}``
        and the study goes on (:func:`~dolfinx_st.app.levels.run_level`).

    Raises:
        ValueError: Bad arguments (e.g. ``k < 1``, an unknown case), or from the solver
            (a case of the wrong dimension).
    """
    if isinstance(case, str):
        case = load_case(case)
    case.check_convection_diffusion()
    if int(k) != k or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k}")
    q_s = int(k) if q_s is None else int(q_s)
    if q_s < 1:
        raise ValueError(f"q_s must be >= 1, got {q_s}")
    blending = FEBlending() if blending is None else blending
    distance_limiter = resolve_limiter(distance_limiter, case.distance_limiter)
    info: dict[str, Any] = {
        "case": case.name,
        "k": int(k),
        "k_s": int(k),
        "k_t": int(k),
        "q_s": q_s,
        "q_t": int(k),
        "blending": blending.name,
        "gamma": gamma,
        "distance_limiter": distance_limiter,
        "levelset_approximation": levelset_approximation,
        "petsc_options": petsc_options,
        "solver": solver,
        "time_point_solver": time_point_solver,
        "error_functionals": resolve_error_functionals(error_functionals, case.gdim),
        "layer_extension": layer_extension,
        "ranks": comm.size,
        "has_solution": case.solution is not None,
    }
    info.update(blending_parameters(blending))

    def callback(info: dict[str, Any], row: dict[str, Any]) -> None:
        if json_path is not None:
            write_json(json_path, info, comm)
        if on_level is not None:
            on_level(info, row)

    def failure_row(level: int) -> dict[str, Any]:
        n_slabs = case.num_slabs(level, exact=False)
        return {
            "level": level,
            "h": case.mesh_size(level),
            "dt": case.t_end / n_slabs,
            "n_slabs": n_slabs,
        }

    return run_levels(
        info,
        levels,
        lambda level: _dg_level(
            case,
            int(k),
            int(level),
            comm,
            blending,
            gamma,
            q_s,
            distance_limiter,
            petsc_options,
            progress,
            mesh_factory,
            rebalance,
            levelset_approximation,
            solver,
            time_point_solver,
            error_functionals,
            layer_extension,
        ),
        comm=comm,
        what="convection-diffusion study",
        failure_row=failure_row,
        error_keys=ERROR_KEYS if case.solution is not None else (),
        on_level=callback,
    )


def _dg_level(
    case: Case,
    k: int,
    level: int,
    comm: MPI.Comm,
    blending: Blending,
    gamma: float,
    q_s: int,
    distance_limiter: float | None,
    petsc_options: dict[str, Any] | None,
    progress: bool,
    mesh_factory: MeshFactory | None,
    rebalance: bool,
    levelset_approximation: str,
    solver_choice: str,
    time_point_solver: str,
    error_functionals: str,
    layer_extension: str,
) -> dict[str, Any]:
    """One level of :func:`convection_diffusion_study`: its row."""
    wall = time.perf_counter()
    seconds: dict[str, float] = {}
    mesh = (mesh_factory or (lambda c, i: case_mesh(case, c, i)))(comm, level)
    balance: dict[str, float] = {}
    if rebalance and comm.size > 1:
        mesh, balance = rebalance_mesh(mesh, case.phi, 0.0, case.t_end)
    seconds["mesh"] = time.perf_counter() - wall
    tic = time.perf_counter()
    mapping = SpaceTimeMapping(
        mesh,
        q_s,
        k,
        blending=blending,
        distance_limiter=distance_limiter,
        levelset_approximation=levelset_approximation,  # type: ignore[arg-type]
        layer_extension=layer_extension,  # type: ignore[arg-type]
    )
    solver = SpaceTimeConvectionDiffusion(
        mapping,
        case,
        k,
        k,
        gamma=gamma,
        petsc_options=petsc_options,
        solver=solver_choice,  # type: ignore[arg-type]
        time_point_solver=time_point_solver,
        error_functionals=error_functionals,
    )
    iterations: list[int] = []
    used: set[str] = set()
    st = solver.space
    u0 = case.initial(st.x, UFL) if case.initial is not None else case.solution(st.x, 0.0, UFL)
    initial_mass = CompiledSpaceTimeForm(st, u0 * st.dOmega_start)
    seconds["setup"] = time.perf_counter() - tic
    n_slabs = case.num_slabs(level, exact=False)
    e_max = 0.0
    grad_sq = 0.0
    ndofs = 0
    mismatch = 0.0
    failures = 0
    affine_points = clamped = one_sided = guarded = 0
    mass_0 = float("nan")
    result = None
    bar = ProgressBar(n_slabs, f"level {level}", comm=comm, enabled=progress)
    for slab in time_slabs(case.t_end, n_slabs, k):
        result = solver.step(slab)
        if slab.index == 1:
            tic = time.perf_counter()
            mass_0 = assemble_scalar(st, initial_mass)
            seconds["errors"] = seconds.get("errors", 0.0) + time.perf_counter() - tic
        for key, value in result.seconds.items():
            seconds[key] = seconds.get(key, 0.0) + value
        e_max = max(e_max, float(np.sqrt(max(result.error_end_squared, 0.0))))
        grad_sq += result.gradient_error_squared
        ndofs = max(ndofs, result.num_dofs)
        mismatch = max(mismatch, result.slab_end_mismatch)
        failures += result.transfer_newton_failures
        affine_points += result.penalty_affine_points
        one_sided += result.penalty_one_sided_points
        guarded += int(result.guarded_gradient_error)
        clamped += result.clamped_nodes
        iterations.append(solver.problem.iterations)
        used.add(solver.problem.solver_used)
        bar.update()
    bar.close()
    assert result is not None
    seconds = {key: comm.allreduce(value, op=MPI.MAX) for key, value in seconds.items()}
    wall = comm.allreduce(time.perf_counter() - wall, op=MPI.MAX)
    has_solution = case.solution is not None
    return {
        "level": level,
        "h": case.mesh_size(level),
        "h_max": mesh_size(mesh),
        "dt": case.t_end / n_slabs,
        "n_slabs": n_slabs,
        "n_cells": int(mesh.topology.index_map(mesh.topology.dim).size_global),
        "e_T": float(np.sqrt(max(result.error_end_squared, 0.0))) if has_solution else None,
        "e_max": e_max if has_solution else None,
        "e_H1": float(np.sqrt(max(grad_sq, 0.0))) if has_solution else None,
        "mass_0": mass_0,
        "mass_T": result.mass_end,
        "mass_drift": abs(result.mass_end - mass_0),
        "ndofs": int(ndofs),
        "slab_end_mismatch": mismatch,
        "transfer_failures": int(failures),
        "penalty_affine_points": int(affine_points),
        "penalty_one_sided_points": int(one_sided),
        "guarded_gradient_error_slabs": int(guarded),
        "clamped_nodes": int(clamped),
        "solver_used": sorted(used),
        "iterative_fallbacks": int(solver.problem.iterative_fallbacks),
        "time_point_solver": solver.problem.time_point_solver,
        "iterations": iteration_summary(iterations),
        "peak_rss_mb": peak_memory_mb(comm),
        "ranks": comm.size,
        "imbalance": balance,
        "seconds": seconds,
        "wall": wall,
    }
