"""Space-time discrete level set phi_h and its P1 interpolant phi_lin (eq. ``eq:decomp_phi_h``)."""

from __future__ import annotations

from functools import cached_property

from mpi4py import MPI

import numpy as np
import numpy.typing as npt
from dolfinx import fem

from dolfinx_st._typing import SpaceTimeCallable
from dolfinx_st.geometry.slab import TimeSlab
from dolfinx_st.geometry.space import BackgroundSpace

__all__ = ["SpaceTimeCallable", "SpaceTimeLevelSet", "evaluate_levelset"]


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
    """Raise the non-finite-value error on every rank of ``comm`` if ``bad`` on one of them."""
    if comm is not None:
        bad = bool(comm.allreduce(int(bad), op=MPI.MAX))
    if bad:
        raise ValueError(
            f"{name}(x, t) returned NaN or inf at t={t}; check the callable for divisions "
            "by zero or values outside its domain on the background mesh"
        )


class SpaceTimeLevelSet:
    r"""Discrete level set :math:`\phi_h(x,t) = \sum_i \ell_i(t) \phi_{h,i}(x)` on one slab.

    :math:`\phi_{h,i} \in W_h^{q_s}` is the nodal interpolant of :math:`\phi(\cdot, t_i)`;
    :math:`\phi^{lin}_i = I_h^1 \phi_{h,i}` holds its vertex values (``def:philin``).

    Args:
        space: Background space with degree :math:`q_s`.
        levelset: ``phi(x, t)`` with ``x`` of shape ``(3, n)``.
        slab: The time slab (its ``time_degree`` is :math:`q_t`).

    Attributes:
        nodal_values: :math:`\phi_{h,i}` dof values, shape ``(q_t + 1, num_dofs)`` (ghosts
            included, so no scatter is needed).
    """

    def __init__(self, space: BackgroundSpace, levelset: SpaceTimeCallable, slab: TimeSlab):
        """Interpolate the level set at every time node of the slab."""
        self.space = space
        self.levelset = levelset
        self.slab = slab
        comm = space.mesh.comm
        self.nodal_values = np.stack(
            [
                evaluate_levelset(levelset, space.dof_coordinates, t, comm=comm)
                for t in slab.time_nodes
            ]
        )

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
        p1 = fem.functionspace(self.space.mesh, ("Lagrange", 1))
        f = fem.Function(p1, name=f"phi_lin_{i}")
        p1_dofs = np.asarray(p1.dofmap.list[: self.space.num_cells])
        f.x.array[p1_dofs.ravel()] = self.nodal_values[i][self.space.vertex_dofs].ravel()
        return f
