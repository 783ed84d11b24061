r"""Issue 25: the kite's e_T at k = 2 is integrated accurately (ours) or not (ngsxfem's demo).

The issue's 1.9x gap to ngsxfem at k = 2 was the measurement, not the method: ngsxfem's demo
integrates :math:`e_T^2` with its default order, which under-integrates
:math:`(u - u_h)^2` (a polynomial of degree :math:`2k + 2` at leading order, times a
non-polynomial u): on the same netgen mesh, level 3, it reads 1.744e-4 where orders 6 to 16
all give 3.595e-4, and ours gives 3.540e-4 (``benchmarks/dg_kite.py``). Here, on our own
mesh: the default :math:`e_T` (degree :math:`2k + 4` inside, the forms' fitted rule on the
cut cells) equals the one with the cut parts' :math:`L^2` projection integrated exactly and
degree :math:`2k + 8` to 1e-2 (level 1: 1.5146e-2 against 1.5084e-2, the same to 1e-5 at
degrees 8 and 16; 1e-4 apart at level 3), while the forms' degree :math:`2k` inside moves it
by more than 5 % (1.3100e-2: the negative control, an under-integrated rule is seen).
"""

from __future__ import annotations

import warnings

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st.app.cases import load_case
from dolfinx_st.app.solve import case_mesh
from dolfinx_st.discretisation.convection_diffusion import SpaceTimeConvectionDiffusion
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import time_slabs


def _kite_e_t(level: int, **options) -> float:
    case = load_case("kite")
    mesh = case_mesh(case, MPI.COMM_WORLD, level)
    mapping = SpaceTimeMapping(mesh, 2, 2, distance_limiter=0.5)
    solver = SpaceTimeConvectionDiffusion(mapping, case, 2, 2, solver="direct", **options)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for slab in time_slabs(case.t_end, case.num_slabs(level), 2):
            r = solver.step(slab)
    return float(np.sqrt(r.error_end_squared))


def test_kite_k2_error_rule_is_converged():
    level = 1
    default = _kite_e_t(level)
    accurate = _kite_e_t(level, error_functionals="nonnegative", error_quadrature_degree=12)
    under = _kite_e_t(level, error_quadrature_degree=4)
    print(f"kite k=2 level {level}: e_T {default:.6e} accurate {accurate:.6e} q=2k {under:.6e}")
    assert default == pytest.approx(accurate, rel=1e-2)
    assert abs(under - accurate) > 5e-2 * accurate
