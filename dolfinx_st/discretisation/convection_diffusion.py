r"""Unfitted space-time DG for convection–diffusion on moving domains (Heimann, Lehrenfeld & Preuß).

The problem: find :math:`u` with

.. math::
    \partial_t u + w\cdot\nabla u + (\operatorname{div} w)\,u - \alpha\Delta u = f
    \ \text{in } \Omega(t),\qquad \alpha\partial_n u = 0 \ \text{on } \partial\Omega(t),
    \qquad u(\cdot, 0) = u_0,

with :math:`w\cdot n = V_n` on the moving boundary (for :math:`f = 0` the total mass
:math:`\int_{\Omega(t)} u` is conserved). Per slab :math:`I_n`, find
:math:`u_h \in V_h^n = (P^{k_s}(\mathcal{T}^n) \otimes P^{k_t}(I_n))\circ(\Theta_h^n)^{-1}` with

.. math::
    \int_{Q_h^n} (D_t u_h + w\cdot\nabla u_h + (\operatorname{div} w) u_h) v_h
        + \alpha \nabla u_h\cdot\nabla v_h
    + \int_{\Omega_h^n(t_{n-1})} u_h^+ v_h^+ + J_n(u_h, v_h)
    = \int_{Q_h^n} f v_h + \int_{\Omega_h^n(t_{n-1})} u_h^{n-1,-} v_h^+,

:math:`D_t v = \partial_t\hat v - \partial_t\Theta_h\cdot\nabla v`, :math:`J_n` the
deformed-patch ghost penalty with :math:`\gamma_J (1 + \Delta t/h) h^{-2}`. In the form
layer of :mod:`dolfinx_st.integration.forms` these are the lines (see
:class:`SpaceTimeConvectionDiffusion`)::

    a = (st.dt(u) + ufl.dot(w, st.grad(u)) + div_w * u) * v * st.dQ \
        + alpha * ufl.inner(st.grad(u), st.grad(v)) * st.dQ + u * v * st.dOmega_start
    L = f * v * st.dQ + u_previous * v * st.dOmega_start

**Transfer between slabs** (the upwind value :math:`u_h^{n-1,-}`, the public
:meth:`SpaceTimeFunctionSpace.previous
<dolfinx_st.integration.forms.SpaceTimeFunctionSpace.previous>`): it is evaluated at each
quadrature point :math:`y = \Theta_h^n(\hat x_q, t_{n-1})` of :math:`\Omega_h^n(t_{n-1})`
through the inverse of the previous mapping :math:`\Theta_h^{n-1}(\cdot, t_{n-1})` on the
same cell (Newton in reference coordinates, the cell's polynomial extension where
:math:`y` lies just outside it): exact at the quadrature points, no projection error.
Wherever the two mappings coincide on a cell the preimage is the reference point and no
Newton runs: on every cell with smooth blending, away from the interface with FE blending
(they differ on the cut cells and their neighbours).
The initial value :math:`u_0` is evaluated exactly at the quadrature points.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, Protocol

from mpi4py import MPI

import numpy as np
import numpy.typing as npt
import ufl
from ufl.algorithms.apply_derivatives import apply_derivatives

from dolfinx_st.discretisation.assembly import SpaceTimeLinearProblem, check_initial_guess
from dolfinx_st.discretisation.ghost_penalty import PatchGhostPenalty
from dolfinx_st.discretisation.solvers import SolverChoice, gmres_asm_ilu_options
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.integration.compiled import (
    CompiledSpaceTimeForm,
    assemble_scalar,
    check_quadrature_degree,
)
from dolfinx_st.integration.norms import SquaredNorm, fitted_parts, resolve_error_functionals
from dolfinx_st.integration.space import SpaceTimeFunctionSpace

__all__ = [
    "ITERATIVE_PETSC_OPTIONS",
    "NUMPY",
    "UFL",
    "ConvectionDiffusionData",
    "SlabResult",
    "SpaceTimeConvectionDiffusion",
]

NUMPY = SimpleNamespace(
    cos=np.cos, sin=np.sin, exp=np.exp, sqrt=np.sqrt, pi=np.pi, zero=lambda x: 0.0 * x[0]
)
"""The numpy namespace for case functions ``g(x, t, m)``."""

UFL = SimpleNamespace(
    cos=ufl.cos, sin=ufl.sin, exp=ufl.exp, sqrt=ufl.sqrt, pi=math.pi, zero=lambda x: 0.0
)
"""The UFL namespace for case functions ``g(x, t, m)`` (exact values at quadrature points)."""

CaseFunction = Callable[[Any, Any, SimpleNamespace], Any]

ITERATIVE_PETSC_OPTIONS: dict[str, Any] = gmres_asm_ilu_options()
"""``petsc_options`` of the iterative slab solve (``dolfinx-st solve --iterative``): GMRES
to a relative residual of 1e-12, preconditioned by additive Schwarz (overlap 2) with ILU(2)
on each rank's block. It runs on any number of ranks; a slab that does not converge raises."""


