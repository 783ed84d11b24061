r"""Test cases: moving domains given by a level set, built-in or read from a user file.

A case describes :math:`\Omega(t) = \{x : \phi(x, t) < 0\}` inside a fixed box
:math:`\tilde\Omega` for :math:`t \in [0, T]`, plus the mesh size :math:`h_0` and time
step :math:`\Delta t_0` of refinement level 0 (level :math:`i` halves both), an optional
exact gradient :math:`\nabla_x \phi` and an optional smooth function :math:`u(x, t)`
(the target of the L2 projection).

All callables use the dolfinx convention: ``x`` has shape ``(3, n)`` (rows ``x, y, z``;
2D cases read only the first two rows), ``t`` is a float in physical time.

Built-in cases (see :func:`available_cases`):

- ``"kite"``: the paper's example (section *Numerical examples*),
  :math:`\rho(t, y) = (1 - y^2) t`, :math:`r = \sqrt{(x - \rho)^2 + y^2}`,
  :math:`\phi = r - 1` on :math:`[-1.6, 2.1] \times [-1.6, 1.6]`, :math:`T = 0.5`,
  :math:`h_0 = 0.9`, :math:`\Delta t_0 = T / 4`, :math:`u = \cos(\pi r) \sin(\pi t)`.
- ``"sphere3d"``: its 3D analogue, :math:`\rho = \tfrac12 (1 - y^2 - z^2) t`,
  :math:`r = \sqrt{(x - \rho)^2 + y^2 + z^2}`, :math:`\phi = r - 0.7` on
  :math:`[-1, 1.4] \times [-1, 1]^2`, :math:`T = 0.5`, :math:`h_0 = 0.5`,
  :math:`\Delta t_0 = 0.125`, :math:`u = \cos(\pi r / 0.7) \sin(\pi t)`.

A case file is a Python file that defines ``GDIM``, ``BOX``, ``T_END`` and
``phi(x, t)``, and optionally ``H0``, ``DT0``, ``LIMITER`` (the case's distance limiter
:math:`\alpha_0`), ``grad_phi(x, t)`` and ``u(x, t)``;
load it with :func:`load_case`.
"""

from __future__ import annotations

import importlib.util
import math
import os
import sys
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import numpy.typing as npt

from dolfinx_st._typing import SpaceTimeCallable
from dolfinx_st.discretisation.convection_diffusion import NUMPY, CaseFunction

__all__ = [
    "Case",
    "ConvectionDiffusionCase",
    "available_cases",
    "available_dg_cases",
    "load_case",
    "load_dg_case",
]


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )


