r"""Output of the moving geometry: VTX (ADIOS2) files of :math:`\Omega_h(t)` over time.

:class:`MovingDomainWriter` keeps one P^{q_s} geometry mesh sharing the topology of the
background mesh; at every written time ``t`` it moves the geometry nodes in place to
:math:`\Theta_h(x_j, t) = x_j + D(x_j, t)` and writes, on that mesh, :math:`\phi_h(t)`,
the smooth blending :math:`b(\phi_h(t))` (smooth blending only), :math:`D(t)` and any user
fields (e.g. a solution :math:`u_h(t)`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

from mpi4py import MPI

import dolfinx
import dolfinx.io
import numpy as np
import numpy.typing as npt
from dolfinx import fem

from dolfinx_st.geometry.blending import SmoothBlending
from dolfinx_st.geometry.mapping import SpaceTimeMapping

__all__ = ["MovingDomainWriter"]

FieldAtTime = Callable[[float], fem.Function]
"""``u(t) -> Function`` on the background mesh, e.g. a solution :math:`u_h(t)`."""


class MovingDomainWriter:
    r"""Write :math:`\Omega_h(t)` with :math:`\phi_h`, :math:`b`, :math:`D` and user fields to VTX.

    The output mesh has P^{q_s} geometry; its nodes are moved in place to
    :math:`\Theta_h(\cdot, t)` (eq. ``eq:def:ThehG``) before every write, so the files
    show the curved, moving cells. Fields: ``phi_h`` (:math:`\phi_h(t)`,
    eq. ``eq:decomp_phi_h``), ``blending`` (:math:`b(\phi_h(t))`, eq.
    ``eq:def_b_example``; smooth blending only), ``deformation`` (:math:`D(t) =
    \Theta_h(\cdot, t) - \mathrm{id}`) and one per entry of ``fields``, interpolated into
    the P^{q_s} space of the background mesh when it lives elsewhere.

    Args:
        comm: Communicator (that of the mapping's mesh).
        filename: The ``.bp`` directory to write.
        mapping: The mapping; call :meth:`write` after each ``mapping.update`` for times
            in the current slab.
        fields: ``name -> u(t)`` callables returning a Function on the background mesh.
        engine: ADIOS2 engine (``"BPFile"`` default).

    Example:
        >>> writer = MovingDomainWriter(comm, "kite.bp", mapping, fields={"u_h": u_at})
        >>> for slab in slabs:
        ...     mapping.update(phi, slab)
        ...     writer.write(slab.t_end)
        >>> writer.close()
    """

    def __init__(
        self,
        comm: MPI.Comm,
        filename: str | Path,
        mapping: SpaceTimeMapping,
        *,
        fields: Mapping[str, FieldAtTime] | None = None,
        engine: str = "BPFile",
    ):
        """Build the P^{q_s} output mesh and the output Functions, open the VTX writer."""
        space = mapping.space
        self.mapping = mapping
        self.fields = dict(fields or {})
        celltype = space.mesh.topology.cell_type
        cmap = fem.coordinate_element(celltype, space.degree, int(space.element.lagrange_variant))
        self.mesh = fem.interpolate_geometry(space.mesh, cmap)
        geometry_dofs = np.asarray(self.mesh.geometry.dofmaps[0][: space.num_cells])
        # geometry node geometry_dofs[c, j] sits at the background P^{q_s} dof cell_dofs[c, j]
        self._geometry_nodes = geometry_dofs.ravel()
        self._geometry_source = space.cell_dofs.ravel()
        V = fem.functionspace(self.mesh, ("Lagrange", space.degree))
        W = fem.functionspace(self.mesh, ("Lagrange", space.degree, (space.gdim,)))
        out_dofs = np.asarray(V.dofmap.list[: space.num_cells])
        self._to_output = np.arange(space.num_dofs)  # background dof -> output dof
        self._to_output[space.cell_dofs.ravel()] = out_dofs.ravel()
        self.phi = fem.Function(V, name="phi_h")
        self.deformation = fem.Function(W, name="deformation")
        outputs = [self.phi, self.deformation]
        self.blending: fem.Function | None = None
        if isinstance(mapping.blending, SmoothBlending):
            self.blending = fem.Function(V, name="blending")
            outputs.append(self.blending)
        self._user: dict[str, fem.Function] = {}
        for name in self.fields:
            self._user[name] = fem.Function(V, name=name)
            outputs.append(self._user[name])
        self._scratch = fem.Function(space.scalar_space)
        self.filename = Path(filename)
        self._writer = dolfinx.io.VTXWriter(comm, self.filename, outputs, engine=engine)
        self.num_writes = 0

    def _copy(self, target: fem.Function, values: npt.NDArray[np.float64]) -> None:
        """Copy background P^{q_s} dof values (``(num_dofs, bs)``) to an output Function."""
        bs = target.function_space.dofmap.index_map_bs
        target.x.array.reshape(-1, bs)[self._to_output] = values.reshape(-1, bs)

    def _field_values(self, u: fem.Function) -> npt.NDArray[np.float64]:
        space = self.mapping.space
        if u.function_space is space.scalar_space:
            return np.asarray(u.x.array[: space.num_dofs])
        self._scratch.interpolate(u)
        self._scratch.x.scatter_forward()
        return np.asarray(self._scratch.x.array)

    def theta_values(self, t: float) -> npt.NDArray[np.float64]:
        r""":math:`\Theta_h(x_j, t)` at the P^{q_s} dofs, shape ``(num_dofs, gdim)``."""
        space = self.mapping.space
        displacement = self.mapping.deformation_at(t).x.array.reshape(-1, space.gdim)
        return space.dof_coordinates + displacement

    def write(self, t: float) -> None:
        r"""Move the mesh to :math:`\Theta_h(\cdot, t)` and write all fields at ``t``.

        ``t`` must lie in the mapping's current slab (collective).
        """
        mapping = self.mapping
        space = mapping.space
        slab = mapping.current_slab()
        if not slab.t_start - 1e-12 * slab.dt <= t <= slab.t_end + 1e-12 * slab.dt:
            raise ValueError(f"t = {t} is outside the current slab ({slab.t_start}, {slab.t_end}]")
        displacement = mapping.deformation_at(t).x.array.reshape(-1, space.gdim)
        theta = space.dof_coordinates + displacement
        self.mesh.geometry.x[self._geometry_nodes, : space.gdim] = theta[self._geometry_source]
        phi = mapping.levelset.function_at(t).x.array
        self._copy(self.phi, phi)
        self._copy(self.deformation, displacement)
        if self.blending is not None:
            self._copy(self.blending, mapping.blending(phi))
        for name, u_at in self.fields.items():
            self._copy(self._user[name], self._field_values(u_at(t)))
        self._writer.write(float(t))
        self.num_writes += 1

    def close(self) -> None:
        """Close the VTX file (collective)."""
        self._writer.close()

    def __enter__(self) -> MovingDomainWriter:
        """Use as a context manager; closes on exit."""
        return self

    def __exit__(self, *args: object) -> None:
        """Close the file."""
        self.close()
