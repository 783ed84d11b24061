r"""The functions of the built-in cases of :mod:`dolfinx_st.app.cases` (one definition each).

Each takes ``(x, t, m)`` (the math namespace ``m``, numpy by default) and so gives numpy
values and UFL expressions; the gradients are numpy only ``(x, t)``. ``x`` has shape
``(3, n)`` (or is a UFL vector), ``t`` is the physical time; lengths are those of the box.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from dolfinx_st.discretisation.convection_diffusion import NUMPY


def _safe_inverse(r: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Return ``1 / r`` where ``r > 0`` and 0 where ``r == 0`` (gradient of r set to 0)."""
    inv = np.zeros_like(r)
    np.divide(1.0, r, out=inv, where=r > 0.0)
    return inv


# --- kite (the paper's example) -------------------------------------------------------


def _kite_r(x: Any, t: Any, m: Any) -> tuple[Any, Any]:
    r""":math:`(x - \rho, r)` of the kite, :math:`\rho = (1 - y^2) t`."""
    rho = (1.0 - x[1] ** 2) * t
    xr = x[0] - rho
    return xr, m.sqrt(xr**2 + x[1] ** 2)


def kite_phi(x: Any, t: Any, m: Any = NUMPY) -> Any:
    r""":math:`\phi = r - 1` of the kite (paper, *Numerical examples*), shape ``(n,)``."""
    return _kite_r(x, t, m)[1] - 1.0


def kite_grad(x: npt.NDArray[np.float64], t: float) -> npt.NDArray[np.float64]:
    r""":math:`\nabla_x \phi` of the kite, shape ``(2, n)`` (numpy; 0 at :math:`r = 0`)."""
    xr, r = _kite_r(x, t, NUMPY)
    inv = _safe_inverse(r)
    # d rho / dy = -2 y t, so d r / dy = (xr * 2 y t + y) / r.
    return np.vstack((xr * inv, (xr * 2.0 * x[1] * t + x[1]) * inv))


def kite_u(x: Any, t: Any, m: Any = NUMPY) -> Any:
    r""":math:`u = \cos(\pi r) \sin(\pi t)` of the kite, shape ``(n,)``."""
    return m.cos(m.pi * _kite_r(x, t, m)[1]) * m.sin(m.pi * t)


def kite_w(x: Any, t: Any, m: Any = NUMPY) -> tuple[Any, ...]:
    r""":math:`w = (1 - y^2, 0)`, the kite's velocity (:math:`w \cdot n = V_n`)."""
    return (1.0 - x[1] ** 2, m.zero(x))


# --- sphere3d (3D analogue) -----------------------------------------------------------

_SPHERE_RADIUS = 0.7


def _sphere_r(x: Any, t: Any, m: Any) -> tuple[Any, Any]:
    r""":math:`(x - \rho, r)` of sphere3d, :math:`\rho = \frac12 (1 - y^2 - z^2) t`."""
    rho = 0.5 * (1.0 - x[1] ** 2 - x[2] ** 2) * t
    xr = x[0] - rho
    return xr, m.sqrt(xr**2 + x[1] ** 2 + x[2] ** 2)


def sphere_phi(x: Any, t: Any, m: Any = NUMPY) -> Any:
    r""":math:`\phi = r - 0.7` of sphere3d, shape ``(n,)``."""
    return _sphere_r(x, t, m)[1] - _SPHERE_RADIUS


def sphere_grad(x: npt.NDArray[np.float64], t: float) -> npt.NDArray[np.float64]:
    r""":math:`\nabla_x \phi` of sphere3d, shape ``(3, n)`` (numpy; 0 at :math:`r = 0`)."""
    xr, r = _sphere_r(x, t, NUMPY)
    inv = _safe_inverse(r)
    # d rho / dy = -y t, d rho / dz = -z t.
    return np.vstack((xr * inv, (xr * x[1] * t + x[1]) * inv, (xr * x[2] * t + x[2]) * inv))


def sphere_u(x: Any, t: Any, m: Any = NUMPY) -> Any:
    r""":math:`u = \cos(\pi r / 0.7) \sin(\pi t)` of sphere3d, shape ``(n,)``."""
    return m.cos(m.pi * _sphere_r(x, t, m)[1] / _SPHERE_RADIUS) * m.sin(m.pi * t)


def sphere_w(x: Any, t: Any, m: Any = NUMPY) -> tuple[Any, ...]:
    r""":math:`w = (\frac12 (1 - y^2 - z^2), 0, 0)`, sphere3d's velocity."""
    return (0.5 * (1.0 - x[1] ** 2 - x[2] ** 2), m.zero(x), m.zero(x))


# --- circle_updown (ngsxfem's space-time DG demo) -------------------------------------

_UPDOWN_RADIUS = 0.5


def _updown_r(x: Any, t: Any, m: Any) -> Any:
    r""":math:`r = \sqrt{x^2 + (y - \rho)^2}`, :math:`\rho = \sin(2\pi t) / \pi`."""
    rho = m.sin(2.0 * m.pi * t) / m.pi
    return m.sqrt(x[0] ** 2 + (x[1] - rho) ** 2)


def updown_phi(x: Any, t: Any, m: Any = NUMPY) -> Any:
    r""":math:`\phi = r - 0.5` of circle_updown, shape ``(n,)``."""
    return _updown_r(x, t, m) - _UPDOWN_RADIUS


def updown_u(x: Any, t: Any, m: Any = NUMPY) -> Any:
    r""":math:`u = \cos(\pi r / 0.5) \sin(\pi t)` of circle_updown, shape ``(n,)``."""
    return m.cos(m.pi * _updown_r(x, t, m) / _UPDOWN_RADIUS) * m.sin(m.pi * t)


def updown_w(x: Any, t: Any, m: Any = NUMPY) -> tuple[Any, ...]:
    r""":math:`w = (0, 2\cos(2\pi t))`, circle_updown's velocity."""
    return (m.zero(x), 2.0 * m.cos(2.0 * m.pi * t) + m.zero(x))
