"""UFL front end: moment-fitted space-time weights assembled by dolfinx."""

from mpi4py import MPI

import numpy as np
import pytest
import ufl
from dolfinx import mesh as dmesh

from dolfinx_st import IdentityMapping, SpaceTimeMapping, TimeSlab, create_box_mesh
from dolfinx_st.integration.forms import SpaceTimeIntegrator

# straight space-time cut: Omega(t) = {x < 0.3 + 0.4 t - 0.1 y} in the unit square, t in [0, 1]


def phi(x, t):
    return x[0] - 0.3 - 0.4 * t + 0.1 * x[1]


def exact(a: int, b: int, c: int) -> float:
    """Integral of x^a y^b t^c over the cut, by 1D Gauss rules (x-integral in closed form)."""
    g, w = np.polynomial.legendre.leggauss(12)
    g, w = 0.5 * (g + 1), 0.5 * w
    y, t = np.meshgrid(g, g, indexing="ij")
    upper = 0.3 + 0.4 * t - 0.1 * y
    return float(np.einsum("i,j,ij->", w, w, upper ** (a + 1) / (a + 1) * y**b * t**c))


def _integrator(mapping_type, comm, degree=3, time_points=3):
    mesh = create_box_mesh(comm, [0, 0], [1, 1], 0.2, kind="structured")
    mapping = mapping_type(mesh, 2, 1)
    mapping.update(phi, TimeSlab(0.0, 1.0, 1))
    return SpaceTimeIntegrator(mapping, degree=degree, time_points=time_points).update()


@pytest.mark.parametrize("mapping_type", [IdentityMapping, SpaceTimeMapping])
@pytest.mark.parametrize(("a", "b", "c"), [(0, 0, 0), (1, 1, 1), (2, 0, 2), (0, 3, 0), (1, 2, 2)])
def test_polynomials_exact_on_straight_cut(mapping_type, a, b, c) -> None:
    # linear phi: Theta_h = id, and the fitted weights are exact for degree <= 3 in x, 2 in t
    integrator = _integrator(mapping_type, MPI.COMM_WORLD)
    value = integrator.assemble_scalar(lambda p: p.x[0] ** a * p.x[1] ** b * p.t**c)
    assert abs(value - exact(a, b, c)) < 1e-13


def test_load_vector_sums_to_integral() -> None:
    integrator = _integrator(SpaceTimeMapping, MPI.COMM_WORLD)
    space = integrator.mapping.space
    v = ufl.TestFunction(space.scalar_space)
    (load,) = integrator.assemble_vector(lambda p: p.x[0] * v)
    owned = space.dof_index_map.size_local
    total = MPI.COMM_WORLD.allreduce(float(load[:owned].sum()), op=MPI.SUM)
    assert abs(total - exact(1, 0, 0)) < 1e-13


def test_matrix_blocks_of_space_time_mass() -> None:
    integrator = _integrator(SpaceTimeMapping, MPI.COMM_WORLD)
    V = integrator.mapping.space.scalar_space
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    psi = np.vstack([1.0 - integrator.tau, integrator.tau])  # P1 Lagrange in time
    blocks = integrator.assemble_matrix(lambda p: u * v, psi)
    ones = blocks[0][0].createVecRight()
    ones.set(1.0)
    y = blocks[0][0].createVecLeft()
    # 1^T A_jl 1 = int psi_j psi_l over Q^lin: sum of all blocks = |Q^lin|
    total = 0.0
    for row in blocks:
        for block in row:
            block.mult(ones, y)
            total += y.sum()
    assert abs(total - exact(0, 0, 0)) < 1e-12


def test_mpi_equals_serial() -> None:
    comm = MPI.COMM_WORLD
    parallel = _integrator(SpaceTimeMapping, comm).assemble_scalar(lambda p: ufl.sin(p.x[0]) * p.t)
    serial = _integrator(SpaceTimeMapping, MPI.COMM_SELF).assemble_scalar(
        lambda p: ufl.sin(p.x[0]) * p.t
    )
    assert abs(parallel - serial) < 1e-13


def test_mapped_circle_area_beats_p1() -> None:
    # static circle r = 0.6: |Q_h| over a unit slab -> pi r^2; mapping of order 2 is far
    # closer than the P1 geometry
    def circle(x, t):
        return np.sqrt(x[0] ** 2 + x[1] ** 2) - 0.6

    comm = MPI.COMM_WORLD
    mesh = create_box_mesh(comm, [-1, -1], [1, 1], 0.2, kind="structured")
    errors = []
    for mapping_type in (IdentityMapping, SpaceTimeMapping):
        mapping = mapping_type(mesh, 2, 1)
        mapping.update(circle, TimeSlab(0.0, 1.0, 1))
        integrator = SpaceTimeIntegrator(mapping, degree=4, time_points=2).update()
        errors.append(abs(integrator.assemble_scalar(lambda p: 1.0 + 0 * p.t) - np.pi * 0.36))
    assert errors[1] < 0.05 * errors[0]


def test_bad_arguments() -> None:
    mesh = dmesh.create_unit_square(MPI.COMM_WORLD, 2, 2)
    mapping = IdentityMapping(mesh, 1, 1)
    with pytest.raises(ValueError):
        SpaceTimeIntegrator(mapping, degree=-1, time_points=2)
    with pytest.raises(ValueError):
        SpaceTimeIntegrator(mapping, degree=2, time_points=0)
