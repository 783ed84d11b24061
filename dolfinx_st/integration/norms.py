r"""Squared norms that cannot come out negative: :math:`\int |w|^2` over a slab measure.

The fitted weights of the cut parts are partly negative (about a third of them), so
``assemble_scalar(st, w**2 * st.dQ)`` can be negative on a cut slab when :math:`w` is not a
polynomial of the rule's degree. :class:`SquaredNorm` integrates :math:`|w|^2` with

- the plain Gauss rules (positive weights) on the inside parts;
- on each cut cell :math:`K` (the cut part of :math:`T\times I_n`, or of :math:`T` at
  :math:`t_{n-1}`, :math:`t_n`, or :math:`\Gamma_h\cap T`), the :math:`L^2(K)` projection
  :math:`\Pi v` of :math:`v = w\sqrt{J}` (:math:`J` the mapped measure:
  :math:`|\det\nabla\Theta_h|`, times the Nanson factor on :math:`\Gamma_h`; :math:`w` and
  :math:`J` are read at the fitted rule's points) onto :math:`P = P^p(\hat x)\otimes
  P^r(\tau)`, :math:`p = \lfloor q/2\rfloor`, :math:`r = \lfloor (n_t - 1)/2\rfloor`, and
  the value :math:`\int_K (\Pi v)^2 = b^T G^{+} b` with the Gram matrix
  :math:`G_{ab} = \int_K \varphi_a\varphi_b` and :math:`b_a = \int_K v\varphi_a`, both by the
  fitted rule (eigenvalues below :math:`10^{-12}\lambda_{\max}` dropped).

The fitted rule is exact on :math:`P^{2p}\otimes P^{2r}` (degree :math:`q` in
:math:`\hat x`, :math:`n_t - 1` in :math:`\tau`), so :math:`G` is the exact Gram matrix
(positive semi-definite) and every cut cell contributes :math:`b^T G^+ b \ge 0`: the
result is nonnegative on every slab and part. It is exact wherever :math:`v` lies in
:math:`P` (e.g. :math:`w` a polynomial on undeformed cells) and misses
:math:`\int_K (v - \Pi v)^2` otherwise (Bessel: it never exceeds the exact cut part when
:math:`b` is exact), of order :math:`h^{2(p+1)}` relative to :math:`\int_K |w|^2` for smooth
:math:`w`.
"""

from __future__ import annotations

from typing import Any

from mpi4py import MPI

import basix.ufl
import numpy as np
import ufl
from dolfinx import fem

from dolfinx_st.integration._cut_projection import projected_squares
from dolfinx_st.integration.compiled import (
    CompiledSpaceTimeForm,
    FormFactory,
    compile_forms,
    part_integral,
)
from dolfinx_st.integration.fitted_weights import moment_exponents, monomials
from dolfinx_st.integration.forms import Part, SpaceTimeMeasure
from dolfinx_st.integration.space import SpaceTimeFunctionSpace

__all__ = ["ERROR_FUNCTIONALS", "SquaredNorm", "fitted_parts", "resolve_error_functionals"]

ERROR_FUNCTIONALS = ("auto", "nonnegative", "fitted")
"""The error-functional routes of the solvers and studies (:func:`resolve_error_functionals`)."""


def _local_parts(form: CompiledSpaceTimeForm, cut: bool = True) -> tuple[float, float]:
    """This rank's inside and cut contributions of a compiled functional on the slab."""
    inside = cut_value = 0.0
    for evaluation in form.evaluations():
        is_cut = evaluation.part.part == Part.CUT
        if is_cut and not cut:
            continue
        value = float(np.real(fem.assemble_scalar(evaluation.form))) * evaluation.time_weight
        if is_cut:
            cut_value += value
        else:
            inside += value
    return inside, cut_value


def fitted_parts(form: CompiledSpaceTimeForm) -> dict[str, float]:
    r"""``{"inside": ..., "cut": ...}`` of a functional on the current slab, all ranks.

    The inside parts are on plain Gauss rules (positive weights); the cut part is on the
    fitted rule, whose weights are partly negative, so for a nonnegative integrand only the
    cut part can come out negative (collective).
    """
    local = np.array(_local_parts(form))
    total = form.space.mesh.comm.allreduce(local, op=MPI.SUM)
    return {"inside": float(total[0]), "cut": float(total[1])}


