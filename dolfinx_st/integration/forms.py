r"""Space-time measures and forms: ``integrand * st.dQ + ...`` on the slab :math:`Q_h^n`.

A :class:`SpaceTimeMeasure` is one of the four measures of a slab (``Q``: :math:`Q_h^n`,
``start`` / ``end``: :math:`\Omega_h^n(t_{n-1})`, :math:`\Omega_h^n(t_n)`, ``interface``:
:math:`\int_{I_n}\int_{\Gamma_h(t)}`), possibly with its own rule; a :class:`SpaceTimeForm`
is a sum of integrands over them. Each measure is integrated in parts (:class:`Part`):
cells inside for the whole slab (deformed or not) and cut cells.

The rest of the form layer lives in its own modules: the space and its operators in
:mod:`dolfinx_st.integration.space`, the per-slab quadrature in
:mod:`~dolfinx_st.integration.slab_quadrature`, the fitted weights in
:mod:`~dolfinx_st.integration.fitted_weights`, the time factorisation in
:mod:`~dolfinx_st.integration.time_factorisation`, and compiling, binding and
:func:`~dolfinx_st.integration.compiled.assemble_scalar` in
:mod:`~dolfinx_st.integration.compiled`. Their names are still served from here (with a
``DeprecationWarning``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any

import ufl

from dolfinx_st._deprecation import moved_names

__all__ = ["MEASURES", "Part", "SpaceTimeForm", "SpaceTimeMeasure"]

MEASURES = ("Q", "start", "end", "interface")
"""The measures of a slab: :math:`Q_h^n`, :math:`\\Omega_h^n(t_{n-1})`, :math:`\\Omega_h^n(t_n)`,
:math:`\\Gamma_h` over :math:`I_n`."""


class Part(enum.IntEnum):
    """The parts a measure is split into; the value is the part's UFL subdomain id."""

    INSIDE = 1
    """Cells inside :math:`\\Omega^{lin}` for the whole slab (or at the time), deformed."""
    CUT = 2
    """Cut cells: the fitted rule."""
    FIXED = 3
    """Cells inside for the whole slab where :math:`\\Theta_h = \\mathrm{id}` (undeformed)."""


def _check_degrees(base: str, degree: int | None, time_degree: int | None) -> None:
    if base not in MEASURES:
        raise ValueError(f"unknown space-time measure {base!r}; use {MEASURES}")
    if degree is not None and (int(degree) != degree or degree < 1):
        raise ValueError(f"the measure's degree must be an integer >= 1, got {degree}")
    if time_degree is not None:
        if base in ("start", "end"):
            raise ValueError(
                f"dOmega_{base} is a spatial measure at one time: it takes no time_degree"
            )
        if int(time_degree) != time_degree or time_degree < 0:
            raise ValueError(f"time_degree must be an integer >= 0, got {time_degree}")


@dataclass(frozen=True)
class SpaceTimeMeasure:
    r"""One of the measures of a slab; ``integrand * measure`` is a :class:`SpaceTimeForm`.

    Attributes:
        base: ``"Q"``, ``"start"``, ``"end"`` or ``"interface"`` (:data:`MEASURES`).
        degree: Its own spatial degree of exactness (None: the space's).
        time_degree: Its own degree of exactness in :math:`\\tau` (None: the space's).

    Calling it sets its own rule, in UFL's way: ``st.dQ(degree=6, time_degree=5)`` or
    ``st.dGamma(metadata={"quadrature_degree": 6, "time_degree": 9})``, also on the cut part
    (see :meth:`__call__`).
    """

    base: str
    degree: int | None = None
    time_degree: int | None = None

    def __post_init__(self) -> None:
        """Check the name and the degrees."""
        _check_degrees(self.base, self.degree, self.time_degree)

    @classmethod
    def from_key(cls, key: str) -> SpaceTimeMeasure:
        """The measure of a :attr:`key` (``"Q"`` or ``"Q|6|5"``)."""
        base, _, rest = key.partition("|")
        q, _, t = rest.partition("|")
        return cls(base, int(q) if q else None, int(t) if t else None)

    @property
    def key(self) -> str:
        """Its name: ``base``, or ``"base|degree|time_degree"`` with its own rule."""
        if self.degree is None and self.time_degree is None:
            return self.base
        q = "" if self.degree is None else self.degree
        t = "" if self.time_degree is None else self.time_degree
        return f"{self.base}|{q}|{t}"

    @property
    def parts(self) -> tuple[Part, ...]:
        """The parts it is split into (the interface lives on cut cells only)."""
        if self.base == "interface":
            return (Part.CUT,)
        return (Part.FIXED, Part.INSIDE, Part.CUT)

    def __rmul__(self, integrand: Any) -> SpaceTimeForm:
        """``integrand * dQ``."""
        return SpaceTimeForm({self: ufl.as_ufl(integrand)})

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
        degree = self.degree if degree is None else degree
        time_degree = self.time_degree if time_degree is None else time_degree
        _check_degrees(self.base, degree, time_degree)
        return SpaceTimeMeasure(
            self.base,
            None if degree is None else int(degree),
            None if time_degree is None else int(time_degree),
        )


