r"""The one failure report of the deformed-patch pull-backs :math:`\Phi_o^{-1}(\Phi_j(\hat x_q))`.

The patch matrices of the ghost penalty pull every quadrature point of one cell back into
its neighbour through the neighbour's deformed map :math:`\Phi_o = F_o + D_o`
(:mod:`dolfinx_st.discretisation.patch_matrices`). How that went is one record,
:class:`PullBackReport`: returned by
:func:`~dolfinx_st.discretisation.patch_matrices.compute_patch_matrices`, summed over the
time points by :class:`~dolfinx_st.discretisation.ghost_penalty.PatchGhostPenalty`
(its ``report``), and turned into the error or the warnings by :meth:`PullBackReport.check`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["PatchNewtonError", "PenaltyMatrices", "PullBackReport"]


class PatchNewtonError(RuntimeError):
    r"""Newton for the deformed pull-back :math:`(F_j + D_j)^{-1}(y)` did not converge.

    Raised on every rank by
    :func:`~dolfinx_st.discretisation.patch_matrices.patch_penalty_matrices` with a
    deformation. ``total`` is the global number of failed points, ``max_residual`` the
    largest final residual divided by the cell diameter.
    """

    def __init__(self, total: int, max_residual: float):
        """Build the message."""
        self.total = total
        self.max_residual = max_residual
        super().__init__(
            f"deformed patch pull-back: neither Newton nor the continuation from the affine "
            f"map converged at {total} quadrature point(s) (residual / h of the affine "
            f"pull-back there up to {max_residual:.3e}). The deformation is too large for "
            "the patch (the neighbour's deformed element map folds over these points): "
            "refine the mesh, or pass on_newton_failure='affine' to use the affine pull-back "
            "there (counted and warned about)."
        )


@dataclass(frozen=True)
class PullBackReport:
    r"""How the pull-backs :math:`\hat x^{(o)}_q = \Phi_o^{-1}(\Phi_j(\hat x_q))` went.

    Counts over all ranks where the computation is collective (with a deformation).

    Attributes:
        failed_points: Quadrature points where no pull-back was found (the neighbour's map
            folds): their half of the patch is left out (``one_sided_points``) or the affine
            pull-back :math:`F_o^{-1}(\Phi_j(\hat x_q))` is used there.
        max_residual_over_h: Largest :math:`|\Phi_o(\hat x^{(o)}_q) - \Phi_j(\hat x_q)| /
            h_{T_o}` (dimensionless) at those points (0 when there are none).
        recovered_points: Points where Newton from the affine start failed and the
            continuation from the affine map found the pull-back.
        folded_points: Points where the converged pull-back lies where
            :math:`\det D\Phi_o` has the opposite sign of :math:`\det DF_o` (the neighbour's
            deformed map is folded there; the value is kept, but it is reported).
        one_sided_points: Of the ``failed_points``, those whose half of the patch was left
            out (the patch integrated over the other cell only, whose pull-back exists at
            every point); the others use the affine pull-back (:attr:`affine_points`).
    """

    failed_points: int = 0
    max_residual_over_h: float = 0.0
    recovered_points: int = 0
    folded_points: int = 0
    one_sided_points: int = 0

    @property
    def affine_points(self) -> int:
        """Points where the affine pull-back was used: ``failed_points - one_sided_points``."""
        return self.failed_points - self.one_sided_points

    def __add__(self, other: PullBackReport) -> PullBackReport:
        """The report of two computations (e.g. two time points): counts summed, residual max."""
        return PullBackReport(
            failed_points=self.failed_points + other.failed_points,
            max_residual_over_h=max(self.max_residual_over_h, other.max_residual_over_h),
            recovered_points=self.recovered_points + other.recovered_points,
            folded_points=self.folded_points + other.folded_points,
            one_sided_points=self.one_sided_points + other.one_sided_points,
        )

    def as_dict(self) -> dict[str, float]:
        """The fields as a dict (the former ``report=`` argument's content)."""
        return {
            "failed_points": self.failed_points,
            "max_residual_over_h": self.max_residual_over_h,
            "recovered_points": self.recovered_points,
            "folded_points": self.folded_points,
            "one_sided_points": self.one_sided_points,
        }

    def check(self, on_newton_failure: Literal["raise", "affine"], stacklevel: int = 2) -> None:
        """Raise or warn as ``on_newton_failure`` says (the same on every rank: global counts).

        ``"raise"``: :class:`PatchNewtonError` where points failed; otherwise (and with
        ``"affine"``) a ``UserWarning`` for the failed and one for the folded points;
        ``stacklevel`` counts from the caller (2: its caller).
        """
        if self.failed_points > 0 and on_newton_failure == "raise":
            raise PatchNewtonError(self.failed_points, self.max_residual_over_h)
        if self.failed_points > 0:
            warnings.warn(
                f"deformed patch pull-back: the neighbour's deformed map has no inverse at "
                f"{self.failed_points} quadrature point(s) (it folds there); at "
                f"{self.one_sided_points} of them the patch is integrated over the other cell "
                f"only, at {self.affine_points} the affine pull-back is used (residual / h up "
                f"to {self.max_residual_over_h:.2e}). "
                "Refine the mesh or reduce the deformation (e.g. a wider smooth blending).",
                UserWarning,
                stacklevel=stacklevel + 1,
            )
        if self.folded_points > 0:
            warnings.warn(
                f"deformed patch pull-back: at {self.folded_points} quadrature point(s) "
                "Newton converged to a preimage where the neighbour's deformed map is folded "
                "(det D Phi_o of the wrong sign); that preimage is used. Refine the mesh or "
                "reduce the deformation.",
                UserWarning,
                stacklevel=stacklevel + 1,
            )


class PenaltyMatrices(np.ndarray):
    r"""The local matrices :math:`A_F` of ``patch_penalty_matrices``, with their report.

    A NumPy array of shape ``(n, 2 ndofs, 2 ndofs)`` whose :attr:`report` is the
    :class:`PullBackReport` of the whole call; arrays derived from it (views, slices) carry
    the same report. ``failed_points``, ``max_residual_over_h``, ``recovered_points`` and
    ``folded_points`` read the report's fields.
    """

    report: PullBackReport

    def __array_finalize__(self, obj: object) -> None:
        """Carry the report over to views and slices."""
        self.report = getattr(obj, "report", PullBackReport())

    @property
    def failed_points(self) -> int:
        """:attr:`PullBackReport.failed_points` of :attr:`report`."""
        return self.report.failed_points

    @property
    def max_residual_over_h(self) -> float:
        """:attr:`PullBackReport.max_residual_over_h` of :attr:`report`."""
        return self.report.max_residual_over_h

    @property
    def recovered_points(self) -> int:
        """:attr:`PullBackReport.recovered_points` of :attr:`report`."""
        return self.report.recovered_points

    @property
    def one_sided_points(self) -> int:
        """:attr:`PullBackReport.one_sided_points` of :attr:`report`."""
        return self.report.one_sided_points

    @property
    def folded_points(self) -> int:
        """:attr:`PullBackReport.folded_points` of :attr:`report`."""
        return self.report.folded_points
