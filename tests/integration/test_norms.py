r"""``SquaredNorm``: :math:`\int |w|^2` nonnegative on every part, exact on its polynomials.

On the planar front of ``test_exactness.py`` (:math:`\Theta_h = \mathrm{id}`, closed-form
integrals):

- exact (1e-12) for :math:`w` in :math:`P^p(\hat x)\otimes P^r(\tau)` on ``dQ``,
  ``dOmega_end`` and ``dGamma``;
- for :math:`w = e^{\lambda(x - 0.3 - 0.2t)}`, growing outside the domain, the fitted rule
  gives a negative :math:`\int\!\!\int w^2` at :math:`\lambda = 20` (measured -2.2e-2 where
  the value is 1.25e-2); the squared norm stays nonnegative on every part; at
  :math:`\lambda = 5` it is within 1e-4 of the value;
- the DG solver's ``error_functionals="nonnegative"`` gives the fitted errors (at
  circle_updown k = 2 levels 3 and 4 both are within 1e-8 of a rule of degree 12-14, the
  fitted ones 6e-7 (e_T) and 3e-5 (e_H1) off);
- the compiled cut-part kernel equals the eigen-decomposition's :math:`b^T G^+ b`, also on
  rank-deficient Gram matrices.
"""

from __future__ import annotations

import warnings

from mpi4py import MPI

import numpy as np
import pytest
import ufl
from test_exactness import T1, _edge, _exact, _time_integral

from dolfinx_st import (
    SpaceTimeFunctionSpace,
    SpaceTimeMapping,
    assemble_scalar,
    create_box_mesh,
    time_slabs,
)
from dolfinx_st.integration.norms import SquaredNorm


@pytest.mark.parametrize("kind", ["Q", "end", "interface"])
def test_squared_norm_is_exact_on_its_polynomials(planar_front_space, kind):
    st = planar_front_space
    x = st.x
    measure = {"Q": st.dQ, "end": st.dOmega_end, "interface": st.dGamma}[kind]
    norm = SquaredNorm(st, x[0] * x[1] ** 2 * st.t**2, measure)
    assert norm.degrees == ((3, 2) if kind == "Q" else (3, 0) if kind == "end" else (3, 3))
    t_factor = T1**4 if kind == "end" else 1.0  # dOmega_end: t = T1
    a, b = 2, 4
    if kind == "interface":  # x = 0.3 + 0.2 t on the front: x^2 t^4 as a function of t
        exact = _time_integral(lambda t: _edge(t) ** 2 * t**4) / (b + 1)
    else:
        exact = _exact(kind, a, b, 4) * t_factor
    assert norm.assemble() == pytest.approx(exact, rel=1e-12)


def _steep(st, lam):
    x = st.x
    return ufl.exp(lam * (x[0] - 0.3 - 0.2 * st.t)) * (1.0 + 0.0 * x[1])


def test_squared_norm_stays_nonnegative_where_the_fitted_rule_does_not(planar_front_space):
    st = SpaceTimeFunctionSpace(planar_front_space.mapping, 1, 1)  # the rule of degree 4
    st.update()
    w = _steep(st, 20.0)
    assert assemble_scalar(st, w * w * st.dQ) < 0.0  # the fitted rule's failure
    for measure in (st.dQ, st.dOmega_end, st.dOmega_start, st.dGamma):
        parts = SquaredNorm(st, w, measure).parts()
        assert parts["inside"] >= 0.0
        assert parts["cut"] >= 0.0


def test_squared_norm_of_a_smooth_function(planar_front_space):
    st = planar_front_space
    exact = _time_integral(lambda t: (1.0 - np.exp(-10.0 * _edge(t))) / 10.0)
    assert SquaredNorm(st, _steep(st, 5.0), st.dQ).assemble() == pytest.approx(exact, rel=1e-4)


