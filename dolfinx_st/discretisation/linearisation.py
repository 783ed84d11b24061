r"""Gateaux derivatives of space-time forms, and the split of :math:`F` by its dependence on u.

:func:`derivative` is ``ufl.derivative`` for a
:class:`~dolfinx_st.integration.forms.SpaceTimeForm`: the derivative
:math:`F'(u)[\delta u]` along the trial function is time-factorised like a bilinear form
written by hand. :func:`split_by_dependence` sorts the terms of :math:`F(u; v)` into those free of
:math:`u_h`, those affine in it and the others, for
:class:`~dolfinx_st.discretisation.nonlinear.SpaceTimeNonlinearProblem`.
"""

from __future__ import annotations

from typing import Any

import ufl
from ufl.algorithms.apply_algebra_lowering import apply_algebra_lowering
from ufl.algorithms.apply_derivatives import apply_derivatives
from ufl.classes import Division, Product, Sum
from ufl.corealg.map_dag import map_expr_dag
from ufl.corealg.multifunction import MultiFunction

from dolfinx_st.integration.forms import SpaceTimeForm
from dolfinx_st.integration.space import SpaceTimeFunction, SpaceTimeFunctionSpace

__all__ = ["derivative"]


class _Substitute(MultiFunction):
    """Replace sub-expressions (not only terminals) of a UFL expression."""

    def __init__(self, mapping: dict[Any, Any]):
        super().__init__()
        self.mapping = mapping

    def expr(self, o: Any, *operands: Any) -> Any:
        hit = self.mapping.get(o)
        return hit if hit is not None else self.reuse_if_untouched(o, *operands)

    def terminal(self, o: Any) -> Any:
        return self.mapping.get(o, o)


def _value_nodes(u: SpaceTimeFunction) -> tuple[Any, Any]:
    r"""The UFL nodes :math:`\sum_m \psi_m \hat u_m`, :math:`\sum_m \partial_t\psi_m \hat u_m`.

    Returns:
        ``(value, time derivative)`` as ``u.value`` and ``st.dt`` write them.
    """
    st = u.space
    return (
        ufl.dot(st.time_basis_values, u.coefficients),
        ufl.dot(st.time_basis_derivatives, u.coefficients),
    )


class _Linearisation:
    r"""One integrand written in two scalar placeholders :math:`U = \hat u(\tau)`, :math:`U_t`.

    ``u.value`` and ``st.dt(u.value)`` (and their ``st.grad``) enter every form through the
    nodes :math:`\psi\cdot\hat u` and :math:`\psi'\cdot\hat u`; with these replaced by two
    scalar coefficients the Gateaux derivative is one in two scalar directions, which are
    then replaced by the trial function's value and time derivative, so that the
    derivative is time-factorised like a bilinear form written by hand.
    """

    def __init__(self, e: Any, u: SpaceTimeFunction):
        st = u.space
        self.u = u
        self.placeholders = [ufl.Coefficient(st.scalar_space) for _ in range(2)]
        self.directions = [ufl.Coefficient(st.scalar_space) for _ in range(2)]
        value, rate = _value_nodes(u)
        self.nodes = (value, rate)
        substituted = map_expr_dag(
            _Substitute({value: self.placeholders[0], rate: self.placeholders[1]}), ufl.as_ufl(e)
        )
        coefficients = ufl.algorithms.extract_coefficients(substituted)
        # u enters otherwise (e.g. through u.coefficients itself): the blocked derivative
        self.blocked = u.coefficients in coefficients
        self.expression = apply_algebra_lowering(substituted if not self.blocked else e)
        self.depends = self.blocked or any(p in coefficients for p in self.placeholders)

    def derivative(self, direction: SpaceTimeFunction | None) -> Any:
        """The Gateaux derivative along the trial function (None) or a function."""
        st = self.u.space
        if self.blocked:
            if direction is None:
                argument: Any = ufl.TrialFunction(st.V)
            else:
                argument = direction.coefficients
            return apply_derivatives(
                ufl.derivative(
                    apply_algebra_lowering(self.expression), self.u.coefficients, argument
                )
            )
        d = sum(
            ufl.derivative(self.expression, p, w)
            for p, w in zip(self.placeholders, self.directions, strict=True)
        )
        d = apply_derivatives(d)
        if direction is None:
            trial = ufl.TrialFunction(st.V)
            targets = (
                ufl.dot(st.trial_basis.value, trial),
                ufl.dot(st.trial_basis.derivative, trial),
            )
        else:
            targets = _value_nodes(direction)
        return ufl.replace(
            d,
            {
                **dict(zip(self.placeholders, self.nodes, strict=True)),
                **dict(zip(self.directions, targets, strict=True)),
            },
        )

    def affine(self, d: Any) -> bool:
        """Whether the integrand is affine in u: its derivative ``d`` is free of u."""
        if self.blocked:
            return self.u.coefficients not in ufl.algorithms.extract_coefficients(d)
        return not any(
            c in ufl.algorithms.extract_coefficients(d)
            for c in (self.u.coefficients, *self.placeholders)
        )

    def at_zero(self) -> Any:
        """The integrand at u = 0 (for an affine integrand: its part without u)."""
        if self.blocked:
            zero = ufl.as_vector([0.0] * self.u.space.num_time_dofs)
            return apply_derivatives(ufl.replace(self.expression, {self.u.coefficients: zero}))
        zero = ufl.as_ufl(0.0)
        return apply_derivatives(
            ufl.replace(self.expression, dict.fromkeys(self.placeholders, zero))
        )


