"""Blending variants: FE blending (b = 0) and smooth blending (eq. ``eq:def_b_example``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = [
    "PAPER_BLENDING_WIDTH",
    "Blending",
    "FEBlending",
    "SmoothBlending",
    "as_blending",
    "smooth_blending_function",
]

PAPER_BLENDING_WIDTH = 0.1
"""The paper's smooth-blending width :math:`w_b` (its geometry figure and projection table):
the default of :class:`SmoothBlending`, of ``dolfinx-st geometry`` and ``project``, and of
``solve`` for a case without its own ``blending_width``."""


def smooth_blending_function(
    levelset_values: npt.ArrayLike, width: float, smoothness: int
) -> npt.NDArray[np.float64]:
    r"""Smooth blending :math:`b(\phi)` of eq. ``eq:def_b_example``.

    .. math::
        b = 0 \text{ if } |\phi| \le w_b,\quad b = 1 \text{ if } |\phi| > 2 w_b,\quad
        b = \pi_s\big((|\phi| - w_b)/w_b\big) \text{ else},

    with :math:`\pi_s(x) = 2^{s-1}x^s` for :math:`x \le 1/2` and
    :math:`1 - 2^{s-1}(1-x)^s` otherwise.

    Args:
        levelset_values: Values of the exact :math:`\phi`, any shape.
        width: :math:`w_b > 0`.
        smoothness: :math:`s \ge 1`.

    Returns:
        :math:`b \in [0, 1]`, same shape as the input.
    """
    x = np.clip((np.abs(np.asarray(levelset_values, dtype=np.float64)) - width) / width, 0.0, 1.0)
    c = 2.0 ** (smoothness - 1)
    return np.where(x <= 0.5, c * x**smoothness, 1.0 - c * (1.0 - x) ** smoothness)


@dataclass(frozen=True)
class FEBlending:
    r"""FE blending: :math:`b \equiv 0`, active cells :math:`\mathcal{T}^\Gamma_{b1}` = cut cells.

    The extension :math:`\mathcal{E}_1` keeps the deformation on the dofs of active cells
    and sets every other dof to zero (decay within one layer of cells).
    """

    name: str = "fe"

    def __call__(self, levelset_values: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Return :math:`b = 0` with the shape of ``levelset_values``."""
        return np.zeros(np.shape(levelset_values))


@dataclass(frozen=True)
class SmoothBlending:
    r"""Smooth blending :math:`b_2` with width :math:`w_b` and smoothness :math:`s`.

    Active cells :math:`\mathcal{T}^\Gamma_{b2}` are those where :math:`b < 1` at a
    P^{q_s} node at some time node (plus the cut cells); outside them
    :math:`\Theta_h = \mathrm{id}` (extension :math:`\mathcal{E}_2`). ``b`` is evaluated
    from the exact level set, as in the paper's experiments.

    Args:
        width: :math:`w_b > 0`.
        smoothness: :math:`s \ge 1`.
    """

    width: float = PAPER_BLENDING_WIDTH
    smoothness: int = 4
    name: str = "smooth"

    def __post_init__(self) -> None:
        """Validate the parameters."""
        if not (np.isfinite(self.width) and self.width > 0):
            raise ValueError(f"smooth blending width w_b must be > 0, got {self.width}")
        if int(self.smoothness) != self.smoothness or self.smoothness < 1:
            raise ValueError(
                f"smooth blending smoothness s must be an integer >= 1, got {self.smoothness}"
            )

    def __call__(self, levelset_values: npt.ArrayLike) -> npt.NDArray[np.float64]:
        r"""Return :math:`b(\phi)`."""
        return smooth_blending_function(levelset_values, self.width, int(self.smoothness))


Blending = FEBlending | SmoothBlending


def as_blending(blending: Blending | str | None) -> Blending:
    """The blending of a mapping argument: FE (default), smooth, or their names.

    ``"fe"`` / ``"smooth"`` give :class:`FEBlending` / :class:`SmoothBlending` with its
    default :math:`w_b` and :math:`s`; None gives :class:`FEBlending`.

    Raises:
        ValueError: An unknown name.
        TypeError: Anything else that is not a blending.
    """
    if isinstance(blending, str):
        named = {"fe": FEBlending, "smooth": SmoothBlending}
        if blending not in named:
            raise ValueError(
                f"blending must be 'fe', 'smooth', FEBlending() or SmoothBlending(w_b, s); "
                f"got {blending!r}"
            )
        blending = named[blending]()
    if blending is not None and not callable(blending):
        raise TypeError(
            f"blending must be FEBlending(), SmoothBlending(w_b, s), 'fe' or 'smooth'; got "
            f"{type(blending).__name__}"
        )
    return FEBlending() if blending is None else blending
