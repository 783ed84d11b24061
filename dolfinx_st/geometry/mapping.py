r"""Space-time mapping :math:`\Theta_h = \mathrm{id} + \sum_i \ell_i(t) D_i` (``eq:def:ThehG``)."""

from __future__ import annotations

import time
from typing import Literal

import dolfinx
import numpy as np
import numpy.typing as npt
from dolfinx import fem

from dolfinx_st._typing import SpaceTimeCallable
from dolfinx_st.geometry.averaging import oswald_average
from dolfinx_st.geometry.blending import Blending, FEBlending
from dolfinx_st.geometry.distance import (
    line_polynomial_coefficients,
    raise_on_failure,
    solve_line_polynomials,
)
from dolfinx_st.geometry.extension import extend_into_neighbour_layer
from dolfinx_st.geometry.levelset import SpaceTimeLevelSet
from dolfinx_st.geometry.reference_geometry import classify_cells
from dolfinx_st.geometry.slab import TimeSlab
from dolfinx_st.geometry.space import BackgroundSpace

__all__ = ["IdentityMapping", "SpaceTimeMapping"]


class SpaceTimeMapping:
    r"""Discrete space-time mapping :math:`\Theta_h` of one slab, for FE or smooth blending.

    Construction per slab (SPEC §1–§5): :math:`\phi_h`, :math:`\phi^{lin}` (eq.
    ``eq:decomp_phi_h``); the active cells :math:`\mathcal{T}^\Gamma` of the blending; the
    search direction :math:`G_{h,i}` (``def:Ghi``); the distances :math:`d_{h,i}` per cell
    and node (``def_dhi``); :math:`\Psi^\Gamma_{h,i} = x + d_{h,i}G_{h,i}` per cell; its
    Oswald average :math:`\Theta^\Gamma_{h,i} = P_h^\Gamma\Psi^\Gamma_{h,i}`
    (``eq:def:ThehG``); and the extension (``E2_intro_eq``, ``eq:intro_Psi_FE_blend``): the
    displacement :math:`D_i = \Theta_{h,i} - \mathrm{id}` keeps its values on dofs of active
    cells; for FE blending it is extended into the neighbour layer by
    :func:`~dolfinx_st.geometry.extension.extend_into_neighbour_layer` (Bernstein–Bézier
    coefficients off the shared sub-simplices set to zero) and is zero beyond. Each :math:`D_i` is a
    vector P^{q_s} dolfinx Function.

    Args:
        mesh: Affine simplicial background mesh.
        degree: Spatial geometry order :math:`q_s \ge 1`.
        time_degree: Temporal geometry order :math:`q_t \ge 1`.
        blending: :class:`FEBlending` or :class:`SmoothBlending`.
        search_direction: ``"averaged"`` (:math:`P_h^\Gamma\nabla\phi_{h,i}`) or
            ``"cellwise"`` (:math:`\nabla\phi_{h,i}|_T`).
        max_distance_ratio: :math:`\alpha_0`: a node with :math:`|d\,G| > \alpha_0 h_T`
            is an error.
        max_newton_iterations: Newton iteration limit per node.

    Example:
        >>> mapping = SpaceTimeMapping(mesh, 2, 2, blending=SmoothBlending(0.1, 4))
        >>> mapping.update(phi, TimeSlab(0.0, 0.125, 2))
        >>> D_end = mapping.deformation_at(0.125)   # Theta_h(., t_n) - id
    """

    def __init__(
        self,
        mesh: dolfinx.mesh.Mesh,
        degree: int,
        time_degree: int,
        *,
        blending: Blending | None = None,
        search_direction: Literal["averaged", "cellwise"] = "averaged",
        max_distance_ratio: float = 0.5,
        max_newton_iterations: int = 20,
    ):
        """Set up the spaces; call :meth:`update` for each slab."""
        if int(time_degree) != time_degree or time_degree < 1:
            raise ValueError(f"time degree q_t must be an integer >= 1, got {time_degree}")
        if search_direction not in ("averaged", "cellwise"):
            raise ValueError(
                f"search_direction must be 'averaged' or 'cellwise', got {search_direction!r}"
            )
        if not max_distance_ratio > 0:
            raise ValueError(f"max_distance_ratio must be > 0, got {max_distance_ratio}")
        self.space = BackgroundSpace(mesh, degree)
        self.time_degree = int(time_degree)
        self.blending = FEBlending() if blending is None else blending
        self.search_direction = search_direction
        self.max_distance_ratio = float(max_distance_ratio)
        self.max_newton_iterations = int(max_newton_iterations)
        self.slab: TimeSlab | None = None
        self.levelset: SpaceTimeLevelSet | None = None
        self.deformation: list[fem.Function] = []
        self.timings: dict[str, float] = {}
        self._search_direction_seconds = 0.0
        self.num_distance_solves = 0

    @property
    def mesh(self) -> dolfinx.mesh.Mesh:
        """The background mesh."""
        return self.space.mesh

    @property
    def degree(self) -> int:
        r"""Spatial order :math:`q_s`."""
        return self.space.degree

    def current_slab(self) -> TimeSlab:
        """The slab of the last :meth:`update` (RuntimeError before the first one)."""
        if self.slab is None:
            raise RuntimeError("call SpaceTimeMapping.update(levelset, slab) first")
        return self.slab

    def update(self, levelset: SpaceTimeCallable, slab: TimeSlab) -> SpaceTimeMapping:
        r"""Build :math:`\Theta_h` on ``slab`` for the level set ``phi(x, t)``.

        Args:
            levelset: Callable ``phi(x, t)``, ``x`` of shape ``(3, n)``, returning ``(n,)``.
            slab: Time slab; its ``time_degree`` must equal :math:`q_t` of the mapping.

        Returns:
            ``self``.

        Raises:
            ValueError: NaN from ``phi`` or a slab of the wrong degree (every rank).
            DistanceNewtonError: A distance solve failed (every rank).
        """
        if slab.time_degree != self.time_degree:
            raise ValueError(
                f"slab has time degree {slab.time_degree}, mapping has q_t={self.time_degree}"
            )
        space = self.space
        timings: dict[str, float] = {}
        tic = time.perf_counter()
        phi = SpaceTimeLevelSet(space, levelset, slab)
        timings["levelset"] = time.perf_counter() - tic

        tic = time.perf_counter()
        cut, inside = classify_cells(phi)
        if isinstance(self.blending, FEBlending):
            active = cut
            dof_blending = None
        else:
            dof_blending = self.blending(phi.nodal_values)  # b_i at the P^{q_s} nodes
            near = np.any(dof_blending < 1.0, axis=0)
            active = cut | np.any(near[space.cell_dofs], axis=1)
        self.cut_cells = cut
        self.inside_cells = inside
        self.active_cells = active
        owned_active = np.flatnonzero(active[: space.num_owned_cells]).astype(np.int32)
        timings["active_cells"] = time.perf_counter() - tic

        tic = time.perf_counter()
        displacement, search = self._cell_displacements(phi, owned_active, dof_blending)
        # the Oswald average of the gradients (G_{h,i}) is O(dofs of the mesh) per slab;
        # "distance" is the kernel: Taylor coefficients along G and the Newton solves
        timings["search_direction"] = self._search_direction_seconds
        timings["distance"] = time.perf_counter() - tic - self._search_direction_seconds

        tic = time.perf_counter()
        nt, nc, nn, gdim = displacement.shape
        stacked = displacement.transpose(1, 2, 0, 3).reshape(nc, nn, nt * gdim)
        averaged, count = oswald_average(
            space.dof_index_map, space.cell_dofs[owned_active], stacked
        )
        if isinstance(self.blending, FEBlending):
            averaged = extend_into_neighbour_layer(space, averaged, count > 0, active)
        averaged = averaged.reshape(-1, nt, gdim)
        self.deformation = []
        for i in range(nt):
            f = fem.Function(space.vector_space, name=f"deformation_{i}")
            f.x.array[:] = averaged[:, i, :].ravel()
            self.deformation.append(f)
        self.search_direction_values = search
        timings["averaging"] = time.perf_counter() - tic

        self.slab = slab
        self.levelset = phi
        self.owned_active_cells = owned_active
        self.timings = timings
        self.num_distance_solves = nt * nc * nn
        return self

    def _cell_displacements(
        self,
        phi: SpaceTimeLevelSet,
        cells: npt.NDArray[np.int32],
        dof_blending: npt.NDArray[np.float64] | None,
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        r"""Per-cell :math:`d_{h,i}G_{h,i}` at the P^{q_s} nodes of ``cells``.

        Returns:
            ``(displacement, search_direction)``, both of shape ``(T, nc, nn, gdim)``.
        """
        space = self.space
        tdim, gdim = space.tdim, space.gdim
        nt = phi.slab.num_nodes
        nn = space.reference_nodes.shape[0]
        nc = cells.size
        tab = space.node_derivatives  # (nder, nn, ndofs)
        dofs = phi.cell_values[:, cells, :]  # (T, nc, ndofs)
        derivs = np.einsum("ajk,tck->tcja", tab, dofs, optimize=True)  # (T, nc, nn, nder)
        inv_jac = space.inverse_jacobians[cells]  # (nc, tdim, gdim)
        grad_ref = derivs[..., 1 : tdim + 1]
        gradient = np.einsum("ckg,tcjk->tcjg", inv_jac, grad_ref)  # J^{-T} grad_ref
        tic = time.perf_counter()
        if self.search_direction == "averaged":
            stacked = gradient.transpose(1, 2, 0, 3).reshape(nc, nn, nt * gdim)
            averaged, _ = oswald_average(space.dof_index_map, space.cell_dofs[cells], stacked)
            search = (
                averaged[space.cell_dofs[cells]].reshape(nc, nn, nt, gdim).transpose(2, 0, 1, 3)
            )
        else:
            search = gradient
        self._search_direction_seconds = time.perf_counter() - tic
        direction_ref = np.einsum("ckg,tcjg->tcjk", inv_jac, search)
        vertex_values = phi.vertex_values[:, cells, :]  # (T, nc, tdim+1)
        linear = np.einsum("jv,tcv->tcj", space.node_barycentric, vertex_values)
        if dof_blending is None:
            target = linear
        else:
            b = dof_blending[:, space.cell_dofs[cells]]
            target = (1.0 - b) * linear + b * derivs[..., 0]
        alphas, inv_fact = space.taylor_weights
        coeffs = line_polynomial_coefficients(
            derivs.reshape(-1, derivs.shape[-1]),
            direction_ref.reshape(-1, tdim),
            alphas,
            inv_fact,
            space.degree,
        )
        h = np.broadcast_to(space.cell_diameters[cells][None, :, None], (nt, nc, nn))
        search_norm = np.linalg.norm(search, axis=-1)
        scale = np.maximum(h * search_norm, np.finfo(np.float64).tiny).reshape(-1)
        d, converged, residual = solve_line_polynomials(
            coeffs, target.reshape(-1), scale, max_iterations=self.max_newton_iterations
        )
        d = d.reshape(nt, nc, nn)
        ratio = np.abs(d) * search_norm / h
        failed = ~converged.reshape(nt, nc, nn) | ~(ratio <= self.max_distance_ratio)
        global_cells = self.mesh.topology.index_map(tdim).local_to_global(cells)
        raise_on_failure(self.mesh.comm, failed, global_cells, residual.reshape(nt, nc, nn), ratio)
        self.distance_values = d
        return d[..., None] * search, search

    def _combine(self, weights: npt.NDArray[np.float64], name: str) -> fem.Function:
        f = fem.Function(self.space.vector_space, name=name)
        f.x.array[:] = 0.0
        for w, di in zip(weights, self.deformation, strict=True):
            f.x.array[:] += w * di.x.array
        return f

    def deformation_at(self, t: float) -> fem.Function:
        r""":math:`\Theta_h(\cdot, t) - \mathrm{id} = \sum_i \ell_i(t) D_i` (``t`` physical)."""
        slab = self.current_slab()
        return self._combine(slab.basis(slab.to_reference(t)), "deformation")

    def deformation_time_derivative_at(self, t: float) -> fem.Function:
        r""":math:`\partial_t\Theta_h(\cdot, t) = \sum_i \ell_i'(t) D_i` (physical time)."""
        slab = self.current_slab()
        return self._combine(slab.basis_derivative(slab.to_reference(t)), "deformation_dt")

    def mapping_at(self, t: float) -> fem.Function:
        r""":math:`\Theta_h(\cdot, t)` as a vector P^{q_s} Function (``x + D(t)``)."""
        f = self.deformation_at(t)
        f.x.array[:] += self.space.dof_coordinates.ravel()
        f.name = "Theta_h"
        return f

    def deformation_values_at(self, tau: npt.ArrayLike) -> npt.NDArray[np.float64]:
        r"""Dof values of :math:`D` at reference times ``tau``, shape ``(m, num_dofs, gdim)``."""
        slab = self.current_slab()
        basis = slab.basis(np.atleast_1d(np.asarray(tau, dtype=np.float64)))
        stacked = np.stack([d.x.array.reshape(-1, self.space.gdim) for d in self.deformation])
        return np.einsum("im,idg->mdg", basis, stacked)

    def deformed_mesh(self, t: float) -> dolfinx.mesh.Mesh:
        r"""The background mesh moved by :math:`\Theta_h(\cdot, t)`, with P^{q_s} geometry.

        The returned mesh shares the topology of the background mesh; its geometry nodes
        are :math:`\Theta_h(x_j, t)` for the P^{q_s} nodes :math:`x_j`. Use it for output
        (VTX) and for assembling forms on :math:`\Omega_h(t)`.
        """
        space = self.space
        celltype = self.mesh.topology.cell_type
        variant = int(space.element.lagrange_variant)
        cmap = fem.coordinate_element(celltype, space.degree, variant)
        moved = fem.interpolate_geometry(self.mesh, cmap)
        geometry_dofs = np.asarray(moved.geometry.dofmaps[0][: space.num_cells])
        theta = space.dof_coordinates + self.deformation_at(t).x.array.reshape(-1, space.gdim)
        moved.geometry.x[geometry_dofs.ravel(), : space.gdim] = theta[space.cell_dofs.ravel()]
        return moved


class IdentityMapping(SpaceTimeMapping):
    r"""The trivial mapping :math:`\Theta_h = \mathrm{id}` (the P1 geometry :math:`Q^{lin}`).

    Same interface as :class:`SpaceTimeMapping`; :math:`D_i = 0` on every slab.
    """

    def _cell_displacements(
        self,
        phi: SpaceTimeLevelSet,
        cells: npt.NDArray[np.int32],
        dof_blending: npt.NDArray[np.float64] | None,
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        shape = (
            phi.slab.num_nodes,
            cells.size,
            self.space.reference_nodes.shape[0],
            self.space.gdim,
        )
        self.distance_values = np.zeros(shape[:3])
        return np.zeros(shape), np.zeros(shape)
