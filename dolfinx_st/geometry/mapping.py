r"""Space-time mapping :math:`\Theta_h = \mathrm{id} + \sum_i \ell_i(t) D_i` (``eq:def:ThehG``)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Literal

from mpi4py import MPI

import dolfinx
import numpy as np
import numpy.typing as npt
from dolfinx import fem
from dolfinx.common import Timer

from dolfinx_st._typing import LevelSetInput
from dolfinx_st.geometry.blending import Blending, FEBlending, as_blending
from dolfinx_st.geometry.displacement import (
    averaged_displacement,
    cell_displacements,
    zero_displacements,
)
from dolfinx_st.geometry.levelset import SpaceTimeLevelSet, check_levelset_approximation
from dolfinx_st.geometry.reference_geometry import classify_cells
from dolfinx_st.geometry.slab import TimeSlab
from dolfinx_st.geometry.space import BackgroundSpace

__all__ = ["IdentityMapping", "SlabGeometry", "SpaceTimeMapping"]

_NOT_UPDATED = "call mapping.update(levelset, slab) first"


def _seconds(name: str) -> Timer:
    """A named dolfinx Timer (it also appears in ``dolfinx.common.list_timings``)."""
    return Timer(f"dolfinx_st: mapping {name}")


def _boundary_vertex_dofs(space: BackgroundSpace) -> npt.NDArray[np.int32]:
    """Local P^{q_s} dofs at the vertices of the boundary facets (ghosts included)."""
    mesh = space.mesh
    tdim = space.tdim
    mesh.topology.create_connectivity(tdim - 1, tdim)
    facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
    on_boundary = fem.locate_dofs_topological(space.scalar_space, tdim - 1, facets)
    return np.intersect1d(on_boundary, space.vertex_dofs.ravel()).astype(np.int32)


def check_inside_box(
    phi: SpaceTimeLevelSet, boundary_vertex_dofs: npt.NDArray[np.int32], outside_box: str
) -> None:
    r"""Act on :math:`\phi^{lin}_i < 0` at boundary vertices (collective, every rank).

    ``outside_box``: ``"warn"`` (a ``UserWarning``), ``"raise"`` (a ``ValueError``) or
    ``"ignore"``, where the domain :math:`\Omega^{lin}(t_i)` reaches a vertex of the
    background mesh's boundary (``boundary_vertex_dofs``) at some time node.
    """
    if outside_box == "ignore":
        return
    values = phi.nodal_values[:, boundary_vertex_dofs]  # (T, nb)
    local = np.count_nonzero(np.any(values < 0.0, axis=0))
    first = np.flatnonzero(np.any(values < 0.0, axis=1))
    comm = phi.space.mesh.comm
    total = int(comm.allreduce(int(local), op=MPI.SUM))  # vertices shared by ranks repeat
    if total == 0:
        return
    node = int(comm.allreduce(int(first[0]) if first.size else phi.slab.num_nodes, MPI.MIN))
    message = (
        f"the domain leaves the background mesh: phi_lin < 0 at {total} boundary vertex "
        f"dof(s) (counted per rank) at time node {node}, t = "
        f"{float(phi.slab.time_nodes[node]):g}; the box cuts Omega_h(t) off there. "
        "Enlarge the background box (BOX) or end the run earlier (T_END); pass "
        "outside_box='ignore' if the domain is meant to meet the box boundary"
    )
    if outside_box == "raise":
        raise ValueError(message)
    warnings.warn(message, UserWarning, stacklevel=3)


@dataclass(frozen=True)
class SlabGeometry:
    r"""The geometry of one slab :math:`I_n`, built by :meth:`SpaceTimeMapping.update`.

    Attributes:
        slab: The time slab :math:`I_n`.
        levelset: :math:`\phi_h` and :math:`\phi^{lin}` (eq. ``eq:decomp_phi_h``).
        cut_cells: Cells cut in the slab (:math:`\mathcal{T}^\Gamma_{b1}`), mask over the
            local cells (owned and ghost), shape ``(num_cells,)``.
        inside_cells: Cells meeting :math:`\Omega^{lin}(t)` for some :math:`t`, shape
            ``(num_cells,)``.
        active_cells: Cells of the blending where :math:`\Theta_h` is built
            (:math:`\mathcal{T}^\Gamma_{b1}` or :math:`\mathcal{T}^\Gamma_{b2}`), shape
            ``(num_cells,)``.
        owned_active_cells: Local indices of the owned active cells, shape ``(m,)``.
        deformation: :math:`D_i = \Theta_h(\cdot, t_i) - \mathrm{id}`, one vector P^{q_s}
            Function per time node (``eq:def:ThehG``), length ``q_t + 1``.
        deformation_values: The same dof values stacked, shape ``(q_t + 1, num_dofs, gdim)``
            (ghosts included).
        distance_values: :math:`d_{h,i}` of eq. ``def_dhi`` per time node, owned active
            cell and P^{q_s} node, shape ``(q_t + 1, m, num_nodes)``.
        timings: Seconds per stage on this rank (``levelset``, ``active_cells``,
            ``search_direction``, ``distance``, ``averaging``).
        num_distance_solves: Distance Newton solves on this rank.
        num_clamped_nodes: Nodes whose :math:`|d_{h,i} G_{h,i}|` the distance limiter
            clamped to :math:`\alpha_0 h_T`, summed over all ranks (0 without limiter).
    """

    slab: TimeSlab
    levelset: SpaceTimeLevelSet
    cut_cells: npt.NDArray[np.bool_]
    inside_cells: npt.NDArray[np.bool_]
    active_cells: npt.NDArray[np.bool_]
    owned_active_cells: npt.NDArray[np.int32]
    deformation: tuple[fem.Function, ...]
    deformation_values: npt.NDArray[np.float64] = field(repr=False)
    distance_values: npt.NDArray[np.float64] = field(repr=False)
    timings: dict[str, float] = field(default_factory=dict)
    num_distance_solves: int = 0
    num_clamped_nodes: int = 0


class SpaceTimeMapping:
    r"""Discrete space-time mapping :math:`\Theta_h` of one slab, for FE or smooth blending.

    Construction per slab (Sections ``sec:levelset_geometry`` to ``sec:global_mappings``):
    :math:`\phi_h`, :math:`\phi^{lin}` (eq. ``eq:decomp_phi_h``); the active cells
    :math:`\mathcal{T}^\Gamma` of the blending (Section ``sec:blendings``); the search
    direction :math:`G_{h,i}` (``def:Ghi``); the distances :math:`d_{h,i}` per cell and node
    (``def_dhi``); :math:`\Psi^\Gamma_{h,i} = x + d_{h,i}G_{h,i}` per cell
    (``eq:def:PsihG``); its Oswald average :math:`\Theta^\Gamma_{h,i} = P_h^\Gamma\Psi^\Gamma_{h,i}`
    (``eq:def:ThehG``); and the extension (``E2_intro_eq``, ``eq:intro_Psi_FE_blend``): the
    displacement :math:`D_i = \Theta_{h,i} - \mathrm{id}` keeps its values on dofs of active
    cells; for FE blending it is extended into the neighbour layer by
    :func:`~dolfinx_st.geometry.extension.extend_into_neighbour_layer` (hierarchically from
    the shared sub-simplices; at :math:`q_s = 2` curvature matched, see
    :mod:`dolfinx_st.geometry.extension`) and is zero beyond. Each
    :math:`D_i` is a vector P^{q_s} dolfinx Function.

    :meth:`update` stores everything of one slab in one frozen :class:`SlabGeometry`
    (:attr:`geometry`); the attributes ``slab``, ``levelset``, ``cut_cells``, ... read it.

    Args:
        mesh: Affine simplicial background mesh.
        degree: Spatial geometry order :math:`q_s \ge 1`.
        time_degree: Temporal geometry order :math:`q_t \ge 1`.
        blending: :class:`FEBlending` or :class:`SmoothBlending` (or ``"fe"`` /
            ``"smooth"``, the latter with its default :math:`w_b` and :math:`s`).
        search_direction: ``"averaged"`` (:math:`P_h^\Gamma\nabla\phi_{h,i}`) or
            ``"cellwise"`` (:math:`\nabla\phi_{h,i}|_T`).
        max_distance_ratio: :math:`\alpha_0`: a node with :math:`|d\,G| > \alpha_0 h_T`
            is an error (:class:`DistanceNewtonError`) unless ``distance_limiter`` is set.
        max_newton_iterations: Newton iteration limit per node.
        distance_limiter: Opt-in limiter :math:`\alpha_0` (like ngsxfem's threshold): a node
            whose Newton fails or whose :math:`|d_{h,i} G_{h,i}|` exceeds
            :math:`\alpha_0 h_T` gets :math:`d_{h,i}` clamped to
            :math:`\pm\alpha_0 h_T / |G_{h,i}|` (0 if Newton failed) instead of raising;
            the count is :attr:`SlabGeometry.num_clamped_nodes` and a ``UserWarning`` names
            it. None (default): no limiter.
        outside_box: What to do when the domain :math:`\Omega^{lin}(t_i)` reaches the
            boundary of the background mesh (:math:`\phi^{lin}_i < 0` at a vertex of a
            boundary facet at some time node), so that the background box cuts it off:
            ``"warn"`` (default, a ``UserWarning`` on every rank), ``"raise"`` (a
            ``ValueError`` on every rank) or ``"ignore"`` (domains meant to meet the box
            boundary, e.g. half-planes).
        levelset_approximation: :math:`\phi_{h,i}` as the nodal interpolant
            (``"interpolation"``, the paper's, default) or the averaged element-wise
            :math:`L^2` projection (``"projection"``, NGSolve's ``Set`` as in ngsxfem; a
            callable level set only), see :class:`SpaceTimeLevelSet`.
        layer_extension: FE blending's extension into the neighbour layer at
            :math:`q_s = 2`: ``"matched"`` (default: the free layer-edge midpoints carry
            the mean Hessian of :math:`D` at the edge's active vertices, so that the
            polynomial extension of :math:`\Theta_h` on a thin layer cell does not fold
            over its cut neighbour) or ``"hierarchical"`` (the former one, linear along
            those edges). No effect for :math:`q_s \ne 2` or smooth blending.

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
        blending: Blending | str | None = None,
        search_direction: Literal["averaged", "cellwise"] = "averaged",
        max_distance_ratio: float = 0.5,
        max_newton_iterations: int = 20,
        distance_limiter: float | None = None,
        outside_box: Literal["warn", "raise", "ignore"] = "warn",
        levelset_approximation: Literal["interpolation", "projection"] = "interpolation",
        layer_extension: Literal["matched", "hierarchical"] = "matched",
    ):
        """Set up the spaces; call :meth:`update` for each slab."""
        self.levelset_approximation = check_levelset_approximation(
            levelset_approximation, "levelset_approximation"
        )
        if int(time_degree) != time_degree or time_degree < 1:
            raise ValueError(f"time degree q_t must be an integer >= 1, got {time_degree}")
        if search_direction not in ("averaged", "cellwise"):
            raise ValueError(
                f"search_direction must be 'averaged' or 'cellwise', got {search_direction!r}"
            )
        if not max_distance_ratio > 0:
            raise ValueError(f"max_distance_ratio must be > 0, got {max_distance_ratio}")
        if distance_limiter is not None and not distance_limiter > 0:
            raise ValueError(f"distance_limiter alpha_0 must be > 0, got {distance_limiter}")
        if layer_extension not in ("matched", "hierarchical"):
            raise ValueError(
                f"layer_extension must be 'matched' or 'hierarchical', got {layer_extension!r}"
            )
        self.layer_extension = layer_extension
        if outside_box not in ("warn", "raise", "ignore"):
            raise ValueError(
                f"outside_box must be 'warn', 'raise' or 'ignore', got {outside_box!r}"
            )
        self.space = BackgroundSpace(mesh, degree)
        self.outside_box = outside_box
        self._boundary_vertex_dofs = _boundary_vertex_dofs(self.space)
        self.time_degree = int(time_degree)
        self.blending = as_blending(blending)
        self.search_direction = search_direction
        self.max_distance_ratio = float(max_distance_ratio)
        self.max_newton_iterations = int(max_newton_iterations)
        self.distance_limiter = None if distance_limiter is None else float(distance_limiter)
        self._geometry: SlabGeometry | None = None

    @property
    def mesh(self) -> dolfinx.mesh.Mesh:
        """The background mesh."""
        return self.space.mesh

    @property
    def degree(self) -> int:
        r"""Spatial order :math:`q_s`."""
        return self.space.degree

    @property
    def geometry(self) -> SlabGeometry:
        """The :class:`SlabGeometry` of the last :meth:`update` (RuntimeError before)."""
        if self._geometry is None:
            raise RuntimeError(_NOT_UPDATED)
        return self._geometry

    @property
    def is_updated(self) -> bool:
        """Whether :meth:`update` has run at least once."""
        return self._geometry is not None

    @property
    def slab(self) -> TimeSlab:
        """The current slab :math:`I_n`."""
        return self.geometry.slab

    @property
    def levelset(self) -> SpaceTimeLevelSet:
        r"""The current :math:`\phi_h` (eq. ``eq:decomp_phi_h``)."""
        return self.geometry.levelset

    @property
    def cut_cells(self) -> npt.NDArray[np.bool_]:
        """Mask of the cells cut in the slab, shape ``(num_cells,)``."""
        return self.geometry.cut_cells

    @property
    def inside_cells(self) -> npt.NDArray[np.bool_]:
        r"""Mask of the cells meeting :math:`\Omega^{lin}(t)` in the slab."""
        return self.geometry.inside_cells

    @property
    def active_cells(self) -> npt.NDArray[np.bool_]:
        """Mask of the active cells of the blending, shape ``(num_cells,)``."""
        return self.geometry.active_cells

    @property
    def owned_active_cells(self) -> npt.NDArray[np.int32]:
        """Local indices of the owned active cells."""
        return self.geometry.owned_active_cells

    @property
    def deformation(self) -> list[fem.Function]:
        r""":math:`D_i = \Theta_h(\cdot, t_i) - \mathrm{id}`, one vector Function per time node."""
        return list(self.geometry.deformation)

    @property
    def distance_values(self) -> npt.NDArray[np.float64]:
        r""":math:`d_{h,i}`, shape ``(q_t + 1, num_owned_active, num_nodes)``."""
        return self.geometry.distance_values

    @property
    def timings(self) -> dict[str, float]:
        """Seconds per stage of the last update on this rank."""
        return self.geometry.timings

    @property
    def num_distance_solves(self) -> int:
        """Distance solves of the last update on this rank."""
        return self.geometry.num_distance_solves

    @property
    def num_clamped_nodes(self) -> int:
        """Nodes clamped by the distance limiter in the last update (all ranks)."""
        return self.geometry.num_clamped_nodes

    def current_slab(self) -> TimeSlab:
        """The slab of the last :meth:`update` (RuntimeError before the first one)."""
        return self.geometry.slab

    def update(
        self, levelset: LevelSetInput, slab: TimeSlab, *, time: fem.Constant | None = None
    ) -> SpaceTimeMapping:
        r"""Build :math:`\Theta_h` on ``slab`` for the level set :math:`\phi`.

        Args:
            levelset: Callable ``phi(x, t)`` (``x`` of shape ``(3, n)``, returning ``(n,)``),
                a dolfinx Function on the background mesh (static), a list of
                ``q_t + 1`` Functions (one per time node), or a UFL expression in
                ``ufl.SpatialCoordinate(mesh)`` and a ``fem.Constant`` time (see
                :class:`SpaceTimeLevelSet`).
            slab: Time slab; its ``time_degree`` must equal :math:`q_t` of the mapping.
            time: The time Constant of a UFL level set (found in it if unique).

        Returns:
            ``self``, with :attr:`geometry` the new :class:`SlabGeometry`.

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
        with _seconds("levelset") as timer:
            phi = SpaceTimeLevelSet(
                space, levelset, slab, time=time, approximation=self.levelset_approximation
            )
            check_inside_box(phi, self._boundary_vertex_dofs, self.outside_box)
        timings["levelset"] = timer.elapsed().total_seconds()

        with _seconds("active cells") as timer:
            cut, inside = classify_cells(phi)
            if isinstance(self.blending, FEBlending):
                active = cut
                dof_blending = None
            else:
                dof_blending = self.blending(phi.nodal_values)  # b_i at the P^{q_s} nodes
                near = np.any(dof_blending < 1.0, axis=0)
                active = cut | np.any(near[space.cell_dofs], axis=1)
            owned_active = np.flatnonzero(active[: space.num_owned_cells]).astype(np.int32)
        timings["active_cells"] = timer.elapsed().total_seconds()

        with _seconds("distance") as timer:
            if self._solves_distances():
                displacement, distances, search_seconds, clamped = cell_displacements(
                    space,
                    phi,
                    owned_active,
                    dof_blending,
                    search_direction=self.search_direction,
                    max_newton_iterations=self.max_newton_iterations,
                    max_distance_ratio=self.max_distance_ratio,
                    distance_limiter=self.distance_limiter,
                )
            else:
                displacement, distances, search_seconds, clamped = zero_displacements(
                    phi, owned_active, space
                )
        # the Oswald average of the gradients (G_{h,i}) is O(dofs of the mesh) per slab;
        # "distance" is the kernel: Taylor coefficients along G and the Newton solves
        timings["search_direction"] = search_seconds
        timings["distance"] = timer.elapsed().total_seconds() - search_seconds

        with _seconds("averaging") as timer:
            values = averaged_displacement(
                space,
                displacement,
                owned_active,
                active,
                isinstance(self.blending, FEBlending),
                matched=self.layer_extension == "matched",
            )
            nt = values.shape[0]
            deformation = []
            for i in range(nt):
                f = fem.Function(space.vector_space, name=f"deformation_{i}")
                f.x.array[:] = values[i].ravel()
                deformation.append(f)
        timings["averaging"] = timer.elapsed().total_seconds()

        self._geometry = SlabGeometry(
            slab=slab,
            levelset=phi,
            cut_cells=cut,
            inside_cells=inside,
            active_cells=active,
            owned_active_cells=owned_active,
            deformation=tuple(deformation),
            deformation_values=values,
            distance_values=distances,
            timings=timings,
            num_distance_solves=distances.size if self._solves_distances() else 0,
            num_clamped_nodes=clamped,
        )
        return self

    def _solves_distances(self) -> bool:
        r"""Whether :math:`d_{h,i}` needs solves.

        Not with :math:`q_s = 1`: there :math:`\phi_h = \phi^{lin}`, so :math:`d_{h,i} = 0`
        and :math:`\Theta_h = \mathrm{id}` exactly.
        """
        return self.space.degree > 1

    def _combine(self, weights: npt.NDArray[np.float64], name: str) -> fem.Function:
        f = fem.Function(self.space.vector_space, name=name)
        f.x.array[:] = 0.0
        for w, di in zip(weights, self.geometry.deformation, strict=True):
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
        return np.einsum("im,idg->mdg", basis, self.geometry.deformation_values)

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

    def _solves_distances(self) -> bool:
        """Never: :math:`D_i = 0`."""
        return False
