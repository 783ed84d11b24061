r"""The kite's smooth-blending width :math:`w_b` (``Case.blending_width``) against the paper's 0.1.

The error of smooth blending sits in the cells of the ramp :math:`w_b < |\phi| < 2w_b`
(eq. ``eq:def_b_example``), where :math:`\Theta_h - \mathrm{id} = (1 - b)\,d\,G` has
derivatives :math:`D^k\Theta_h \sim \sum_j w_b^{-j} D^{k-j} d`: with :math:`w_b \lesssim h`
the ramp is not resolved and the mapped space :math:`V_h \circ \Theta_h^{-1}` approximates
smooth functions worse (README, "Kite: smooth blending"). These tests check, on the kite's
own meshes at level 2 (:math:`h = 0.225`), the two properties the case's width is chosen
for, each against the paper's :math:`w_b = 0.1` as the negative control:

- assumption ``ass:blending`` (1): :math:`b = 0` on every cut cell (:math:`w_b \gtrsim h`),
  checked as :math:`b < 0.01` at level 2 (measured 0 with the kite's 0.3, 0.0088 with 0.25);
- the nodal interpolant of :math:`u(\cdot, t)` in :math:`V_h^{k} \circ \Theta_h^{-1}`
  (:math:`k = q_s = 3`) is within twice its FE-blending error (measured 1.33x with 0.3, 1.61x
  with 0.25; 0.1: 4.0x).
"""

from __future__ import annotations

from mpi4py import MPI

import basix
import numpy as np
import pytest

from dolfinx_st.app.cases import load_case
from dolfinx_st.app.solve import case_mesh
from dolfinx_st.geometry.blending import PAPER_BLENDING_WIDTH, FEBlending, SmoothBlending
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import time_slabs

PAPER_WIDTH = PAPER_BLENDING_WIDTH
LEVEL = 2


@pytest.fixture(scope="module")
def kite():
    """The kite case and its level-2 mesh (serial: the cells of one rank)."""
    case = load_case("kite")
    return case, case_mesh(case, MPI.COMM_SELF, LEVEL)


def _slab(case, k: int):
    """The slab of degree ``k`` that starts at T/2."""
    n = case.num_slabs(LEVEL, exact=False)
    return list(time_slabs(case.t_end, n, k))[n // 2]


def _mapping(kite, blending, k: int = 3) -> SpaceTimeMapping:
    case, mesh = kite
    return SpaceTimeMapping(mesh, k, k, blending=blending, distance_limiter=0.5).update(
        case.levelset, _slab(case, k)
    )


def _interpolation_error(kite, mapping: SpaceTimeMapping, tau: float = 0.5) -> float:
    r""":math:`\|I_h(u \circ \Theta_h) \circ \Theta_h^{-1} - u\|` over the cut and inside cells.

    At :math:`t = t_{n-1} + \tau\Delta t`, :math:`I_h` the nodal P^{q_s} interpolant on each
    cell, integrated on the deformed cells by a rule of degree 2k + 8 in :math:`\hat x`.
    """
    case = kite[0]
    slab = mapping.current_slab()
    t = slab.t_start + tau * (slab.t_end - slab.t_start)
    space = mapping.space
    theta = space.dof_coordinates + mapping.deformation_values_at(tau)[0]
    cells = np.flatnonzero(mapping.cut_cells | mapping.inside_cells)
    cells = cells[cells < space.num_owned_cells]
    points, weights = basix.make_quadrature(basix.CellType.triangle, 2 * space.degree + 8)
    table = np.asarray(space.element.tabulate(1, points))[:, :, :, 0]  # (3, q, nodes)
    nodes = theta[space.cell_dofs[cells]]  # (c, nodes, 2)
    x = np.einsum("qn,cng->cqg", table[0], nodes)
    jac = np.stack([np.einsum("qn,cng->cqg", table[1 + j], nodes) for j in range(2)], axis=-1)
    det = jac[..., 0, 0] * jac[..., 1, 1] - jac[..., 0, 1] * jac[..., 1, 0]

    def u(p):
        return case.solution(np.vstack([p.reshape(-1, 2).T, np.zeros(p.size // 2)]), t).reshape(
            p.shape[:-1]
        )

    interpolant = np.einsum("qn,cn->cq", table[0], u(nodes))
    return float(np.sqrt(np.einsum("q,cq->", weights, det * (interpolant - u(x)) ** 2)))


def test_kite_width_is_the_case_default() -> None:
    """The kite's own width (what ``dolfinx-st solve`` uses) is 0.3; other cases: None."""
    assert load_case("kite").blending_width == 0.3
    assert load_case("circle_updown").blending_width is None


@pytest.mark.parametrize("k", [2, 3])
def test_blending_nearly_vanishes_on_cut_cells(kite, k) -> None:
    r"""Assumption ``ass:blending`` (1), b = 0 on the cut cells, at level 2 (h = 0.225).

    The kite's width: :math:`b = 0` at the nodes of the cut cells of the slab from T/2 (0.25
    gave up to 0.0088); the paper's 0.1 reaches b = 1 there (Θ_h = id at nodes of
    cut cells; at level 3 still b = 0.73, on 45 % of the cut cells).
    """
    case = load_case("kite")
    for width, bound in ((case.blending_width, 0.01), (PAPER_WIDTH, None)):
        blending = SmoothBlending(width, 4)
        mapping = _mapping(kite, blending, k)
        geometry = mapping.geometry
        cut = np.flatnonzero(geometry.cut_cells)
        assert cut.size > 0
        b_max = float(
            blending(geometry.levelset.nodal_values)[:, mapping.space.cell_dofs[cut]].max()
        )
        if bound is None:
            assert b_max > 0.5, (width, b_max)
        else:
            assert b_max < bound, (width, b_max)


def test_kite_width_keeps_the_interpolation_error(kite) -> None:
    r"""k = q_s = 3: the mapped space's interpolation error with the kite's width is within 2x
    of FE blending's (measured 1.33x); with the paper's 0.1 it is 4x (negative control)."""
    fe = _interpolation_error(kite, _mapping(kite, FEBlending()))
    width = load_case("kite").blending_width
    case_width = _interpolation_error(kite, _mapping(kite, SmoothBlending(width, 4)))
    paper = _interpolation_error(kite, _mapping(kite, SmoothBlending(PAPER_WIDTH, 4)))
    assert 0.0 < fe < case_width < 2.0 * fe, (fe, case_width)
    assert paper > 2.0 * fe, (fe, paper)
    assert paper > 2.0 * case_width, (case_width, paper)