def expanded_terms(e: Any, limit: int = 64) -> list[Any]:
    """The terms of an integrand: its sums split and products of sums multiplied out."""
    if isinstance(e, Sum):
        return [t for o in e.ufl_operands for t in expanded_terms(o, limit)]
    if isinstance(e, Product):
        left, right = (expanded_terms(o, limit) for o in e.ufl_operands)
        if len(left) * len(right) <= limit and len(left) * len(right) > 1:
            return [a * b for a in left for b in right]
    if isinstance(e, Division):
        numerator, denominator = e.ufl_operands
        parts = expanded_terms(numerator, limit)
        if len(parts) > 1:
            return [t / denominator for t in parts]
    return [e]


def _is_zero(e: Any) -> bool:
    return isinstance(e, ufl.constantvalue.Zero)


def _blocked_trial(e: Any, st: SpaceTimeFunctionSpace) -> Any:
    r"""The trial function's time factors written blocked, :math:`\psi\cdot\hat w`.

    A form's time factorisation needs the trial function to enter only through
    ``st.trial_function()``; where one term has the blocked trial function (a derivative
    along ``u.coefficients``), every term of that form is written blocked (the same values
    at every time point).
    """
    return ufl.replace(
        e,
        {
            st.trial_basis.value: st.time_basis_values,
            st.trial_basis.derivative: st.time_basis_derivatives,
        },
    )


def derivative(
    form: SpaceTimeForm, u: SpaceTimeFunction, direction: SpaceTimeFunction | None = None
) -> SpaceTimeForm:
    r"""The Gateaux derivative :math:`F'(u)[\delta u]` of a space-time form in ``u``.

    Like ``ufl.derivative`` for :class:`~dolfinx_st.integration.forms.SpaceTimeForm`:
    the derivative of each integrand along :math:`\delta u` = ``st.trial_function()``
    (``direction`` None; the result is bilinear and time-factorised like a form written
    with ``st.trial_function()``, :math:`\partial_t\delta u` included) or along a
    :class:`~dolfinx_st.integration.forms.SpaceTimeFunction` ``direction`` (the result has
    the rank of ``form``). ``u`` must enter through ``u.value`` (with ``st.grad`` and
    ``st.dt`` of it); a form that uses ``u.coefficients`` otherwise is differentiated
    along the blocked trial function (correct, but assembled without the time
    factorisation).

    Args:
        form: :math:`F(u; v)`, a space-time form in ``u``.
        u: The function :math:`u` of the linearisation point.
        direction: :math:`\delta u`; None: the trial function.

    Returns:
        The derivative as a space-time form on the same measures.
    """
    if not isinstance(form, SpaceTimeForm):
        raise TypeError(f"derivative needs a SpaceTimeForm, got {type(form).__name__}")
    if not isinstance(u, SpaceTimeFunction):
        raise TypeError(
            f"derivative is taken in a SpaceTimeFunction (st.function()), got {type(u).__name__}"
        )
    integrands = {}
    blocked = False
    for kind, e in form.integrands.items():
        lin = _Linearisation(e, u)
        blocked = blocked or lin.blocked
        d = lin.derivative(direction)
        if not _is_zero(d):
            integrands[kind] = d
    if blocked and direction is None:
        integrands = {kind: _blocked_trial(e, u.space) for kind, e in integrands.items()}
    return SpaceTimeForm(integrands)


def split_by_dependence(form: SpaceTimeForm, u: SpaceTimeFunction) -> dict[str, dict[str, Any]]:
    r"""Sort the terms of :math:`F` by how they depend on u.

    Returns ``constant`` (free of u, with the affine terms at u = 0), ``linear`` (the
    derivative of the affine terms), ``nonlinear`` (the other terms) and ``jacobian``
    (their derivative), each ``{measure: integrand}``.
    """
    out: dict[str, dict[str, Any]] = {
        key: {} for key in ("constant", "linear", "nonlinear", "jacobian")
    }

    def add(key: str, kind: str, e: Any) -> None:
        if _is_zero(e):
            return
        group = out[key]
        group[kind] = group[kind] + e if kind in group else e

    blocked = {"linear": False, "jacobian": False}
    for kind, integrand in form.integrands.items():
        for term in expanded_terms(integrand):
            lin = _Linearisation(term, u)
            if not lin.depends:
                add("constant", kind, term)
                continue
            d = lin.derivative(None)
            group = "linear" if lin.affine(d) else "jacobian"
            blocked[group] = blocked[group] or lin.blocked
            add(group, kind, d)
            if group == "linear":
                add("constant", kind, lin.at_zero())
            else:
                add("nonlinear", kind, term)
    for group, is_blocked in blocked.items():
        if is_blocked:
            out[group] = {k: _blocked_trial(e, u.space) for k, e in out[group].items()}
    return out


def depends_on(e: Any, u: SpaceTimeFunction) -> bool:
    """Whether the UFL expression ``e`` contains the coefficients of ``u``."""
    return u.coefficients in ufl.algorithms.extract_coefficients(e)
