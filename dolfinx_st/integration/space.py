r"""The space-time space :math:`V_h^n` of a slab, its mapped operators and measures.

The discrete space of a slab :math:`I_n` is

.. math::
    V_h^n = \big(P^{k_s}(\mathcal{T}^n) \otimes P^{k_t}(I_n)\big) \circ (\Theta_h^n)^{-1},
    \qquad \hat v(\hat x, \tau) = \sum_{m=0}^{k_t} \hat v_m(\hat x)\,\psi_m(\tau),

with :math:`\psi_m` the Lagrange basis of the Gauss–Lobatto nodes of the slab. Its
coefficients :math:`(\hat v_0, \dots, \hat v_{k_t})` are one blocked dolfinx Function of
block size :math:`k_t + 1`; the space-time matrix is a PETSc matrix of that block size.

A form is written once in UFL at a generic time point :math:`t = t_{n-1} + \tau\Delta t`
of the slab, with the mapped operators of the paper's parametric approach:

- :meth:`SpaceTimeFunctionSpace.grad`: :math:`\nabla v = (\nabla\Theta_h)^{-T}\hat\nabla\hat v`;
- :meth:`SpaceTimeFunctionSpace.dt`:
  :math:`D_t v = \partial_t\hat v - \partial_t\Theta_h\cdot\nabla v`;
- :attr:`SpaceTimeFunctionSpace.x`: the physical point :math:`\Theta_h(\hat x, t) = \hat x + D(t)`;
- :attr:`SpaceTimeFunctionSpace.t`: the time; :meth:`~SpaceTimeFunctionSpace.coefficient`
  turns a callable ``f(x, t)`` into values at the physical quadrature points.

and the measures :attr:`~SpaceTimeFunctionSpace.dQ` (:math:`Q_h^n`),
:attr:`~SpaceTimeFunctionSpace.dOmega_start` / :attr:`~SpaceTimeFunctionSpace.dOmega_end`
(:math:`\Omega_h^n(t_{n-1})`, :math:`\Omega_h^n(t_n)`) and
:attr:`~SpaceTimeFunctionSpace.dGamma` (:math:`\int_{I_n}\int_{\Gamma_h(t)} \cdot\,ds\,dt`,
with the normal :attr:`~SpaceTimeFunctionSpace.n`).

How it is integrated (route chosen, measured in ``benchmarks/forms.py``): each measure is
split into cells entirely inside :math:`\Omega^{lin}` (plain Gauss rule of the spatial
degree, Gauss–Legendre in time) and cut cells. On cut cells the weights on a fixed rule —
basix's rule of twice the degree in space times Gauss–Legendre in time — are *fitted* to
the moments of the cut part of :math:`T \times I_n` (computed by the subdivision rules of
:mod:`dolfinx_st.integration.rules`, Gauss per time piece), so that they integrate every
polynomial of the spatial degree in :math:`\hat x` and of degree ``n_t - 1`` in
:math:`\tau` exactly. The weights live in a ``quadrature_element`` Function. The form is
compiled by ffcx once, and assembled by dolfinx once per time point with the deformation
:math:`D(t_j) = \sum_i \ell_i(\tau_j) D_i`, the time basis values and the weights as
Constants and coefficients: the integral

.. math::
    \int_{I_n}\int_{\Omega_h(t)} g\,dy\,dt
    = \sum_j \int_{\Omega} W_j\, g\big(\hat x + D(t_j), t_j\big)\,
      |\det(I + \hat\nabla D(t_j))|\,d\hat x.

The rule is exact for the mapped integrand where it is a polynomial of the degrees asked
for (e.g. mass matrices of undeformed cells); the fitted weights can be negative (their
signs and sizes: :meth:`SpaceTimeFunctionSpace.weight_statistics`).

Per slab and measure part the time table, the fitted weights and the samples of the
callables (one call at all the part's time points) are computed once and shared by every
form of the slab; a part of undeformed cells whose integrand has no time-dependent
Constant or coefficient is assembled once, with the time weights summed into its factors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem

from dolfinx_st._typing import SpaceTimeCallable
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.space import BackgroundSpace
from dolfinx_st.integration._deprecated import DeprecatedSlabMethods
from dolfinx_st.integration.forms import MEASURES, Part, SpaceTimeMeasure, as_measure
from dolfinx_st.integration.measures import evaluate_at_points
from dolfinx_st.integration.slab_quadrature import (
    MeasureRule,
    QuadratureCoefficient,
    QuadratureSettings,
    RuleSet,
    SlabQuadrature,
    TimePointConstants,
)
from dolfinx_st.integration.time_factorisation import (
    TimeBasisConstants,
    TimeFactorisation,
    time_basis,
)

if TYPE_CHECKING:
    from dolfinx_st.integration.transfer import SlabTransfer

__all__ = ["SpaceTimeFunction", "SpaceTimeFunctionSpace"]


class SpaceTimeFunction:
    r"""A function of :math:`V_h^n`: blocked coefficients :math:`(\hat u_0, \dots, \hat u_{k_t})`.

    Attributes:
        coefficients: The blocked dolfinx Function (block size :math:`k_t + 1`).
        value: UFL expression of :math:`u` at the current time point of the forms.
    """

    def __init__(self, space: SpaceTimeFunctionSpace, name: str = "u"):
        """Zero function of ``space``."""
        self.space = space
        self.coefficients = fem.Function(space.V, name=f"{name}_coefficients")
        self.value = ufl.dot(space.time_basis_values, self.coefficients)
        self.name = name

    def values_at(self, tau: float) -> npt.NDArray[np.float64]:
        r"""Dof values of :math:`\hat u(\cdot, \tau)` (local, ghosts included), shape ``(n,)``."""
        psi, _ = time_basis(self.space.time_degree, np.array([tau]))
        return self.coefficients.x.array.reshape(-1, self.space.num_time_dofs) @ psi[:, 0]

    def eval(self, x: npt.ArrayLike, t: float) -> npt.NDArray[np.float64]:
        r""":math:`u_h(y, t)` at physical points ``x`` (shape ``(3, n)``) of this rank (collective).

        Through the inverse of :math:`\Theta_h(\cdot, t)`, found on every rank's cells;
        NaN where no cell holds the point. See
        :func:`~dolfinx_st.integration.evaluation.evaluate_space_time_function`.
        """
        from dolfinx_st.integration.evaluation import evaluate_space_time_function

        return evaluate_space_time_function(self, x, t)

    def at(self, t: float) -> fem.Function:
        r""":math:`\hat u(\cdot, t)` as a scalar P^{k_s} Function on the background mesh.

        Composed with :math:`\Theta_h(\cdot, t)^{-1}` it is :math:`u_h(\cdot, t)`: use it on
        ``mapping.deformed_mesh(t)`` (which shares the dofmap) to evaluate physically.
        """
        slab = self.space.mapping.current_slab()
        f = fem.Function(self.space.scalar_space, name=self.name)
        f.x.array[:] = self.values_at(float(slab.to_reference(t)))
        return f


def _constant_pair(mesh: Any, size: int) -> TimeBasisConstants:
    return TimeBasisConstants(
        fem.Constant(mesh, np.zeros(size)), fem.Constant(mesh, np.zeros(size))
    )


@dataclass(frozen=True)
class MappedSymbols:
    r"""The UFL symbols of :math:`\Theta_h` at the current time point of a slab.

    Attributes:
        deformation: :math:`D(t) = \Theta_h(\cdot, t) - \mathrm{id}` (vector).
        deformation_velocity: :math:`\partial_t\Theta_h` (vector).
        deformation_gradient: :math:`\nabla\Theta_h = I + \hat\nabla D` (matrix).
        inverse_gradient: :math:`(\nabla\Theta_h)^{-1}`.
        jacobian: :math:`|\det\nabla\Theta_h|`.
        x: The physical point :math:`\Theta_h(\hat x, t)` (vector).
        n: Unit normal of :math:`\Gamma_h(t)` towards :math:`\phi > 0`, i.e. the outward
            normal of :math:`\Omega_h(t) = \{\phi < 0\}`:
            :math:`(\nabla\Theta_h)^{-T}\nabla\phi^{lin}`, normalised (shape ``(gdim,)``).
        nanson: :math:`|(\nabla\Theta_h)^{-T}\nabla\phi^{lin}| / |\nabla\phi^{lin}|`, the
            area factor of :math:`\Gamma_h` against :math:`\Gamma^{lin}`.
    """

    deformation: Any
    deformation_velocity: Any
    deformation_gradient: Any
    inverse_gradient: Any
    jacobian: Any
    x: Any
    n: Any
    nanson: Any

    @classmethod
    def make(
        cls, mesh: Any, geometry: TimeBasisConstants, deformations: list, phi_lin: list
    ) -> MappedSymbols:
        r"""From the basis :math:`\ell_i` (Constants) and the :math:`D_i`, :math:`\phi^{lin}_i`."""
        D = sum(c * d for c, d in zip(geometry.value, deformations, strict=True))
        D_t = sum(c * d for c, d in zip(geometry.derivative, deformations, strict=True))
        gradient = ufl.Identity(mesh.geometry.dim) + ufl.grad(D)
        inverse = ufl.inv(gradient)
        phi = sum(c * f for c, f in zip(geometry.value, phi_lin, strict=True))
        grad_lin = ufl.grad(phi)
        mapped = ufl.dot(ufl.transpose(inverse), grad_lin)
        return cls(
            deformation=D,
            deformation_velocity=D_t,
            deformation_gradient=gradient,
            inverse_gradient=inverse,
            jacobian=abs(ufl.det(gradient)),
            x=ufl.SpatialCoordinate(mesh) + D,
            n=mapped / ufl.sqrt(ufl.dot(mapped, mapped)),
            nanson=ufl.sqrt(ufl.dot(mapped, mapped)) / ufl.sqrt(ufl.dot(grad_lin, grad_lin)),
        )


def _setting(name: str) -> property:
    """A read-only view of one of the space's :class:`QuadratureSettings`."""
    return property(lambda self: getattr(self.settings, name), doc=f"``settings.{name}``.")


