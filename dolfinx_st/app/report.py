r"""Reports of the studies: tables (one row per level, streamed), plots and a progress bar.

The geometry table shows :math:`\max_t \mathrm{dist}^*` with its EOC, :math:`\|\Theta_h -
\Psi\|_\infty`, :math:`\|\nabla(\Theta_h - \mathrm{id})\|_\infty`,
:math:`\|\partial_t\Theta_h\|_\infty` (paper: figure ``fig:geom_approx_conv``); the projection
table is the layout of the paper's table ``num_res2``: :math:`\|u - u_h\|_{L^2(\Omega_h(T))}`,
:math:`\|u - u_h\|_{L^2(Q_h)}` and the EOC of the latter. Each table is a header
(:func:`geometry_header`, :func:`projection_header`), one row per level
(:func:`geometry_row`, :func:`projection_row`, printable as soon as the level is done) and a
block of seconds per stage (:func:`stage_seconds`).
"""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

from mpi4py import MPI

__all__ = [
    "ProgressBar",
    "format_geometry_table",
    "format_projection_table",
    "geometry_header",
    "geometry_row",
    "plot_convergence",
    "plot_projection",
    "projection_header",
    "projection_row",
    "stage_seconds",
]


def _blending(info: dict[str, Any]) -> str:
    return f"blending={info['blending']}" + (
        f" wb={info['wb']} s={info['s']}" if "wb" in info else ""
    )


def _limiter(info: dict[str, Any]) -> str:
    """The header's note of the distance limiter in use, if any."""
    alpha = info.get("distance_limiter")
    return f" limiter={alpha:g}" if alpha else ""


def geometry_header(info: dict[str, Any]) -> str:
    """Title and column names of the geometry table."""
    return "\n".join(
        [
            f"case={info['case']} k={info['k']} {_blending(info)}"
            f" search={info['search_direction']} mesh={info['mesh']}" + _limiter(info),
            f"{'i':>2} {'h':>9} {'dt':>9} {'slabs':>5} {'cells':>8} {'active':>7} "
            f"{'dist*':>10} {'eoc':>5} {'|Th-Psi|':>10} {'|grad D|':>9} {'|dtTh|':>9} "
            f"{'solves/s':>9} {'sec':>7}",
        ]
    )


def failed_row(r: dict[str, Any]) -> str | None:
    """The table line of a level whose row is a failure record, or None for a normal row.

    The first line of the error, and the way out: a finer level, or the limiter.
    """
    if not r.get("failed"):
        return None
    first = str(r["failed"]).splitlines()[0].rstrip(":")
    return (
        f"level {r['level']} (h = {r['h']:.3g}) FAILED: {first}; the geometry is "
        "under-resolved here (see the JSON for the nodes): the study goes on; `--limiter 0.5` "
        "runs this level with the distance limiter"
    )


def _or_failure_record(row_text: Callable[..., str]) -> Callable[..., str]:
    """A row function that gives :func:`failed_row`'s line for a failure record.

    The row ``r`` is the last positional argument of ``row_text``.
    """

    @functools.wraps(row_text)
    def line(*args: Any) -> str:
        failed = failed_row(args[-1])
        return failed if failed is not None else row_text(*args)

    return line


@_or_failure_record
def geometry_row(r: dict[str, Any]) -> str:
    """One level of the geometry table (``r`` one entry of ``info["levels"]``)."""
    rate = "" if r.get("eoc") is None else f"{r['eoc']:.2f}"
    return (
        f"{r['level']:>2} {r['h']:>9.3e} {r['dt']:>9.3e} {r['n_slabs']:>5} {r['n_cells']:>8} "
        f"{r['n_active_cells']:>7} {r['geometry_error']:>10.3e} {rate:>5} "
        f"{r['mapping_error']:>10.3e} {r['deformation_gradient']:>9.3e} "
        f"{r['mapping_time_derivative']:>9.3e} {r['distance_solves_per_second']:>9.2e} "
        f"{r['seconds']['total']:>7.2f}"
    ) + _clamped(r)


def _clamped(r: dict[str, Any]) -> str:
    """The limiter's note on a row: it changed the geometry at that many nodes."""
    count = r.get("clamped_nodes", 0)
    return f"  [fallbacks: clamped nodes {count}]" if count else ""


def projection_header(info: dict[str, Any]) -> str:
    """Title and column names of the projection table (paper's ``num_res2``)."""
    degrees = f"quadrature degree={info['quadrature_degree']}"
    if info.get("error_degree") is not None:
        degrees += f" error degree={info['error_degree']}"
    if info.get("penalty_degree") is not None:
        degrees += f" penalty degree={info['penalty_degree']}"
    return "\n".join(
        [
            f"case={info['case']} k={info['k']} {_blending(info)} gamma={info['gamma']} "
            + degrees
            + _limiter(info),
            f"{'k':>2} {'i':>2} {'err L2(T)':>10} {'L2(Q_h)':>10} {'(eoc)':>6} {'ndofs':>8} "
            f"{'affine':>7} {'sec':>8}",
        ]
    )


