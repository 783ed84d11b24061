r"""Ghost-penalty stabilised space-time L² projection on :math:`Q_h^n` (paper table ``num_res2``).

Per slab find :math:`u_h \in V_h^n = (P^{k_s}(\mathcal{T}^n) \otimes P^{k_t}(I_n)) \circ
(\Theta_h^n)^{-1}` with

.. math::
    (u_h, v_h)_{Q_h^n} + J(u_h, v_h) = (u, v_h)_{Q_h^n} \quad \forall v_h \in V_h^n,

:math:`\mathcal{T}^n` the cells that meet :math:`\Omega^{lin}(t)` for some
:math:`t \in I_n`, and the direct ghost penalty :math:`J` of
:class:`~dolfinx_st.discretisation.ghost_penalty.PatchGhostPenalty` on the deformed patches.
The projection is written in the UFL form layer of :mod:`dolfinx_st.integration.forms`,
in the lines a user writes for it::

    u, v = st.trial_function(), st.test_function()
    f = st.coefficient(target)               # u(x, t) at the physical quadrature points
    a = u * v * st.dQ
    L = f * v * st.dQ
    problem = SpaceTimeLinearProblem(a, L, st, penalty=PatchGhostPenalty(st, gamma))

and assembled by dolfinx.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from mpi4py import MPI

import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem

from dolfinx_st._typing import SpaceTimeCallable
from dolfinx_st.discretisation.assembly import SpaceTimeLinearProblem
from dolfinx_st.discretisation.ghost_penalty import PatchGhostPenalty
from dolfinx_st.discretisation.solvers import (
    asm_options,
    direct_options,
    iterative_options,
    jacobi_cg_options,
)
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.integration.compiled import CompiledSpaceTimeForm, assemble_scalar
from dolfinx_st.integration.norms import SquaredNorm, fitted_parts, resolve_error_functionals
from dolfinx_st.integration.space import SpaceTimeFunction, SpaceTimeFunctionSpace

__all__ = ["ProjectionResult", "SpaceTimeL2Projection"]


@dataclass
class ProjectionResult:
    r"""Errors and sizes of the projection on one slab.

    Attributes:
        error_squared: :math:`\|u - u_h\|^2_{L^2(Q_h^n)}` (all ranks).
        final_error_squared: :math:`\|u - u_h\|^2_{L^2(\Omega_h(t_n))}` (all ranks).
        num_dofs: Global number of space-time unknowns (active dofs).
        seconds: Wall time per stage on this rank.
        penalty_affine_points: Quadrature points (all ranks, all penalty time points) where
            the deformed-patch pull-back did not converge and the affine one was used.
        penalty_max_residual: Largest pull-back residual at those points.
        penalty_one_sided_points: Points without a pull-back whose half of the patch was
            left out (the patch integrated over the neighbour only).
        solution: :math:`u_h` on the slab.
        guarded_error: The nonnegative route's guard: the fitted cut part of
            :math:`\|u - u_h\|^2_{L^2(Q_h^n)}` was negative, and this slab's value is the
            :class:`~dolfinx_st.integration.norms.SquaredNorm` one.
    """

    error_squared: float
    final_error_squared: float
    num_dofs: int
    seconds: dict[str, float] = field(default_factory=dict)
    penalty_affine_points: int = 0
    penalty_max_residual: float = 0.0
    solution: SpaceTimeFunction | None = None
    penalty_one_sided_points: int = 0
    guarded_error: bool = False


def solver_options(
    solver: str, gdim: int, mumps_ordering: str = "auto", rtol: float = 1e-13
) -> dict[str, Any]:
    """PETSc options of the named solvers of the (SPD) projection system.

    ``"mumps"`` / ``"direct"``: MUMPS Cholesky (:func:`~dolfinx_st.discretisation.solvers.
    direct_options`, ``ICNTL(7)`` = ``mumps_ordering``; ``"auto"`` is QAMD in 2D and METIS
    in 3D, measured fastest); ``"iterative"``: CG with the nearest-Kronecker preconditioner
    (:func:`~dolfinx_st.discretisation.solvers.iterative_options`); ``"asm"``: CG with
    additive Schwarz (overlap 1) and a MUMPS Cholesky per rank
    (:func:`~dolfinx_st.discretisation.solvers.asm_options`); ``"cg"``: CG with Jacobi
    (:func:`~dolfinx_st.discretisation.solvers.jacobi_cg_options`). The presets are those
    of :mod:`dolfinx_st.discretisation.solvers`.
    """
    direct = direct_options(True, gdim, mumps_ordering)
    icntl = direct["mat_mumps_icntl_7"]
    if solver in ("mumps", "direct"):
        return direct
    if solver == "iterative":
        return iterative_options(True, max(rtol, 1e-12))
    if solver == "asm":
        return asm_options(rtol, icntl)
    if solver == "cg":
        return jacobi_cg_options(rtol)
    raise ValueError(
        f"solver must be 'auto', 'direct', 'iterative', 'mumps', 'asm' or 'cg', got {solver!r}"
    )


class SpaceTimeL2Projection:
    r"""The stabilised space-time L² projection of the paper's section "Interpolation Quality".

    Args:
        mapping: Space-time mapping; :meth:`solve` uses its current slab.
        degree: Spatial order :math:`k_s` of the unknowns.
        time_degree: Temporal order :math:`k_t` of the unknowns.
        gamma: Ghost-penalty parameter :math:`\gamma` (paper: 0.05).
        dt_over_h_factor: Multiply the penalty by :math:`1 + \Delta t/h_F`.
        penalty_h_power: :math:`p` of the factor :math:`h_F^{-2p}` (0 for the L² projection).
        deformed_penalty: Integrate the patch penalty on the deformed patch (default; it
            vanishes on :math:`V_h \circ \Theta_h^{-1}` functions that are polynomials on the
            deformed patch), else on the background patch.
        quadrature_degree: Spatial degree of the rules (default :math:`2k_s + 2`).
        time_points: Gauss points in time on inside cells (default :math:`k_t + q_t + 2`).
        cut_time_points: Points in time of the fitted rule on cut cells.
        penalty_time_points: Gauss points in time for :math:`J` (default :math:`k_t + 1`).
        penalty_degree: Spatial degree of the penalty's patch rule (default: the library's).
        error_degree: Spatial degree of the error integrals (default ``quadrature_degree``;
            the paper measured with :math:`2k`).
        error_functionals: ``"auto"`` (default: ``"nonnegative"`` in 2D, ``"fitted"`` in 3D,
            :func:`~dolfinx_st.integration.norms.resolve_error_functionals`);
            ``"nonnegative"``: :math:`L^2(\Omega_h(t_n))` by
            :class:`~dolfinx_st.integration.norms.SquaredNorm` (nonnegative on every slab),
            :math:`L^2(Q_h)` on the fitted rule, guarded: a slab whose fitted cut part is
            negative takes the ``SquaredNorm`` value (:math:`2k_t + 4` in time) and sets
            :attr:`ProjectionResult.guarded_error`; ``"fitted"``: both on the fitted rule
            (partly negative weights on the cut cells). Kite, FE blending: the routes differ by
            at most 9e-4 relative (k = 2, levels 1–3) and 5e-5 (k = 4, levels 1–2).
        solver: ``"mumps"`` (default; = ``"direct"``), ``"iterative"`` (CG with the
            nearest-Kronecker preconditioner, h-robust: 14–16 iterations), ``"auto"`` (per
            slab by the measured crossover,
            :func:`~dolfinx_st.discretisation.solvers.choose_solver`), ``"asm"`` or
            ``"cg"`` (:func:`solver_options`); ignored where ``petsc_options`` are given.
        solver_rtol: Relative tolerance of ``"asm"`` and ``"cg"``.
        mumps_ordering: MUMPS ``ICNTL(7)`` ordering (``"auto"``: QAMD 2D, METIS 3D).
        petsc_options: PETSc options of the KSP (replace the ``solver`` preset).
        petsc_options_prefix: Options prefix of the KSP.
        matrix_type: PETSc type of the slab matrix (``"auto"``: SBAIJ for MUMPS Cholesky,
            AIJ otherwise; see :class:`~dolfinx_st.discretisation.assembly.SpaceTimeLinearProblem`).
    """

    def __init__(
        self,
        mapping: SpaceTimeMapping,
        degree: int,
        time_degree: int,
        *,
        gamma: float = 0.05,
        dt_over_h_factor: bool = True,
        penalty_h_power: float = 0.0,
        deformed_penalty: bool = True,
        quadrature_degree: int | None = None,
        time_points: int | None = None,
        cut_time_points: int | None = None,
        penalty_time_points: int | None = None,
        penalty_degree: int | None = None,
        error_degree: int | None = None,
        error_functionals: str = "auto",
        solver: Literal["mumps", "direct", "iterative", "auto", "asm", "cg"] = "mumps",
        solver_rtol: float = 1e-13,
        mumps_ordering: str = "auto",
        petsc_options: dict[str, Any] | None = None,
        petsc_options_prefix: str | None = None,
        matrix_type: Literal["auto", "aij", "baij", "sbaij"] = "auto",
    ):
        """Write the forms in UFL and compile them; nothing is assembled before :meth:`solve`."""
        gdim = mapping.mesh.geometry.dim
        auto = solver == "auto" and not petsc_options and mumps_ordering == "auto"
        options = petsc_options or solver_options(
            "mumps" if auto else solver, gdim, mumps_ordering, solver_rtol
        )
        self.solver = solver
        self.mumps_ordering = (
            ("qamd" if gdim == 2 else "metis") if mumps_ordering == "auto" else mumps_ordering
        )
        self.mapping = mapping
        st = SpaceTimeFunctionSpace(
            mapping,
            degree,
            time_degree,
            quadrature_degree=quadrature_degree,
            time_points=time_points,
            cut_time_points=cut_time_points,
        )
        self.space = st
        self.time_degree = st.time_degree
        self._target: SpaceTimeCallable | None = None
        self.penalty = PatchGhostPenalty(
            st,
            gamma,
            h_power=penalty_h_power,
            dt_over_h_factor=dt_over_h_factor,
            time_points=penalty_time_points,
            deformed=deformed_penalty,
            penalty_degree=penalty_degree,
        )
        self.gamma = self.penalty.gamma

        # the projection in the form layer
        u, v = st.trial_function(), st.test_function()
        f = st.coefficient(self._evaluate_target)
        a = u * v * st.dQ
        L = f * v * st.dQ
        self.problem = SpaceTimeLinearProblem(
            a,
            L,
            st,
            penalty=self.penalty,
            petsc_options=None if auto else options,
            petsc_options_prefix=petsc_options_prefix,
            matrix_type=matrix_type,
            solver="auto" if auto else "direct",
            symmetric=True,
        )

        # its errors, on a rule of the error degree
        same = error_degree is None or error_degree == st.quadrature_degree
        es = (
            st
            if same
            else SpaceTimeFunctionSpace(
                mapping,
                degree,
                time_degree,
                quadrature_degree=error_degree,
                time_points=time_points,
                cut_time_points=cut_time_points,
            )
        )
        self.error_space = es
        uh = ufl.dot(es.time_basis_values, self.problem.u.coefficients)
        fe = es.coefficient(self._evaluate_target)
        error_functionals = resolve_error_functionals(error_functionals, mapping.mesh.topology.dim)
        self.error_functionals = error_functionals
        """The route of the errors, ``"nonnegative"`` or ``"fitted"`` (``"auto"`` resolved)."""
        self._errors: dict[str, Any] = {}
        self._error_q = CompiledSpaceTimeForm(es, (uh - fe) ** 2 * es.dQ)
        if error_functionals == "nonnegative":
            # L2(Omega_h(t_n)): nonnegative on every slab; L2(Q_h): the fitted rule where its
            # cut part is >= 0, else the cut parts' projection (guarded, counted)
            self._errors = {
                "Q": SquaredNorm(es, uh - fe, es.dQ(time_degree=2 * es.time_degree + 4)),
                "end": SquaredNorm(es, uh - fe, es.dOmega_end),
            }
        else:
            self._errors = {
                "end": CompiledSpaceTimeForm(es, (uh - fe) ** 2 * es.dOmega_end),
            }

    def _evaluate_target(self, x: npt.NDArray[np.float64], t: Any) -> npt.ArrayLike:
        assert self._target is not None
        return self._target(x, t)

    @property
    def solution(self) -> npt.NDArray[np.float64]:
        """Blocked coefficients of :math:`u_h` (``dof * (k_t + 1) + j``, local incl. ghosts)."""
        return self.problem.u.coefficients.x.array

    def solution_at(self, t: float) -> fem.Function:
        r""":math:`\hat u_h(\cdot, t)` as a P^{k_s} Function.

        On ``mapping.deformed_mesh(t)`` (same dofmap) it is :math:`u_h(\cdot, t)`.
        """
        return self.problem.u.at(t)

    def solve(self, solution: SpaceTimeCallable) -> ProjectionResult:
        r"""Assemble and solve on the mapping's current slab; return the errors.

        Args:
            solution: The function :math:`u(x, t)` to project, ``x`` of shape ``(3, n)``.

        Returns:
            :class:`ProjectionResult` with :math:`\|u - u_h\|^2` on :math:`Q_h^n` and on
            :math:`\Omega_h(t_n)`. On a slab where no rank has an active cell (empty
            domain) :math:`u_h = 0` and both errors are 0.
        """
        import time

        self._target = solution
        st = self.space
        tic = time.perf_counter()
        st.update()
        if st is not self.error_space:
            self.error_space.update()
        quadrature = time.perf_counter() - tic
        comm = self.mapping.mesh.comm
        if comm.allreduce(st.active_cells().size, op=MPI.SUM) == 0:
            self.problem.u.coefficients.x.array[:] = 0.0
            return ProjectionResult(
                0.0, 0.0, 0, {"quadrature": quadrature}, solution=self.problem.u
            )
        self.problem.solve()
        seconds = {"quadrature": quadrature, **self.problem.seconds}
        tic = time.perf_counter()
        parts = fitted_parts(self._error_q)
        err_q = parts["inside"] + parts["cut"]
        guarded = False
        if self.error_functionals == "nonnegative":
            err_t = self._errors["end"].assemble()
            if parts["cut"] < 0.0:  # a global sum: the same on every rank
                err_q = self._errors["Q"].assemble()
                guarded = True
        else:
            err_t = assemble_scalar(self.error_space, self._errors["end"])
        seconds["errors"] = time.perf_counter() - tic
        return ProjectionResult(
            error_squared=err_q,
            final_error_squared=err_t,
            num_dofs=self.problem.num_active_dofs,
            seconds=seconds,
            penalty_affine_points=self.penalty.affine_points,
            penalty_max_residual=self.penalty.max_residual,
            penalty_one_sided_points=self.penalty.one_sided_points,
            solution=self.problem.u,
            guarded_error=guarded,
        )