@dataclass(frozen=True, kw_only=True)
class Case:
    r"""A moving-domain test case :math:`\Omega(t) = \{\phi(\cdot, t) < 0\}`.

    Attributes:
        name: Case name (a built-in name, or the stem of the case file).
        gdim: Space dimension, 2 or 3.
        box: ``(lower, upper)`` corners of the background box :math:`\tilde\Omega`,
            each a tuple of ``gdim`` floats.
        t_end: Final time :math:`T > 0`; the time interval is :math:`[0, T]`.
        levelset: :math:`\phi(x, t)`; ``x`` of shape ``(3, n)``, ``t`` physical time;
            returns shape ``(n,)``.
        levelset_gradient: Exact spatial gradient :math:`\nabla_x \phi(x, t)`, returns
            shape ``(gdim, n)``; ``None`` if not known (finite differences are used).
        solution: Smooth :math:`u(x, t)` (returns ``(n,)``) for the L2 projection test,
            or ``None``.
        h0: Mesh size :math:`h_0` of level 0.
        dt0: Time step :math:`\Delta t_0` of level 0.
        distance_limiter: The case's own :math:`\alpha_0` of the distance limiter
            :math:`|d_{h,i} G_{h,i}| \le \alpha_0 h_T` (``def_dhi``), used by the studies
            and the CLI unless the user passes one; None: no limiter.
    """

    name: str
    gdim: int
    box: tuple[tuple[float, ...], tuple[float, ...]]
    t_end: float
    levelset: SpaceTimeCallable
    levelset_gradient: SpaceTimeCallable | None = None
    solution: SpaceTimeCallable | None = None
    h0: float
    dt0: float
    distance_limiter: float | None = None

    def __post_init__(self) -> None:
        """Validate the fields and normalise ``box`` to tuples of floats."""
        if not isinstance(self.name, str) or not self.name:
            raise TypeError(f"Case name must be a non-empty str; got {self.name!r}.")
        if isinstance(self.gdim, (bool, np.bool_)) or self.gdim not in (2, 3):
            raise ValueError(f"Case {self.name!r}: gdim must be 2 or 3; got {self.gdim!r}.")
        object.__setattr__(self, "gdim", int(self.gdim))
        object.__setattr__(self, "box", _validate_box(self.box, self.gdim, self.name))
        for field, value in (("t_end", self.t_end), ("h0", self.h0), ("dt0", self.dt0)):
            if not _is_real(value) or not (math.isfinite(value) and value > 0):
                raise ValueError(
                    f"Case {self.name!r}: {field} must be a finite positive number; got {value!r}."
                )
            object.__setattr__(self, field, float(value))
        object.__setattr__(
            self, "distance_limiter", check_limiter(self.distance_limiter, self.name)
        )
        if not callable(self.levelset):
            raise TypeError(f"Case {self.name!r}: levelset must be callable phi(x, t).")
        for field, value in (
            ("levelset_gradient", self.levelset_gradient),
            ("solution", self.solution),
        ):
            if value is not None and not callable(value):
                raise TypeError(f"Case {self.name!r}: {field} must be callable or None.")

    def mesh_size(self, level: int) -> float:
        r"""Mesh size :math:`h_i = h_0 \, 2^{-i}` of refinement level ``i = level``."""
        return self.h0 * 2.0 ** -_check_level(level)

    def time_step(self, level: int) -> float:
        r"""Time step :math:`\Delta t_i = \Delta t_0 \, 2^{-i}` of level ``i = level``."""
        return self.dt0 * 2.0 ** -_check_level(level)

    def num_slabs(self, level: int) -> int:
        r"""Number of time slabs :math:`N_i = T / \Delta t_i` of level ``i = level``.

        Raises:
            ValueError: If :math:`T / \Delta t_i` is not an integer (to 1e-9 relative).
        """
        ratio = self.t_end / self.time_step(level)
        n = round(ratio)
        if n < 1 or abs(ratio - n) > 1e-9 * ratio:
            raise ValueError(
                f"Case {self.name!r}: t_end / time_step({level}) = {self.t_end} / "
                f"{self.time_step(level)} = {ratio} is not an integer; choose dt0 = t_end / m "
                "for an integer m."
            )
        return int(n)


def check_limiter(value: Any, name: str) -> float | None:
    r"""Validate a case's distance limiter :math:`\alpha_0`: None or a finite number > 0."""
    if value is None:
        return None
    if not _is_real(value) or not (math.isfinite(value) and value > 0):
        raise ValueError(
            f"Case {name!r}: the distance limiter alpha_0 (LIMITER) must be a finite number "
            f"> 0 or None; got {value!r}."
        )
    return float(value)


def _check_level(level: int) -> int:
    if isinstance(level, (bool, np.bool_)) or not isinstance(level, (int, np.integer)):
        raise TypeError(f"level must be an int; got {type(level).__name__}.")
    if level < 0:
        raise ValueError(f"level must be >= 0 (0 is the coarsest); got {level}.")
    return int(level)