@_or_failure_record
def projection_row(info: dict[str, Any], r: dict[str, Any]) -> str:
    """One level of the projection table.

    Its ``affine`` column counts the ghost-penalty points where the deformed pull-back
    does not exist and the affine one is used; those whose half of the patch was left out
    instead (the patch integrated over the neighbour only) follow the row.
    """
    rate = "" if r.get("eoc_Q") is None else f"({r['eoc_Q']:.1f})"
    return (
        (
            f"{info['k']:>2} {r['level']:>2} {r['err_T']:>10.2e} {r['err_Q']:>10.2e} {rate:>6} "
            f"{r['ndofs']:>8} {r.get('penalty_affine_points', 0):>7} {r['seconds']['total']:>8.2f}"
        )
        + _one_sided(r)
        + _clamped(r)
        + _krylov(r)
    )


def _one_sided(r: dict[str, Any]) -> str:
    """The penalty's note on a projection row: patches integrated over one cell."""
    count = r.get("penalty_one_sided_points", 0)
    return f"  [penalty one-sided points {count}]" if count else ""


def stage_seconds(info: dict[str, Any]) -> str:
    """Seconds per stage and level (the slowest rank), one line per level."""
    levels = [r for r in info["levels"] if not r.get("failed")]
    if not levels:
        return ""
    stages = [k for k in levels[-1]["seconds"] if k != "total"]
    rows = ["seconds per stage: " + ", ".join(stages)]
    for r in levels:
        rows.append(
            f"  i={r['level']}: " + " ".join(f"{r['seconds'].get(k, 0.0):.3f}" for k in stages)
        )
    return "\n".join(rows)


def format_geometry_table(info: dict[str, Any]) -> str:
    """Plain-text table of a geometry study (one row per level, with EOCs)."""
    rows = [geometry_header(info), *(geometry_row(r) for r in info["levels"])]
    rows.append(stage_seconds(info) or "seconds per stage: ")
    return "\n".join(rows)


def format_projection_table(info: dict[str, Any]) -> str:
    """Table in the layout of the paper's ``num_res2``: err L2(T), L2(Q_h), (eoc)."""
    rows = [projection_header(info), *(projection_row(info, r) for r in info["levels"])]
    if info["levels"]:
        rows.append(stage_seconds(info))
    return "\n".join(rows)


PROJECTION_CURVES = (("err_T", r"$L^2(\Omega_h(T))$", "o-"), ("err_Q", r"$L^2(Q_h)$", "s-"))
"""The curves of the projection plot: ``(key, label, style)``."""

SOLVE_CURVES = (("e_T", "e_T", "o-"), ("e_max", "e_max", "o-"), ("e_H1", "e_H1", "o-"))
"""The curves of the convection–diffusion plot: ``(key, label, style)``."""


