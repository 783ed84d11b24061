r"""UFL front end: space-time integrals over :math:`Q_h^n` assembled by dolfinx (SPEC §6).

Route: moment fitting on a fixed rule. Per slab, the time points are the Gauss–Legendre
points :math:`\tau_j` of :math:`I_n` and the spatial points the basix default rule of degree
:math:`2p` on every cell. On each cut cell, weights :math:`W_{j,q}` on these points are
fitted to the moments of :math:`Q^{lin} \cap (T \times I_n)` (from the subdivision rule of
:func:`~dolfinx_st.integration.rules.cut_cell_rule`), so that
:math:`\sum_{j,q} W_{j,q}\,\hat x_q^\alpha \tau_j^\beta` equals the integral of
:math:`\hat x^\alpha\tau^\beta` over the cut part for :math:`|\alpha| \le p`,
:math:`\beta < n_t`. Cells inside for the whole slab get the plain tensor weights, cells
outside zero. The weights of time point ``j`` live in a ``quadrature_element`` Function,
and the user's UFL integrand is assembled with dolfinx's own assembler (and MPI) once per
time point, with the deformation :math:`D(t_j)` and the time :math:`t_j` updated in place:

.. math::
    \int_{I_n}\int_{\Omega_h(t)} f\,dy\,dt \approx \sum_j \int_{\Omega} W_j\,
    f\big(x + D(t_j), t_j\big)\,|\det(I + \nabla D(t_j))|\,dx.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from mpi4py import MPI

import basix
import basix.ufl
import dolfinx
import dolfinx.fem.petsc
import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem

from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.space import derivative_multi_indices
from dolfinx_st.integration.rules import cut_cell_rule

__all__ = ["SpaceTimeIntegrator", "TimePoint"]


@dataclass
class TimePoint:
    r"""What a UFL integrand may use at one time point :math:`t_j` of the slab.

    Attributes:
        t: Physical time :math:`t_j` as a dolfinx Constant.
        tau: Reference time :math:`\tau_j` (float).
        deformation: :math:`D(t_j) = \Theta_h(\cdot, t_j) - \mathrm{id}` (vector Function).
        x: Mapped coordinate :math:`\Theta_h(x, t_j) = x + D(t_j)` (UFL expression).
        index: ``j``.
    """

    t: fem.Constant
    tau: float
    deformation: fem.Function
    x: Any
    index: int


class SpaceTimeIntegrator:
    r"""Assemble :math:`\int_{I_n}\int_{\Omega_h(t)} (\dots)` for UFL integrands.

    Args:
        mapping: Mapping after :meth:`SpaceTimeMapping.update` (call :meth:`update` after
            every mapping update).
        degree: Spatial polynomial degree :math:`p` for which the fitted weights are exact
            on cut cells (the fixed rule has degree :math:`2p`).
        time_points: Gauss points :math:`n_t` in time (exact for degree :math:`n_t - 1`
            in :math:`\tau` in the fit).
        moment_time_points: Gauss points per time piece for the reference moments.
    """

    def __init__(
        self,
        mapping: SpaceTimeMapping,
        *,
        degree: int,
        time_points: int,
        moment_time_points: int | None = None,
    ):
        """Create the weight Functions; :meth:`update` fills them for the current slab."""
        if degree < 0 or time_points < 1:
            raise ValueError(f"need degree >= 0 and time_points >= 1, got {degree}, {time_points}")
        self.mapping = mapping
        self.degree = int(degree)
        self.time_points = int(time_points)
        self.moment_time_points = moment_time_points or self.time_points + 2 * mapping.time_degree
        mesh = mapping.mesh
        self.rule_degree = max(2 * self.degree, 1)
        element = basix.ufl.quadrature_element(
            mesh.basix_cell(), value_shape=(), scheme="default", degree=self.rule_degree
        )
        self.weight_space = fem.functionspace(mesh, element)
        self.points, self.reference_weights = basix.make_quadrature(
            getattr(basix.CellType, mesh.topology.cell_type.name), self.rule_degree
        )
        self.weights = [fem.Function(self.weight_space) for _ in range(self.time_points)]
        self.weight = fem.Function(self.weight_space, name="W")
        self.deformation = fem.Function(mapping.space.vector_space, name="D")
        self.time = fem.Constant(mesh, 0.0)
        self.dx = ufl.Measure(
            "dx",
            domain=mesh,
            metadata={"quadrature_degree": self.rule_degree, "quadrature_rule": "default"},
        )
        x = ufl.SpatialCoordinate(mesh)
        identity = ufl.Identity(mesh.geometry.dim)
        self.jacobian_determinant = abs(ufl.det(identity + ufl.grad(self.deformation)))
        self.mapped_x = x + self.deformation
        g, gw = np.polynomial.legendre.leggauss(self.time_points)
        self.tau = 0.5 * (g + 1.0)
        self.tau_weights = 0.5 * gw

    def _fit_cut_weights(self, cells: npt.NDArray[np.int32]) -> npt.NDArray[np.float64]:
        r"""Moment-fitted weights on the cut cells, shape ``(n, n_t, n_s)`` (physical)."""
        phi = self.mapping.levelset
        assert phi is not None
        space = self.mapping.space
        rule = cut_cell_rule(
            phi, cells, degree=self.degree + 2, time_points=self.moment_time_points
        )
        alphas = np.array(derivative_multi_indices(space.tdim, self.degree))  # (N_a, tdim)
        spatial_basis = np.prod(rule.points[:, :, None, :] ** alphas[None, None], axis=-1)
        time_basis = np.polynomial.legendre.legvander(2 * rule.tau - 1, self.time_points - 1)
        moments = np.einsum("cp,cpa,cpb->cab", rule.weights, spatial_basis, time_basis)
        # fixed tensor rule: P (n_s, N_a), Q (n_t, N_b); W = pinv(P^T) M pinv(Q)
        fixed_p = np.prod(self.points[:, None, :] ** alphas[None], axis=-1)
        fixed_q = np.polynomial.legendre.legvander(2 * self.tau - 1, self.time_points - 1)
        left = np.linalg.pinv(fixed_p.T)  # (n_s, N_a)
        right = np.linalg.pinv(fixed_q)  # (N_b, n_t)
        return np.einsum("sa,cab,bt->cts", left, moments, right)

    def update(self) -> SpaceTimeIntegrator:
        """Fit the weights of the mapping's current slab (after ``mapping.update``)."""
        mapping = self.mapping
        slab = mapping.current_slab()
        space = mapping.space
        owned = np.arange(space.num_owned_cells, dtype=np.int32)
        cut = owned[mapping.cut_cells[owned]]
        inside = owned[(mapping.inside_cells & ~mapping.cut_cells)[owned]]
        dofs = self.weight_space.dofmap.list
        values = np.zeros(
            (
                self.time_points,
                self.weight_space.dofmap.index_map.size_local
                + self.weight_space.dofmap.index_map.num_ghosts,
            )
        )
        # dolfinx multiplies by w_q |det J|: store W / (w_q |det J|)
        scale = self.reference_weights[None, :]
        if inside.size:
            values[:, dofs[inside]] = (
                slab.dt * self.tau_weights[:, None, None] * np.ones((1, inside.size, 1))
            )
        if cut.size:
            fitted = self._fit_cut_weights(cut)  # physical weights (dt and |det J| included)
            det = np.abs(np.linalg.det(space.jacobians[cut]))
            values[:, dofs[cut]] = np.moveaxis(fitted, 1, 0) / (scale[None] * det[None, :, None])
        for j in range(self.time_points):
            self.weights[j].x.array[:] = values[j]
        return self

    def time_point(self, j: int) -> TimePoint:
        """Set ``W``, ``D`` and ``t`` to time point ``j`` and describe it."""
        mapping = self.mapping
        slab = mapping.current_slab()
        self.weight.x.array[:] = self.weights[j].x.array
        self.deformation.x.array[:] = mapping.deformation_values_at([self.tau[j]])[0].ravel()
        self.time.value = float(slab.to_physical(self.tau[j]))
        return TimePoint(self.time, float(self.tau[j]), self.deformation, self.mapped_x, j)

    def form(self, integrand: Callable[[TimePoint], Any]) -> fem.Form:
        """Compile ``integrand(point) * W * |det(I + grad D)| * dx`` once.

        The integrand must build its expression from ``point.t``, ``point.x`` and
        ``point.deformation`` (updated in place per time point), not from their values.
        """
        point = self.time_point(0)
        return fem.form(integrand(point) * self.weight * self.jacobian_determinant * self.dx)

    def assemble_scalar(self, integrand: Callable[[TimePoint], Any]) -> float:
        r""":math:`\int_{I_n}\int_{\Omega_h(t)} f` for a scalar UFL integrand ``f(point)``."""
        compiled = self.form(integrand)
        total = 0.0
        for j in range(self.time_points):
            self.time_point(j)
            total += fem.assemble_scalar(compiled)
        return float(self.mapping.mesh.comm.allreduce(total, op=MPI.SUM))

    def assemble_vector(
        self,
        integrand: Callable[[TimePoint], Any],
        time_basis: npt.NDArray[np.float64] | None = None,
    ) -> list[npt.NDArray[np.float64]]:
        r"""Space-time load vectors :math:`b_{a,l} = \int_{I_n}\int f\,v_a\,\psi_l`.

        Args:
            integrand: Returns a linear form integrand (with a TestFunction) at a point.
            time_basis: :math:`\psi_l(\tau_j)`, shape ``(m, n_t)``; default ``ones``.

        Returns:
            ``m`` arrays of dof values (owned and ghost entries, ghosts accumulated on
            their owners).
        """
        compiled = self.form(integrand)
        psi = np.ones((1, self.time_points)) if time_basis is None else time_basis
        out = None
        for j in range(self.time_points):
            self.time_point(j)
            vec = fem.assemble_vector(compiled)
            vec.scatter_reverse(dolfinx.la.InsertMode.add)
            if out is None:
                out = [np.zeros_like(vec.array) for _ in range(psi.shape[0])]
            for ell in range(psi.shape[0]):
                out[ell] += psi[ell, j] * vec.array
        assert out is not None
        return out

    def assemble_matrix(
        self, integrand: Callable[[TimePoint], Any], time_basis: npt.NDArray[np.float64]
    ) -> list[list[Any]]:
        r"""Space-time matrix blocks :math:`A_{jl} = \int_{I_n}\int a(u, v)\,\psi_j\psi_l`.

        Args:
            integrand: Returns a bilinear form integrand (Trial- and TestFunction).
            time_basis: :math:`\psi_l(\tau_j)` at :attr:`tau`, shape ``(m, n_t)``.

        Returns:
            ``m x m`` nested list of assembled PETSc matrices (one sparsity pattern), e.g.
            for ``PETSc.Mat().createNest``.
        """
        compiled = self.form(integrand)
        m = time_basis.shape[0]
        blocks: list[list[Any]] = [[None] * m for _ in range(m)]
        for j in range(self.time_points):
            self.time_point(j)
            matrix = dolfinx.fem.petsc.assemble_matrix(compiled)
            matrix.assemble()
            for a in range(m):
                for b in range(m):
                    c = float(time_basis[a, j] * time_basis[b, j])
                    if blocks[a][b] is None:
                        blocks[a][b] = matrix.copy()
                        blocks[a][b].scale(c)
                    else:
                        blocks[a][b].axpy(c, matrix)
            matrix.destroy()
        return blocks
