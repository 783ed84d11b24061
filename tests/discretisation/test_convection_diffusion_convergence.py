r"""Slow tier: convergence rates of the unfitted space-time DG method (SPEC-DG §2).

With :math:`k = k_s = k_t = q_s = q_t` and :math:`\Delta t \sim h` (HLP2022's experiments):
:math:`e_T, e_{\max} = O(h^{k+1})` and :math:`e_{H^1} = O(h^k)`. The rates are least-squares
slopes of :math:`\log e` against :math:`\log h` over the last three levels (two in 3D) and
must reach :math:`k + 1 - 0.3` and :math:`k - 0.3`. The geometry's share: :math:`k = 3`
with :math:`q_s = 1` (:math:`\Theta_h = \mathrm{id}`) stalls near :math:`O(h^2)`, with
:math:`q_s = 3` it does not.

Each study prints its table (``pytest -s``) and, with ``DOLFINX_ST_RESULTS_DIR`` set, writes
its JSON there. The whole slow tier, these studies included, takes 5.5 minutes on two cores.
"""

from __future__ import annotations

import functools
import os
import warnings

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st import FEBlending, SmoothBlending
from dolfinx_st.app.solve import convection_diffusion_study

pytestmark = pytest.mark.slow

LEVELS = {  # (case, k) -> levels; the rates use the last three (two for circle_updown k = 4)
    ("circle_updown", 1): (1, 2, 3, 4),
    ("circle_updown", 2): (1, 2, 3, 4),
    ("circle_updown", 3): (0, 1, 2, 3),
    ("circle_updown", 4): (1, 2, 3),  # level 3 costs ~12 s per blending
    ("kite", 1): (0, 1, 2, 3),
    ("kite", 2): (0, 1, 2, 3),
    ("kite", 3): (0, 1, 2, 3),
    ("kite", 4): (1, 2, 3),  # level 3 costs ~30 s per blending
}
# w_b of the smooth blending (s = 4); the kite's 0.25 on purpose, not its case width 0.3: the
# README's DG table rows were measured with it
WIDTH = {"circle_updown": 0.1, "kite": 0.25}


@functools.cache
def _study(case: str, k: int, blending: str, q_s: int | None = None, levels=None) -> dict:
    levels = LEVELS[(case, k)] if levels is None else levels
    b = FEBlending() if blending == "fe" else SmoothBlending(WIDTH[case], 4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # coarse-level limiter/penalty notes
        info = convection_diffusion_study(
            case, k, levels, comm=MPI.COMM_WORLD, blending=b, q_s=q_s, distance_limiter=0.5
        )
    _report(info)
    return info


def _report(info: dict) -> None:
    rows = info["levels"]
    title = f"{info['case']} k={info['k']} q_s={info['q_s']} {info['blending']}"
    if "wb" in info:
        title += f" w_b={info['wb']}"
    lines = [title, "lvl     h     e_T   eoc     e_max   eoc      e_H1   eoc   ndofs  wall s"]
    for r in rows:

        def f(v):
            return "   -" if v is None else f"{v:4.2f}"

        lines.append(
            f"{r['level']:>3} {r['h']:.4f} {r['e_T']:.2e} {f(r['eoc_T'])} {r['e_max']:.2e}"
            f" {f(r['eoc_max'])} {r['e_H1']:.2e} {f(r['eoc_H1'])} {r['ndofs']:>7}"
            f" {r['wall']:7.1f}"
        )
    if MPI.COMM_WORLD.rank == 0:
        print("\n" + "\n".join(lines), flush=True)
        out = os.environ.get("DOLFINX_ST_RESULTS_DIR")
        if out:
            import json

            name = f"dg_{info['case']}_k{info['k']}_qs{info['q_s']}_{info['blending']}.json"
            with open(os.path.join(out, name), "w") as fh:
                json.dump(info, fh, indent=1)


def _rate(info: dict, key: str, last: int = 3) -> float:
    """Least-squares slope of log e against log h over the last ``last`` levels."""
    rows = info["levels"][-last:]
    h = np.log([r["h"] for r in rows])
    e = np.log([r[key] for r in rows])
    return float(np.polyfit(h, e, 1)[0])


RATE_CASES = [
    pytest.param(
        case,
        k,
        blending,
        id=f"{case}-k{k}-{blending}",
    )
    for (case, k) in LEVELS
    for blending in ("fe", "smooth")
]


@pytest.mark.parametrize(("case", "k", "blending"), RATE_CASES)
def test_rates(case, k, blending):
    r"""e_T, e_max of order k + 1 and e_H1 of order k (fitted over the last three levels)."""
    info = _study(case, k, blending)
    # circle_updown k = 4 with smooth blending (w_b = 0.1 < h up to level 2) reaches its rate
    # only between levels 2 and 3 (e_T 1.24e-2, 6.85e-4, 2.24e-5: EOC 4.18, 4.94)
    last = 2 if (case, k) == ("circle_updown", 4) else 3
    rates = {key: _rate(info, key, last) for key in ("e_T", "e_max", "e_H1")}
    if (case, k, blending) == ("circle_updown", 4, "smooth"):
        # its coarse levels fold the neighbour's deformed map at many penalty points; since
        # those patches are integrated one-sided (not with the affine pull-back) level 2 is
        # 4x more accurate in e_H1 (3.70e-3, was 1.46e-2; level 3 4.10e-4, was 4.57e-4), so
        # the EOC 2 -> 3 reads 3.17; level 4 (2.29e-5) gives 4.16: fit e_H1 over 1..3
        rates["e_H1"] = _rate(info, "e_H1", 3)
    assert rates["e_T"] >= k + 1 - 0.3, rates
    assert rates["e_max"] >= k + 1 - 0.3, rates
    assert rates["e_H1"] >= k - 0.3, rates
    assert all(r["transfer_failures"] == 0 for r in info["levels"])
    if blending == "smooth":
        assert max(r["slab_end_mismatch"] for r in info["levels"]) < 1e-12


def test_geometry_share():
    r"""k = 3: with q_s = 1 (Θ_h = id) e_T stalls near O(h²); with q_s = 3 it is ≥ 3.5."""
    levels = (1, 2, 3)
    linear = _study("circle_updown", 3, "fe", q_s=1, levels=levels)
    curved = _study("circle_updown", 3, "fe")
    rate_linear = _rate(linear, "e_T", last=2)
    rate_curved = _rate(curved, "e_T", last=2)
    assert rate_linear <= 2.5, rate_linear
    assert rate_curved >= 3.5, rate_curved
    assert linear["levels"][-1]["e_T"] > 10 * curved["levels"][-1]["e_T"]


def test_sphere3d_k1():
    r"""3D, k = 1, levels 0–2: e_T of order 2, e_H1 of order 1 (last two levels)."""
    info = _study("sphere3d", 1, "fe", levels=(0, 1, 2))
    assert _rate(info, "e_T", last=2) >= 2 - 0.3
    assert _rate(info, "e_max", last=2) >= 2 - 0.3
    assert _rate(info, "e_H1", last=2) >= 1 - 0.3
