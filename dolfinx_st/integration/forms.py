r"""Space-time variational forms in UFL on the mapped domain :math:`Q_h^n`, compiled by dolfinx.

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

import functools
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from mpi4py import MPI

import basix
import basix.ufl
import dolfinx
import dolfinx.jit
import ffcx
import ffcx.codegeneration.jit
import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem

from dolfinx_st._typing import SpaceTimeCallable
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import TimeSlab, gauss_legendre
from dolfinx_st.geometry.space import BackgroundSpace, derivative_multi_indices
from dolfinx_st.integration.measures import evaluate_at_points
from dolfinx_st.integration.rules import (
    CellRule,
    cut_cell_moments,
    interface_rule,
    spatial_rule_at,
)

if TYPE_CHECKING:
    from dolfinx_st.integration.transfer import SlabTransfer

__all__ = [
    "SpaceTimeForm",
    "SpaceTimeFunction",
    "SpaceTimeFunctionSpace",
    "SpaceTimeMeasure",
    "assemble_scalar",
]

MEASURES = ("Q", "start", "end", "interface")
_INSIDE, _CUT, _FIXED = 1, 2, 3  # deformed inside cells, cut cells, undeformed inside cells


@functools.cache
def _unit_slab(degree: int) -> TimeSlab:
    return TimeSlab(0.0, 1.0, degree)


def _time_basis(degree: int, tau: npt.ArrayLike) -> tuple[npt.NDArray, npt.NDArray]:
    r"""Lagrange basis :math:`\psi_m(\tau)` of P^{k_t} (Gauss–Lobatto nodes) and :math:`\psi_m'`.

    Returns:
        Values and reference derivatives, each of shape ``(k_t + 1, len(tau))``.
    """
    tau = np.atleast_1d(np.asarray(tau, dtype=np.float64))
    if degree == 0:
        return np.ones((1, tau.size)), np.zeros((1, tau.size))
    slab = _unit_slab(degree)
    return slab.basis(tau), slab.basis_derivative(tau)


def _weighted_moments(
    points: npt.NDArray[np.float64], weights: npt.NDArray[np.float64], alphas: npt.NDArray[np.int64]
) -> npt.NDArray[np.float64]:
    r"""Per block :math:`\sum_p w_p \hat x_p^\alpha`: points ``(K, p, tdim)``, weights ``(K, p)``.

    Formed from the powers of each coordinate as one contraction per dimension (no
    gather of all monomials at all points). Returns shape ``(K, len(alphas))``.
    """
    degree = int(alphas.max(initial=0))
    tdim = points.shape[-1]
    powers = np.ones((*points.shape, degree + 1))
    for p in range(1, degree + 1):
        powers[..., p] = powers[..., p - 1] * points
    px = powers[..., 0, :] * weights[..., None]  # (K, p, deg + 1)
    if tdim == 2:
        table = np.matmul(px.transpose(0, 2, 1), powers[..., 1, :])  # (K, i, j)
        return table[:, alphas[:, 0], alphas[:, 1]]
    n1 = degree + 1
    yz = (powers[..., 1, :, None] * powers[..., 2, None, :]).reshape(*points.shape[:2], n1 * n1)
    table = np.matmul(px.transpose(0, 2, 1), yz).reshape(-1, n1, n1, n1)
    return table[:, alphas[:, 0], alphas[:, 1], alphas[:, 2]]


def _monomials(points: npt.NDArray[np.float64], alphas: npt.NDArray[np.int64]) -> npt.NDArray:
    r"""Monomials :math:`\hat x^\alpha` at points ``(..., tdim)``, shape ``(..., len(alphas))``."""
    degree = int(alphas.max(initial=0))
    powers = np.ones((*points.shape, degree + 1))
    for p in range(1, degree + 1):
        powers[..., p] = powers[..., p - 1] * points
    out = powers[..., 0, alphas[:, 0]]
    for d in range(1, points.shape[-1]):
        out = out * powers[..., d, alphas[:, d]]
    return out


def _kind_of(base: str, degree: int | None, time_degree: int | None) -> str:
    """The key of a measure with its own rule: ``base`` or ``"base|q|t"``."""
    if degree is None and time_degree is None:
        return base
    return f"{base}|{'' if degree is None else degree}|{'' if time_degree is None else time_degree}"


def _parse_kind(kind: str) -> tuple[str, int | None, int | None]:
    """``(base, degree, time_degree)`` of a measure key made by :func:`_kind_of`."""
    base, _, rest = kind.partition("|")
    if not rest:
        return base, None, None
    q, _, t = rest.partition("|")
    return base, (int(q) if q else None), (int(t) if t else None)


@dataclass(frozen=True)
class SpaceTimeMeasure:
    """One of the measures of a slab; ``integrand * measure`` is a :class:`SpaceTimeForm`.

    Calling it sets its own rule, in UFL's way: ``st.dQ(degree=6, time_degree=5)`` or
    ``st.dGamma(metadata={"quadrature_degree": 6, "time_degree": 9})``, also on the cut part
    (see :meth:`__call__`).
    """

    kind: str

    def __rmul__(self, integrand: Any) -> SpaceTimeForm:
        """``integrand * dQ``."""
        return SpaceTimeForm({self.kind: ufl.as_ufl(integrand)})

    def __call__(
        self,
        degree: int | None = None,
        time_degree: int | None = None,
        *,
        metadata: dict[str, Any] | None = None,
    ) -> SpaceTimeMeasure:
        r"""The same measure with its own rule, on every part (inside and cut).

        Args:
            degree: Spatial degree of exactness in :math:`\hat x`: the plain Gauss rule of
                this degree on inside cells; on cut cells the weights fitted to the moments
                :math:`|\alpha| \le` ``degree`` on basix's rule of twice the degree.
            time_degree: Degree of exactness in :math:`\tau` (``Q`` and ``interface``
                only): ``time_degree + 1`` fitted time points on cut cells,
                ``time_degree // 2 + 1`` Gauss–Legendre points on inside cells.
            metadata: UFL's way: ``{"quadrature_degree": q, "time_degree": t}``.

        A callable coefficient (``st.coefficient``) is sampled on the measure's rule.
        """
        metadata = dict(metadata or {})
        unknown = set(metadata) - {"quadrature_degree", "time_degree"}
        if unknown:
            raise ValueError(
                f"unknown metadata {sorted(unknown)}: use 'quadrature_degree' and 'time_degree'"
            )
        for name, value, key in (
            ("degree", degree, "quadrature_degree"),
            ("time_degree", time_degree, "time_degree"),
        ):
            if value is not None and key in metadata and metadata[key] != value:
                raise ValueError(f"{name}={value} and metadata[{key!r}]={metadata[key]} differ")
        degree = metadata.get("quadrature_degree", degree)
        time_degree = metadata.get("time_degree", time_degree)
        base, old_degree, old_time = _parse_kind(self.kind)
        degree = old_degree if degree is None else degree
        time_degree = old_time if time_degree is None else time_degree
        if degree is not None and (int(degree) != degree or degree < 1):
            raise ValueError(f"the measure's degree must be an integer >= 1, got {degree}")
        if time_degree is not None:
            if base in ("start", "end"):
                raise ValueError(
                    f"dOmega_{base} is a spatial measure at one time: it takes no time_degree"
                )
            if int(time_degree) != time_degree or time_degree < 0:
                raise ValueError(f"time_degree must be an integer >= 0, got {time_degree}")
        return SpaceTimeMeasure(
            _kind_of(
                base,
                None if degree is None else int(degree),
                None if time_degree is None else int(time_degree),
            )
        )


class SpaceTimeForm:
    r"""A sum of integrals over the measures of a slab (``Q``, ``start``, ``end``, ``interface``).

    Built as ``integrand * st.dQ + ...``; the integrands are UFL expressions at a generic
    time point of the slab. Supports ``+``, ``-`` and multiplication by numbers.
    """

    def __init__(self, integrands: dict[str, Any]):
        """Wrap ``{measure: integrand}``; integrands that UFL simplified to zero are dropped."""
        unknown = {k for k in integrands if _parse_kind(k)[0] not in MEASURES}
        if unknown:
            raise ValueError(f"unknown space-time measure(s) {sorted(unknown)}; use {MEASURES}")
        self.integrands = {
            kind: e for kind, e in integrands.items() if not isinstance(e, ufl.constantvalue.Zero)
        }

    def __add__(self, other: Any) -> SpaceTimeForm:
        """Sum of two forms (or ``form + 0``)."""
        if isinstance(other, (int, float)) and other == 0:
            return self
        if not isinstance(other, SpaceTimeForm):
            return NotImplemented
        merged = dict(self.integrands)
        for kind, e in other.integrands.items():
            merged[kind] = merged[kind] + e if kind in merged else e
        return SpaceTimeForm(merged)

    __radd__ = __add__

    def __neg__(self) -> SpaceTimeForm:
        """``-form``."""
        return SpaceTimeForm({k: -e for k, e in self.integrands.items()})

    def __sub__(self, other: SpaceTimeForm) -> SpaceTimeForm:
        """Difference of two forms."""
        return self + (-other)

    def __mul__(self, c: float) -> SpaceTimeForm:
        """Form times a number."""
        return SpaceTimeForm({k: c * e for k, e in self.integrands.items()})

    __rmul__ = __mul__

    @property
    def rank(self) -> int:
        """0 (functional), 1 (linear) or 2 (bilinear); 0 for the zero form (no integrand)."""
        from ufl.algorithms.apply_algebra_lowering import apply_algebra_lowering
        from ufl.algorithms.apply_derivatives import apply_derivatives
        from ufl.algorithms.check_arities import ArityMismatch, check_integrand_arity
        from ufl.algorithms.remove_complex_nodes import remove_complex_nodes

        ranks = set()
        for kind, e in self.integrands.items():
            arguments = ufl.algorithms.extract_arguments(e)
            try:
                lowered = apply_algebra_lowering(e)
                if _has_derivatives_beyond_grad(lowered):
                    # the arity checker takes grad as a linear operator; other derivatives
                    # (diff, derivative) must be applied first (the costly pass)
                    lowered = apply_derivatives(lowered)
                lowered = remove_complex_nodes(lowered)
                check_integrand_arity(lowered, arguments, False)
            except ArityMismatch as exc:
                raise ValueError(
                    f"the {kind!r} integrand mixes arities (e.g. a bilinear and a linear "
                    f"term): {exc}"
                ) from None
            ranks.add(len(arguments))
        if not ranks:  # the zero form (every integrand simplified to 0): a zero functional
            return 0
        if len(ranks) != 1:
            raise ValueError(f"integrands of one form have different arities {sorted(ranks)}")
        return ranks.pop()


def _has_derivatives_beyond_grad(e: ufl.core.expr.Expr) -> bool:
    """Whether ``e`` has a derivative node other than ``grad`` (``diff``, ``derivative``)."""
    from ufl.classes import Derivative, Grad, ReferenceGrad
    from ufl.corealg.traversal import unique_pre_traversal

    return any(
        isinstance(o, Derivative) and not isinstance(o, (Grad, ReferenceGrad))
        for o in unique_pre_traversal(e)
    )


class _QuadratureCoefficient:
    """Values at the quadrature points of each part, from ``evaluate(cells, X, y, t)``.

    ``sample_all(cells, X, y, t)`` (optional, replaces ``evaluate``) takes the points of
    all time points of a part at once, ``y`` of shape ``(n_t, n, q, gdim)`` and ``t`` of
    shape ``(n_t,)``.
    ``cached``: the values are a function of the points and times alone, so they are
    kept per slab and part and shared by every form that uses them.
    """

    def __init__(
        self,
        evaluate: Any,
        spaces: dict[int, fem.FunctionSpace],
        sample_all: Any = None,
        cache_key: Any = None,
    ):
        self.evaluate = evaluate
        self.sample_all = sample_all
        self.cache_key = cache_key
        self.functions = {part: fem.Function(V) for part, V in spaces.items()}
        # the same on the rules of other spatial degrees (measures with their own rule)
        self.by_degree: dict[int, dict[int, fem.Function]] = {}

    def function(self, degree: int | None, part: int, spaces: Any) -> fem.Function:
        """The Function of a part on the rule of ``degree`` (None: the space's own)."""
        key = _CUT if part == _CUT else _INSIDE
        if degree is None:
            return self.functions[key]
        if degree not in self.by_degree:
            self.by_degree[degree] = {p: fem.Function(V) for p, V in spaces(degree).items()}
        return self.by_degree[degree][key]

    def all_functions(self) -> list[fem.Function]:
        """Every Function of the coefficient (all rules)."""
        return [*self.functions.values(), *(f for d in self.by_degree.values() for f in d.values())]

    def sample(self, cells, reference_points, physical_points, times) -> npt.NDArray:
        """Values at all time points of a part, shape ``(n_t, n, q)``."""
        if self.sample_all is not None:
            return np.asarray(
                self.sample_all(cells, reference_points, physical_points, times), dtype=np.float64
            )
        return np.stack(
            [
                np.asarray(self.evaluate(cells, reference_points, y, float(t)), dtype=np.float64)
                for y, t in zip(physical_points, times, strict=True)
            ]
        )

    @property
    def placeholder(self) -> fem.Function:
        return self.functions[_CUT]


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
        psi, _ = _time_basis(self.space.time_degree, np.array([tau]))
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


class SpaceTimeFunctionSpace:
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

        def given(value: int | None, default: int) -> int:
            return int(default if value is None else value)

        self.quadrature_degree = given(quadrature_degree, 2 * self.degree + 2)
        self.time_points = given(time_points, self.time_degree + qt + 2)
        self.fixed_time_points = given(fixed_time_points, self.time_degree + 2)
        self.cut_time_points = given(cut_time_points, 2 * self.time_degree + 1)
        self.moment_time_points = given(moment_time_points, self.cut_time_points + qt)
        self.interface_time_points = given(interface_time_points, self.cut_time_points + 2)
        self.interface_moment_time_points = given(
            interface_moment_time_points, self.interface_time_points + qt
        )
        for name in (
            "quadrature_degree",
            "time_points",
            "fixed_time_points",
            "cut_time_points",
            "moment_time_points",
            "interface_time_points",
            "interface_moment_time_points",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        self.space = (
            mapping.space if self.degree == mapping.degree else BackgroundSpace(mesh, self.degree)
        )
        self.scalar_space = self.space.scalar_space
        self.V = fem.functionspace(mesh, ("Lagrange", self.degree, (self.num_time_dofs,)))
        gdim = mesh.geometry.dim
        self.gdim = gdim

        # quadrature spaces: plain rule (inside cells) and the fitted rule's points (cut)
        cell = mesh.basix_cell()
        self.rule_degrees = {_INSIDE: self.quadrature_degree, _CUT: 2 * self.quadrature_degree}
        self._quadrature_spaces = {}
        self._reference_points = {}
        self._reference_weights = {}
        for part, deg in self.rule_degrees.items():
            element = basix.ufl.quadrature_element(
                cell, value_shape=(), scheme="default", degree=deg
            )
            self._quadrature_spaces[part] = fem.functionspace(mesh, element)
            pts, wts = basix.make_quadrature(
                getattr(basix.CellType, mesh.topology.cell_type.name), deg
            )
            self._reference_points[part] = pts
            self._reference_weights[part] = wts
        self._reference_points[_FIXED] = self._reference_points[_INSIDE]
        self._reference_weights[_FIXED] = self._reference_weights[_INSIDE]
        # rules of measures with their own spatial degree: degree -> resources
        self._rules: dict[int, dict[str, Any]] = {}
        self._dx = {
            part: ufl.Measure(
                "dx",
                domain=mesh,
                metadata={"quadrature_degree": deg, "quadrature_rule": "default"},
            )
            for part, deg in self.rule_degrees.items()
        }
        self._dx[_FIXED] = self._dx[_INSIDE]

        # Constants set per time point
        ng = qt + 1
        self.time_basis_values = fem.Constant(mesh, np.zeros(self.num_time_dofs))
        self.time_basis_derivatives = fem.Constant(mesh, np.zeros(self.num_time_dofs))
        # the trial and test functions carry their own copies, so that a bilinear form can be
        # split into scalar spatial forms per pair (value / derivative) of time factors
        nt = self.num_time_dofs
        self._trial_basis = fem.Constant(mesh, np.zeros(nt))
        self._trial_basis_derivative = fem.Constant(mesh, np.zeros(nt))
        self._test_basis = fem.Constant(mesh, np.zeros(nt))
        self._test_basis_derivative = fem.Constant(mesh, np.zeros(nt))
        self._factor_spaces: dict[int, fem.FunctionSpace] = {1: self.scalar_space}
        self._geometry_basis = fem.Constant(mesh, np.zeros(ng))
        self._geometry_basis_derivative = fem.Constant(mesh, np.zeros(ng))
        self._scale = fem.Constant(mesh, 0.0)
        self.t = fem.Constant(mesh, 0.0)
        """The time :math:`t` of the current time point (a dolfinx Constant)."""
        self._weight = fem.Function(self._quadrature_spaces[_CUT], name="fitted_weight")
        self._custom_kinds: list[str] = []
        self._deformations = [
            fem.Function(mapping.space.vector_space, name=f"D_{i}") for i in range(ng)
        ]
        p1 = mapping.space.linear_space
        self._phi_lin = [fem.Function(p1, name=f"phi_lin_{i}") for i in range(ng)]

        D = sum(c * d for c, d in zip(self._geometry_basis, self._deformations, strict=True))
        D_t = sum(
            c * d for c, d in zip(self._geometry_basis_derivative, self._deformations, strict=True)
        )
        self.deformation = D
        r""":math:`D(t) = \Theta_h(\cdot, t) - \mathrm{id}` at the current time point (UFL)."""
        self.deformation_velocity = D_t
        r""":math:`\partial_t\Theta_h` at the current time point (UFL vector)."""
        identity = ufl.Identity(gdim)
        self.deformation_gradient = identity + ufl.grad(D)
        self._inverse_gradient = ufl.inv(self.deformation_gradient)
        self.jacobian = abs(ufl.det(self.deformation_gradient))
        self.x = ufl.SpatialCoordinate(mesh) + D
        r"""The physical point :math:`\Theta_h(\hat x, t)` (UFL vector)."""
        phi_lin = sum(c * f for c, f in zip(self._geometry_basis, self._phi_lin, strict=True))
        grad_lin = ufl.grad(phi_lin)
        mapped = ufl.dot(ufl.transpose(self._inverse_gradient), grad_lin)
        self.n = mapped / ufl.sqrt(ufl.dot(mapped, mapped))
        r"""Unit normal of :math:`\Gamma_h(t)` towards :math:`\phi > 0`, i.e. the outward
        normal of :math:`\Omega_h(t) = \{\phi < 0\}`:
        :math:`(\nabla\Theta_h)^{-T}\nabla\phi^{lin}`, normalised (UFL vector, shape
        ``(gdim,)``); :math:`\partial_n u` = ``ufl.dot(st.grad(u), st.n)``."""
        self._nanson = ufl.sqrt(ufl.dot(mapped, mapped)) / ufl.sqrt(ufl.dot(grad_lin, grad_lin))

        self.dQ = SpaceTimeMeasure("Q")
        self.dOmega_start = SpaceTimeMeasure("start")
        self.dOmega_end = SpaceTimeMeasure("end")
        self.dGamma = SpaceTimeMeasure("interface")
        self._callables: list[_QuadratureCoefficient] = []
        self._transfers: list[SlabTransfer] = []
        self._state: dict[str, Any] | None = None
        self.h = ufl.CellDiameter(mesh)
        r"""Cell size :math:`h_T` (UFL ``CellDiameter`` of the background cell, the longest
        edge; :math:`\Theta_h` changes it by :math:`O(h^{q_s+1})`), e.g. for a Nitsche
        penalty :math:`\lambda k_s^2/h`."""

    # -- arguments and operators --------------------------------------------------------
    def trial_function(self) -> ufl.core.expr.Expr:
        r"""Trial function :math:`u = \sum_m \psi_m(\tau)\hat u_m` at the current time point."""
        return ufl.dot(self._trial_basis, ufl.TrialFunction(self.V))

    def test_function(self) -> ufl.core.expr.Expr:
        r"""Test function :math:`v = \sum_m \psi_m(\tau)\hat v_m` at the current time point."""
        return ufl.dot(self._test_basis, ufl.TestFunction(self.V))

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
                self.time_basis_values: self.time_basis_derivatives,
                self._trial_basis: self._trial_basis_derivative,
                self._test_basis: self._test_basis_derivative,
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

        coefficient = _QuadratureCoefficient(
            None, self._quadrature_spaces, sample_all=sample_all, cache_key=f
        )
        self._callables.append(coefficient)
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
        coefficient = _QuadratureCoefficient(evaluate, self._quadrature_spaces, cache_key=cache_key)
        self._callables.append(coefficient)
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
        phi = mapping.levelset
        if self._transfers and self._state is not None and self._state["slab"] is not slab:
            # the slab just ended: its u_h(., 1) and D(., 1) for st.previous
            ended = np.stack([d.x.array.reshape(-1, self.gdim) for d in self._deformations])
            for transfer in self._transfers:
                transfer._take(self._state["slab"], ended)
        for d, source in zip(self._deformations, mapping.deformation, strict=True):
            d.x.array[:] = source.x.array
        if self._transfers:
            started = np.stack([d.x.array.reshape(-1, self.gdim) for d in self._deformations])
            for transfer in self._transfers:
                transfer._start(started)
        for i, f in enumerate(self._phi_lin):
            f.x.array[:] = phi.linear_function(i).x.array
        space = self.space
        owned = np.arange(space.num_owned_cells, dtype=np.int32)
        cut = owned[mapping.cut_cells[owned]]
        inside = owned[(mapping.inside_cells & ~mapping.cut_cells)[owned]]
        state: dict[str, Any] = {
            "slab": slab,
            "cells": {},
            "weights": {},
            "times": {},
            "fits": {},
            "points": {},
            "tables": {},
            "samples": {},
            "dofs": {},
        }
        local = np.stack([d.x.array.reshape(-1, self.gdim) for d in self._deformations])
        deformed = np.any(local[:, mapping.space.cell_dofs] != 0.0, axis=(0, 2, 3))
        band = owned[(mapping.cut_cells | mapping.inside_cells)[owned]]
        state["shared"] = {"cut": cut, "inside": inside, "deformed": deformed, "band": band}
        for kind in (*MEASURES, *self._custom_kinds):
            self._setup_kind(state, kind)
        self._state = state
        return self

    def _rule_of(self, kind: str) -> dict[str, int]:
        """Spatial degree and time points of a measure key (its own rule or the defaults)."""
        base, degree, time_degree = _parse_kind(kind)
        qt = self.mapping.time_degree
        if time_degree is None:
            interface = base == "interface"
            cut = self.interface_time_points if interface else self.cut_time_points
            moment = self.interface_moment_time_points if interface else self.moment_time_points
            inside, fixed = self.time_points, self.fixed_time_points
        else:
            cut, moment = time_degree + 1, time_degree + 1 + qt
            inside = fixed = time_degree // 2 + 1
        return {
            "degree": self.quadrature_degree if degree is None else degree,
            "cut": cut,
            "moment": moment,
            "inside": inside,
            "fixed": fixed,
        }

    def _resources(self, degree: int | None) -> dict[str, Any]:
        """Quadrature spaces, reference rules, measures and weight Function of a degree."""
        if degree is None or degree == self.quadrature_degree:
            return {
                "spaces": self._quadrature_spaces,
                "points": self._reference_points,
                "weights": self._reference_weights,
                "dx": self._dx,
                "weight": self._weight,
            }
        if degree not in self._rules:
            mesh = self.mesh
            cell = mesh.basix_cell()
            res: dict[str, Any] = {"spaces": {}, "points": {}, "weights": {}, "dx": {}}
            for part, deg in ((_INSIDE, degree), (_CUT, 2 * degree)):
                element = basix.ufl.quadrature_element(
                    cell, value_shape=(), scheme="default", degree=deg
                )
                res["spaces"][part] = fem.functionspace(mesh, element)
                pts, wts = basix.make_quadrature(
                    getattr(basix.CellType, mesh.topology.cell_type.name), deg
                )
                res["points"][part], res["weights"][part] = pts, wts
                res["dx"][part] = ufl.Measure(
                    "dx",
                    domain=mesh,
                    metadata={"quadrature_degree": deg, "quadrature_rule": "default"},
                )
            for key in ("points", "weights", "dx"):
                res[key][_FIXED] = res[key][_INSIDE]
            res["weight"] = fem.Function(res["spaces"][_CUT], name=f"fitted_weight_{degree}")
            self._rules[degree] = res
        return self._rules[degree]

    def _spaces_of(self, degree: int) -> dict[int, fem.FunctionSpace]:
        return self._resources(degree)["spaces"]

    def _kind_degree(self, kind: str) -> int | None:
        """The measure's own spatial degree, None where it is the space's."""
        degree = _parse_kind(kind)[1]
        return None if degree == self.quadrature_degree else degree

    def _setup_kind(self, state: dict[str, Any], kind: str) -> None:
        """Cells, time points and weight fits of a measure on the current slab."""
        shared = state["shared"]
        slab = state["slab"]
        phi = self.mapping.levelset
        base = _parse_kind(kind)[0]
        rule = self._rule_of(kind)
        degree, moment = rule["degree"], rule["moment"]
        own = self._kind_degree(kind)
        cut, inside, deformed, band = (shared[k] for k in ("cut", "inside", "deformed", "band"))
        if base in ("Q", "interface"):
            tau_cut, _ = gauss_legendre(rule["cut"])
            state["cells"][(kind, _CUT)] = cut
            state["times"][(kind, _CUT)] = (tau_cut, np.ones_like(tau_cut))
        if base == "Q":
            tau_in, w_in = gauss_legendre(rule["inside"])
            tau_fixed, w_fixed = gauss_legendre(rule["fixed"])
            state["cells"][(kind, _INSIDE)] = inside[deformed[inside]]
            state["cells"][(kind, _FIXED)] = inside[~deformed[inside]]
            state["times"][(kind, _INSIDE)] = (tau_in, w_in * slab.dt)
            state["times"][(kind, _FIXED)] = (tau_fixed, w_fixed * slab.dt)
            # moments straight from the subdivision (compiled)
            state["fits"][(kind, _CUT)] = functools.partial(
                self._cut_cell_weights, cut, tau_cut, own, moment
            )
        elif base == "interface":
            state["fits"][(kind, _CUT)] = lambda: self._fitted_weights(
                interface_rule(phi, cut, degree=degree, time_points=moment), cut, tau_cut, own
            )
        else:
            tau = 0.0 if base == "start" else 1.0
            values = phi.vertex_values_at([tau])[0][band]
            full = np.all(values < 0.0, axis=1)
            partial = np.any(values < 0.0, axis=1) & ~full
            state["cells"][(kind, _INSIDE)] = band[full & deformed[band]]
            state["cells"][(kind, _FIXED)] = band[full & ~deformed[band]]
            state["cells"][(kind, _CUT)] = band[partial]
            for part in (_INSIDE, _FIXED, _CUT):
                state["times"][(kind, part)] = (np.array([tau]), np.ones(1))
            state["fits"][(kind, _CUT)] = functools.partial(
                lambda tau, cells: self._fitted_weights(
                    spatial_rule_at(phi, tau, degree=degree, cells=cells)[0], cells, None, own
                ),
                tau,
                band[partial],
            )

    def _weights(self, kind: str, part: int) -> npt.NDArray[np.float64] | None:
        """Fitted weight factors of a measure part (computed on first use per slab)."""
        state = self._require_state()
        key = (kind, part)
        if key not in state["fits"]:
            return None
        if key not in state["weights"]:
            state["weights"][key] = state["fits"][key]()
        return state["weights"][key]

    def _fitted_weights(
        self,
        rule: CellRule,
        cells: npt.NDArray[np.int32],
        tau: npt.NDArray[np.float64] | None,
        degree: int | None = None,
    ) -> npt.NDArray[np.float64]:
        r"""Weight factors on the fixed rule, fitted to the moments of ``rule``.

        ``degree``: the spatial degree :math:`p` (None: :attr:`quadrature_degree`).

        :math:`\sum_{j,q} W_{jq}\,\hat w_q |\det J_T|\,\hat x_q^\alpha P_\beta(\tau_j)` equals
        the rule's :math:`\sum w\,\hat x^\alpha P_\beta(\tau)` for :math:`|\alpha| \le p`,
        :math:`\beta < n_t` (Legendre :math:`P_\beta`); the least-norm solution.

        Returns:
            Shape ``(n_t, n, n_q)`` (``n_t = 1`` for a spatial rule, ``tau is None``): the
            factors that multiply dolfinx's :math:`\hat w_q |\det J_T|`.
        """
        nt = 1 if tau is None else tau.size
        n = cells.size
        if n == 0:
            return np.zeros((nt, 0, self._resources(degree)["points"][_CUT].shape[0]))
        alphas = self._moment_exponents(degree)
        det = np.abs(np.linalg.det(self.space.jacobians[cells]))
        # the rule comes in blocks of points sharing one time; skip the padding blocks
        ppt = rule.points_per_time or 1
        num_blocks = rule.weights.shape[1] // ppt
        w_blocks = rule.weights.reshape(n * num_blocks, ppt)
        keep = np.flatnonzero(np.any(w_blocks != 0.0, axis=1))
        cell_of = keep // num_blocks
        pts = rule.points.reshape(n * num_blocks, ppt, -1)[keep]
        spatial = _weighted_moments(pts, w_blocks[keep], alphas)  # (K, N_a)
        counts = np.bincount(cell_of, minlength=n)
        filled = np.flatnonzero(counts)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[filled]
        if tau is None:
            moments = np.zeros((n, alphas.shape[0], 1))
            moments[filled, :, 0] = np.add.reduceat(spatial, starts, axis=0)
            return self._weights_from_moments(moments / det[:, None, None], None, degree)
        block_tau = rule.tau.reshape(n * num_blocks, ppt)[keep, 0]
        time_b = np.polynomial.legendre.legvander(2 * block_tau - 1, nt - 1)  # (K, N_b)
        moments = np.zeros((n, alphas.shape[0], nt))
        moments[filled] = np.add.reduceat(spatial[:, :, None] * time_b[:, None, :], starts, axis=0)
        return self._weights_from_moments(moments / det[:, None, None], tau, degree)

    def _moment_exponents(self, degree: int | None = None) -> npt.NDArray[np.int64]:
        r"""The multi-indices :math:`|\alpha| \le q` of the fitted moments, ``(N_a, tdim)``."""
        q = self.quadrature_degree if degree is None else degree
        return np.array(derivative_multi_indices(self.space.tdim, q))

    def _weights_from_moments(
        self,
        moments: npt.NDArray[np.float64],
        tau: npt.NDArray[np.float64] | None,
        degree: int | None = None,
    ) -> npt.NDArray[np.float64]:
        r"""The least-norm weight factors of :meth:`_fitted_weights` from the moments.

        ``moments`` ``(n, N_a, N_b)``: :math:`\int \hat x^\alpha P_b(2\tau - 1)` in the
        reference measure (:math:`N_b = 1` and ``tau is None`` for a spatial rule). Returns
        ``(n_t, n, n_q)``.
        """
        resources = self._resources(degree)
        points = resources["points"][_CUT]
        ref_w = resources["weights"][_CUT]
        fixed_p = _monomials(points, self._moment_exponents(degree)) * ref_w[:, None]
        left = np.linalg.pinv(fixed_p.T)  # (n_q, N_a)
        if tau is None:
            return np.einsum("sa,ca->cs", left, moments[:, :, 0])[None]
        fixed_q = np.polynomial.legendre.legvander(2 * tau - 1, tau.size - 1)  # (n_t, N_b)
        right = np.linalg.pinv(fixed_q)  # (N_b, n_t)
        return np.einsum("sa,cab,bt->tcs", left, moments, right, optimize=True)

    def _cut_cell_weights(
        self,
        cells: npt.NDArray[np.int32],
        tau: npt.NDArray[np.float64],
        degree: int | None = None,
        moment_points: int | None = None,
    ) -> npt.NDArray[np.float64]:
        """The fitted factors of the space-time cut part from compiled moments (no points)."""
        if cells.size == 0:
            return np.zeros((tau.size, 0, self._resources(degree)["points"][_CUT].shape[0]))
        moments = cut_cell_moments(
            self.mapping.levelset,
            cells,
            self._moment_exponents(degree),
            tau.size,
            degree=self.quadrature_degree if degree is None else degree,
            time_points=self.moment_time_points if moment_points is None else moment_points,
        )
        return self._weights_from_moments(moments, tau, degree)

    def _statistics(self, state: dict[str, Any]) -> dict[str, float]:
        """Signs and sizes of the fitted weight factors of this rank (then reduced)."""
        comm = self.mesh.comm
        values = [w.ravel() for w in state["weights"].values() if w.size]
        allw = np.concatenate(values) if values else np.zeros(0)
        local = np.array(
            [
                allw.size,
                np.count_nonzero(allw < 0),
                -np.min(allw, initial=0.0),
                np.max(allw, initial=0.0),
            ]
        )
        total = np.zeros(2)
        extremes = np.zeros(2)
        comm.Allreduce(np.ascontiguousarray(local[:2]), total, op=MPI.SUM)
        comm.Allreduce(np.ascontiguousarray(local[2:]), extremes, op=MPI.MAX)
        return {
            "num_weights": float(total[0]),
            "num_negative": float(total[1]),
            "most_negative": float(-extremes[0]),
            "largest": float(extremes[1]),
        }

    def weight_statistics(self) -> dict[str, float]:
        r"""Number of fitted weight factors, how many are negative, the extremes (all ranks).

        A factor multiplies the plain rule's weight :math:`\\hat w_q |\\det J_T|`; factors of
        cells inside for the whole slab are 1, outside 0.
        """
        state = self._require_state()
        for kind, part in list(state["fits"]):
            self._weights(kind, part)
        return self._statistics(state)

    def _require_state(self) -> dict[str, Any]:
        if self._state is None:
            raise RuntimeError(
                "call SpaceTimeFunctionSpace.update() after mapping.update(levelset, slab)"
            )
        if self._state["slab"] is not self.mapping.current_slab():
            raise RuntimeError(
                "the mapping moved to another slab: call SpaceTimeFunctionSpace.update() again"
            )
        return self._state

    # -- evaluation at time points ------------------------------------------------------
    def time_table(self, kind: str, part: int) -> dict[str, npt.NDArray[np.float64]]:
        r"""The time points of a measure part of the current slab and the values there.

        Returns (kept per slab and part) ``tau`` and ``t`` (reference and physical times,
        ``(n_t,)``), ``scale`` (time weights :math:`\omega_j\Delta t`, ``(n_t,)``), ``psi``
        and ``dpsi`` (:math:`\psi_m(\tau_j)`, :math:`\partial_t\psi_m(\tau_j)`,
        ``(n_t, k_t + 1)``) and ``geometry``, ``geometry_derivative`` (:math:`\ell_i(\tau_j)`,
        :math:`\partial_t\ell_i(\tau_j)`, ``(n_t, q_t + 1)``).
        """
        state = self._require_state()
        key = (kind, part)
        table = state["tables"].get(key)
        if table is None:
            slab = self.mapping.current_slab()
            tau, scale = state["times"][key]
            psi, dpsi = _time_basis(self.time_degree, tau)
            table = {
                "tau": tau,
                "t": np.asarray(slab.to_physical(tau), dtype=np.float64),
                "scale": np.asarray(scale, dtype=np.float64),
                "psi": np.ascontiguousarray(psi.T),
                "dpsi": np.ascontiguousarray(dpsi.T / slab.dt),
                "geometry": np.ascontiguousarray(slab.basis(tau).T),
                "geometry_derivative": np.ascontiguousarray(slab.basis_derivative(tau).T),
            }
            state["tables"][key] = table
        return table

    def _physical_points(self, kind: str, part: int) -> npt.NDArray[np.float64]:
        r"""Physical points :math:`\hat x_q + D(\hat x_q, t_j)` of a part at all its times.

        Shape ``(n_t, n, q, gdim)``.

        The affine images and the :math:`D_i` at the points are kept per slab and part.
        """
        state = self._require_state()
        key = (kind, part)
        if key not in state["points"]:
            mspace = self.mapping.space
            cells = state["cells"][key]
            ref = self._resources(self._kind_degree(kind))["points"][part]
            x = mspace.push_forward(cells, ref)
            tab = mspace.element.tabulate(0, ref)[0, :, :, 0]  # (q, ndofs)
            dofs = mspace.cell_dofs[cells]
            d = np.stack([f.x.array.reshape(-1, self.gdim)[dofs] for f in self._deformations])
            state["points"][key] = (x, np.matmul(tab, d) if np.any(d) else None)  # (T, n, q, g)
        x, d_points = state["points"][key]
        geometry = self.time_table(kind, part)["geometry"]  # (n_t, q_t + 1)
        if d_points is None:
            return np.broadcast_to(x, (geometry.shape[0], *x.shape))
        n_g = d_points.shape[0]
        moved = (geometry @ d_points.reshape(n_g, -1)).reshape(geometry.shape[0], *x.shape)
        return x[None] + moved

    def sample(
        self, kind: str, part: int, callables: list[Any] | None = None
    ) -> list[npt.NDArray[np.float64]]:
        r"""Values of the quadrature coefficients at all time points of a part (collective).

        Coefficients of :meth:`coefficient` are sampled once per slab and part and shared;
        those of :meth:`quadrature_coefficient` are evaluated at every call.

        Returns:
            Per coefficient an array ``(n_t, n, q)`` (owned cells of the part).
        """
        callables = self._callables if callables is None else callables
        if not callables:
            return []
        state = self._require_state()
        cells = self.cells_of(kind, part)
        table = self.time_table(kind, part)
        ref = self._resources(self._kind_degree(kind))["points"][part]
        samples = state["samples"]
        out: list[npt.NDArray[np.float64] | None] = []
        todo = []
        for c in callables:
            key = None if c.cache_key is None else (c.cache_key, kind, part)
            out.append(samples.get(key) if key is not None else None)
            if out[-1] is None:
                todo.append((len(out) - 1, c, key))
        if not todo:
            return out  # type: ignore[return-value]
        error = ""
        y = self._physical_points(kind, part) if cells.size else None
        for index, c, key in todo:
            values = np.zeros((table["t"].size, 0, ref.shape[0]))
            if cells.size and not error:
                try:
                    values = c.sample(cells, ref, y, table["t"]).reshape(
                        table["t"].size, cells.size, ref.shape[0]
                    )
                    if not np.all(np.isfinite(values)):
                        raise ValueError("NaN or inf")
                except Exception as exc:  # reported on every rank below
                    error = f"{type(exc).__name__}: {exc}"
            out[index] = values
            if key is not None:
                samples[key] = values
        # every rank samples the same parts: decide together, so that a bad value on one
        # rank raises on all of them instead of leaving the others waiting
        errors = self.mesh.comm.allgather(error)
        if any(errors):
            for _, _, key in todo:
                samples.pop(key, None)
            rank = next(r for r, e in enumerate(errors) if e)
            slab = self.mapping.current_slab()
            raise ValueError(
                f"a coefficient callable f(x, t) failed in slab [{slab.t_start:g}, "
                f"{slab.t_end:g}] on rank {rank}: {errors[rank]}; check the callable for "
                "NaN/inf and its (3, n) input"
            )
        return out  # type: ignore[return-value]

    def time_points_of(self, kind: str, part: int) -> range:
        """Indices ``j`` of the time points of a measure part of the current slab."""
        return range(self.time_table(kind, part)["t"].size)

    def _quadrature_dofs(self, kind: str, part: int) -> npt.NDArray[np.int32]:
        state = self._require_state()
        key = (kind, part)
        if key not in state["dofs"]:
            spaces = self._resources(self._kind_degree(kind))["spaces"]
            space = spaces[_CUT if part == _CUT else _INSIDE]
            state["dofs"][key] = space.dofmap.list[state["cells"][key]].ravel()
        return state["dofs"][key]

    def prepare(
        self,
        kind: str,
        part: int,
        j: int,
        callables: list[Any] | None = None,
        samples: list[npt.NDArray[np.float64]] | None = None,
        scale: float | None = None,
    ) -> None:
        """Set Constants, fitted weights and coefficient values for time point ``j`` of a part.

        ``callables`` (default: all) with their ``samples`` from :meth:`sample` (sampled
        here if not given); ``scale`` overrides the time weight.
        """
        table = self.time_table(kind, part)
        for values, derivatives in (
            (self.time_basis_values, self.time_basis_derivatives),
            (self._trial_basis, self._trial_basis_derivative),
            (self._test_basis, self._test_basis_derivative),
        ):
            values.value[:] = table["psi"][j]
            derivatives.value[:] = table["dpsi"][j]
        self._geometry_basis.value[:] = table["geometry"][j]
        self._geometry_basis_derivative.value[:] = table["geometry_derivative"][j]
        self.t.value = float(table["t"][j])
        self._scale.value = float(table["scale"][j] if scale is None else scale)
        cells = self.cells_of(kind, part)
        if not cells.size:
            return
        dofs = self._quadrature_dofs(kind, part)
        weights = self._weights(kind, part)
        own = self._kind_degree(kind)
        if weights is not None:
            self._resources(own)["weight"].x.array[dofs] = weights[j].ravel()
        callables = self._callables if callables is None else callables
        if samples is None:
            samples = self.sample(kind, part, callables)
        for c, values in zip(callables, samples, strict=True):
            c.function(own, part, self._spaces_of).x.array[dofs] = values[j].ravel()

    def cells_of(self, kind: str, part: int) -> npt.NDArray[np.int32]:
        """Owned cells of a measure part of the current slab."""
        return self._require_state()["cells"][(kind, part)]

    def integral(
        self, kind: str, part: int, integrand: Any, *, quadrature_degree: int | None = None
    ) -> ufl.Form:
        r"""The UFL form of one measure part: integrand, Jacobian, weights and measure.

        ``quadrature_degree`` replaces the degree of the plain rule on the inside parts; the
        cut part keeps its fitted rule, exact to degree ``self.quadrature_degree`` in
        :math:`\hat x` (its points are those of basix's rule of twice that degree). A measure
        with its own rule (``st.dQ(degree=...)``) sets both.
        """
        base = _parse_kind(kind)[0]
        own = self._kind_degree(kind)
        if own is not None and quadrature_degree is not None:
            raise ValueError(
                "the measure has its own degree (st.dQ(degree=...)): do not also pass "
                "quadrature_degree to the form"
            )
        if kind not in MEASURES and kind not in self._custom_kinds:
            self._custom_kinds.append(kind)
            if self._state is not None:
                self._setup_kind(self._state, kind)
        resources = self._resources(own)
        e = ufl.as_ufl(integrand)
        factor = self.jacobian * self._scale
        if base == "interface":
            factor = factor * self._nanson
        if part == _CUT:
            factor = factor * resources["weight"]
        e = e * factor
        if part != _CUT or own is not None:
            e = ufl.replace(
                e, {c.placeholder: c.function(own, part, self._spaces_of) for c in self._callables}
            )
        if part == _FIXED:
            # Theta_h = id on these cells: ffcx gets the integrand without D (cheaper kernel)
            zero = ufl.as_vector([0.0] * self.gdim)
            e = ufl.replace(e, {d: zero for d in self._deformations})
        if part != _CUT and quadrature_degree is not None:
            metadata = {"quadrature_degree": int(quadrature_degree), "quadrature_rule": "default"}
            return e * ufl.Measure("dx", domain=self.mesh, metadata=metadata)(part)
        return e * resources["dx"][part](part)

    def time_factors(self, ufl_form: ufl.Form, rank: int) -> tuple[list[int], list[int]]:
        r"""The time factors of the trial and the test function that occur in a form.

        Factor 0 is the value :math:`\psi_m(\tau)`, factor 1 the derivative
        :math:`\partial_t\psi_m` (absent for :math:`k_t = 0`, where it is zero). Returns
        ``(trial, test)``, each a sorted list of the factors used (``trial`` empty for
        ``rank < 2``).
        """
        used = set(ufl_form.constants())

        def occurring(value: Any, derivative: Any) -> list[int]:
            return [
                f
                for f, c in enumerate((value, derivative))
                if c in used and (f == 0 or self.num_time_dofs > 1)
            ]

        test = occurring(self._test_basis, self._test_basis_derivative)
        if rank < 2:
            return [], test
        return occurring(self._trial_basis, self._trial_basis_derivative), test

    def factor_space(self, size: int) -> fem.FunctionSpace:
        """P^{k_s} with ``size`` components (1: the scalar space): the time factors' blocks."""
        if size not in self._factor_spaces:
            self._factor_spaces[size] = fem.functionspace(
                self.mesh, ("Lagrange", self.degree, (size,))
            )
        return self._factor_spaces[size]

    def factorise(
        self, ufl_form: ufl.Form, rank: int, trial: list[int], test: list[int]
    ) -> tuple[ufl.Form, list | None, list[int]]:
        r"""Split a blocked form into one spatial form on the time factors' blocks.

        The trial function is :math:`\sum_m \psi_m(\tau)\hat u_m` (its time derivative
        :math:`\sum_m \psi'_m \hat u_m`), so a bilinear form at a time point is
        :math:`\sum_{pq} f^{p}_m g^{q}_l\, a_{pq}(\hat w, \hat z)` with :math:`f^0 = \psi`,
        :math:`f^1 = \psi'` (trial) and :math:`g^0, g^1` (test). The spatial forms
        :math:`a_{pq}` are the blocks of one form on P^{k_s} with :math:`n` components (for
        a bilinear form :math:`n` = ``max(len(trial), len(test))``, as dolfinx assembles
        square blocks only; component ``i`` of the trial function stands for
        :math:`f^{trial[i]}\hat u`, the components beyond the factors are unused): one ffcx
        kernel and one assembly give all of them, and the
        time blocks are formed afterwards (kernels of size :math:`(n_d \cdot 2)^2` at most
        instead of :math:`(n_d (k_t + 1))^2`). ``trial`` and ``test`` come from
        :meth:`time_factors` (the union over a form's parts, so that its parts share one
        block layout). The blocked arguments must enter through :meth:`trial_function` and
        :meth:`test_function` (and :meth:`dt` of them).

        Returns:
            The spatial form, its pairs ``(p, q)`` and for each pair its entry in the
            row-major :math:`n \times n` block (``n`` for a linear form), or
            ``(ufl_form, None, [])`` where the form does not split.
        """
        nt = self.num_time_dofs
        if not test or (rank == 2 and not trial):
            return ufl_form, None, []
        size = max(len(trial), len(test)) if rank == 2 else len(test)
        arguments = {a.number(): a for a in ufl_form.arguments()}
        sides = [(0, test, ufl.TestFunction, self._test_basis, self._test_basis_derivative)]
        if rank == 2:
            sides.append(
                (1, trial, ufl.TrialFunction, self._trial_basis, self._trial_basis_derivative)
            )
        mapping: dict[Any, Any] = {}
        space = self.factor_space(size)
        for number, factors, argument, value, derivative in sides:
            w = argument(space)
            components = [w] if size == 1 else [w[i] for i in range(len(factors))]
            mapping[arguments[number]] = ufl.as_vector(components + [0.0] * (nt - len(factors)))
            for f, constant in enumerate((value, derivative)):
                unit = [0.0] * nt
                if f in factors:
                    unit[factors.index(f)] = 1.0
                mapping[constant] = ufl.as_vector(unit)
        scalar = ufl.replace(ufl_form, mapping)
        if any(a.ufl_function_space() != space for a in scalar.arguments()):
            return ufl_form, None, []
        if rank == 1:
            return scalar, [(0, q) for q in test], list(range(len(test)))
        pairs = [(p, q) for q in test for p in trial]
        return scalar, pairs, [test.index(q) * size + trial.index(p) for p, q in pairs]

    def time_block_weights(
        self, kind: str, part: int, pair: tuple[int, int], j: int, rank: int
    ) -> npt.NDArray[np.float64]:
        r"""Time factors of the scalar form of ``pair`` at time point ``j`` of a part.

        With :math:`f^0 = \psi`, :math:`f^1 = \partial_t\psi` (trial, ``pair[0]``) and
        :math:`g^0, g^1` (test, ``pair[1]``): :math:`g_j \otimes f_j`, shape
        ``(k_t + 1, k_t + 1)`` (rank 2), or :math:`g_j`, shape ``(k_t + 1,)`` (rank 1). For a
        steady part (``j = -1``) the sum over the time points with the time weights,
        :math:`\sum_j \omega_j\Delta t\, g_j \otimes f_j` (the form then has weight 1).
        """
        table = self.time_table(kind, part)
        factors = (table["psi"], table["dpsi"])
        g = factors[pair[1]]
        if rank == 1:
            return table["scale"] @ g if j < 0 else g[j]
        f = factors[pair[0]]
        if j < 0:
            return np.einsum("j,jl,jm->lm", table["scale"], g, f)
        return np.outer(g[j], f[j])

    def _time_dependent_constants(self) -> set[Any]:
        """Constants that change from one time point of a slab to the next."""
        return {
            self.t,
            self.time_basis_values,
            self.time_basis_derivatives,
            self._geometry_basis,
            self._geometry_basis_derivative,
        }

    def parts(self, kind: str) -> tuple[int, ...]:
        """The parts (inside, cut) a measure is split into."""
        return (_CUT,) if _parse_kind(kind)[0] == "interface" else (_FIXED, _INSIDE, _CUT)

    def active_cells(self) -> npt.NDArray[np.int32]:
        """Owned cells that carry unknowns in this slab (cut or inside at some time)."""
        state = self._require_state()
        return np.unique(
            np.concatenate([state["cells"][("Q", p)] for p in (_FIXED, _INSIDE, _CUT)])
        )


def check_quadrature_degree(name: str, degree: int | None) -> None:
    """ValueError unless ``degree`` is None or an integer >= 1 (a rule's spatial degree)."""
    if degree is not None and (int(degree) != degree or degree < 1):
        raise ValueError(f"{name} must be an integer >= 1, got {degree}")


def _compile_forms_locally(forms, form_compiler_options, jit_options):
    """JIT several forms by ffcx as one module (the local part of :func:`compile_forms`)."""
    return ffcx.codegeneration.jit.compile_forms(
        forms,
        options=ffcx.get_options(form_compiler_options),
        **dolfinx.jit.get_options(jit_options),
    )


_compile_forms_collectively = dolfinx.jit.mpi_jit_decorator(_compile_forms_locally)


def compile_forms(
    comm: MPI.Comm,
    forms: list[ufl.Form],
    *,
    form_compiler_options: dict | None = None,
    jit_options: dict | None = None,
) -> list[fem.forms.CompiledForm]:
    """Compile several UFL forms in one ffcx module (one JIT cache lookup for all).

    The same as ``[fem.compile_form(comm, f) for f in forms]``, but one module: under MPI,
    dolfinx's JIT compiles (or loads) on rank 0 before the other ranks load, so every
    call costs a cache lookup per rank in turn (4 ms each here); the solver's 21 forms
    took 0.1 s serially and 0.2 s on 2 ranks one by one.
    """
    if form_compiler_options is None:
        form_compiler_options = {"scalar_type": dolfinx.default_scalar_type}
    if not forms:
        return []
    ufcx_forms, module, code = _compile_forms_collectively(
        comm, forms, form_compiler_options, jit_options
    )
    dtype = ffcx.get_options(form_compiler_options)["scalar_type"]
    return [
        fem.forms.CompiledForm(f, ufcx, module, code, dtype)
        for f, ufcx in zip(forms, ufcx_forms, strict=True)
    ]


class FormFactory:
    """Dolfinx Forms of one compiled form on changing integration entities.

    ``fem.create_form`` finds the coefficients and constants by traversing the whole UFL
    expression at every call (0.15 s of 368 calls in a circle_updown k = 2, level 4 run);
    here they are found once, because they are the form's own dolfinx Functions and
    Constants. Only the cells (and interior facets) change from slab to slab.

    Args:
        compiled: From :func:`compile_forms` (coefficients: dolfinx Functions).
    """

    def __init__(self, compiled: fem.forms.CompiledForm):
        """Collect the C++ objects of the coefficients, constants and spaces once."""
        ufl_form = compiled.ufl_form
        ufcx = compiled.ufcx_form
        original = ufl.algorithms.extract_coefficients(ufl_form)
        self.compiled = compiled
        self._coefficients = {
            f"w{c}": original[ufcx.original_coefficient_positions[c]]._cpp_object
            for c in range(ufcx.num_coefficients)
        }
        self._constants = {
            f"c{i}": c._cpp_object
            for i, c in enumerate(ufl.algorithms.analysis.extract_constants(ufl_form))
        }
        self._spaces = [a.ufl_function_space()._cpp_object for a in ufl_form.arguments()]
        module = compiled.module
        self._address = module.ffi.cast("uintptr_t", module.ffi.addressof(ufcx))
        self._creator = fem.forms.form_cpp_creator(compiled.dtype)

    def __call__(
        self,
        mesh: Any,
        cells: dict[int, npt.NDArray[np.int32]],
        facets: dict[int, npt.NDArray[np.int32]] | None = None,
    ) -> fem.Form:
        """The Form on the given integration entities.

        Args:
            mesh: The mesh of the form.
            cells: Subdomain id -> local cells.
            facets: Subdomain id -> ``compute_integration_domains`` data of interior facets.
        """
        subdomains: dict[Any, list] = {fem.IntegralType.cell: sorted(cells.items())}
        if facets:
            subdomains[fem.IntegralType.interior_facet] = sorted(facets.items())
        cpp = self._creator(
            self._address,
            self._spaces,
            self._coefficients,
            self._constants,
            subdomains,
            [],
            mesh._cpp_object,
        )
        return fem.Form(cpp, self.compiled.ufcx_form, self.compiled.code)


@dataclass
class _CompiledPart:
    kind: str
    part: int
    compiled: Any
    callables: list[Any]
    # time-factorised: the pairs (trial factor, test factor) of the spatial form's blocks,
    # 0 = value, 1 = derivative; None: the blocked form
    pairs: list[tuple[int, int]] | None = None
    # per pair its entry in the row-major block of the spatial form's arguments
    columns: list[int] = field(default_factory=list)
    # the same at every time point but for the time weight and factors (undeformed cells,
    # no coefficient or Constant that changes with t): assembled once per slab
    steady: bool = False
    factory: FormFactory = field(init=False)

    def __post_init__(self) -> None:
        """One :class:`FormFactory` per part."""
        self.factory = FormFactory(self.compiled)


class CompiledSpaceTimeForm:
    """A :class:`SpaceTimeForm` compiled by ffcx once; per slab :meth:`forms` are its Forms."""

    def __init__(
        self,
        st: SpaceTimeFunctionSpace,
        form: SpaceTimeForm,
        *,
        jit_options=None,
        form_compiler_options=None,
        quadrature_degree: int | None = None,
    ):
        r"""JIT-compile one ufcx form per measure part.

        ``quadrature_degree`` sets the spatial degree of the plain rule on the inside parts
        (e.g. a higher one for an error functional); the cut part keeps the fitted rule, exact
        to degree ``st.quadrature_degree`` in :math:`\hat x` and ``st.cut_time_points - 1``
        in :math:`\tau` (not ``2 * st.quadrature_degree``: that is the degree of the basix
        rule whose points carry the fitted weights). To raise the cut part's degree too,
        give the measure its own rule: ``st.dQ(degree=..., time_degree=...)``. Callables
        sampled by ``st.coefficient`` live on the space's own rule, so a form with one of
        them cannot take another degree here (they can on a measure with its own rule).
        """
        check_quadrature_degree("quadrature_degree", quadrature_degree)
        self.space = st
        self.rank = form.rank
        self.parts: list[_CompiledPart] = []
        comm = st.mesh.comm
        pending = []
        integrals = [
            (kind, part, st.integral(kind, part, integrand, quadrature_degree=quadrature_degree))
            for kind, integrand in form.integrands.items()
            for part in st.parts(kind)
        ]
        # one block layout of the time factors for all parts: the union of those used
        used: tuple[set[int], set[int]] = (set(), set())
        if self.rank > 0:
            for *_, ufl_form in integrals:
                for union, factors in zip(used, st.time_factors(ufl_form, self.rank), strict=True):
                    union.update(factors)
        trial, test = (sorted(union) for union in used)
        self.factor_size = max(len(test), len(trial))
        """Components of the arguments of the factorised parts' spatial forms."""
        for kind, part, ufl_form in integrals:
            pairs, columns = None, []
            if self.rank > 0:
                ufl_form, pairs, columns = st.factorise(ufl_form, self.rank, trial, test)
            used = set(ufl_form.coefficients())
            callables = [c for c in st._callables if any(f in used for f in c.all_functions())]
            if callables and part != _CUT and quadrature_degree not in (None, st.quadrature_degree):
                raise ValueError(
                    "a form with a callable coefficient (st.coefficient, "
                    "st.quadrature_coefficient) is sampled on the space's rule: build a "
                    f"SpaceTimeFunctionSpace with quadrature_degree={quadrature_degree} "
                    "instead of passing it to the form"
                )
            steady = (
                part == _FIXED
                and (self.rank == 0 or pairs is not None)
                and not callables
                and not (set(ufl_form.constants()) & st._time_dependent_constants())
            )
            pending.append((kind, part, ufl_form, callables, (pairs, columns), steady))
        compiled = compile_forms(
            comm,
            [p[2] for p in pending],
            form_compiler_options=form_compiler_options,
            jit_options=jit_options,
        )
        for (kind, part, _, callables, (pairs, columns), steady), c in zip(
            pending, compiled, strict=True
        ):
            self.parts.append(_CompiledPart(kind, part, c, callables, pairs, columns, steady))

    def forms(self) -> list[tuple[_CompiledPart, fem.Form]]:
        """Dolfinx Forms on the current slab's cells (one per part)."""
        st = self.space
        return [(p, p.factory(st.mesh, {p.part: st.cells_of(p.kind, p.part)})) for p in self.parts]

    def evaluations(self) -> Iterator[tuple[_CompiledPart, fem.Form, int]]:
        """Every ``(part, Form, j)`` to assemble, the data of time point ``j`` set.

        A steady part is yielded once (``j = -1``) with time weight 1 (multiply by the sum
        of the time weights).
        """
        st = self.space
        for p, form in self.forms():
            if p.steady:
                st.prepare(p.kind, p.part, 0, p.callables, scale=1.0)
                yield p, form, -1
                continue
            samples = st.sample(p.kind, p.part, p.callables)
            for j in st.time_points_of(p.kind, p.part):
                st.prepare(p.kind, p.part, j, p.callables, samples)
                yield p, form, j


def assemble_scalar(
    st: SpaceTimeFunctionSpace, form: SpaceTimeForm | CompiledSpaceTimeForm
) -> float:
    r"""Value of a functional (rank-0 :class:`SpaceTimeForm`) on the current slab, all ranks."""
    compiled = form if isinstance(form, CompiledSpaceTimeForm) else CompiledSpaceTimeForm(st, form)
    if compiled.rank != 0:
        raise ValueError(f"assemble_scalar needs a functional, got a form of rank {compiled.rank}")
    total = 0.0
    for p, f, j in compiled.evaluations():
        value = fem.assemble_scalar(f)
        total += value * st.time_table(p.kind, p.part)["scale"].sum() if j < 0 else value
    return float(st.mesh.comm.allreduce(total, op=MPI.SUM))
