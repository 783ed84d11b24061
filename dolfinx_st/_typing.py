"""Types shared by the package."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    import ufl
    from dolfinx import fem

__all__ = ["LevelSetInput", "SpaceTimeCallable"]

SpaceTimeCallable = Callable[[npt.NDArray[np.float64], float], npt.ArrayLike]
"""A function ``f(x, t)`` of the physical point ``x`` (shape ``(3, n)``, dolfinx's
convention) and the time ``t`` (a float, or an array of shape ``(n,)``), returning values
of shape ``(n,)`` (scalar) or ``(gdim, n)`` (vector, e.g. a gradient)."""

type LevelSetInput = SpaceTimeCallable | fem.Function | Sequence[fem.Function] | ufl.core.expr.Expr
r"""A level set :math:`\phi`: a :data:`SpaceTimeCallable`, a dolfinx Function on the
background mesh (static in time), one Function per time node of the slab, or a UFL
expression in ``ufl.SpatialCoordinate(mesh)`` and a ``fem.Constant`` time (see
:class:`~dolfinx_st.geometry.levelset.SpaceTimeLevelSet`)."""