def resolve_error_functionals(choice: str, tdim: int) -> str:
    r"""The route of the reported error functionals: ``"nonnegative"`` or ``"fitted"``.

    ``"auto"`` is ``"nonnegative"`` (:class:`SquaredNorm`: nonnegative on every slab) in 2D
    and ``"fitted"`` (the fitted cut-cell rule, partly negative weights) in 3D, where the
    cut parts' projection costs as much as the solve: at sphere3d k = 2 level 2 on 2 ranks
    the errors stage took 52.8 s of a 110 s level (the Gram matrices have N = 100 functions
    per cut cell for :math:`e_{H^1}`, on rules of 140 and more points).

    Raises:
        ValueError: An unknown choice.
    """
    if choice not in ERROR_FUNCTIONALS:
        raise ValueError(f"error_functionals must be one of {ERROR_FUNCTIONALS}, got {choice!r}")
    if choice == "auto":
        return "nonnegative" if tdim <= 2 else "fitted"
    return choice


CUTOFF = 1e-6
"""Relative eigenvalue cut-off of the cut cells' Gram matrices (see :class:`SquaredNorm`)."""


class SquaredNorm:
    r""":math:`\int |w|^2` over one measure of a slab, nonnegative on every part (module doc).

    Args:
        space: The space-time space of the forms.
        w: UFL expression, scalar or vector (e.g. ``uh.value - u`` or a gradient error).
        measure: One of the space's measures, possibly with its own rule
            (``st.dOmega_end(degree=8)``).

    Call :meth:`assemble` on each slab (collective); :meth:`parts` gives the inside and
    cut contributions separately.
    """

    def __init__(
        self,
        space: SpaceTimeFunctionSpace,
        w: Any,
        measure: SpaceTimeMeasure,
        degrees: tuple[int, int] | None = None,
    ):
        """Compile the inside functional and the cut part's point-value forms once."""
        st = space
        self.space = st
        self.measure = measure
        w = ufl.as_ufl(w)
        self.w = w
        """The integrand's root :math:`w` (UFL)."""
        components = [w] if w.ufl_shape == () else [w[i] for i in range(w.ufl_shape[0])]
        if w.ufl_shape not in ((),) and len(w.ufl_shape) != 1:
            raise ValueError("SquaredNorm takes a scalar or a vector expression")
        self._inside: CompiledSpaceTimeForm | None = None
        base = measure.base
        if base != "interface":
            self._inside = CompiledSpaceTimeForm(st, ufl.inner(w, w) * measure)
        # the cut part: w_i and 1 times the measure's factors at the fitted rule's points,
        # as linear forms in a test function of the quadrature space (one entry per point)
        rules = st.rule_set(st.own_degree(measure))
        # one blocked quadrature space (a slot per component and one for J c_q): one
        # assembly per time point gives every value, with the Jacobian factors once
        entries = [*components, ufl.as_ufl(1.0)]
        element = basix.ufl.quadrature_element(
            st.mesh.basix_cell(),
            value_shape=(len(entries),),
            scheme="default",
            degree=2 * rules.degree,
        )
        self._values_space = fem.functionspace(st.mesh, element)
        psi = ufl.TestFunction(self._values_space)
        integrals = [
            ufl.replace(part_integral(st, measure, Part.CUT, e), {rules.weight: psi[i]})
            for i, e in enumerate(entries)
        ]
        form: ufl.Form = integrals[0]
        for integral in integrals[1:]:
            form = form + integral
        (compiled,) = compile_forms(st.mesh.comm, [form])
        self._factory = FormFactory(compiled)
        used = set(form.coefficients())
        self._coefficients = [
            c for c in st.coefficients if any(f in used for f in c.all_functions())
        ]
        points = rules.points[Part.CUT]
        self._reference_weights = rules.weights[Part.CUT]
        rule = st.rule_of(measure)
        self._time_points = 1 if base in ("start", "end") else rule.cut
        bounds = (rule.degree // 2, (self._time_points - 1) // 2)
        if degrees is None:
            degrees = bounds
        if not all(0 <= d <= b for d, b in zip(degrees, bounds, strict=True)):
            raise ValueError(
                f"the projection's degrees {degrees} must lie in [0, {bounds}] (the rule of "
                f"the measure integrates the Gram matrix exactly up to there): raise the "
                "measure's degree or time_degree, or lower the degrees"
            )
        p = int(degrees[0])
        alphas = moment_exponents(st.space.tdim, p)
        # a basis orthonormal on the whole reference cell (its plain rule): G = I there
        values = monomials(points, alphas)
        weights = rules.weights[Part.CUT]
        _, r = np.linalg.qr(np.sqrt(weights)[:, None] * values)
        self._space_basis = np.linalg.solve(r.T, values.T).T  # (n_q, N_p)
        self.degrees = (p, int(degrees[1]))
        """The projection's degrees :math:`(p, r)` in :math:`\\hat x` and :math:`\\tau`."""

    def _time_measure(self) -> float:
        """The time weight that the fitted rule's weights carry (1 at one time point)."""
        if self._time_points == 1:
            return 1.0
        return float(self.space.mapping.current_slab().dt)

    def parts(self) -> dict[str, float]:
        """``{"inside": ..., "cut": ...}`` on the current slab, all ranks (collective)."""
        st = self.space
        inside = 0.0
        if self._inside is not None:
            inside = _local_parts(self._inside, cut=False)[0]
        cut = self._cut_value()
        comm = st.mesh.comm
        total = comm.allreduce(np.array([inside, cut]), op=MPI.SUM)
        return {"inside": float(total[0]), "cut": float(total[1])}

    def assemble(self) -> float:
        r""":math:`\int |w|^2` on the current slab, all ranks (collective); :math:`\ge 0`."""
        parts = self.parts()
        return parts["inside"] + parts["cut"]

    def _cut_value(self) -> float:
        st = self.space
        quadrature = st.quadrature
        pq = quadrature[self.measure, Part.CUT]
        cells = pq.cells
        form = self._factory(st.mesh, {int(Part.CUT): cells})
        samples = quadrature.sample(pq, self._coefficients)
        if cells.size == 0:
            return 0.0
        nq = self._reference_weights.size
        space = self._values_space
        blocks = space.dofmap.list[cells].ravel()
        n_values = space.dofmap.index_map_bs
        size = space.dofmap.index_map.size_local + space.dofmap.index_map.num_ghosts
        vector = np.zeros(size * n_values)
        values = np.empty((n_values, pq.table.t.size, cells.size, nq))
        for j in range(pq.table.t.size):
            quadrature.prepare(pq, j, self._coefficients, samples)
            vector[:] = 0.0
            fem.assemble_vector(vector, form)  # type: ignore[arg-type]
            values[:, j] = vector.reshape(-1, n_values)[blocks].T.reshape(n_values, cells.size, nq)
        ones = values[-1]  # J * c_q, with c_q = w_q |det J_T| (and the time scale 1)
        measure = (
            self._reference_weights[None, :]
            * np.abs(np.linalg.det(st.space.jacobians[cells]))[:, None]
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            root = np.sqrt(np.maximum(ones / measure[None], 0.0))
            v = np.where(ones != 0.0, values[:-1] / ones, 0.0) * root  # (comp, n_t, n, n_q)
        tau = pq.table.tau
        weights = pq.weights
        assert weights is not None
        # the L2(cut part) projection onto P^p x P^r: Gram matrix G and right-hand sides b
        # by the fitted rule (exact for G), value b^T G^+ b = int (Pi v)^2 >= 0
        time_basis = np.asarray(
            np.polynomial.legendre.legvander(2 * tau - 1, self.degrees[1])
            * np.sqrt(2 * np.arange(self.degrees[1] + 1) + 1),
            dtype=np.float64,
        )  # (t, R), orthonormal on [0, 1]
        mu = weights * measure[None]  # (t, c, s)
        # the full cell's Gram matrix is |det J_T| |I_n| I: drop directions of the cut part
        # below CUTOFF of it (functions that live outside the cut part)
        scale = np.abs(np.linalg.det(st.space.jacobians[cells])) * self._time_measure()
        return float(
            np.sum(projected_squares(mu, v, self._space_basis, time_basis, CUTOFF * scale))
        )