class ConvectionDiffusionData(Protocol):
    r"""The data of the problem that :class:`SpaceTimeConvectionDiffusion` reads.

    :class:`dolfinx_st.app.cases.Case` is one. The functions take ``(x, t, m)``: ``x``
    indexable by component, ``t`` the time and ``m`` the namespace :data:`NUMPY` or
    :data:`UFL` (``initial`` takes ``(x, m)``).

    Attributes:
        name: Case name (for messages).
        gdim: Space dimension :math:`d`, 2 or 3.
        alpha: Diffusion :math:`\alpha > 0`.
        velocity: :math:`w(x, t, m)`, a sequence of ``gdim`` components.
        solution: Exact :math:`u(x, t, m)`, or None.
        source: :math:`f(x, t, m)`; None: derived from ``solution`` with UFL.
        initial: :math:`u_0(x, m)`; None: ``solution`` at :math:`t = 0`.
    """

    @property
    def name(self) -> str: ...  # noqa: D102
    @property
    def gdim(self) -> int: ...  # noqa: D102
    @property
    def alpha(self) -> Any: ...  # noqa: D102
    @property
    def velocity(self) -> Any: ...  # noqa: D102
    @property
    def solution(self) -> Any: ...  # noqa: D102
    @property
    def source(self) -> Any: ...  # noqa: D102
    @property
    def initial(self) -> Any: ...  # noqa: D102

    def phi(self, x: npt.NDArray[np.float64], t: float) -> npt.NDArray[np.float64]:
        r""":math:`\phi(x, t)` in numpy, ``x`` of shape ``(3, n)``; returns shape ``(n,)``."""
        ...