def test_dg_nonnegative_error_functionals():
    r"""circle_updown k = 2 level 1: the nonnegative e_T^2, e_H1^2 equal the fitted ones to
    1e-3 and 1e-2 (level 1 is coarse; the cut cells carry much of the error)."""
    from dolfinx_st.app.cases import load_case
    from dolfinx_st.app.solve import case_mesh
    from dolfinx_st.discretisation.convection_diffusion import SpaceTimeConvectionDiffusion

    case = load_case("circle_updown")
    mesh = case_mesh(case, MPI.COMM_WORLD, 1)
    results = {}
    for route in ("fitted", "nonnegative"):
        mapping = SpaceTimeMapping(mesh, 2, 2, distance_limiter=0.5)
        solver = SpaceTimeConvectionDiffusion(mapping, case, 2, 2, error_functionals=route)
        h1 = 0.0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            for slab in time_slabs(case.t_end, case.num_slabs(1), 2):
                r = solver.step(slab)
                assert r.error_end_squared >= 0.0 and r.gradient_error_squared >= 0.0
                h1 += r.gradient_error_squared
        results[route] = (r.error_end_squared, h1)
    # e_T: 0.0521779 (nonnegative), 0.0521753 (fitted), 0.0521786 on a rule of degree 14
    assert results["nonnegative"][0] == pytest.approx(results["fitted"][0], rel=1e-3)
    assert results["nonnegative"][1] == pytest.approx(results["fitted"][1], rel=1e-2)
    with pytest.raises(ValueError, match="error_functionals"):
        SpaceTimeConvectionDiffusion(
            SpaceTimeMapping(mesh, 2, 2), case, 2, 2, error_functionals="positive"
        )


def test_projection_nonnegative_error_functionals():
    r"""Kite, k = 2, level 1, FE blending: ``error_functionals="nonnegative"`` gives the
    fitted L2(Omega_h(T)) error to 4e-3 in the square (measured 1.8e-3; the paper's table is
    kept to 1 %) by the projection, and L2(Q_h) on the fitted rule where no slab's cut part
    is negative (none here: equal to the fitted route), nonnegative on every slab."""
    from dolfinx_st import load_case
    from dolfinx_st.discretisation.projection import SpaceTimeL2Projection

    case = load_case("kite")
    mesh = create_box_mesh(MPI.COMM_WORLD, *case.box, case.mesh_size(1))
    totals = {}
    for route in ("fitted", "nonnegative"):
        mapping = SpaceTimeMapping(mesh, 2, 2)
        projection = SpaceTimeL2Projection(mapping, 2, 2, error_functionals=route)
        err_q = 0.0
        for slab in time_slabs(case.t_end, case.num_slabs(1), 2):
            mapping.update(case.levelset, slab)
            r = projection.solve(case.solution)
            assert r.error_squared >= 0.0 and r.final_error_squared >= 0.0
            assert not r.guarded_error
            err_q += r.error_squared
        totals[route] = (err_q, r.final_error_squared)
    assert totals["nonnegative"][0] == pytest.approx(totals["fitted"][0], rel=1e-12)
    assert totals["nonnegative"][1] == pytest.approx(totals["fitted"][1], rel=4e-3)
    assert totals["nonnegative"][1] != totals["fitted"][1]


def _pseudo_inverse_value(mu, v, space_basis, time_basis, cutoff):
    """b^T G^+ b by eigh, the definition the compiled kernel must reproduce."""
    phi = np.einsum("sa,tb->tsba", space_basis, time_basis).reshape(
        -1, space_basis.shape[1] * time_basis.shape[1]
    )
    out = []
    for c in range(mu.shape[1]):
        weights = mu[:, c, :].ravel()
        gram = phi.T @ (weights[:, None] * phi)
        rhs = np.stack([phi.T @ (weights * v[i, :, c, :].ravel()) for i in range(v.shape[0])])
        lam, vecs = np.linalg.eigh(gram)
        keep = lam > cutoff[c]
        coords = rhs @ vecs[:, keep]
        out.append(np.sum(coords**2 / lam[keep]))
    return np.array(out)