def as_measure(measure: SpaceTimeMeasure | str) -> SpaceTimeMeasure:
    """A measure, or the measure of a name (``"Q"``, ``"interface|6|"``)."""
    if isinstance(measure, SpaceTimeMeasure):
        return measure
    if isinstance(measure, str):
        return SpaceTimeMeasure.from_key(measure)
    raise TypeError(f"expected a SpaceTimeMeasure or its name, got {type(measure).__name__}")


class SpaceTimeForm:
    r"""A sum of integrals over the measures of a slab (``Q``, ``start``, ``end``, ``interface``).

    Built as ``integrand * st.dQ + ...``; the integrands are UFL expressions at a generic
    time point of the slab. Supports ``+``, ``-`` and multiplication by numbers.

    Attributes:
        integrands: ``{SpaceTimeMeasure: UFL integrand}``.
    """

    def __init__(self, integrands: dict[Any, Any]):
        """Wrap ``{measure: integrand}`` (a measure or its name); zero integrands are dropped."""
        self.integrands: dict[SpaceTimeMeasure, Any] = {
            as_measure(m): e
            for m, e in integrands.items()
            if not isinstance(e, ufl.constantvalue.Zero)
        }

    def __add__(self, other: Any) -> SpaceTimeForm:
        """Sum of two forms (or ``form + 0``)."""
        if isinstance(other, (int, float)) and other == 0:
            return self
        if not isinstance(other, SpaceTimeForm):
            return NotImplemented
        merged = dict(self.integrands)
        for measure, e in other.integrands.items():
            merged[measure] = merged[measure] + e if measure in merged else e
        return SpaceTimeForm(merged)

    __radd__ = __add__

    def __neg__(self) -> SpaceTimeForm:
        """``-form``."""
        return SpaceTimeForm({m: -e for m, e in self.integrands.items()})

    def __sub__(self, other: SpaceTimeForm) -> SpaceTimeForm:
        """Difference of two forms."""
        return self + (-other)

    def __mul__(self, c: float) -> SpaceTimeForm:
        """Form times a number."""
        return SpaceTimeForm({m: c * e for m, e in self.integrands.items()})

    __rmul__ = __mul__

    @property
    def rank(self) -> int:
        """0 (functional), 1 (linear) or 2 (bilinear); 0 for the zero form (no integrand)."""
        from ufl.algorithms.apply_algebra_lowering import apply_algebra_lowering
        from ufl.algorithms.apply_derivatives import apply_derivatives
        from ufl.algorithms.check_arities import ArityMismatch, check_integrand_arity
        from ufl.algorithms.remove_complex_nodes import remove_complex_nodes

        ranks = set()
        for measure, e in self.integrands.items():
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
                    f"the {measure.key!r} integrand mixes arities (e.g. a bilinear and a "
                    f"linear term): {exc}"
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


# names that lived here before the form layer was split (issue 21), served from their homes
__getattr__ = moved_names(
    __name__,
    {
        "SpaceTimeFunctionSpace": "dolfinx_st.integration.space",
        "SpaceTimeFunction": "dolfinx_st.integration.space",
        "CompiledSpaceTimeForm": "dolfinx_st.integration.compiled",
        "FormFactory": "dolfinx_st.integration.compiled",
        "assemble_scalar": "dolfinx_st.integration.compiled",
        "compile_forms": "dolfinx_st.integration.compiled",
        "check_quadrature_degree": "dolfinx_st.integration.compiled",
        "_time_basis": "dolfinx_st.integration.time_factorisation:time_basis",
        "_weighted_moments": "dolfinx_st.integration.fitted_weights:weighted_moments",
        "_monomials": "dolfinx_st.integration.fitted_weights:monomials",
    },
)