def __getattr__(name: str) -> Any:
    """The case names that moved to :mod:`dolfinx_st.app.cases`, with a DeprecationWarning.

    ``ConvectionDiffusionCase`` is ``Case`` there now, ``load_dg_case`` ``load_case``,
    ``available_dg_cases`` ``available_cases`` (issue 21).
    """
    if name not in ("ConvectionDiffusionCase", "available_dg_cases", "load_dg_case"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    # a lazy re-export for old scripts only: the core itself never uses the app
    from dolfinx_st.app.cases import moved_name

    return moved_name(__name__, name)


@dataclass
class SlabResult:
    r"""Results of one slab.

    Attributes:
        error_end_squared: :math:`\|u(t_n) - u_h(t_n^-)\|^2_{L^2(\Omega_h(t_n))}` (0 without u).
        gradient_error_squared: :math:`\int_{Q_h^n} |\nabla(u - u_h)|^2` (0 without u).
        mass_end: :math:`\int_{\Omega_h(t_n)} u_h(t_n^-)`.
        num_dofs: Active space-time dofs.
        slab_end_mismatch: :math:`\|\Theta_h^{n-1}(\cdot, t_{n-1}) - \Theta_h^n(\cdot,
            t_{n-1})\|_\infty` over the dofs (0 on the first slab).
        transfer_newton_failures: Quadrature points where the inverse of the previous
            mapping was not found (the cell's affine start was used there).
        penalty_affine_points: Ghost-penalty points (all ranks, all time points) where the
            deformed patch map :math:`\Phi_o` has no inverse and the affine pull-back was
            used: a fallback of coarse meshes whose mapping folds, where the penalty (and
            so :math:`u_h`) also depends on rounding, e.g. on the partition.
        penalty_one_sided_points: Ghost-penalty points where :math:`\Phi_o` has no inverse
            and the half of the patch on their cell was left out (the patch integrated over
            the neighbour only; see
            :func:`~dolfinx_st.discretisation.patch_matrices.compute_patch_matrices`).
        clamped_nodes: Nodes clamped by the mapping's distance limiter in this slab (all
            ranks; a study sums them over the slabs).
        seconds: Wall time per stage on this rank (``transfer``: the values of
            :math:`u_h^{n-1,-}` at the start quadrature points, taken out of ``assembly``).
        guarded_gradient_error: The nonnegative route's guard: the fitted cut part of
            :math:`e_{H^1}^2` was negative, and this slab's value is the
            :class:`~dolfinx_st.integration.norms.SquaredNorm` one.
    """

    error_end_squared: float
    gradient_error_squared: float
    mass_end: float
    num_dofs: int
    slab_end_mismatch: float
    transfer_newton_failures: int
    penalty_affine_points: int
    clamped_nodes: int
    seconds: dict[str, float]
    penalty_one_sided_points: int = 0
    guarded_gradient_error: bool = False


class SpaceTimeConvectionDiffusion:
    r"""The unfitted space-time DG method of the module docstring, slab by slab.

    Args:
        mapping: Space-time mapping :math:`\Theta_h` (FE or smooth blending).
        case: The problem data (:class:`ConvectionDiffusionData`, e.g. a
            :class:`dolfinx_st.app.cases.Case`).
        degree: Spatial order :math:`k_s`.
        time_degree: Temporal order :math:`k_t`.
        gamma: Ghost-penalty :math:`\gamma_J` (default 0.05).
        quadrature_degree: Spatial degree of the rules (default :math:`2k_s`, the order of
            ngsxfem's space-time DG demo; the cut cells' fitted rule is exact to this degree
            in :math:`\hat x`, on the points of basix's rule of twice the degree).
        error_quadrature_degree: Spatial degree of the plain rule of :math:`e_T` on inside
            cells (default :math:`\max(q, 2k_s + 4)`; two less for :math:`e_{H^1}`; the cut
            cells keep the fitted rule, exact to degree :math:`q` in :math:`\hat x` and
            :math:`2k_t` in :math:`\tau`). :math:`(u - u_h)^2` is of degree
            :math:`2k_s + 2` at leading order, so the rule of the forms (:math:`2k_s`)
            would under-integrate it: at circle_updown k = 2 level 4 it reads
            4.4e-05 where the converged value is 5.0e-05.
        error_functionals: ``"auto"`` (default: ``"nonnegative"`` in 2D, ``"fitted"`` in 3D,
            :func:`~dolfinx_st.integration.norms.resolve_error_functionals`);
            ``"nonnegative"``: :math:`e_T^2` by
            :class:`~dolfinx_st.integration.norms.SquaredNorm` (positive rules inside, the
            :math:`L^2` projection of the error on each cut part integrated exactly:
            nonnegative on every slab), :math:`e_{H^1}^2` on the fitted rule, guarded: a slab
            whose fitted cut part is negative takes the ``SquaredNorm`` value (on the error
            degree, :math:`2k_t + 4` in time) and is counted in
            :attr:`SlabResult.guarded_gradient_error`; ``"fitted"``: both on the fitted rule
            of the forms' degree on the cut cells (partly negative weights: a slab's value can
            be negative). circle_updown k = 2 against a rule of degree 14 (16 in time): the
            nonnegative :math:`e_T^2` is 3e-7 / 5e-9 relative off at levels 2 / 3.
        time_points: Gauss points in time on inside cells.
        cut_time_points: Points in time of the fitted rule on cut cells.
        petsc_options: KSP options of the non-symmetric slab systems; they override
            ``solver`` (:data:`ITERATIVE_PETSC_OPTIONS` for GMRES with additive Schwarz /
            ILU on any number of ranks).
        petsc_options_prefix: Options prefix.
        solver: ``"direct"`` (MUMPS LU,
            :func:`~dolfinx_st.discretisation.solvers.direct_options`: QAMD in 2D, METIS in
            3D, 25 % faster than MUMPS's default on circle_updown k = 2 level 4),
            ``"iterative"`` (GMRES with the time-point block Gauss-Seidel,
            :class:`~dolfinx_st.discretisation.time_points.TimePointGaussSeidel`) or ``"auto"``
            (default: by the measured crossover,
            :func:`~dolfinx_st.discretisation.solvers.choose_solver`).
        time_point_solver: The spatial solves at the time points of the iterative DG
            solve (:func:`~dolfinx_st.discretisation.time_points.time_point_options`):
            ``"auto"`` (default: one GAMG V-cycle in 3D at :math:`k_s \le 2`, MUMPS LU
            otherwise), ``"lu"`` or ``"amg"``.
        initial_guess: The iterative solve's start, ``"zero"`` (default) or
            ``"previous_end"`` (:math:`u_h(t_{n-1}^-)`, constant in time; see
            :class:`~dolfinx_st.discretisation.assembly.SpaceTimeLinearProblem`).

    Call :meth:`step` for each slab in order; :attr:`solution` is :math:`u_h` on the
    current slab.
    """

    def __init__(
        self,
        mapping: SpaceTimeMapping,
        case: ConvectionDiffusionData,
        degree: int,
        time_degree: int,
        *,
        gamma: float = 0.05,
        quadrature_degree: int | None = None,
        error_quadrature_degree: int | None = None,
        error_functionals: str = "auto",
        time_points: int | None = None,
        cut_time_points: int | None = None,
        petsc_options: dict[str, Any] | None = None,
        petsc_options_prefix: str | None = None,
        solver: SolverChoice = "auto",
        time_point_solver: str = "auto",
        initial_guess: str = "zero",
    ):
        """Write the forms in UFL and compile them."""
        check_initial_guess(initial_guess)  # before anything collective is built
        if case.gdim != mapping.mesh.geometry.dim:
            raise ValueError(f"case {case.name!r} is {case.gdim}D, the mesh is not")
        self.mapping = mapping
        self.case = case
        st = SpaceTimeFunctionSpace(
            mapping,
            degree,
            time_degree,
            quadrature_degree=2 * degree if quadrature_degree is None else quadrature_degree,
            time_points=time_points,
            cut_time_points=cut_time_points,
        )
        self.space = st
        X = ufl.variable(st.x)
        T = ufl.variable(st.t)
        w = ufl.as_vector(case.velocity(X, T, UFL))
        div_w = apply_derivatives(ufl.tr(ufl.diff(w, X)))
        alpha = case.alpha
        exact = None if case.solution is None else case.solution(X, T, UFL)
        if case.source is not None:
            f = case.source(X, T, UFL)
        else:
            assert exact is not None
            grad_exact = ufl.diff(exact, X)
            f = (
                ufl.diff(exact, T)
                + ufl.dot(w, grad_exact)
                + div_w * exact
                - alpha * ufl.tr(ufl.diff(grad_exact, X))
            )
        f = apply_derivatives(f)
        w = apply_derivatives(w)

        # the method, as a user writes it
        u, v = st.trial_function(), st.test_function()
        uh_function = st.function("u")
        if case.initial is not None:
            initial = case.initial

            def u0(x):
                return initial(x, NUMPY)
        else:
            solution = case.solution
            assert solution is not None

            def u0(x):
                return solution(x, 0.0, NUMPY)

        # u_h^{n-1,-} at t_{n-1} (u_0 on the first slab), the public transfer
        self.transfer = st.previous(uh_function, u0)
        u_previous = self.transfer.value
        a = (
            (st.dt(u) + ufl.dot(w, st.grad(u)) + div_w * u) * v * st.dQ
            + alpha * ufl.inner(st.grad(u), st.grad(v)) * st.dQ
            + u * v * st.dOmega_start
        )
        L = f * v * st.dQ + u_previous * v * st.dOmega_start
        self.penalty = PatchGhostPenalty(st, gamma, h_power=1.0)
        self.problem = SpaceTimeLinearProblem(
            a,
            L,
            st,
            penalty=self.penalty,
            petsc_options=petsc_options,
            petsc_options_prefix=petsc_options_prefix,
            solver=solver,
            time_point_solver=time_point_solver,
            initial_guess=initial_guess,
            u=uh_function,
        )
        uh = self.problem.u.value
        check_quadrature_degree("error_quadrature_degree", error_quadrature_degree)
        self.error_quadrature_degree: int | None = None
        self._functionals: dict[str, Any] = {
            "mass_end": CompiledSpaceTimeForm(st, uh * st.dOmega_end)
        }
        self._nonnegative: dict[str, SquaredNorm] = {}
        if exact is not None:
            grad_error = st.grad(uh) - apply_derivatives(ufl.diff(exact, X))
            e = apply_derivatives(uh - exact)
            if error_quadrature_degree is None:
                error_quadrature_degree = max(st.quadrature_degree, 2 * degree + 4)
            self.error_quadrature_degree = int(error_quadrature_degree)
        error_functionals = resolve_error_functionals(error_functionals, mapping.mesh.topology.dim)
        self.error_functionals = error_functionals
        """The route of the errors, ``"nonnegative"`` or ``"fitted"`` (``"auto"`` resolved)."""
        self._gradient_fitted: CompiledSpaceTimeForm | None = None
        if exact is not None:
            assert self.error_quadrature_degree is not None
            # |grad(u - u_h)|^2 is of degree 2k_s at leading order: two degrees less
            self._gradient_fitted = CompiledSpaceTimeForm(
                st,
                ufl.inner(grad_error, grad_error) * st.dQ,
                quadrature_degree=max(st.quadrature_degree, self.error_quadrature_degree - 2),
            )
        if exact is not None and error_functionals == "fitted":
            assert self.error_quadrature_degree is not None
            self._functionals["error_end"] = CompiledSpaceTimeForm(
                st, e**2 * st.dOmega_end, quadrature_degree=self.error_quadrature_degree
            )
        self.guarded_slabs = 0
        """Slabs whose fitted :math:`e_{H^1}^2` had a negative cut part and were integrated by
        :class:`~dolfinx_st.integration.norms.SquaredNorm` instead (nonnegative route)."""
        if exact is not None and error_functionals == "nonnegative":
            # e_T: nonnegative on every slab (positive rules inside, the L2 projection on
            # each cut part integrated exactly: integration/norms.py); e_H1: the fitted rule
            # where its cut part is >= 0, else the same projection (guarded)
            assert self.error_quadrature_degree is not None
            self._nonnegative = {
                "error_end": SquaredNorm(st, e, st.dOmega_end(degree=self.error_quadrature_degree)),
                "gradient_error": SquaredNorm(
                    st,
                    grad_error,
                    st.dQ(
                        degree=max(st.quadrature_degree, self.error_quadrature_degree - 2),
                        time_degree=2 * time_degree + 4,
                    ),
                ),
            }
        self._last_end: float | None = None

    @property
    def solution(self):
        """:math:`u_h` on the current slab (a SpaceTimeFunction)."""
        return self.problem.u

    def step(self, slab) -> SlabResult:
        """Update the mapping to ``slab``, assemble, solve and measure (collective)."""
        mapping = self.mapping
        comm = mapping.mesh.comm
        seconds: dict[str, float] = {}
        mismatch = 0.0
        if self._last_end is None and abs(slab.t_start) > 1e-14 * max(1.0, abs(slab.t_end)):
            raise ValueError(
                f"the first slab must start at t = 0 (u_0 is the initial value), got "
                f"[{slab.t_start}, {slab.t_end}]"
            )
        if self._last_end is not None and abs(slab.t_start - self._last_end) > 1e-12 * max(
            1.0, abs(slab.t_end)
        ):
            raise ValueError(
                f"slab [{slab.t_start}, {slab.t_end}] does not start where the last one ended "
                f"(t = {self._last_end}): step through consecutive slabs"
            )
        tic = time.perf_counter()
        mapping.update(self.case.phi, slab)
        seconds["mapping"] = time.perf_counter() - tic
        tic = time.perf_counter()
        self.space.update()  # the transfer takes u_h(t_{n-1}^-) of the last slab here
        seconds["quadrature"] = time.perf_counter() - tic
        mismatch = self.transfer.slab_end_mismatch()
        if comm.allreduce(self.space.active_cells().size, op=MPI.SUM) == 0:
            raise ValueError(
                f"the domain is empty on the slab [{slab.t_start}, {slab.t_end}]: phi > 0 at "
                "every vertex; check the level set and the box"
            )
        self.problem.solve()
        seconds.update(self.problem.seconds)
        # the transfer of u_h^{n-1,-} (u_0 on the first slab) runs inside the assembly
        seconds["transfer"] = self.transfer.seconds
        seconds["assembly"] = seconds.get("assembly", 0.0) - self.transfer.seconds
        self._last_end = float(slab.t_end)
        tic = time.perf_counter()
        values = {key: assemble_scalar(self.space, form) for key, form in self._functionals.items()}
        guarded = False
        if self._gradient_fitted is not None:
            parts = fitted_parts(self._gradient_fitted)
            values["gradient_error"] = parts["inside"] + parts["cut"]
            if self.error_functionals == "nonnegative":
                values["error_end"] = self._nonnegative["error_end"].assemble()
                if parts["cut"] < 0.0:  # the same on every rank (a global sum)
                    values["gradient_error"] = self._nonnegative["gradient_error"].assemble()
                    guarded = True
                    self.guarded_slabs += 1
        seconds["errors"] = time.perf_counter() - tic
        failures = self.transfer.global_failures()
        return SlabResult(
            error_end_squared=values.get("error_end", 0.0),
            gradient_error_squared=values.get("gradient_error", 0.0),
            mass_end=values["mass_end"],
            num_dofs=self.problem.num_active_dofs,
            slab_end_mismatch=mismatch,
            transfer_newton_failures=failures,
            penalty_affine_points=int(self.penalty.affine_points),
            penalty_one_sided_points=int(self.penalty.one_sided_points),
            clamped_nodes=int(self.mapping.num_clamped_nodes),
            seconds=seconds,
            guarded_gradient_error=guarded,
        )
