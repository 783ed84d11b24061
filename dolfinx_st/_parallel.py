"""Raise on every rank: a local failure becomes the same exception on all ranks of a communicator.

Under ``mpiexec`` an exception on one rank alone leaves the others waiting forever in their
next collective call. Each place that can fail on some ranks only therefore agrees with
the others first and then raises on all of them. The one primitive is
:func:`gather_failures`; the two helpers on top of it cover the usual patterns:

- :func:`gather_failures` ``(comm, failure) -> [(rank, failure), ...]``: collective. Each
  rank passes its local failure (any picklable payload: a message, counts, the first bad
  points) or ``None``; every rank gets the same list of the failing ranks' payloads, in
  rank order (empty: no rank failed). The caller builds its exception from the list and
  raises it on every rank (e.g. :func:`dolfinx_st.geometry.distance.raise_on_failure` sums
  the counts and keeps the first points).
- :func:`raise_on_every_rank` ``(comm, error, make_exception)``: collective. ``error`` is
  this rank's message (``None``: no failure). If any rank has one, every rank raises
  ``make_exception(rank, message)`` with the *first* failing rank and its message;
  ``comm=None`` is a local check (raises where ``error`` is set). For example a
  coefficient callable that failed on some rank of a form's sampling::

      raise_on_every_rank(
          mesh.comm,
          error or None,  # "ValueError: NaN or inf" on this rank, or None
          lambda rank, message: ValueError(f"... failed on rank {rank}: {message}; ..."),
      )

  ``make_exception`` runs on every rank after the decision, before the raise (so it can
  also drop caches that the failure left half-filled).
- :func:`run_on_every_rank` ``(comm, work, what, *, wait=None, error_type=OtherRankError)``:
  runs ``work()`` on every rank and catches any ``Exception``; the failing rank(s) re-raise
  their own exception, the others raise ``error_type("{what} failed on rank(s) 1, 3: Type:
  message")``. With ``wait`` (seconds) the agreement runs on a duplicate communicator and
  a failing rank gives up waiting after ``wait`` seconds (the others may be stuck in a
  collective call inside ``work``: the caller must then abort the job, as
  :func:`dolfinx_st.app.cli.main` does with ``MPI.Abort``).

This module imports nothing of the package (the core and the app both use it).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from mpi4py import MPI

__all__ = ["OtherRankError", "gather_failures", "raise_on_every_rank", "run_on_every_rank"]


class OtherRankError(RuntimeError):
    """Raised by :func:`run_on_every_rank` on the ranks where ``work`` did not fail."""


def gather_failures[F](comm: MPI.Comm, failure: F | None) -> list[tuple[int, F]]:
    """The failures of all ranks, the same list on every rank (collective).

    Args:
        comm: The communicator whose ranks decide together.
        failure: This rank's failure (a picklable payload), or ``None``.

    Returns:
        ``[(rank, failure), ...]`` of the ranks whose ``failure`` is not None, in rank
        order; ``[]`` when no rank failed.
    """
    return [(rank, f) for rank, f in enumerate(comm.allgather(failure)) if f is not None]


def raise_on_every_rank(
    comm: MPI.Comm | None,
    error: str | None,
    make_exception: Callable[[int, str], BaseException],
) -> None:
    """Raise ``make_exception(rank, message)`` on every rank if some rank has an ``error``.

    Args:
        comm: The communicator (collective); None: a local check, ``rank`` 0.
        error: This rank's message, or ``None`` (no failure here).
        make_exception: Builds the exception from the first failing rank and its message;
            called on every rank.

    Raises:
        BaseException: ``make_exception(...)``, on every rank, when any rank failed.
    """
    failures = [(0, error)] if comm is None and error is not None else []
    if comm is not None:
        failures = gather_failures(comm, error)
    if failures:
        rank, message = failures[0]
        raise make_exception(rank, message)


def run_on_every_rank[T](
    comm: MPI.Comm,
    work: Callable[[], T],
    what: str,
    *,
    wait: float | None = None,
    error_type: Callable[[str], BaseException] = OtherRankError,
) -> T:
    """Run ``work()`` on every rank; if it raises on any rank, raise on every rank.

    The rank(s) where it failed re-raise their own exception; the others raise
    ``error_type(f"{what} failed on rank(s) {ranks}: {type}: {message}")`` with the first
    failing rank's exception.

    Args:
        comm: The communicator (collective).
        work: The local work.
        what: Its name in the message, e.g. ``"geometry study, level 3"``.
        wait: None: agree on ``comm`` (blocking). Seconds: agree on a duplicate of
            ``comm`` (never mixed with a collective call inside ``work``) and let a failing
            rank re-raise after that long if the others do not arrive (they are stuck in
            a collective call of ``work``; the caller must abort the job).
        error_type: The exception class of the ranks that did not fail.

    Returns:
        ``work()``'s value, on every rank.
    """
    check = comm if wait is None else comm.Dup()
    error: Exception | None = None
    value: Any = None
    try:
        value = work()
    except Exception as exc:  # re-raised below, on every rank
        error = exc
    if wait is not None:
        _wait_for_every_rank(check, error, wait)
    failures = gather_failures(check, None if error is None else f"{type(error).__name__}: {error}")
    if wait is not None:
        check.Free()
    if error is not None:
        raise error
    if failures:
        ranks = ", ".join(str(rank) for rank, _ in failures)
        raise error_type(f"{what} failed on rank(s) {ranks}: {failures[0][1]}")
    return value  # type: ignore[no-any-return]


def _wait_for_every_rank(check: MPI.Comm, error: Exception | None, wait: float) -> None:
    """A non-blocking handshake of all ranks; a failing rank gives up after ``wait`` s."""
    import numpy as np

    flags = np.zeros(check.size, dtype=np.int32)
    request = check.Iallgather(np.array([error is not None], dtype=np.int32), flags)
    if error is None:
        request.Wait()
        return
    deadline = time.monotonic() + wait
    while not request.Test():
        if time.monotonic() > deadline:
            raise error  # the others are stuck elsewhere: the caller must abort
        time.sleep(0.01)
