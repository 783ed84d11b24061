r"""The level loop of a study: one collective check per level, failure records, EOCs, resume.

A study (:mod:`dolfinx_st.app.studies`, :mod:`dolfinx_st.app.solve`) runs its levels
through :func:`run_levels`: each level is one :func:`run_level`, an exception on one rank is
raised on every rank (:func:`collective`), a level whose geometry is under-resolved
(:class:`~dolfinx_st.geometry.distance.DistanceNewtonError`) is a failure record
``{"level", "h", "failed": message}``, and :func:`add_level` inserts the row and updates
the EOCs :math:`\log(e_{i-1}/e_i) / \log(h_{i-1}/h_i)`. ``previous`` resumes from an earlier
result (its levels are skipped).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

from mpi4py import MPI

import numpy as np

from dolfinx_st._parallel import OtherRankError, run_on_every_rank
from dolfinx_st.geometry.blending import (
    PAPER_BLENDING_WIDTH,
    Blending,
    FEBlending,
    SmoothBlending,
)
from dolfinx_st.geometry.distance import DistanceNewtonError
from dolfinx_st.geometry.errors import eoc

__all__ = [
    "LevelCallback",
    "StudyError",
    "add_level",
    "blending_parameters",
    "collective",
    "failed_levels",
    "make_blending",
    "resolve_limiter",
    "run_level",
    "run_levels",
]

LevelCallback = Callable[[dict[str, Any], dict[str, Any]], None]
"""``on_level(info, row)``: called on every rank after each level with the study so far
(``info["levels"]`` includes ``row``, EOCs updated)."""


class StudyError(OtherRankError):
    """An exception on some rank(s) of a study, raised on the other ranks too."""


def collective[T](comm: MPI.Comm, work: Callable[[], T], what: str, wait: float = 10.0) -> T:
    """Run ``work()`` on every rank; if it raises on any rank, raise on every rank.

    The rank that failed re-raises its own exception; the others raise
    :class:`StudyError` naming the failing ranks and the first message
    (:func:`dolfinx_st._parallel.run_on_every_rank`). The check runs on a duplicate of
    ``comm``, so it never mixes with a collective call inside ``work``: if a rank fails
    while the others wait in such a call (they never reach the check), the failing rank
    re-raises after ``wait`` seconds, and the CLI ends the job with ``MPI.Abort``
    (:func:`dolfinx_st.app.cli.main`).
    """
    return run_on_every_rank(comm, work, what, wait=wait, error_type=StudyError)


def resolve_limiter(requested: float | None, case_default: float | None) -> float | None:
    r"""The distance limiter :math:`\alpha_0` a study uses (``def_dhi``).

    Args:
        requested: The user's :math:`\alpha_0` (``--limiter``); None: the case's own;
            0: no limiter, whatever the case says.
        case_default: The case's :math:`\alpha_0` (None: no limiter).

    Returns:
        :math:`\alpha_0 > 0`, or None for no limiter.

    Raises:
        ValueError: ``requested`` is negative or not finite.
    """
    if requested is None:
        return case_default
    if not (np.isfinite(requested) and requested >= 0):
        raise ValueError(
            f"the distance limiter alpha_0 must be > 0 (or 0 for none), got {requested}"
        )
    return float(requested) if requested > 0 else None


def run_level[T](
    comm: MPI.Comm, work: Callable[[], T], what: str, failure_row: dict[str, Any]
) -> T | dict[str, Any]:
    """:func:`collective` for one level; an under-resolved geometry gives a failure record.

    A :class:`~dolfinx_st.geometry.distance.DistanceNewtonError` (raised on every rank by
    the mapping) is returned as ``failure_row`` with ``"failed"`` set to its message, so
    that the study goes on with its next level; every other exception propagates.
    """
    try:
        return collective(comm, work, what)
    except DistanceNewtonError as exc:
        return {
            **failure_row,
            "failed": f"{type(exc).__name__}: {exc}",
            "ranks": comm.size,
        }


def failed_levels(info: dict[str, Any]) -> list[int]:
    """The levels of a study whose row is a failure record (see :func:`run_level`)."""
    return [int(r["level"]) for r in info["levels"] if r.get("failed")]


def _check_previous(previous: dict[str, Any] | None, info: dict[str, Any]) -> list[dict]:
    """Levels of an earlier result of the same study (``--resume``), or ``[]``.

    Raises:
        ValueError: The earlier result was made with other parameters.
    """
    if previous is None:
        return []
    keys = [k for k in info if k != "levels"]
    different = {k: (previous.get(k), info[k]) for k in keys if previous.get(k) != info[k]}
    if different or "levels" not in previous:
        detail = ", ".join(
            f"{k}: {old!r} there, {new!r} now" for k, (old, new) in different.items()
        )
        raise ValueError(
            "cannot resume: the earlier results were made with other parameters ("
            + (detail or "no levels")
            + "); use the same arguments, or another --json file, or drop --resume"
        )
    return [dict(r) for r in previous["levels"]]


def add_level(
    info: dict[str, Any],
    row: dict[str, Any],
    error_keys: Sequence[tuple[str, str]],
    on_level: LevelCallback | None,
) -> None:
    """Insert ``row`` (levels sorted), update the EOCs, call ``on_level``."""
    levels = [r for r in info["levels"] if r["level"] != row["level"]] + [row]
    levels.sort(key=lambda r: r["level"])
    sizes = [r["h"] for r in levels]
    for key, name in error_keys:
        values = [np.nan if r.get(key) is None else r[key] for r in levels]
        for r, rate in zip(levels, eoc(values, sizes), strict=True):
            r[name] = None if np.isnan(rate) else float(rate)
    info["levels"] = levels
    if on_level is not None:
        on_level(info, row)


def run_levels(
    info: dict[str, Any],
    levels: Sequence[int],
    work: Callable[[int], dict[str, Any]],
    *,
    comm: MPI.Comm,
    what: str,
    failure_row: Callable[[int], dict[str, Any]],
    error_keys: Sequence[tuple[str, str]],
    on_level: LevelCallback | None,
    previous: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The level loop of a study: each level one :func:`run_level`, then :func:`add_level`.

    Args:
        info: The study's parameters (``"levels"`` is set here).
        levels: Refinement levels :math:`i`; those of ``previous`` are skipped.
        work: ``work(level)``: the row of one level (collective).
        comm: Communicator of the study.
        what: The study's name in messages (``"{what}, level {i}"``).
        failure_row: ``failure_row(level)``: the fields of a failure record.
        error_keys: ``(error, eoc)`` key pairs of the EOCs.
        on_level: Called after each level, see :data:`LevelCallback`.
        previous: An earlier result of the same study (``--resume``).

    Returns:
        ``info`` with its rows.

    Raises:
        ValueError: ``previous`` was made with other parameters.
    """
    info["levels"] = _check_previous(previous, info)
    done = {r["level"] for r in info["levels"]}
    for level in levels:
        if int(level) in done:
            continue
        row = run_level(
            comm, functools.partial(work, level), f"{what}, level {level}", failure_row(int(level))
        )
        add_level(info, row, error_keys, on_level)
    return info


def blending_parameters(blending: Blending) -> dict[str, Any]:
    """``{"wb": w_b, "s": s}`` of a smooth blending (for a study's JSON), ``{}`` for FE."""
    if isinstance(blending, SmoothBlending):
        return {"wb": blending.width, "s": blending.smoothness}
    return {}


def make_blending(name: str, width: float = PAPER_BLENDING_WIDTH, smoothness: int = 4) -> Blending:
    """Blending object from its CLI name ``"fe"`` or ``"smooth"``."""
    if name == "fe":
        return FEBlending()
    if name == "smooth":
        return SmoothBlending(width, smoothness)
    raise ValueError(f"blending must be 'fe' or 'smooth', got {name!r}")
