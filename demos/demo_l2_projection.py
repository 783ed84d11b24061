# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
#       format_version: '1.5'
#       jupytext_version: 1.16.4
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# # Stabilised space-time L² projection on the kite
#
# This demo reproduces the paper's table `num_res2` (section "Interpolation Quality"):
#
# - the kite geometry of `demo_geometry_convergence.py` with the mapping $\Theta_h$ of
#   order $k = k_s = k_t = q_s = q_t$;
# - per slab, find $u_h \in V_h^{k_s,k_t}(\mathcal{E}Q^{lin}) \circ (\Theta^{st})^{-1}$ with
#   $$(u_h, v_h)_{Q_h^n} + J(u_h, v_h) = (u, v_h)_{Q_h^n}\quad\forall v_h,$$
#   $u = \cos(\pi r)\sin(\pi t)$, $J$ the direct (facet-patch) ghost penalty with
#   $\gamma = 0.05$ and the factor $1 + \Delta t/h$;
# - the errors $\|u - u_h\|_{L^2(\Omega_h(T))}$ and $\|u - u_h\|_{L^2(Q_h)}$ with EOCs, next
#   to the paper's values (`tests/data/paper_results.json` where available).
#
# The default size runs levels 0–3 at $k = 2$ (well under a minute). Set
# `DOLFINX_ST_DEMO_LEVELS` (number of levels) and `DOLFINX_ST_DEMO_ORDERS` (e.g. `2,4`)
# for the full study.

# +
import os
from pathlib import Path

from mpi4py import MPI

from dolfinx_st import FEBlending, SmoothBlending, load_case

try:  # the table formatters move from app.cli to app.report
    from dolfinx_st.app.report import format_projection_table, plot_projection
except ImportError:
    from dolfinx_st.app.cli import format_projection_table, plot_projection
from dolfinx_st.app.studies import projection_study

num_levels = int(os.environ.get("DOLFINX_ST_DEMO_LEVELS", "4"))
orders = [int(k) for k in os.environ.get("DOLFINX_ST_DEMO_ORDERS", "2").split(",")]
small = os.environ.get("DOLFINX_ST_DEMO_SMALL") == "1"
comm = MPI.COMM_WORLD
case = load_case("kite")
out = Path("out_l2_projection")
if comm.rank == 0:
    out.mkdir(exist_ok=True)
blendings = (
    [FEBlending()] if small else [FEBlending(), SmoothBlending(0.1, 4), SmoothBlending(0.2, 4)]
)
# -

# The paper's numbers (`tests/data/paper_results.json`, or the file named by
# `DOLFINX_ST_PAPER_RESULTS`), for the comparison column; without it the column is empty.

# +
# $DOLFINX_ST_PAPER_RESULTS, else tests/data/ of the repository when run from its root
paper_file = Path(
    os.environ.get("DOLFINX_ST_PAPER_RESULTS", Path("tests") / "data" / "paper_results.json")
)
paper = {}
if paper_file.exists():
    import json

    paper = json.loads(paper_file.read_text())["l2_projection"]


def paper_key(blending) -> str:
    return "fe" if isinstance(blending, FEBlending) else f"smooth_wb{blending.width:g}_s4"


# -

# Run the study, print the table in the paper's layout and the ratio to the paper.

# +
for k in orders:
    for blending in blendings:
        info = projection_study(case, k, range(num_levels), comm=comm, blending=blending)
        if comm.rank == 0:
            print(format_projection_table(info))
            ref = paper.get(paper_key(blending), {}).get(str(k))
            if ref:
                for r in info["levels"]:
                    i = r["level"]
                    if i < len(ref["err_Q"]):
                        ratio_q = r["err_Q"] / ref["err_Q"][i]
                        ratio_t = r["err_T"] / ref["err_T"][i]
                        print(f"  i={i}: err_Q/paper = {ratio_q:.2f}, err_T/paper = {ratio_t:.2f}")
            name = f"kite_k{k}_{info['blending']}{info.get('wb', '')}.png"
            plot_projection(info, str(out / name))
            print(f"plot: {out / name}\n", flush=True)
# -
