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

import numpy as np
import ufl
from dolfinx import fem

from dolfinx_st.integration.compiled import (
    CompiledSpaceTimeForm,
    FormFactory,
    compile_forms,
    part_integral,
)
from dolfinx_st.integration.fitted_weights import moment_exponents, monomials
from dolfinx_st.integration.forms import Part, SpaceTimeMeasure
from dolfinx_st.integration.space import SpaceTimeFunctionSpace

__all__ = ["SquaredNorm"]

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

    def __init__(self, space: SpaceTimeFunctionSpace, w: Any, measure: SpaceTimeMeasure):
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
        psi = ufl.TestFunction(rules.spaces[Part.CUT])
        forms = []
        for e in [*components, ufl.as_ufl(1.0)]:
            f = part_integral(st, measure, Part.CUT, e)
            forms.append(ufl.replace(f, {rules.weight: psi}))
        compiled = compile_forms(st.mesh.comm, forms)
        self._factories = [FormFactory(c) for c in compiled]
        used = set().union(*(set(f.coefficients()) for f in forms))
        self._coefficients = [
            c for c in st.coefficients if any(f in used for f in c.all_functions())
        ]
        self._space_cut = rules.spaces[Part.CUT]
        points = rules.points[Part.CUT]
        self._reference_weights = rules.weights[Part.CUT]
        rule = st.rule_of(measure)
        p = rule.degree // 2
        alphas = moment_exponents(st.space.tdim, p)
        # a basis orthonormal on the whole reference cell (its plain rule): G = I there
        values = monomials(points, alphas)
        weights = rules.weights[Part.CUT]
        _, r = np.linalg.qr(np.sqrt(weights)[:, None] * values)
        self._space_basis = np.linalg.solve(r.T, values.T).T  # (n_q, N_p)
        self._time_points = 1 if base in ("start", "end") else rule.cut
        self.degrees = (p, (self._time_points - 1) // 2)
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
            for evaluation in self._inside.evaluations():
                if evaluation.part.part == Part.CUT:
                    continue
                inside += float(np.real(fem.assemble_scalar(evaluation.form))) * (
                    evaluation.time_weight
                )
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
        forms = [f(st.mesh, {int(Part.CUT): cells}) for f in self._factories]
        samples = quadrature.sample(pq, self._coefficients)
        if cells.size == 0:
            return 0.0
        dofs = pq.quadrature_dofs
        nq = self._reference_weights.size
        size = self._space_cut.dofmap.index_map.size_local
        size += self._space_cut.dofmap.index_map.num_ghosts
        times = range(pq.table.t.size)
        values = np.zeros((len(forms), len(times), cells.size, nq))
        for j in times:
            quadrature.prepare(pq, j, self._coefficients, samples)
            for i, form in enumerate(forms):
                vector = np.zeros(size)
                fem.assemble_vector(vector, form)  # type: ignore[arg-type]
                values[i, j] = vector[dofs].reshape(cells.size, nq)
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
        time_basis = np.polynomial.legendre.legvander(2 * tau - 1, self.degrees[1]) * np.sqrt(
            2 * np.arange(self.degrees[1] + 1) + 1
        )  # (t, R), orthonormal on [0, 1]
        phi = np.einsum("sa,tb->tsab", self._space_basis, time_basis).reshape(
            tau.size, nq, -1
        )  # (t, s, N)
        mu = (weights * measure[None]).transpose(1, 0, 2).reshape(cells.size, -1)  # (c, m)
        phi = phi.reshape(-1, phi.shape[-1])  # (m, N), m = (t, s)
        gram = np.matmul(phi.T[None] * mu[:, None, :], phi)  # (c, N, N)
        weighted = v.transpose(2, 0, 1, 3).reshape(cells.size, v.shape[0], -1) * mu[:, None]
        rhs = np.matmul(weighted, phi)  # (c, comp, N)
        lam, vecs = np.linalg.eigh(gram)
        # the full cell's Gram matrix is |det J_T| |I_n| I: drop directions of the cut part
        # below CUTOFF of it (functions that live outside the cut part)
        scale = np.abs(np.linalg.det(st.space.jacobians[cells])) * self._time_measure()
        keep = lam > CUTOFF * scale[:, None]
        coords = np.einsum("cak,cia->cik", vecs, rhs)  # (c, comp, N): b in the eigenbasis
        inverse = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)  # (c, N)
        return float(np.einsum("cia,ca->", coords**2, inverse))
