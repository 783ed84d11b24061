"""Space-time discrete level set phi_h and its P1 interpolant phi_lin (eq. ``eq:decomp_phi_h``)."""

from __future__ import annotations

from functools import cached_property
from typing import cast

from mpi4py import MPI

import basix
import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem

from dolfinx_st._parallel import raise_on_every_rank
from dolfinx_st._typing import LevelSetInput, SpaceTimeCallable
from dolfinx_st.geometry.averaging import oswald_average
from dolfinx_st.geometry.slab import TimeSlab
from dolfinx_st.geometry.space import BackgroundSpace

__all__ = [
    "LEVELSET_APPROXIMATIONS",
    "SpaceTimeCallable",
    "SpaceTimeLevelSet",
    "check_levelset_approximation",
    "evaluate_levelset",
]

LEVELSET_APPROXIMATIONS = ("interpolation", "projection")


def check_levelset_approximation(approximation: str, name: str = "approximation") -> str:
    """``approximation`` if it names one of :data:`LEVELSET_APPROXIMATIONS`, else ValueError.

    ``name``: the argument's name in the message.
    """
    if approximation not in LEVELSET_APPROXIMATIONS:
        raise ValueError(f"{name} must be 'interpolation' or 'projection', got {approximation!r}")
    return approximation


def evaluate_levelset(
    levelset: SpaceTimeCallable,
    points: npt.NDArray[np.float64],
    t: float,
    *,
    comm: MPI.Comm | None = None,
    name: str = "phi",
) -> npt.NDArray[np.float64]:
    r"""Evaluate a user level set :math:`\phi(x, t)` in the dolfinx convention.

    Args:
        levelset: Callable ``phi(x, t)`` with ``x`` of shape ``(3, n)``, returning ``(n,)``.
        points: Points of shape ``(n, gdim)``.
        t: Physical time.
        comm: If given, a NaN/inf on any rank raises on every rank.
        name: Name used in error messages.

    Returns:
        Values of shape ``(n,)``.

    Raises:
        ValueError: Wrong output shape, or non-finite values.
    """
    n, gdim = points.shape
    x = np.zeros((3, n))
    x[:gdim] = points.T
    values = np.asarray(levelset(x, float(t)), dtype=np.float64)
    if values.size != n:
        raise ValueError(
            f"{name}(x, t) returned {values.size} values for {n} points; it must return an "
            "array of shape (n,) for x of shape (3, n)"
        )
    values = values.reshape(n)
    raise_if_any(comm, not np.all(np.isfinite(values)), name, t)
    return values


def raise_if_any(comm: MPI.Comm | None, bad: bool, name: str, t: float) -> None:
    """Raise the non-finite-value error on every rank of ``comm`` if ``bad`` on one of them.

    ``comm=None``: a local check (:func:`dolfinx_st._parallel.raise_on_every_rank`).
    """
    message = (
        f"{name}(x, t) returned NaN or inf at t={t}; check the callable for divisions "
        "by zero or values outside its domain on the background mesh"
    )
    raise_on_every_rank(comm, message if bad else None, lambda _rank, text: ValueError(text))


