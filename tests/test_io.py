"""The VTX writer of the moving geometry (dolfinx_st.io.MovingDomainWriter)."""

from __future__ import annotations

from pathlib import Path

from mpi4py import MPI

import numpy as np
import pytest
from dolfinx import fem

from dolfinx_st import SmoothBlending, SpaceTimeMapping, create_box_mesh, load_case, time_slabs
from dolfinx_st.io import MovingDomainWriter


@pytest.fixture
def out_dir(comm, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("vtx") if comm.rank == 0 else None
    return Path(comm.bcast(str(path) if path else None, root=0))


@pytest.mark.parametrize("blending", [None, SmoothBlending(0.1, 4)], ids=["fe", "smooth"])
def test_writer_moves_the_mesh_to_theta_and_writes_bp(comm, out_dir, blending) -> None:
    case = load_case("kite")
    mesh = create_box_mesh(comm, *case.box, h=0.45)
    mapping = SpaceTimeMapping(mesh, 2, 2, blending=blending)
    U = fem.functionspace(mesh, ("Lagrange", 1))  # another space: interpolated into P^2

    def u_at(t: float) -> fem.Function:
        u = fem.Function(U)
        u.interpolate(lambda x: case.solution(x, t))
        return u

    filename = out_dir / f"kite_{'fe' if blending is None else 'smooth'}.bp"
    writer = MovingDomainWriter(comm, filename, mapping, fields={"u_h": u_at})
    assert (writer.blending is None) == (blending is None)
    worst = 0.0
    for slab in list(time_slabs(case.t_end, 4, 2))[:2]:
        mapping.update(case.levelset, slab)
        for tau in (0.0, 0.5, 1.0):
            t = float(slab.to_physical(tau))
            writer.write(t)
            # the output geometry is x + D(t), node for node, and equals deformed_mesh(t)
            fresh = mapping.deformed_mesh(t).geometry.x
            worst = max(worst, float(np.max(np.abs(writer.mesh.geometry.x - fresh), initial=0)))
            space = mapping.space
            nodes = np.asarray(writer.mesh.geometry.dofmaps[0][: space.num_cells]).ravel()
            theta = writer.theta_values(t)[space.cell_dofs.ravel()]
            assert np.array_equal(writer.mesh.geometry.x[nodes, :2], theta)
            # phi_h(t) and D(t) copied exactly onto the output dofs
            phi = mapping.levelset.function_at(t).x.array
            assert np.array_equal(writer.phi.x.array[writer._to_output], phi)
        with pytest.raises(ValueError, match="outside the current slab"):
            writer.write(slab.t_end + 0.1)
    writer.close()
    assert comm.allreduce(worst, op=MPI.MAX) == 0.0
    assert writer.num_writes == 6
    comm.barrier()
    if comm.rank == 0:
        files = {p.name for p in filename.iterdir()}
        assert {"md.idx", "md.0"} <= files and any(f.startswith("data.") for f in files)
        assert sum(p.stat().st_size for p in filename.iterdir()) > 0
