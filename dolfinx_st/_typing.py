"""Types shared by the package."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

__all__ = ["SpaceTimeCallable"]

SpaceTimeCallable = Callable[[npt.NDArray[np.float64], float], npt.ArrayLike]
"""A function ``f(x, t)`` of the physical point ``x`` (shape ``(3, n)``, dolfinx's
convention) and the time ``t`` (a float, or an array of shape ``(n,)``), returning values
of shape ``(n,)`` (scalar) or ``(gdim, n)`` (vector, e.g. a gradient)."""
