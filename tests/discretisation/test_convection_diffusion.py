r"""Fast tier of the unfitted space-time DG method (SPEC-DG §2) and its study.

Facts checked (each runs in seconds, serially and on 2 ranks):

- the distributed solve gives the serial errors to rounding;
- with :math:`u` in :math:`V_h^n` and the geometry exact, :math:`u_h = u` to rounding;
- for :math:`f = 0` the drift of :math:`\int_{\Omega_h(t)} u_h` decreases under refinement;
- smooth blending: :math:`\Theta_h^{n-1}(\cdot, t_{n-1}) = \Theta_h^n(\cdot, t_{n-1})` to
  rounding; FE blending: they differ;
- bad input raises ``ValueError``.
"""

from __future__ import annotations

import dataclasses
import warnings

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest

from dolfinx_st import (
    FEBlending,
    SmoothBlending,
    SpaceTimeMapping,
    TimeSlab,
    create_box_mesh,
    time_slabs,
)
from dolfinx_st.app.cases import Case, load_case
from dolfinx_st.app.solve import convection_diffusion_study
from dolfinx_st.discretisation.convection_diffusion import (
    ITERATIVE_PETSC_OPTIONS,
    UFL,
    SpaceTimeConvectionDiffusion,
)


def _study(comm, case, k, levels, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # coarse-level limiter/penalty notes
        return convection_diffusion_study(case, k, levels, comm=comm, **kwargs)


def test_mpi_equals_serial():
    """circle_updown, k = 2, level 1: COMM_WORLD gives the COMM_SELF errors and mass."""
    world = _study(MPI.COMM_WORLD, "circle_updown", 2, [1], distance_limiter=0.5)["levels"][0]
    serial = _study(MPI.COMM_SELF, "circle_updown", 2, [1], distance_limiter=0.5)["levels"][0]
    for key in ("e_T", "e_max", "e_H1", "mass_T"):
        assert world[key] == pytest.approx(serial[key], rel=1e-10, abs=1e-14), key
    assert world["ndofs"] == serial["ndofs"]
    assert world["e_T"] < 0.1  # a real solve, not two zeros


def test_iterative_solve_gives_the_direct_errors():
    """GMRES + additive Schwarz / ILU (``--iterative``) reaches the direct solve's errors,
    also on several ranks (circle_updown, k = 2, level 2)."""
    common = {"distance_limiter": 0.5}
    direct = _study(MPI.COMM_WORLD, "circle_updown", 2, [2], **common)["levels"][0]
    info = _study(
        MPI.COMM_WORLD, "circle_updown", 2, [2], petsc_options=ITERATIVE_PETSC_OPTIONS, **common
    )
    assert info["petsc_options"] == ITERATIVE_PETSC_OPTIONS
    iterative = info["levels"][0]
    for key in ("e_T", "e_max", "e_H1", "mass_T"):
        assert iterative[key] == pytest.approx(direct[key], rel=1e-8), key
    assert iterative["e_T"] != direct["e_T"]  # another solver: equal only to its tolerance
    assert direct["e_T"] < 0.02  # a real solve (measured 6.5e-3)


MOVING_FRONT = Case(
    name="moving_front",
    gdim=2,
    box=((0.0, 0.0), (1.0, 1.0)),
    t_end=0.5,
    levelset=lambda x, t, m: x[0] - 0.3 - 0.2 * t,  # Omega(t) = {x < 0.3 + 0.2 t}
    velocity=lambda x, t, m: (0.2 + m.zero(x), m.zero(x)),  # w . n = V_n = 0.2
    alpha=1.0,
    solution=lambda x, t, m: 1.0 + t + m.zero(x),  # f = 1 (derived), d_n u = 0
    h0=0.25,
    dt0=0.25,
)


@pytest.mark.parametrize("k", [1, 2])
@pytest.mark.parametrize("blending", [FEBlending(), SmoothBlending(0.1, 4)], ids=["fe", "smooth"])
def test_exact_solution_in_space(k, blending):
    r"""u = 1 + t lies in V_h^n, the planar front is exact with Θ_h = id: u_h = u to rounding.

    The DG form is consistent (no boundary term, J_n(u, v) = 0 for u constant in space), so
    every slab reproduces u, also the upwind transfer.
    """
    comm = MPI.COMM_WORLD
    case = MOVING_FRONT
    mesh = create_box_mesh(comm, *case.box, case.h0)
    mapping = SpaceTimeMapping(mesh, k, k, blending=blending, outside_box="ignore")
    solver = SpaceTimeConvectionDiffusion(mapping, case, k, k)
    errors = []
    for slab in time_slabs(case.t_end, case.num_slabs(0), k):
        r = solver.step(slab)
        errors.append(np.sqrt(r.error_end_squared))
        assert np.sqrt(r.gradient_error_squared) <= 1e-10
        area = 0.3 + 0.2 * slab.t_end  # |Omega(t_n)|
        assert r.mass_end == pytest.approx((1.0 + slab.t_end) * area, rel=1e-10)
    assert len(errors) == 2
    assert max(errors) <= 1e-10


def _mass_case(source=lambda x, t, m: x[0] - x[0]):
    # f = x0 - x0: zero, but not UFL's Zero (test_literal_zero_source checks the literal)
    base = load_case("circle_updown")
    return dataclasses.replace(
        base,
        name="circle_updown_f0",
        solution=None,
        source=source,
        initial=lambda x, m: 1.0 + m.cos(m.pi * m.sqrt(x[0] ** 2 + x[1] ** 2)),
    )


def test_literal_zero_source():
    # f = 0 * x[0] is UFL's Zero: the form layer drops that integral, and the slab gives
    # the same solution as f = x0 - x0 (a zero that UFL does not simplify)
    masses = []
    for source in (lambda x, t, m: 0.0 * x[0], lambda x, t, m: x[0] - x[0]):
        case = _mass_case(source=source)
        mesh = create_box_mesh(MPI.COMM_WORLD, *case.box, 0.25)
        mapping = SpaceTimeMapping(mesh, 1, 1)
        solver = SpaceTimeConvectionDiffusion(mapping, case, 1, 1)
        masses.append(solver.step(TimeSlab(0.0, 0.125, 1)).mass_end)
    assert masses[0] == pytest.approx(masses[1], rel=1e-12)
    assert masses[0] > 0.5


def test_mass_drift_decreases():
    r"""f = 0: |∫_{Ω_h(T)} u_h − ∫_{Ω_h(0)} u_0| decreases with h (k = 2, levels 0–2).

    Measured: 3.6e-3, 2.7e-3, 3.8e-4 (level 3: 3.0e-5). With k = 1 the drift is
    pre-asymptotic up to level 3 (1.1e-3, 7.6e-4, 1.4e-3, 7.6e-4; then 2.6e-4, 7.9e-5).
    """
    info = _study(MPI.COMM_WORLD, _mass_case(), 2, [0, 1, 2], distance_limiter=0.5)
    rows = info["levels"]
    drift = [r["mass_drift"] for r in rows]
    assert all(r["e_T"] is None for r in rows)
    # ∫ u_0 over the disc of radius 0.5: π/4 + 1 − 2/π = 1.14878...
    assert rows[2]["mass_0"] == pytest.approx(np.pi / 4 + 1 - 2 / np.pi, rel=1e-4)
    assert drift[2] < drift[1] < drift[0]
    assert drift[2] < drift[1] / 4
    assert drift[2] < 1e-3 * rows[2]["mass_0"]


def test_smooth_blending_slab_ends_coincide():
    r"""Smooth blending: max_n ‖Θ_h^{n−1}(t_{n−1}) − Θ_h^n(t_{n−1})‖∞ is at rounding level."""
    row = _study(
        MPI.COMM_WORLD,
        "circle_updown",
        2,
        [2],
        blending=SmoothBlending(0.1, 4),
        distance_limiter=0.5,
    )["levels"][0]
    assert row["n_slabs"] == 4
    assert row["slab_end_mismatch"] < 1e-12


def test_fe_blending_slab_ends_differ():
    """FE blending: the mappings of two slabs differ at the common time (a transfer is needed)."""
    row = _study(MPI.COMM_WORLD, "circle_updown", 2, [2], distance_limiter=0.5)["levels"][0]
    assert row["slab_end_mismatch"] > 1e-4
    assert row["transfer_failures"] == 0
    assert row["e_T"] < 1e-2


def test_wrong_dimension_raises():
    mesh = dolfinx.mesh.create_unit_cube(MPI.COMM_WORLD, 2, 2, 2)
    mapping = SpaceTimeMapping(mesh, 1, 1)
    with pytest.raises(ValueError, match="2D"):
        SpaceTimeConvectionDiffusion(mapping, load_case("kite"), 1, 1)


def test_bad_alpha_raises():
    with pytest.raises(ValueError, match="alpha"):
        dataclasses.replace(MOVING_FRONT, alpha=0.0)
    with pytest.raises(ValueError, match="alpha"):
        dataclasses.replace(MOVING_FRONT, alpha=-1.0)


def test_neither_solution_nor_source_raises():
    # a case without them still serves the geometry study; the DG study checks them
    case = dataclasses.replace(MOVING_FRONT, solution=None, source=None)
    with pytest.raises(ValueError, match="solution u or a source f"):
        case.check_convection_diffusion()
    with pytest.raises(ValueError, match="solution u or a source f"):
        convection_diffusion_study(case, 1, [0], comm=MPI.COMM_WORLD)
    case = dataclasses.replace(MOVING_FRONT, solution=None, source=lambda x, t, m: 0.0 * x[0])
    with pytest.raises(ValueError, match="u0"):
        case.check_convection_diffusion()
    with pytest.raises(ValueError, match="velocity"):
        dataclasses.replace(MOVING_FRONT, velocity=None).check_convection_diffusion()


def test_study_bad_arguments_raise():
    with pytest.raises(ValueError, match="k must be"):
        convection_diffusion_study("circle_updown", 0, [0], comm=MPI.COMM_WORLD)
    with pytest.raises(ValueError, match="q_s"):
        convection_diffusion_study("circle_updown", 2, [0], comm=MPI.COMM_WORLD, q_s=0)
    with pytest.raises(ValueError, match=r"[Uu]nknown case"):
        convection_diffusion_study("no_such_case", 2, [0], comm=MPI.COMM_WORLD)


def test_slabs_must_be_consecutive():
    # u_h^{n-1,-} is the last slab's top trace: a gap or a restart is an error
    case = MOVING_FRONT
    mesh = create_box_mesh(MPI.COMM_WORLD, *case.box, 0.25, kind="structured")
    solver = SpaceTimeConvectionDiffusion(SpaceTimeMapping(mesh, 1, 1), case, 1, 1)
    with pytest.raises(ValueError, match="start at t = 0"):
        solver.step(TimeSlab(0.1, 0.2, 1))
    solver.step(TimeSlab(0.0, 0.125, 1))
    with pytest.raises(ValueError, match="consecutive"):
        solver.step(TimeSlab(0.25, 0.375, 1))


def test_error_functional_is_converged_in_its_quadrature():
    r"""e_T on the default error rule (2k_s + 4) is converged; the forms' rule (2k_s) is not.

    :math:`(u - u_h)^2` is of degree :math:`2k_s + 2` at leading order, and the forms' rule
    misses more of it the smaller the error: circle_updown, k = 2, last slab, relative
    difference of degree 4 to degree 16: 9.6e-03 at level 2, 6.4e-02 at level 3 (at level 4
    the forms' rule reads 4.4e-05 for 5.0e-05).
    """
    from dolfinx_st.app.solve import case_mesh
    from dolfinx_st.integration.compiled import CompiledSpaceTimeForm, assemble_scalar

    comm = MPI.COMM_WORLD
    case = load_case("circle_updown")
    mesh = case_mesh(case, comm, 3)
    mapping = SpaceTimeMapping(mesh, 2, 2, distance_limiter=0.5)
    solver = SpaceTimeConvectionDiffusion(mapping, case, 2, 2)
    assert solver.error_quadrature_degree == 8
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for slab in time_slabs(case.t_end, case.num_slabs(3), 2):
            result = solver.step(slab)
    st = solver.space
    e = solver.problem.u.value - case.solution(st.x, st.t, UFL)

    def e_T(degree):
        form = CompiledSpaceTimeForm(st, e**2 * st.dOmega_end, quadrature_degree=degree)
        return np.sqrt(assemble_scalar(st, form))

    reference = e_T(16)
    assert np.sqrt(result.error_end_squared) == pytest.approx(reference, rel=1e-5)
    assert abs(e_T(4) - reference) > 3e-2 * reference
    assert 1e-4 < reference < 1e-3  # a real solve


def test_error_degree_with_a_callable_raises():
    """A callable's samples live on the space's rule: another degree would misread them."""
    from dolfinx_st.integration.compiled import CompiledSpaceTimeForm
    from dolfinx_st.integration.space import SpaceTimeFunctionSpace

    mesh = create_box_mesh(MPI.COMM_WORLD, [0.0, 0.0], [1.0, 1.0], 0.25)
    mapping = SpaceTimeMapping(mesh, 1, 1, outside_box="ignore")
    mapping.update(lambda x, t: x[0] - 0.4, TimeSlab(0.0, 0.1, 1))
    st = SpaceTimeFunctionSpace(mapping, 1, 1).update()
    f = st.coefficient(lambda x, t: x[0])
    with pytest.raises(ValueError, match="quadrature_degree=7"):
        CompiledSpaceTimeForm(st, f * st.dQ, quadrature_degree=7)
    with pytest.raises(ValueError, match="integer >= 1"):
        CompiledSpaceTimeForm(st, 1.0 * st.dQ, quadrature_degree=0)
