r"""Smooth against FE blending in the space-time DG solver: accuracy, time, the transfer.

FE blending makes :math:`\Theta_h` jump across slab boundaries, so :math:`u_h^{n-1,-}` is
transferred from :math:`\Theta_h^{n-1}(\cdot, t_{n-1})` to :math:`\Theta_h^n(\cdot, t_{n-1})`
(inverse-map evaluation at the quadrature points); with smooth blending the slab-end meshes
coincide, the transfer skips its Newton (the preimage is the reference point), and only
the evaluation is left.
For each blending and level this prints e_T, e_max, e_H1, the largest slab-end mismatch
:math:`\|\Theta_h^{n-1}(\cdot, t_{n-1}) - \Theta_h^n(\cdot, t_{n-1})\|_\infty`, the seconds
of the transfer and of the whole level (one run, the blendings one after the other).

Example::

    python benchmarks/dg_blending.py --case circle_updown --k 2 3 --levels 2 3 4 --wb 0.1
"""

from __future__ import annotations

import argparse
import json
import warnings

from mpi4py import MPI

from dolfinx_st import FEBlending, SmoothBlending
from dolfinx_st.app.solve import convection_diffusion_study


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--case", default="circle_updown")
    parser.add_argument("--k", type=int, nargs="+", default=[2, 3])
    parser.add_argument("--levels", type=int, nargs="+", default=[2, 3])
    parser.add_argument("--wb", type=float, default=0.1, help="smooth blending width w_b")
    parser.add_argument("--s", type=int, default=4, help="smooth blending smoothness s")
    parser.add_argument("--json", help="write the rows to this JSON file")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    warnings.simplefilter("ignore", UserWarning)
    blendings = {"fe": FEBlending(), f"smooth w_b={args.wb}": SmoothBlending(args.wb, args.s)}
    common = dict(comm=comm, distance_limiter=0.5)
    convection_diffusion_study(args.case, 1, [0], **common)  # JIT caches
    rows = []
    for k in args.k:
        for name, blending in blendings.items():
            info = convection_diffusion_study(
                args.case, k, args.levels, blending=blending, **common
            )
            for r in info["levels"]:
                rows.append(
                    {
                        "k": k,
                        "blending": name,
                        "level": r["level"],
                        "e_T": r["e_T"],
                        "e_max": r["e_max"],
                        "e_H1": r["e_H1"],
                        "mismatch": r["slab_end_mismatch"],
                        "transfer_s": r["seconds"].get("transfer", 0.0),
                        "wall_s": r["wall"],
                    }
                )
    if comm.rank == 0:
        print(f"{args.case}, {comm.size} rank(s)")
        print(
            f"{'k':>2} {'blending':<16} {'lvl':>3} {'e_T':>10} {'e_max':>10} {'e_H1':>10}"
            f" {'mismatch':>9} {'transfer s':>10} {'total s':>8}"
        )
        for r in rows:
            print(
                f"{r['k']:>2} {r['blending']:<16} {r['level']:>3} {r['e_T']:10.3e}"
                f" {r['e_max']:10.3e} {r['e_H1']:10.3e} {r['mismatch']:9.1e}"
                f" {r['transfer_s']:10.3f} {r['wall_s']:8.2f}"
            )
        if args.json:
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
