r"""What each space-time measure integrates exactly (the README's table), one test per line.

The geometry is a planar front :math:`\Omega(t) = \{x < 0.3 + 0.2t\}` in the unit square,
moving at constant speed: :math:`\Theta_h = \mathrm{id}` (:math:`q_s = 1`) and the cut parts
of :math:`T\times I_n` are polytopes whose vertices move linearly in :math:`t`, so their
moments are computed exactly and the integrals of monomials :math:`x^a y^b t^c` are known
in closed form. Each statement is checked at its degree (error :math:`\le 10^{-12}`
relative) and, as a negative control, one degree above (error :math:`> 10^{-9}`): in
space with :math:`a + b = p + 1`, in time with :math:`c = r + 1`.
"""

from __future__ import annotations

import numpy as np
import pytest

from dolfinx_st import (
    assemble_scalar,
)
from dolfinx_st.geometry.slab import gauss_legendre

T0, T1 = 0.0, 0.5


def _front(x, t):
    return x[0] - 0.3 - 0.2 * t


def _edge(t):
    return 0.3 + 0.2 * t


def _time_integral(g):
    tau, w = gauss_legendre(40)
    t = T0 + (T1 - T0) * tau
    return float(np.sum(w * (T1 - T0) * g(t)))


def _exact(kind, a, b, c):
    r"""Closed forms of :math:`\int x^a y^b t^c` over the measure (unit square, front)."""
    if kind == "Q":
        return _time_integral(lambda t: t**c * _edge(t) ** (a + 1) / (a + 1)) / (b + 1)
    if kind == "end":
        return _edge(T1) ** (a + 1) / (a + 1) / (b + 1)
    if kind == "interface":
        return _time_integral(lambda t: t**c * _edge(t) ** a) / (b + 1)
    raise ValueError(kind)


def _relative_error(st, measure, kind, a, b, c):
    x = st.x
    value = assemble_scalar(st, x[0] ** a * x[1] ** b * st.t**c * measure)
    exact = _exact(kind, a, b, c)
    return abs(value - exact) / abs(exact)


# (measure, options, spatial degree p, time degree r, degree of the negative control in
# time): the table's lines. In time the fitted rules of the cut parts are exact to degree r
# and, on this front, beyond it: the cut measure has a density of low degree in tau, against
# which the r + 1 Gauss-Legendre points act like a Gauss rule (on the interface the density
# of the whole front is constant: exact to 2r + 1). Their negative control in time is taken
# where that ends: one point (r = 0) against t (dQ, a density of degree > 0) and against t^2
# (dGamma). The plain Gauss-Legendre parts (dQ with time_degree = 3: two points) fail one
# degree above.
CASES = [
    # default rules of SpaceTimeFunctionSpace(mapping, 2, 2): q = 2k_s + 2 = 6
    ("Q", {}, 6, 4, None),  # cut part: 2k_t + 1 = 5 fitted time points -> degree 4
    ("interface", {}, 6, 6, None),  # 2k_t + 3 = 7 fitted time points -> degree 6
    ("end", {}, 6, None, None),
    # own rules
    ("Q", {"degree": 3, "time_degree": 3}, 3, 3, 4),
    ("Q", {"degree": 4, "time_degree": 0}, 4, 0, 1),
    ("interface", {"degree": 4, "time_degree": 2}, 4, 2, None),
    ("interface", {"degree": 3, "time_degree": 0}, 3, 0, 2),
    ("end", {"metadata": {"quadrature_degree": 5}}, 5, None, None),
]


@pytest.mark.parametrize(("kind", "options", "p", "r", "time_control"), CASES)
def test_measure_exactness(planar_front_space, kind, options, p, r, time_control):
    st = planar_front_space
    measure = {"Q": st.dQ, "interface": st.dGamma, "end": st.dOmega_end}[kind]
    if options:
        measure = measure(**options)
    c = 0 if r is None else r
    # on the interface x = 0.3 + 0.2 t: x^a is of degree a in t, so only y carries space
    a, b = (0, p) if kind == "interface" else (p // 2, p - p // 2)
    assert _relative_error(st, measure, kind, a, b, c) <= 1e-12
    # negative controls one degree above
    a1, b1 = (0, p + 1) if kind == "interface" else (a + 1, b)
    assert _relative_error(st, measure, kind, a1, b1, c) > 1e-9
    if time_control is not None:
        assert _relative_error(st, measure, kind, a, b, time_control) > 1e-9


def test_measure_options_bad_input(planar_front_space):
    st = planar_front_space
    with pytest.raises(ValueError, match="degree"):
        st.dQ(degree=0)
    with pytest.raises(ValueError, match="time_degree"):
        st.dOmega_start(time_degree=2)
    with pytest.raises(ValueError, match="metadata"):
        st.dQ(metadata={"quadrature_rule": "GLL"})
    with pytest.raises(ValueError, match="differ"):
        st.dQ(degree=3, metadata={"quadrature_degree": 4})


def test_callable_on_a_measure_of_its_own_rule(planar_front_space):
    """``st.coefficient(f)`` is sampled on the measure's rule: it gives the UFL integrand's
    value on dQ(degree=3, time_degree=3), also on the cut part."""
    st = planar_front_space
    f = st.coefficient(lambda x, t: x[0] ** 2 * x[1] * t**3)
    measure = st.dQ(degree=3, time_degree=3)
    sampled = assemble_scalar(st, f * measure)
    assert sampled == pytest.approx(_exact("Q", 2, 1, 3), rel=1e-12)
    x = st.x
    assert sampled == pytest.approx(
        assemble_scalar(st, x[0] ** 2 * x[1] * st.t**3 * measure), rel=1e-13
    )
