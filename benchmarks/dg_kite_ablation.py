r"""Our side of the kite decomposition (issue 25): one term of the DG method changed at a time.

Runs :class:`~dolfinx_st.discretisation.convection_diffusion.SpaceTimeConvectionDiffusion`
on the kite on the netgen meshes that ``benchmarks/ngsxfem_dg_kite.py --export-mesh DIR``
writes (``DIR/kite_level{i}.npz``), with FE blending, limiter 0.5, γ = 0.05 and the
library's defaults, except for the switches: ``--gamma``, ``--q`` (spatial degree of the
forms' rules), ``--eq`` and ``--errf nonnegative`` (the e_T rule: degree inside; the cut
parts' L² projection integrated exactly), ``--time-points`` / ``--cut-time-points`` (time
rules of dQ), ``--pen-time-points`` (the penalty's time rule), ``--levelset projection``,
``--blending smooth --wb W [--s S]``, ``--limiter 0``, ``--on-fold affine`` (the penalty's
former fallback where the neighbour's deformed map folds), ``--flat-penalty`` (the penalty on
the undeformed patches). One JSON line per level (e_T, dofs, the
slab-end mismatch of Θ_h). The ngsxfem side of each row: ``ngsxfem_dg_kite.py`` with
``--gamma``, ``--time-order``, ``--penalty-time-order``, ``--penalty-h diameter``,
``--transfer-order``, ``--error-order``.

Example (run it with this tree first on the path)::

    build/ngs-venv/bin/python benchmarks/ngsxfem_dg_kite.py --k 2 --export-mesh /tmp/kite-meshes
    PYTHONPATH=$PWD OMP_NUM_THREADS=1 python benchmarks/dg_kite_ablation.py --k 2 --levels 2 3 \
        --mesh-dir /tmp/kite-meshes --gamma 0.1
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

from mpi4py import MPI

import numpy as np
from dg_circle_updown import load_mesh

from dolfinx_st.app.cases import load_case
from dolfinx_st.discretisation.convection_diffusion import SpaceTimeConvectionDiffusion
from dolfinx_st.geometry.blending import FEBlending, SmoothBlending
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import time_slabs


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--k", type=int, default=2)
    p.add_argument("--levels", type=int, nargs="+", default=[2, 3])
    p.add_argument("--mesh-dir", required=True)
    p.add_argument("--blending", choices=("fe", "smooth"), default="fe")
    p.add_argument("--wb", type=float, default=0.1)
    p.add_argument("--s", type=int, default=4, help="smooth blending smoothness s")
    p.add_argument("--on-fold", choices=("one_sided", "affine"), default="one_sided")
    p.add_argument("--flat-penalty", action="store_true", help="penalty on undeformed patches")
    p.add_argument("--gamma", type=float, default=0.05)
    p.add_argument("--q", type=int, default=None)
    p.add_argument("--eq", type=int, default=None)
    p.add_argument("--errf", choices=("fitted", "nonnegative"), default="fitted")
    p.add_argument("--limiter", type=float, default=0.5)
    p.add_argument("--levelset", choices=("interpolation", "projection"), default="interpolation")
    p.add_argument("--time-points", type=int, default=None)
    p.add_argument("--cut-time-points", type=int, default=None)
    p.add_argument("--pen-time-points", type=int, default=None)
    p.add_argument("--label", default="")
    a = p.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    case = load_case("kite")
    comm = MPI.COMM_WORLD
    for level in a.levels:
        tic = time.perf_counter()
        mesh = load_mesh(comm, f"{a.mesh_dir}/kite_level{level}.npz")
        blending = FEBlending() if a.blending == "fe" else SmoothBlending(a.wb, a.s)
        mapping = SpaceTimeMapping(
            mesh,
            a.k,
            a.k,
            blending=blending,
            distance_limiter=a.limiter or None,
            levelset_approximation=a.levelset,
        )
        solver = SpaceTimeConvectionDiffusion(
            mapping,
            case,
            a.k,
            a.k,
            gamma=a.gamma,
            quadrature_degree=a.q,
            error_quadrature_degree=a.eq,
            error_functionals=a.errf,
            time_points=a.time_points,
            cut_time_points=a.cut_time_points,
            solver="direct",
        )
        solver.penalty.on_fold = a.on_fold
        solver.penalty.deformed = not a.flat_penalty
        if a.pen_time_points:
            solver.penalty.time_points = a.pen_time_points
        mismatch, ndofs = 0.0, 0
        for slab in time_slabs(case.t_end, case.num_slabs(level), a.k):
            r = solver.step(slab)
            mismatch, ndofs = max(mismatch, r.slab_end_mismatch), max(ndofs, r.num_dofs)
        row = {
            "label": a.label,
            "k": a.k,
            "level": level,
            "cells": mesh.topology.index_map(2).size_global,
            "dofs": ndofs,
            "e_T": float(np.sqrt(max(r.error_end_squared, 0.0))),
            "slab_end_mismatch": mismatch,
            "seconds": round(time.perf_counter() - tic, 1),
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