def plot_convergence(
    info: dict[str, Any],
    path: str | os.PathLike,
    curves: Sequence[tuple[str, str, str]],
    *,
    slope_of: str | None = None,
) -> None:
    r"""Convergence plot (PNG): the errors of a study's levels against :math:`h`, log-log.

    Args:
        info: The study (its failed levels are left out; nothing is drawn without levels).
        path: The PNG file.
        curves: ``(key, label, style)`` per error; a key that the first level does not
            have (or has as None) is left out.
        slope_of: Draw the slope :math:`h^{k+1}` through this error at the finest level.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = [r for r in info["levels"] if not r.get("failed")]
    if not levels:
        return
    h = [r["h"] for r in levels]
    fig, ax = plt.subplots(figsize=(5, 4))
    for key, label, style in curves:
        if levels[0].get(key) is not None:
            ax.loglog(h, [r[key] for r in levels], style, label=label)
    k = info["k"]
    if slope_of is not None:
        ref = [levels[-1][slope_of] * (x / h[-1]) ** (k + 1) for x in h]
        ax.loglog(h, ref, "k--", label=f"$h^{{{k + 1}}}$")
    ax.set_xlabel("h")
    ax.set_ylabel("error")
    ax.set_title(f"{info['case']}, k={k}, {info['blending']} blending")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_projection(info: dict[str, Any], path: str) -> None:
    """Convergence plot (PNG) of err_T and err_Q against h with the slope h^(k+1)."""
    plot_convergence(info, path, PROJECTION_CURVES, slope_of="err_Q")


class ProgressBar:
    """A one-line progress bar over the slabs of a level, on rank 0 of ``comm`` only.

    It draws only where it is enabled, on rank 0, and where both ``stream`` and stdout are
    terminals (so logs and pipes get no control characters); otherwise every method does
    nothing. No collective calls: ranks may call it in any pattern.

    Args:
        total: Number of steps (slabs).
        label: Text before the bar, e.g. ``"level 3"``.
        comm: Communicator; only its rank 0 draws.
        enabled: Switch (``--quiet`` turns it off).
        stream: Where to draw (default ``sys.stderr``).
        width: Characters of the bar.
    """

    def __init__(
        self,
        total: int,
        label: str,
        *,
        comm: MPI.Comm | None = None,
        enabled: bool = True,
        stream: TextIO | None = None,
        width: int = 30,
    ):
        """Start the clock; draw the empty bar."""
        self.total = max(int(total), 1)
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        self.count = 0
        rank = 0 if comm is None else comm.rank
        self.active = bool(enabled) and rank == 0 and _is_tty(self.stream) and _is_tty(sys.stdout)
        self._start = time.perf_counter()
        self._draw()

    def update(self, steps: int = 1) -> None:
        """Advance by ``steps`` and redraw."""
        self.count = min(self.count + steps, self.total)
        self._draw()

    def close(self) -> None:
        """Erase the bar (the caller prints its table row in its place)."""
        if self.active:
            self.stream.write("\r\x1b[2K")
            self.stream.flush()
            self.active = False

    def line(self) -> str:
        """The text of the bar, e.g. ``level 2 [#####.....] 16/32 slabs 3.1 s``."""
        done = int(self.width * self.count / self.total)
        seconds = time.perf_counter() - self._start
        bar = "#" * done + "." * (self.width - done)
        return f"{self.label} [{bar}] {self.count}/{self.total} slabs {seconds:.1f} s"

    def _draw(self) -> None:
        if self.active:
            self.stream.write("\r" + self.line())
            self.stream.flush()

    def __enter__(self) -> ProgressBar:
        """Use as a context manager: the bar is erased on exit, also on an exception."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Erase the bar."""
        self.close()


def _is_tty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def solve_header(info: dict[str, Any]) -> str:
    """Header of the convection–diffusion (space-time DG) table."""
    return (
        f"case={info['case']} k={info['k']} q_s={info['q_s']} {_blending(info)} "
        f"gamma={info['gamma']}{_limiter(info)}\n"
        "level  h        slabs  dofs     e_T        eoc   e_max      eoc   e_H1       eoc   "
        "mass(T)      |drift|    seconds"
    )


@_or_failure_record
def solve_row(r: dict[str, Any]) -> str:
    """One level of the convection–diffusion table (errors and EOCs, mass, dofs, seconds)."""

    def num(key: str) -> str:
        value = r.get(key)
        return f"{value:.3e}" if value is not None else "    -    "

    def rate(key: str) -> str:
        value = r.get(key)
        return f"{value:5.2f}" if value is not None else "  -  "

    row = (
        f"{r['level']:<6d} {r['h']:.2e} {r['n_slabs']:<6d} {r['ndofs']:<8d} "
        f"{num('e_T')}  {rate('eoc_T')} {num('e_max')}  {rate('eoc_max')} "
        f"{num('e_H1')}  {rate('eoc_H1')} {r['mass_T']: .5e} {r['mass_drift']:.2e}  "
        f"{r['wall']:.2f}"
    )
    # fallbacks that change the result are part of the row, not only of a log
    fallbacks = {
        "penalty affine points": r.get("penalty_affine_points", 0),
        "penalty one-sided points": r.get("penalty_one_sided_points", 0),
        "clamped nodes": r.get("clamped_nodes", 0),
        "transfer failures": r.get("transfer_failures", 0),
        "slabs solved by MUMPS after the iterative solve failed": r.get("iterative_fallbacks", 0),
    }
    used = [f"{name} {count}" for name, count in fallbacks.items() if count]
    return row + (f"  [fallbacks: {', '.join(used)}]" if used else "") + _krylov(r)


def _krylov(r: dict[str, Any]) -> str:
    """The row's note of the Krylov iterations per slab, where an iterative solver ran."""
    its = r.get("iterations") or {}
    if not its.get("max", 0) or its.get("max", 0) <= 1:
        return ""
    return f"  [iterations {its['min']}-{its['max']}, mean {its['mean']:.1f}]"


def write_json(path: str | os.PathLike, info: dict[str, Any]) -> None:
    """Write ``info`` atomically (a temporary file, then rename); call on one rank.

    A study killed while writing keeps the previous file.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(info, f, indent=1)
    os.replace(tmp, path)