class SpaceTimeFunctionSpace(DeprecatedSlabMethods):
    r"""The space-time space :math:`V_h^n` of a mapping, its mapped operators and measures.

    Args:
        mapping: The space-time mapping :math:`\Theta_h`; call :meth:`update` after each
            ``mapping.update(levelset, slab)``.
        degree: Spatial order :math:`k_s \ge 1`.
        time_degree: Temporal order :math:`k_t \ge 0`.
        quadrature_degree: Spatial degree of exactness of the rules (default
            :math:`2k_s + 2`, the degree of :math:`u v \det\nabla\Theta_h` for
            :math:`q_s \le 2` in 2D plus one).
        time_points: Gauss–Legendre points in time on deformed cells inside for the whole
            slab (default :math:`k_t + q_t + 2`).
        fixed_time_points: Gauss–Legendre points in time on inside cells where
            :math:`\Theta_h = \mathrm{id}` for the whole slab (default :math:`k_t + 2`:
            exact for degree :math:`2k_t + 3` in :math:`\tau`).
        cut_time_points: Points in time of the fitted rule on cut cells; it is exact for
            degree ``cut_time_points - 1`` in :math:`\tau` (default :math:`2k_t + 1`).
        moment_time_points: Gauss points per time piece for the moments of the cut parts
            (default ``cut_time_points + q_t``).
        interface_time_points: Points in time of the fitted rule of :attr:`dGamma` (default
            ``cut_time_points + 2`` = :math:`2k_t + 3`, chosen by measurement: the moving
            normal and the Nanson factor are not polynomial in :math:`\tau`; with it a Nitsche
            problem whose solution lies in :math:`V_h^n` is reproduced to 7e-11 (k = 1) and
            1e-14 (k = 2) at level 2 of ``tests/integration/test_nitsche.py``, against 2e-8
            and 9e-12 with :math:`2k_t + 1`).
        interface_moment_time_points: Gauss points per time piece for the moments of the
            interface (default ``interface_time_points + q_t``).

    The per-slab quadrature is :attr:`quadrature`
    (:class:`~dolfinx_st.integration.slab_quadrature.SlabQuadrature`), the split of forms
    into spatial forms :attr:`factorisation`
    (:class:`~dolfinx_st.integration.time_factorisation.TimeFactorisation`).
    """

    def __init__(
        self,
        mapping: SpaceTimeMapping,
        degree: int,
        time_degree: int,
        *,
        quadrature_degree: int | None = None,
        time_points: int | None = None,
        fixed_time_points: int | None = None,
        cut_time_points: int | None = None,
        moment_time_points: int | None = None,
        interface_time_points: int | None = None,
        interface_moment_time_points: int | None = None,
    ):
        """Create the blocked space, the symbolic operators and the weight Functions."""
        if int(degree) != degree or degree < 1:
            raise ValueError(f"spatial degree k_s must be an integer >= 1, got {degree}")
        if int(time_degree) != time_degree or time_degree < 0:
            raise ValueError(f"time degree k_t must be an integer >= 0, got {time_degree}")
        self.mapping = mapping
        mesh = mapping.mesh
        self.mesh = mesh
        self.degree = int(degree)
        self.time_degree = int(time_degree)
        self.num_time_dofs = self.time_degree + 1
        qt = mapping.time_degree
        self.settings = QuadratureSettings.with_defaults(
            self.degree,
            self.time_degree,
            qt,
            quadrature_degree=quadrature_degree,
            time_points=time_points,
            fixed_time_points=fixed_time_points,
            cut_time_points=cut_time_points,
            moment_time_points=moment_time_points,
            interface_time_points=interface_time_points,
            interface_moment_time_points=interface_moment_time_points,
        )
        """The rules' degrees and time points (:class:`QuadratureSettings`)."""
        self.quadrature_degree = self.settings.quadrature_degree
        self.space = (
            mapping.space if self.degree == mapping.degree else BackgroundSpace(mesh, self.degree)
        )
        self.scalar_space = self.space.scalar_space
        self.V = fem.functionspace(mesh, ("Lagrange", self.degree, (self.num_time_dofs,)))
        self.gdim = mesh.geometry.dim
        self._rule_sets: dict[int | None, RuleSet] = {
            None: RuleSet.make(mesh, self.quadrature_degree, "fitted_weight")
        }

        nt = self.num_time_dofs
        self.constants = TimePointConstants(
            t=fem.Constant(mesh, 0.0),
            time_weight=fem.Constant(mesh, 0.0),
            function_basis=_constant_pair(mesh, nt),
            # the trial and test functions carry their own copies, so that a bilinear form
            # can be split into scalar spatial forms per pair (value / derivative) of factors
            trial=_constant_pair(mesh, nt),
            test=_constant_pair(mesh, nt),
            geometry=_constant_pair(mesh, qt + 1),
        )
        """The Constants set per time point (:class:`TimePointConstants`)."""
        self.t = self.constants.t
        """The time :math:`t` of the current time point (a dolfinx Constant)."""
        self.time_basis_values = self.constants.function_basis.value
        r""":math:`\psi_m(\tau)` at the current time point (Constant, ``(k_t + 1,)``)."""
        self.time_basis_derivatives = self.constants.function_basis.derivative
        r""":math:`\partial_t\psi_m(\tau)` at the current time point (Constant)."""
        self.trial_basis = self.constants.trial
        self.test_basis = self.constants.test
        self.factorisation = TimeFactorisation(
            mesh, self.degree, nt, self.trial_basis, self.test_basis, self.scalar_space
        )
        self.deformations = [
            fem.Function(mapping.space.vector_space, name=f"D_{i}") for i in range(qt + 1)
        ]
        r"""The nodal :math:`D_i` of :math:`\Theta_h` on the current slab (Functions)."""
        p1 = mapping.space.linear_space
        self._phi_lin = [fem.Function(p1, name=f"phi_lin_{i}") for i in range(qt + 1)]
        symbols = MappedSymbols.make(
            mesh, self.constants.geometry, self.deformations, self._phi_lin
        )
        self.symbols = symbols
        """The UFL symbols of :math:`\\Theta_h` (:class:`MappedSymbols`)."""
        self.deformation, self.deformation_velocity = (
            symbols.deformation,
            symbols.deformation_velocity,
        )
        self.deformation_gradient, self.jacobian = symbols.deformation_gradient, symbols.jacobian
        self.x, self.n, self.nanson = symbols.x, symbols.n, symbols.nanson
        r"""``st.n``: the unit normal of :math:`\Gamma_h(t)` towards :math:`\phi > 0` (outward of
        :math:`\Omega_h(t)`); :math:`\partial_n u` = ``ufl.dot(st.grad(u), st.n)``."""
        self._inverse_gradient = symbols.inverse_gradient

        self.dQ = SpaceTimeMeasure("Q")
        self.dOmega_start = SpaceTimeMeasure("start")
        self.dOmega_end = SpaceTimeMeasure("end")
        self.dGamma = SpaceTimeMeasure("interface")
        self.coefficients: list[QuadratureCoefficient] = []
        """The quadrature coefficients of the space (:meth:`coefficient` and the like)."""
        self._measures = [SpaceTimeMeasure(base) for base in MEASURES]
        self._transfers: list[SlabTransfer] = []
        self._quadrature: SlabQuadrature | None = None
        self.h = ufl.CellDiameter(mesh)
        r"""Cell size :math:`h_T` (UFL ``CellDiameter`` of the background cell, the longest
        edge; :math:`\Theta_h` changes it by :math:`O(h^{q_s+1})`), e.g. for a Nitsche
        penalty :math:`\lambda k_s^2/h`."""

    time_points = _setting("time_points")
    fixed_time_points = _setting("fixed_time_points")
    cut_time_points = _setting("cut_time_points")
    moment_time_points = _setting("moment_time_points")
    interface_time_points = _setting("interface_time_points")
    interface_moment_time_points = _setting("interface_moment_time_points")

    # -- arguments and operators --------------------------------------------------------
    def trial_function(self) -> ufl.core.expr.Expr:
        r"""Trial function :math:`u = \sum_m \psi_m(\tau)\hat u_m` at the current time point."""
        return ufl.dot(self.trial_basis.value, ufl.TrialFunction(self.V))

    def test_function(self) -> ufl.core.expr.Expr:
        r"""Test function :math:`v = \sum_m \psi_m(\tau)\hat v_m` at the current time point."""
        return ufl.dot(self.test_basis.value, ufl.TestFunction(self.V))

    def function(self, name: str = "u") -> SpaceTimeFunction:
        """A (zero) function of the space; its ``.value`` goes into forms."""
        return SpaceTimeFunction(self, name)

    def grad(self, e: Any) -> ufl.core.expr.Expr:
        r"""Physical gradient :math:`(\nabla\Theta_h)^{-T}\hat\nabla e`.

        Shape ``(gdim,)`` for a scalar ``e``, ``(..., gdim)`` otherwise.
        """
        e = ufl.as_ufl(e)
        g = ufl.grad(e)
        if e.ufl_shape == ():
            return ufl.dot(ufl.transpose(self._inverse_gradient), g)
        return ufl.dot(g, self._inverse_gradient)

    def div(self, w: Any) -> ufl.core.expr.Expr:
        r"""Physical divergence :math:`\operatorname{tr}(\hat\nabla w\,(\nabla\Theta_h)^{-1})`."""
        return ufl.tr(self.grad(w))

    def dt(self, e: Any) -> ufl.core.expr.Expr:
        r"""Time derivative :math:`D_t v = \partial_t\hat v - \partial_t\Theta_h\cdot\nabla v`.

        ``e`` is a trial or test function or a :class:`SpaceTimeFunction`'s ``value``
        (anything linear in the time basis).
        """
        e = ufl.as_ufl(e)
        d_hat = ufl.replace(
            e,
            {
                basis.value: basis.derivative
                for basis in (self.constants.function_basis, self.trial_basis, self.test_basis)
            },
        )
        return d_hat - ufl.dot(self.deformation_velocity, self.grad(e))

    def coefficient(self, f: SpaceTimeCallable) -> fem.Function:
        """A callable ``f(x, t)`` (``x`` of shape ``(3, n)``) at the physical quadrature points.

        The returned Function stands for ``f(Θ_h(x̂, t), t)`` in forms of this space. ``f``
        is sampled once per slab and measure part, at all its time points in one call (``t``
        an array of shape ``(n,)``, or a float per time if ``f`` does not take arrays), and
        the values are shared by every form of the slab: ``f`` must be a function of
        ``(x, t)`` alone, and :meth:`update` starts a new slab.
        """

        def sample_all(cells, reference_points, physical_points, times):
            t = np.broadcast_to(times[:, None, None], physical_points.shape[:3])
            return evaluate_at_points(f, physical_points, t)

        coefficient = QuadratureCoefficient(None, self.rule_set, sample_all=sample_all, cache_key=f)
        self.coefficients.append(coefficient)
        return coefficient.placeholder

    def quadrature_coefficient(self, evaluate: Any, *, cache_key: Any = None) -> fem.Function:
        r"""A coefficient given by its values at the quadrature points of each time point.

        ``evaluate(cells, reference_points, physical_points, t)`` gets the owned cells
        ``(n,)``, the reference points of the rule ``(q, tdim)``, their images
        :math:`\Theta_h(\hat x_q, t)` ``(n, q, gdim)`` and the time, and returns the values
        ``(n, q)``. Used for values that are not a function of the physical point alone,
        e.g. the previous slab's solution through the previous mapping (see
        :meth:`previous`). ``cache_key`` (hashable): the values depend on the slab alone and
        are computed once per slab and part, shared by every form (None: at every assembly).
        """
        coefficient = QuadratureCoefficient(evaluate, self.rule_set, cache_key=cache_key)
        self.coefficients.append(coefficient)
        return coefficient.placeholder

    def previous(
        self, u: SpaceTimeFunction, initial: Any, *, on_failure: str = "warn"
    ) -> SlabTransfer:
        r"""The upwind value :math:`u_h^{n-1,-}` on :math:`\Omega_h^n(t_{n-1})` (``u_0`` first).

        Returns a :class:`~dolfinx_st.integration.transfer.SlabTransfer`; its ``.value`` is a
        coefficient for integrands on :attr:`dOmega_start`, e.g. the DG coupling
        ``u * v * st.dOmega_start`` in ``a`` and ``prev.value * v * st.dOmega_start`` in
        ``L``. On the first slab it is ``initial`` (a callable ``u0(x)``, ``x`` of shape
        ``(3, n)``, or a scalar dolfinx Function on the background mesh); on each later
        slab, :math:`\hat u(\cdot, 1)` of ``u`` as it stood when :meth:`update` moved on,
        evaluated through the inverse of the previous mapping at :math:`t_{n-1}` (exact at
        the quadrature points; no Newton where the two mappings agree on a cell, i.e.
        everywhere with smooth blending). Failures of the inverse map are counted in
        ``failures`` and warned about (``on_failure="raise"``: a ValueError on every rank).
        """
        from dolfinx_st.integration.transfer import SlabTransfer

        transfer = SlabTransfer(self, u, initial, on_failure=on_failure)  # type: ignore[arg-type]
        self._transfers.append(transfer)
        return transfer

    # -- slab data ----------------------------------------------------------------------
    def update(self) -> SpaceTimeFunctionSpace:
        """Take the mapping's current slab: deformations, cells of each measure, fitted weights."""
        mapping = self.mapping
        slab = mapping.current_slab()
        ended = self._quadrature is not None and self._quadrature.slab is not slab
        if self._transfers and ended:
            # the slab just ended: its u_h(., 1) and D(., 1) for st.previous
            previous = self._deformation_values()
            for transfer in self._transfers:
                transfer.end_slab(self._quadrature.slab, previous)  # type: ignore[union-attr]
        for d, source in zip(self.deformations, mapping.deformation, strict=True):
            d.x.array[:] = source.x.array
        if self._transfers:
            started = self._deformation_values()
            for transfer in self._transfers:
                transfer.start_slab(started)
        for i, f in enumerate(self._phi_lin):
            f.x.array[:] = mapping.levelset.linear_function(i).x.array
        self._quadrature = SlabQuadrature(self, slab, self._measures)
        return self

    def _deformation_values(self) -> npt.NDArray[np.float64]:
        """The dof values of the :math:`D_i`, ``(q_t + 1, num_dofs, gdim)``."""
        arrays = [d.x.array.reshape(-1, self.gdim) for d in self.deformations]
        return np.asarray(np.stack(arrays), dtype=np.float64)

    @property
    def quadrature(self) -> SlabQuadrature:
        """The quadrature of the current slab (RuntimeError before :meth:`update`)."""
        if self._quadrature is None:
            raise RuntimeError(
                "call SpaceTimeFunctionSpace.update() after mapping.update(levelset, slab)"
            )
        if self._quadrature.slab is not self.mapping.current_slab():
            raise RuntimeError(
                "the mapping moved to another slab: call SpaceTimeFunctionSpace.update() again"
            )
        return self._quadrature

    def rule_of(self, measure: SpaceTimeMeasure) -> MeasureRule:
        """Spatial degree and time points of a measure (its own rule or the space's)."""
        return self.settings.rule_of(measure, self.mapping.time_degree)

    def own_degree(self, measure: SpaceTimeMeasure) -> int | None:
        """The measure's own spatial degree, None where it is the space's."""
        return None if measure.degree == self.quadrature_degree else measure.degree

    def rule_set(self, degree: int | None) -> RuleSet:
        """The plain rules of a spatial degree (None: the space's), made on first use."""
        if degree == self.quadrature_degree:
            degree = None
        if degree is not None and degree not in self._rule_sets:
            self._rule_sets[degree] = RuleSet.make(self.mesh, degree, f"fitted_weight_{degree}")
        return self._rule_sets[degree]

    def register(self, measure: SpaceTimeMeasure) -> None:
        """Set up a measure with its own rule on every slab (done by the forms that use it)."""
        if measure not in self._measures:
            self._measures.append(measure)
            if self._quadrature is not None:
                self._quadrature.add(measure)

    def cells_of(self, measure: SpaceTimeMeasure | str, part: Part) -> npt.NDArray[np.int32]:
        """Owned cells of a measure part of the current slab."""
        return self.quadrature[as_measure(measure), Part(part)].cells

    def active_cells(self) -> npt.NDArray[np.int32]:
        """Owned cells that carry unknowns in this slab (cut or inside at some time)."""
        return self.quadrature.active_cells()

    def weight_statistics(self) -> dict[str, float]:
        r"""Number of fitted weight factors, how many are negative, the extremes (all ranks).

        A factor multiplies the plain rule's weight :math:`\hat w_q |\det J_T|`; factors of
        cells inside for the whole slab are 1, outside 0.
        """
        return self.quadrature.weight_statistics()