def test_compiled_cut_projection_is_the_pseudo_inverse_value():
    r"""The pivoted-Cholesky kernel gives :math:`b^T G^+ b` of the eigen-decomposition: to
    1e-12 on full-rank Gram matrices, and on rank-deficient ones (points with zero weight,
    a function of the basis that vanishes on all weighted points) where the cut-off drops
    the null directions; the value never exceeds :math:`\sum \mu v^2` (Bessel)."""
    from dolfinx_st.integration._cut_projection import projected_squares

    rng = np.random.default_rng(3)
    n_t, n_c, n_s, n_p, n_r = 5, 7, 12, 6, 3
    space_basis = rng.standard_normal((n_s, n_p))
    time_basis = rng.standard_normal((n_t, n_r))
    mu = rng.uniform(0.1, 1.0, (n_t, n_c, n_s))
    v = rng.standard_normal((2, n_t, n_c, n_s))
    cutoff = np.full(n_c, 1e-10)
    value = projected_squares(mu, v, space_basis, time_basis, cutoff)
    assert np.allclose(
        value, _pseudo_inverse_value(mu, v, space_basis, time_basis, cutoff), rtol=1e-12
    )
    assert np.all(value <= np.einsum("tcs,itcs->c", mu, v**2) * (1 + 1e-12))
    # rank-deficient: only 4 of 12 points weighted -> rank <= 4 * 5 < 18
    mu[:, :, 4:] = 0.0
    value = projected_squares(mu, v, space_basis, time_basis, cutoff)
    reference = _pseudo_inverse_value(mu, v, space_basis, time_basis, cutoff)
    assert np.allclose(value, reference, rtol=1e-8)
    assert np.all(value <= np.einsum("tcs,itcs->c", mu, v**2) * (1 + 1e-10))


def test_squared_norm_degrees_are_bounded_by_the_rule(planar_front_space):
    st = planar_front_space
    norm = SquaredNorm(st, st.x[0], st.dQ, degrees=(1, 0))
    assert norm.degrees == (1, 0)
    with pytest.raises(ValueError, match="projection's degrees"):
        SquaredNorm(st, st.x[0], st.dQ, degrees=(st.quadrature_degree, 0))


def test_error_functionals_route_by_dimension():
    """``"auto"``: the nonnegative route in 2D, the fitted one in 3D (cost); explicit wins."""
    from dolfinx_st.integration.norms import resolve_error_functionals

    assert resolve_error_functionals("auto", 2) == "nonnegative"
    assert resolve_error_functionals("auto", 3) == "fitted"
    assert resolve_error_functionals("nonnegative", 3) == "nonnegative"
    assert resolve_error_functionals("fitted", 2) == "fitted"
    with pytest.raises(ValueError, match="error_functionals"):
        resolve_error_functionals("positive", 2)


def test_fitted_parts_split_the_functional(planar_front_space):
    """``fitted_parts``: inside (positive rules) + cut = the functional; on the steep w the
    fitted cut part is the negative one (what the guarded routes replace)."""
    from dolfinx_st.integration.compiled import CompiledSpaceTimeForm
    from dolfinx_st.integration.norms import fitted_parts

    st = SpaceTimeFunctionSpace(planar_front_space.mapping, 1, 1)
    st.update()
    w = _steep(st, 20.0)
    form = CompiledSpaceTimeForm(st, w * w * st.dQ)
    parts = fitted_parts(form)
    assert parts["inside"] >= 0.0 > parts["cut"]
    assert parts["inside"] + parts["cut"] == pytest.approx(assemble_scalar(st, form), rel=1e-12)


def test_projection_guard_replaces_a_negative_cut_part(planar_front_space):
    """The projection's nonnegative route: where the fitted cut part of L2(Q_h) is negative
    (a steep target on the rule of degree 4), the slab takes the SquaredNorm value (>= 0)."""
    from dolfinx_st.discretisation.projection import SpaceTimeL2Projection

    def steep(x, t):
        return np.exp(20.0 * (x[0] - 0.3 - 0.2 * t))

    results = {}
    for route in ("fitted", "nonnegative"):
        projection = SpaceTimeL2Projection(
            planar_front_space.mapping, 1, 1, quadrature_degree=2, error_functionals=route
        )
        results[route] = projection.solve(steep)
    assert results["fitted"].error_squared < 0.0
    assert results["nonnegative"].guarded_error
    assert results["nonnegative"].error_squared > 0.0
    assert not results["fitted"].guarded_error