def _validate_box(box: Any, gdim: int, name: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Check that ``box`` is ``(lower, upper)`` with ``gdim`` finite floats, upper > lower."""
    hint = f"BOX must be a pair (lower, upper) of {gdim}-tuples, e.g. " + (
        "((-1.0, -1.0), (1.0, 1.0))" if gdim == 2 else "((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))"
    )
    try:
        arr = np.asarray(box, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"Case {name!r}: bad box {box!r}. {hint}.") from err
    if arr.shape != (2, gdim):
        raise ValueError(
            f"Case {name!r}: box has shape {arr.shape}, expected (2, {gdim}) for "
            f"gdim = {gdim}. {hint}."
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"Case {name!r}: box corners must be finite; got {box!r}.")
    if not np.all(arr[1] > arr[0]):
        raise ValueError(
            f"Case {name!r}: box needs upper > lower in every direction; got "
            f"lower={arr[0].tolist()}, upper={arr[1].tolist()}."
        )
    return tuple(float(v) for v in arr[0]), tuple(float(v) for v in arr[1])


def _safe_inverse(r: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Return ``1 / r`` where ``r > 0`` and 0 where ``r == 0`` (gradient of r set to 0)."""
    inv = np.zeros_like(r)
    np.divide(1.0, r, out=inv, where=r > 0.0)
    return inv


# --- kite (the paper's example) -------------------------------------------------------


def _kite_r(x: npt.NDArray[np.float64], t: float) -> tuple[npt.NDArray[np.float64], ...]:
    rho = (1.0 - x[1] ** 2) * t
    xr = x[0] - rho
    return xr, np.sqrt(xr**2 + x[1] ** 2)


def _kite_phi(x: npt.NDArray[np.float64], t: float) -> npt.NDArray[np.float64]:
    _, r = _kite_r(x, t)
    return r - 1.0


def _kite_grad(x: npt.NDArray[np.float64], t: float) -> npt.NDArray[np.float64]:
    xr, r = _kite_r(x, t)
    inv = _safe_inverse(r)
    # d rho / dy = -2 y t, so d r / dy = (xr * 2 y t + y) / r.
    return np.vstack((xr * inv, (xr * 2.0 * x[1] * t + x[1]) * inv))


def _kite_u(x: npt.NDArray[np.float64], t: float) -> npt.NDArray[np.float64]:
    _, r = _kite_r(x, t)
    return np.cos(np.pi * r) * np.sin(np.pi * t)


# --- sphere3d (3D analogue) -----------------------------------------------------------

_SPHERE_RADIUS = 0.7


def _sphere_r(x: npt.NDArray[np.float64], t: float) -> tuple[npt.NDArray[np.float64], ...]:
    rho = 0.5 * (1.0 - x[1] ** 2 - x[2] ** 2) * t
    xr = x[0] - rho
    return xr, np.sqrt(xr**2 + x[1] ** 2 + x[2] ** 2)


def _sphere_phi(x: npt.NDArray[np.float64], t: float) -> npt.NDArray[np.float64]:
    _, r = _sphere_r(x, t)
    return r - _SPHERE_RADIUS


def _sphere_grad(x: npt.NDArray[np.float64], t: float) -> npt.NDArray[np.float64]:
    xr, r = _sphere_r(x, t)
    inv = _safe_inverse(r)
    # d rho / dy = -y t, d rho / dz = -z t.
    return np.vstack((xr * inv, (xr * x[1] * t + x[1]) * inv, (xr * x[2] * t + x[2]) * inv))


def _sphere_u(x: npt.NDArray[np.float64], t: float) -> npt.NDArray[np.float64]:
    _, r = _sphere_r(x, t)
    return np.cos(np.pi * r / _SPHERE_RADIUS) * np.sin(np.pi * t)


_BUILTIN_CASES: dict[str, Case] = {
    "kite": Case(
        name="kite",
        gdim=2,
        box=((-1.6, -1.6), (2.1, 1.6)),
        t_end=0.5,
        levelset=_kite_phi,
        levelset_gradient=_kite_grad,
        solution=_kite_u,
        h0=0.9,
        dt0=0.125,
    ),
    "sphere3d": Case(
        name="sphere3d",
        gdim=3,
        box=((-1.0, -1.0, -1.0), (1.4, 1.0, 1.0)),
        t_end=0.5,
        levelset=_sphere_phi,
        levelset_gradient=_sphere_grad,
        solution=_sphere_u,
        h0=0.5,
        dt0=0.125,
    ),
}

_REQUIRED = {
    "GDIM": "the space dimension, 2 or 3",
    "BOX": "a pair (lower, upper) of GDIM-tuples, the background box",
    "T_END": "the final time T > 0",
    "phi": "the level set function phi(x, t), x of shape (3, n), returning shape (n,)",
}


def available_cases() -> list[str]:
    """Names of the built-in cases, sorted.

    Returns:
        E.g. ``["kite", "sphere3d"]``.
    """
    return sorted(_BUILTIN_CASES)


def load_case(name_or_path: str | os.PathLike[str]) -> Case:
    r"""Return a built-in case by name, or load a case from a Python file.

    A case file defines

    - ``GDIM``: 2 or 3;
    - ``BOX``: ``(lower, upper)``, two ``GDIM``-tuples, ``upper > lower``;
    - ``T_END``: the final time, ``> 0``;
    - ``phi(x, t)``: the level set, ``x`` of shape ``(3, n)``, returns ``(n,)``;

    and optionally ``H0`` (default: 0.25 times the shortest box edge), ``DT0``
    (default ``T_END / 4``), ``LIMITER`` (the distance limiter :math:`\alpha_0` the
    studies use by default; default None), ``grad_phi(x, t)`` (returns ``(GDIM, n)``) and
    ``u(x, t)``. The file is executed as a module (it may import numpy etc.).

    Args:
        name_or_path: A name from :func:`available_cases`, or a path to a ``.py`` file.

    Returns:
        The case. A file case is named after the file stem.

    Raises:
        ValueError: If the name is neither a built-in case nor an existing file, the
            file is not a ``.py`` file, a required name is missing, or a value is
            invalid.
    """
    key = os.fspath(name_or_path)
    if key in _BUILTIN_CASES:
        return _BUILTIN_CASES[key]
    path = Path(key)
    if not path.is_file():
        raise ValueError(
            f"Unknown case {key!r}: not a built-in case and not an existing file. "
            f"Built-in cases: {', '.join(available_cases())}; or pass the path to a .py "
            "case file."
        )
    if path.suffix != ".py":
        raise ValueError(f"Case file {key!r} must be a Python file ending in .py.")
    module = _exec_case_file(path)
    return _case_from_module(module, path)


def _exec_case_file(path: Path) -> Any:
    """Execute the case file as a fresh module with a unique name and return it."""
    module_name = f"_dolfinx_st_case_{path.stem}_{uuid.uuid4().hex}"
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise ValueError(f"Case file {str(path)!r} cannot be loaded as a Python module.")
    module = importlib.util.module_from_spec(spec)
    # Registered while it runs, so that e.g. dataclasses in the file work.
    sys.modules[module_name] = module
    try:
        spec.loader.exec_module(module)
    finally:
        sys.modules.pop(module_name, None)
    return module


def _case_from_module(module: Any, path: Path) -> Case:
    """Build a :class:`Case` from the names defined in a loaded case file."""
    missing = [n for n in _REQUIRED if not hasattr(module, n)]
    if missing:
        details = "; ".join(f"{n}: {_REQUIRED[n]}" for n in missing)
        raise ValueError(
            f"Case file {str(path)!r} does not define {', '.join(missing)}. Define {details}."
        )
    gdim = module.GDIM
    is_int = isinstance(gdim, (int, np.integer)) and not isinstance(gdim, (bool, np.bool_))
    if not is_int or gdim not in (2, 3):
        raise ValueError(f"Case file {str(path)!r}: GDIM must be 2 or 3; got {gdim!r}.")
    if not callable(module.phi):
        raise ValueError(f"Case file {str(path)!r}: phi must be a function phi(x, t).")
    t_end = module.T_END
    if not _is_real(t_end) or not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(
            f"Case file {str(path)!r}: T_END must be a finite number > 0; got {t_end!r}."
        )
    try:
        box = _validate_box(module.BOX, int(gdim), path.stem)
    except ValueError as err:
        raise ValueError(f"Case file {str(path)!r}: {err}") from err
    h0 = getattr(module, "H0", 0.25 * min(u - lo for lo, u in zip(*box, strict=True)))
    dt0 = getattr(module, "DT0", float(t_end) / 4.0)
    try:
        return Case(
            name=path.stem,
            gdim=int(gdim),
            box=box,
            t_end=float(t_end),
            levelset=module.phi,
            levelset_gradient=getattr(module, "grad_phi", None),
            solution=getattr(module, "u", None),
            h0=h0,
            dt0=dt0,
            distance_limiter=getattr(module, "LIMITER", None),
        )
    except (TypeError, ValueError) as err:
        raise ValueError(f"Case file {str(path)!r}: {err}") from err


# --- convection-diffusion cases (``dolfinx-st solve``) --------------------------------


@dataclass(frozen=True, kw_only=True)
class ConvectionDiffusionCase:
    r"""A convection–diffusion problem on :math:`\Omega(t) = \{\phi(\cdot, t) < 0\}`.

    The functions take ``(x, t, m)``: ``x`` indexable by component (``x[0]``, ``x[1]``, ...),
    ``t`` the time and ``m`` the namespace :data:`NUMPY` or :data:`UFL`, so that one
    definition gives numpy values and exact UFL expressions (and derivatives).

    Attributes:
        name: Case name.
        gdim: 2 or 3.
        box: Background box ``(lower, upper)``.
        t_end: Final time :math:`T`.
        levelset: :math:`\phi(x, t, m)`.
        velocity: :math:`w(x, t, m)` as a sequence of ``gdim`` components.
        alpha: Diffusion :math:`\alpha > 0`.
        solution: Exact :math:`u(x, t, m)` (for errors; default source and initial value).
        source: :math:`f(x, t, m)`; None: derived from ``solution`` with UFL.
        initial: :math:`u_0(x, m)`; None: ``solution`` at :math:`t = 0`.
        h0: Mesh size of level 0; level :math:`i` has :math:`h_0 2^{-i}`.
        dt0: Time step of level 0; level :math:`i` has :math:`\Delta t_0 2^{-i}`.
        refine: True: the mesh of level :math:`i` is the level-0 mesh refined :math:`i`
            times (uniformly), as ngsxfem's demo does; False: a new mesh of size
            :math:`h_0 2^{-i}`.
        distance_limiter: The case's own :math:`\alpha_0` of the mapping's distance limiter
            :math:`|d_{h,i}G_{h,i}| \le \alpha_0 h_T`, used by the study and the CLI unless
            the user passes one (circle_updown: 0.5, ngsxfem's demo threshold); None: none.
    """

    name: str
    gdim: int
    box: tuple[tuple[float, ...], tuple[float, ...]]
    t_end: float
    levelset: CaseFunction
    velocity: CaseFunction
    alpha: float
    solution: CaseFunction | None = None
    source: CaseFunction | None = None
    initial: Callable[[Any, SimpleNamespace], Any] | None = None
    h0: float = 0.5
    dt0: float = 0.125
    refine: bool = False
    distance_limiter: float | None = None

    def __post_init__(self) -> None:
        """Check the data: one of ``solution``/``source`` and a positive ``alpha``."""
        if not self.alpha > 0:
            raise ValueError(f"case {self.name!r}: alpha must be > 0, got {self.alpha}")
        if self.solution is None and self.source is None:
            raise ValueError(f"case {self.name!r} needs a solution u or a source f")
        if self.solution is None and self.initial is None:
            raise ValueError(f"case {self.name!r} has no solution: give the initial value u0")
        if not self.t_end > 0:
            raise ValueError(f"case {self.name!r}: T_END must be > 0, got {self.t_end}")
        if self.distance_limiter is not None and not (
            math.isfinite(self.distance_limiter) and self.distance_limiter > 0
        ):
            raise ValueError(
                f"case {self.name!r}: LIMITER (alpha_0) must be > 0 or None, got "
                f"{self.distance_limiter}"
            )

    def phi(self, x: npt.NDArray[np.float64], t: float) -> npt.NDArray[np.float64]:
        """The level set as a dolfinx-style callable ``phi(x, t)``, ``x`` of shape (3, n)."""
        return np.asarray(self.levelset(x, t, NUMPY), dtype=np.float64) + 0.0 * x[0]

    def mesh_size(self, level: int) -> float:
        """:math:`h_0 2^{-i}`."""
        return self.h0 * 2.0**-level

    def num_slabs(self, level: int) -> int:
        r"""Slabs of :math:`[0, T]` at level ``i`` (:math:`\Delta t \le \Delta t_0 2^{-i}`)."""
        return max(1, math.ceil(self.t_end / (self.dt0 * 2.0**-level) - 1e-12))


def _dg_kite_r(x, t, m):
    rho = (1.0 - x[1] ** 2) * t
    return m.sqrt((x[0] - rho) ** 2 + x[1] ** 2)


def _updown_rho(t, m):
    return m.sin(2.0 * m.pi * t) / m.pi


def _updown_r(x, t, m):
    return m.sqrt(x[0] ** 2 + (x[1] - _updown_rho(t, m)) ** 2)


def _dg_sphere_r(x, t, m):
    rho = 0.5 * (1.0 - x[1] ** 2 - x[2] ** 2) * t
    return m.sqrt((x[0] - rho) ** 2 + x[1] ** 2 + x[2] ** 2)


_DG_CASES: dict[str, ConvectionDiffusionCase] = {
    "kite": ConvectionDiffusionCase(
        name="kite",
        gdim=2,
        box=((-1.6, -1.6), (2.1, 1.6)),
        t_end=0.5,
        levelset=lambda x, t, m: _dg_kite_r(x, t, m) - 1.0,
        velocity=lambda x, t, m: (1.0 - x[1] ** 2, m.zero(x)),
        alpha=1.0,
        solution=lambda x, t, m: m.cos(m.pi * _dg_kite_r(x, t, m)) * m.sin(m.pi * t),
        h0=0.9,
        dt0=0.125,
    ),
    "circle_updown": ConvectionDiffusionCase(
        name="circle_updown",
        gdim=2,
        box=((-0.6, -1.0), (0.6, 1.0)),
        t_end=0.5,
        levelset=lambda x, t, m: _updown_r(x, t, m) - 0.5,
        velocity=lambda x, t, m: (m.zero(x), 2.0 * m.cos(2.0 * m.pi * t) + m.zero(x)),
        alpha=1.0,
        solution=lambda x, t, m: m.cos(m.pi * _updown_r(x, t, m) / 0.5) * m.sin(m.pi * t),
        h0=0.5,
        dt0=0.5,
        refine=True,
        distance_limiter=0.5,  # ngsxfem's demo threshold: level 0 needs it
    ),
    "sphere3d": ConvectionDiffusionCase(
        name="sphere3d",
        gdim=3,
        box=((-1.0, -1.0, -1.0), (1.4, 1.0, 1.0)),
        t_end=0.5,
        levelset=lambda x, t, m: _dg_sphere_r(x, t, m) - 0.7,
        velocity=lambda x, t, m: (0.5 * (1.0 - x[1] ** 2 - x[2] ** 2), m.zero(x), m.zero(x)),
        alpha=1.0,
        solution=lambda x, t, m: m.cos(m.pi * _dg_sphere_r(x, t, m) / 0.7) * m.sin(m.pi * t),
        h0=0.5,
        dt0=0.125,
    ),
}


def available_dg_cases() -> list[str]:
    """Names of the built-in convection–diffusion cases."""
    return sorted(_DG_CASES)


def load_dg_case(name_or_path: str) -> ConvectionDiffusionCase:
    r"""A built-in case by name, or a case file.

    A case file defines ``GDIM``, ``BOX``, ``T_END``, ``phi(x, t, m)``, ``w(x, t, m)``
    (``gdim`` components), ``ALPHA`` and ``u(x, t, m)`` and/or ``f(x, t, m)`` and
    ``u0(x, m)``, optionally ``H0``, ``DT0``, ``LIMITER`` (the case's distance limiter
    :math:`\alpha_0`); ``m`` is the math namespace (``m.cos``,
    ``m.sin``, ``m.exp``, ``m.sqrt``, ``m.pi``), so the same function gives numpy values
    and UFL expressions (from which ``f`` is derived when it is not given).
    """
    if name_or_path in _DG_CASES:
        return _DG_CASES[name_or_path]
    path = Path(name_or_path)
    if not path.is_file():
        raise ValueError(
            f"unknown case {name_or_path!r}: use one of {available_dg_cases()} or a case file"
        )
    spec = importlib.util.spec_from_file_location(f"dolfinx_st_dg_case_{path.stem}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    missing = [n for n in ("GDIM", "BOX", "T_END", "phi", "w", "ALPHA") if not hasattr(module, n)]
    if missing:
        raise ValueError(f"case file {path} lacks {missing}")
    return ConvectionDiffusionCase(
        name=path.stem,
        gdim=int(module.GDIM),
        box=(tuple(module.BOX[0]), tuple(module.BOX[1])),
        t_end=float(module.T_END),
        levelset=module.phi,
        velocity=module.w,
        alpha=float(module.ALPHA),
        solution=getattr(module, "u", None),
        source=getattr(module, "f", None),
        initial=getattr(module, "u0", None),
        h0=float(getattr(module, "H0", 0.5)),
        dt0=float(getattr(module, "DT0", 0.125)),
        distance_limiter=getattr(module, "LIMITER", None),
    )