class SpaceTimeLevelSet:
    r"""Discrete level set :math:`\phi_h(x,t) = \sum_i \ell_i(t) \phi_{h,i}(x)` on one slab.

    :math:`\phi_{h,i} \in W_h^{q_s}` is the nodal interpolant of :math:`\phi(\cdot, t_i)`
    (eq. ``eq:decomp_phi_h``); :math:`\phi^{lin}_i = I_h^1 \phi_{h,i}` holds its vertex
    values (``def:philin``). With ``approximation="projection"`` it is instead
    :math:`P_h^\Gamma \Pi_T \phi(\cdot, t_i)`: the element-wise :math:`L^2` projection
    onto :math:`P^{q_s}(T)` (a rule of degree :math:`2q_s + 4`), averaged at shared dofs
    like :math:`P_h^\Gamma` (nodal values; NGSolve's ``Set``, which ngsxfem's
    ``LevelSetMeshAdaptation_Spacetime`` uses, averages hierarchical coefficients: the same
    function at :math:`q_s = 1`, a higher-order difference above). Both are
    :math:`O(h^{q_s+1})`, but where :math:`\phi` is convex across the interface the
    interpolant is biased to one side: at :math:`q_s = 1` the P1 interpolant of a circle's
    distance function encloses :math:`|\Omega| - c h^2` (measured :math:`c \approx 0.52`),
    the projection has no such bias (:math:`|c| \approx 0.005`). Its sums over the cells
    of a dof depend on the partition at rounding level, as the averages of the mapping do.
    The level set may be given as

    - a callable ``phi(x, t)``, ``x`` of shape ``(3, n)``, returning ``(n,)``;
    - a dolfinx ``fem.Function`` on the background mesh (static in time), or a list/tuple of
      ``q_t + 1`` Functions, one per time node :math:`t_i`; a Function of another space
      is interpolated into :math:`W_h^{q_s}`;
    - a UFL expression in ``ufl.SpatialCoordinate(mesh)`` and a ``fem.Constant`` time
      ``t`` (``time``; found in the expression if it holds exactly one scalar Constant),
      interpolated at the P^{q_s} nodes for each :math:`t_i` through ``fem.Expression``
      (the Constant keeps the value :math:`t_{q_t}` afterwards).

    Args:
        space: Background space with degree :math:`q_s`.
        levelset: The level set, see above.
        slab: The time slab (its ``time_degree`` is :math:`q_t`).
        time: The time Constant of a UFL level set.
        approximation: ``"interpolation"`` (the paper's, default) or ``"projection"``
            (callables only).

    Attributes:
        nodal_values: :math:`\phi_{h,i}` dof values, shape ``(q_t + 1, num_dofs)`` (ghosts
            included, so no scatter is needed).

    Raises:
        ValueError: Non-finite values, a list of the wrong length, or a UFL expression
            without a unique time Constant (on every rank).
    """

    def __init__(
        self,
        space: BackgroundSpace,
        levelset: LevelSetInput,
        slab: TimeSlab,
        *,
        time: fem.Constant | None = None,
        approximation: str = "interpolation",
    ):
        """Interpolate (or project) the level set at every time node of the slab."""
        check_levelset_approximation(approximation)
        if approximation == "projection" and (
            isinstance(levelset, list | tuple | ufl.core.expr.Expr) or not callable(levelset)
        ):
            raise ValueError(
                "approximation='projection' needs the level set as a callable phi(x, t); a "
                "Function or UFL expression is interpolated (pass a callable, or use "
                "approximation='interpolation')"
            )
        self.approximation = approximation
        self.space = space
        self.levelset = levelset
        self.slab = slab
        comm = space.mesh.comm
        if isinstance(levelset, fem.Function):
            self.nodal_values = np.stack([self._from_function(levelset)] * slab.num_nodes)
        elif isinstance(levelset, list | tuple):
            if len(levelset) != slab.num_nodes or not all(
                isinstance(f, fem.Function) for f in levelset
            ):
                raise ValueError(
                    f"a level set given as a sequence needs q_t + 1 = {slab.num_nodes} "
                    f"dolfinx Functions (one per time node), got {len(levelset)} item(s)"
                )
            self.nodal_values = np.stack([self._from_function(f) for f in levelset])
        elif isinstance(levelset, ufl.core.expr.Expr):
            self.nodal_values = self._from_ufl(levelset, time)
        elif approximation == "projection":
            self.nodal_values = self._projected(cast(SpaceTimeCallable, levelset))
        else:
            self.nodal_values = np.stack(
                [
                    evaluate_levelset(
                        cast(SpaceTimeCallable, levelset), space.dof_coordinates, t, comm=comm
                    )
                    for t in slab.time_nodes
                ]
            )
        if isinstance(levelset, list | tuple | ufl.core.expr.Expr):  # Functions are Exprs
            for i, t in enumerate(slab.time_nodes):
                raise_if_any(comm, not np.all(np.isfinite(self.nodal_values[i])), "phi", t)

    def _projected(self, levelset: SpaceTimeCallable) -> npt.NDArray[np.float64]:
        r""":math:`P_h^\Gamma \Pi_T \phi(\cdot, t_i)` for every time node, ghosts included.

        On an affine cell the :math:`L^2(T)` projection is :math:`c = M^{-1} N^T W \phi(F_T
        \hat x_q)` with the reference mass matrix :math:`M = N^T W N` (the Jacobian cancels),
        one matrix for all cells; the per-cell coefficients are averaged over the owned cells
        of all ranks (sum, count and a reverse scatter).
        """
        space = self.space
        rule = basix.make_quadrature(space.element.cell_type, 2 * space.degree + 4)
        points = np.asarray(rule[0], dtype=np.float64)
        weights = np.asarray(rule[1], dtype=np.float64)
        basis = np.asarray(space.element.tabulate(0, points))[0, :, :, 0]  # (nq, nd)
        projector = np.linalg.solve(basis.T @ (weights[:, None] * basis), basis.T * weights)
        owned = space.num_owned_cells
        physical = space.push_forward(np.arange(owned, dtype=np.int32), points)
        flat = physical.reshape(-1, space.gdim)
        comm = space.mesh.comm
        per_cell = np.stack(
            [
                evaluate_levelset(levelset, flat, t, comm=comm).reshape(owned, points.shape[0])
                @ projector.T
                for t in self.slab.time_nodes
            ],
            axis=2,
        )
        averaged, _ = oswald_average(space.dof_index_map, space.cell_dofs[:owned], per_cell)
        return np.ascontiguousarray(averaged.T)

    def _from_function(self, f: fem.Function) -> npt.NDArray[np.float64]:
        """Dof values of ``f`` in :math:`W_h^{q_s}` (copied, or interpolated), ghosts included."""
        space = self.space
        if f.function_space.mesh is not space.mesh:
            raise ValueError("a level set Function must live on the background mesh")
        if f.function_space is space.scalar_space:
            return np.array(f.x.array[: space.num_dofs], dtype=np.float64)
        target = fem.Function(space.scalar_space)
        target.interpolate(f)
        target.x.scatter_forward()
        return np.array(target.x.array, dtype=np.float64)

    def _from_ufl(
        self, expr: ufl.core.expr.Expr, time: fem.Constant | None
    ) -> npt.NDArray[np.float64]:
        r""":math:`\phi_{h,i}` from a UFL expression at each time node, via fem.Expression."""
        if time is None:
            constants = [
                c
                for c in ufl.algorithms.analysis.extract_type(expr, ufl.Constant)
                if isinstance(c, fem.Constant) and c.value.size == 1
            ]
            if len(constants) != 1:
                raise ValueError(
                    "a UFL level set needs its time as a fem.Constant: pass time=t "
                    f"(found {len(constants)} scalar Constant(s) in the expression)"
                )
            time = constants[0]
        space = self.space
        expression = fem.Expression(expr, space.scalar_space.element.interpolation_points)
        target = fem.Function(space.scalar_space)
        values = []
        for t in self.slab.time_nodes:
            time.value = t
            target.interpolate(expression)
            target.x.scatter_forward()
            values.append(np.array(target.x.array, dtype=np.float64))
        return np.stack(values)

    @cached_property
    def cell_values(self) -> npt.NDArray[np.float64]:
        r""":math:`\phi_{h,i}` dofs per local cell, shape ``(q_t + 1, num_cells, num_dofs)``."""
        return self.nodal_values[:, self.space.cell_dofs]

    @cached_property
    def vertex_values(self) -> npt.NDArray[np.float64]:
        r""":math:`\phi^{lin}_i` per local cell vertex, shape ``(q_t + 1, num_cells, tdim + 1)``."""
        return self.nodal_values[:, self.space.vertex_dofs]

    def vertex_values_at(self, tau: npt.ArrayLike) -> npt.NDArray[np.float64]:
        r""":math:`\phi^{lin}(v, t)` at reference times ``tau`` (shape ``(m,)``).

        Returns:
            Shape ``(m, num_cells, tdim + 1)``.
        """
        basis = self.slab.basis(np.atleast_1d(np.asarray(tau, dtype=np.float64)))
        return np.einsum("im,icv->mcv", basis, self.vertex_values)

    def function(self, i: int) -> fem.Function:
        r"""The dolfinx Function :math:`\phi_{h,i}` of time node ``i``."""
        f = fem.Function(self.space.scalar_space, name=f"phi_h_{i}")
        f.x.array[:] = self.nodal_values[i]
        return f

    def function_at(self, t: float) -> fem.Function:
        r""":math:`\phi_h(\cdot, t)` as a P^{q_s} Function (``t`` physical, in the slab)."""
        basis = self.slab.basis(self.slab.to_reference(t))
        f = fem.Function(self.space.scalar_space, name="phi_h")
        f.x.array[:] = basis @ self.nodal_values
        return f

    def linear_function(self, i: int) -> fem.Function:
        r""":math:`\phi^{lin}_i = I_h^1 \phi_{h,i}` as a P1 Function."""
        p1 = self.space.linear_space
        f = fem.Function(p1, name=f"phi_lin_{i}")
        p1_dofs = np.asarray(p1.dofmap.list[: self.space.num_cells])
        f.x.array[p1_dofs.ravel()] = self.nodal_values[i][self.space.vertex_dofs].ravel()
        return f
