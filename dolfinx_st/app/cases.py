r"""Test cases: moving domains given by a level set, built-in or read from a user file.

A case describes :math:`\Omega(t) = \{x : \phi(x, t) < 0\}` inside a fixed box
:math:`\tilde\Omega` for :math:`t \in [0, T]`, the mesh size :math:`h_0` and time step
:math:`\Delta t_0` of refinement level 0 (level :math:`i` halves both), an optional exact
gradient :math:`\nabla_x \phi`, an optional smooth function :math:`u(x, t)` (the target of
the L2 projection, the exact solution of the convection–diffusion problem) and, for
``dolfinx-st solve``, the convection–diffusion data: the velocity :math:`w`, the diffusion
:math:`\alpha`, the source :math:`f` and the initial value :math:`u_0`. One :class:`Case`
serves the three studies; each reads what it needs.

The case functions take ``(x, t, m)``: ``x`` of shape ``(3, n)`` (dolfinx's convention;
rows ``x, y, z``, 2D cases read only the first two) or a UFL vector, ``t`` the physical
time and ``m`` the math namespace (:data:`~dolfinx_st.discretisation.convection_diffusion.NUMPY`
or :data:`~dolfinx_st.discretisation.convection_diffusion.UFL`: ``m.cos``, ``m.sin``,
``m.exp``, ``m.sqrt``, ``m.pi``, ``m.zero``), so that one definition gives numpy values and
exact UFL expressions (and their derivatives). A function of ``(x, t)`` alone is numpy only:
enough for the geometry and projection studies. A case calls either kind as ``g(x, t)``
(numpy) or ``g(x, t, m)`` (:class:`CaseFunction`). The initial value is ``u0(x, m)``.

Built-in cases (see :func:`available_cases`):

- ``"kite"``: the paper's example (section *Numerical examples*),
  :math:`\rho(t, y) = (1 - y^2) t`, :math:`r = \sqrt{(x - \rho)^2 + y^2}`,
  :math:`\phi = r - 1` on :math:`[-1.6, 2.1] \times [-1.6, 1.6]`, :math:`T = 0.5`,
  :math:`h_0 = 0.9`, :math:`\Delta t_0 = T / 4`, :math:`u = \cos(\pi r) \sin(\pi t)`,
  :math:`w = (1 - y^2, 0)`, :math:`\alpha = 1`.
- ``"sphere3d"``: its 3D analogue, :math:`\rho = \tfrac12 (1 - y^2 - z^2) t`,
  :math:`r = \sqrt{(x - \rho)^2 + y^2 + z^2}`, :math:`\phi = r - 0.7` on
  :math:`[-1, 1.4] \times [-1, 1]^2`, :math:`T = 0.5`, :math:`h_0 = 0.5`,
  :math:`\Delta t_0 = 0.125`, :math:`u = \cos(\pi r / 0.7) \sin(\pi t)`,
  :math:`w = (\tfrac12 (1 - y^2 - z^2), 0, 0)`, :math:`\alpha = 1`.
- ``"circle_updown"``: ngsxfem's space-time DG demo, a disc of radius 0.5 moving up and
  down, :math:`\rho = \sin(2\pi t)/\pi`, :math:`r = \sqrt{x^2 + (y - \rho)^2}`,
  :math:`\phi = r - 0.5` on :math:`[-0.6, 0.6] \times [-1, 1]`, :math:`T = 0.5`,
  :math:`h_0 = \Delta t_0 = 0.5` (level :math:`i`: the level-0 mesh refined :math:`i`
  times), :math:`u = \cos(\pi r / 0.5) \sin(\pi t)`, :math:`w = (0, 2\cos(2\pi t))`,
  :math:`\alpha = 1`, distance limiter :math:`\alpha_0 = 0.5`.

A case file is a Python file with the same data in capitals and the functions by their
symbols (``phi``, ``grad_phi``, ``u``, ``w``, ``f``, ``u0``); see :func:`load_case`.
"""

from __future__ import annotations

import importlib.util
import inspect
import math
import os
import sys
import uuid
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from dolfinx_st.app import case_functions
from dolfinx_st.app.meshes import check_box
from dolfinx_st.discretisation.convection_diffusion import NUMPY

__all__ = ["Case", "CaseFunction", "available_cases", "load_case"]


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )


def _takes_namespace(function: Callable[..., Any]) -> bool:
    """Whether ``function`` takes a third positional argument (the namespace ``m``)."""
    try:
        parameters = inspect.signature(function).parameters.values()
    except (TypeError, ValueError):  # some builtins have no signature
        return False
    kinds = [p.kind for p in parameters]
    positional = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    return inspect.Parameter.VAR_POSITIONAL in kinds or sum(k in positional for k in kinds) >= 3


class CaseFunction:
    r"""A case function :math:`g(x, t)`, callable as ``g(x, t)`` (numpy) and ``g(x, t, m)``.

    Wraps the user's function: one of ``(x, t, m)`` gets ``m`` (:data:`NUMPY` when it is
    not given); one of ``(x, t)`` is numpy only (``m`` other than numpy is a TypeError).

    Attributes:
        function: The user's function.
        name: Its name in messages (e.g. ``"phi"``).
        takes_namespace: Whether ``function`` takes ``m``.
    """

    __slots__ = ("function", "name", "takes_namespace")

    def __init__(self, function: Callable[..., Any], name: str):
        """Wrap ``function`` (see the class docstring)."""
        self.function = function
        self.name = name
        self.takes_namespace = _takes_namespace(function)

    def __call__(self, x: Any, t: Any, m: Any = None) -> Any:
        """:math:`g(x, t)`: shape ``(n,)`` (``(gdim, n)`` for a gradient) for ``x`` ``(3, n)``."""
        if self.takes_namespace:
            return self.function(x, t, NUMPY if m is None else m)
        if m is not None and m is not NUMPY:
            raise TypeError(
                f"{self.name}(x, t) is given for numpy only; the convection-diffusion solver "
                f"needs {self.name}(x, t, m), written in the math namespace m (m.sqrt, m.cos, "
                "m.pi, ...)"
            )
        return self.function(x, t)

    def __eq__(self, other: object) -> bool:
        """Equal when they wrap the same function."""
        return isinstance(other, CaseFunction) and other.function is self.function

    def __hash__(self) -> int:
        """The hash of the wrapped function."""
        return hash(self.function)


@dataclass(frozen=True, kw_only=True)
class Case:
    r"""A moving-domain test case :math:`\Omega(t) = \{\phi(\cdot, t) < 0\}`.

    Attributes:
        name: Case name (a built-in name, or the stem of the case file).
        gdim: Space dimension :math:`d`, 2 or 3.
        box: ``(lower, upper)`` corners of the background box :math:`\tilde\Omega`,
            each a tuple of ``gdim`` floats.
        t_end: Final time :math:`T > 0`; the time interval is :math:`[0, T]`.
        levelset: :math:`\phi(x, t)`: shape ``(n,)`` for ``x`` of shape ``(3, n)``.
        levelset_gradient: Exact spatial gradient :math:`\nabla_x \phi(x, t)`, shape
            ``(gdim, n)`` (numpy); ``None`` if not known (finite differences are used).
        solution: Smooth :math:`u(x, t)`, shape ``(n,)``: the target of the L2
            projection, the exact solution of the convection–diffusion problem; or None.
        h0: Mesh size :math:`h_0` of level 0.
        dt0: Time step :math:`\Delta t_0` of level 0.
        distance_limiter: The case's own :math:`\alpha_0` of the distance limiter
            :math:`|d_{h,i} G_{h,i}| \le \alpha_0 h_T` (``def_dhi``), used by the studies
            and the CLI unless the user passes one; None: no limiter.
        blending_width: The case's own width :math:`w_b` of the smooth blending
            (eq. ``eq:def_b_example``) for ``dolfinx-st solve`` when ``--wb`` is not given;
            None: the paper's 0.1. :math:`w_b` must be :math:`O(1)` (not :math:`\propto h`),
            at least the mesh size of the levels one studies (so that :math:`b = 0` on the cut
            cells, assumption ``ass:blending``) and with the band :math:`|\phi| < 2w_b`
            inside the region where :math:`\phi` is smooth (kite: 0.3, the best of the
            widths measured at level 2, with :math:`2w_b = 0.6` clear of the kink of
            :math:`\phi = r - 1` at :math:`r = 0`; README, "Kite: smooth blending").
        velocity: Convection–diffusion only: :math:`w(x, t, m)`, ``gdim`` components with
            :math:`w \cdot n = V_n` on :math:`\partial\Omega(t)`; None: not a
            convection–diffusion case.
        alpha: Diffusion :math:`\alpha > 0` (with ``velocity``).
        source: :math:`f(x, t, m)`; None: derived from ``solution`` with UFL.
        initial: :math:`u_0(x, m)`; None: ``solution`` at :math:`t = 0`.
        refine: True: the convection–diffusion mesh of level :math:`i` is the level-0 mesh
            refined :math:`i` times (uniformly), as ngsxfem's demo does; False: a new mesh
            of size :math:`h_0 2^{-i}` (the geometry and projection studies always are).
    """

    name: str
    gdim: int
    box: tuple[tuple[float, ...], tuple[float, ...]]
    t_end: float
    levelset: Callable[..., Any]
    levelset_gradient: Callable[..., Any] | None = None
    solution: Callable[..., Any] | None = None
    h0: float
    dt0: float
    distance_limiter: float | None = None
    blending_width: float | None = None
    velocity: Callable[..., Any] | None = None
    alpha: float | None = None
    source: Callable[..., Any] | None = None
    initial: Callable[..., Any] | None = None
    refine: bool = False

    def __post_init__(self) -> None:
        """Validate the fields, normalise ``box`` to tuples of floats, wrap the functions."""
        if not isinstance(self.name, str) or not self.name:
            raise TypeError(f"Case name must be a non-empty str; got {self.name!r}.")
        if isinstance(self.gdim, (bool, np.bool_)) or self.gdim not in (2, 3):
            raise ValueError(f"Case {self.name!r}: gdim must be 2 or 3; got {self.gdim!r}.")
        object.__setattr__(self, "gdim", int(self.gdim))
        object.__setattr__(self, "box", _case_box(self.box, self.gdim, self.name))
        for field, value in (("t_end", self.t_end), ("h0", self.h0), ("dt0", self.dt0)):
            object.__setattr__(self, field, _positive(value, f"Case {self.name!r}: {field}"))
        object.__setattr__(
            self, "distance_limiter", check_limiter(self.distance_limiter, self.name)
        )
        object.__setattr__(
            self, "blending_width", check_blending_width(self.blending_width, self.name)
        )
        if not callable(self.levelset):
            raise TypeError(f"Case {self.name!r}: levelset must be callable phi(x, t).")
        for field, symbol in (
            ("levelset", "phi"),
            ("levelset_gradient", "grad_phi"),
            ("solution", "u"),
            ("velocity", "w"),
            ("source", "f"),
        ):
            value = getattr(self, field)
            if value is not None and not callable(value):
                raise TypeError(f"Case {self.name!r}: {field} must be callable or None.")
            if value is not None and not isinstance(value, CaseFunction):
                object.__setattr__(self, field, CaseFunction(value, symbol))
        if self.initial is not None and not callable(self.initial):
            raise TypeError(f"Case {self.name!r}: initial must be callable u0(x, m) or None.")
        if self.alpha is not None:
            if not (_is_real(self.alpha) and self.alpha > 0):
                raise ValueError(f"case {self.name!r}: alpha must be > 0, got {self.alpha}")
            object.__setattr__(self, "alpha", float(self.alpha))

    def check_convection_diffusion(self) -> Case:
        r"""This case, if it defines the convection–diffusion problem; else ValueError.

        It needs :math:`w` (``velocity``), :math:`\alpha` (``alpha``), and :math:`u`
        (``solution``) or :math:`f` (``source``) with :math:`u_0` (``initial``). Called by
        :func:`~dolfinx_st.app.solve.convection_diffusion_study`.
        """
        if self.velocity is None:
            raise ValueError(
                f"case {self.name!r} is not a convection-diffusion case: it defines no "
                "velocity w(x, t, m) (and diffusion ALPHA)"
            )
        if self.alpha is None:
            raise ValueError(f"case {self.name!r}: alpha must be > 0, got {self.alpha}")
        if self.solution is None and self.source is None:
            raise ValueError(f"case {self.name!r} needs a solution u or a source f")
        if self.solution is None and self.initial is None:
            raise ValueError(f"case {self.name!r} has no solution: give the initial value u0")
        return self

    def phi(self, x: npt.NDArray[np.float64], t: float) -> npt.NDArray[np.float64]:
        r""":math:`\phi(x, t)` in numpy, ``x`` of shape ``(3, n)``, broadcast to ``(n,)``."""
        return np.asarray(self.levelset(x, t, NUMPY), dtype=np.float64) + 0.0 * x[0]

    def mesh_size(self, level: int) -> float:
        r"""Mesh size :math:`h_i = h_0 \, 2^{-i}` of refinement level ``i = level``."""
        return self.h0 * 2.0 ** -_check_level(level)

    def time_step(self, level: int) -> float:
        r"""Time step :math:`\Delta t_i = \Delta t_0 \, 2^{-i}` of level ``i = level``."""
        return self.dt0 * 2.0 ** -_check_level(level)

    def num_slabs(self, level: int, *, exact: bool = True) -> int:
        r"""Number of time slabs :math:`N_i` of :math:`[0, T]` at level ``i = level``.

        Args:
            level: The level :math:`i \ge 0`.
            exact: True: :math:`N_i = T / \Delta t_i`, which must be an integer (the
                geometry and projection studies); False: the fewest slabs of length
                :math:`\le \Delta t_i` (the convection–diffusion study: any
                :math:`\Delta t_0`, slabs of length :math:`T / N_i`).

        Raises:
            ValueError: ``exact`` and :math:`T / \Delta t_i` is not an integer (to 1e-9
                relative).
        """
        ratio = self.t_end / self.time_step(level)
        if not exact:
            return max(1, math.ceil(ratio - 1e-12))
        n = round(ratio)
        if n < 1 or abs(ratio - n) > 1e-9 * ratio:
            raise ValueError(
                f"Case {self.name!r}: t_end / time_step({level}) = {self.t_end} / "
                f"{self.time_step(level)} = {ratio} is not an integer; choose dt0 = t_end / m "
                "for an integer m."
            )
        return int(n)


def _positive(value: Any, what: str) -> float:
    """``float(value)`` of a finite number > 0, else ValueError naming ``what``."""
    if not _is_real(value) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{what} must be a finite positive number; got {value!r}.")
    return float(value)


def _optional_positive(value: Any, name: str, what: str) -> float | None:
    """None, or ``value`` as a float if it is a finite number > 0; else ValueError."""
    if value is None:
        return None
    if not _is_real(value) or not (math.isfinite(value) and value > 0):
        raise ValueError(
            f"Case {name!r}: {what} must be a finite number > 0 or None; got {value!r}."
        )
    return float(value)


def check_limiter(value: Any, name: str) -> float | None:
    r"""Validate a case's distance limiter :math:`\alpha_0`: None or a finite number > 0."""
    return _optional_positive(value, name, "the distance limiter alpha_0 (LIMITER)")


def check_blending_width(value: Any, name: str) -> float | None:
    r"""Validate a case's smooth-blending width :math:`w_b`: None or a finite number > 0."""
    return _optional_positive(value, name, "the smooth blending width w_b (BLENDING_WIDTH)")


def _check_level(level: int) -> int:
    if isinstance(level, (bool, np.bool_)) or not isinstance(level, (int, np.integer)):
        raise TypeError(f"level must be an int; got {type(level).__name__}.")
    if level < 0:
        raise ValueError(f"level must be >= 0 (0 is the coarsest); got {level}.")
    return int(level)


def _case_box(box: Any, gdim: int, name: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``box`` as ``(lower, upper)`` tuples of ``gdim`` floats (:func:`check_box`)."""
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
    try:
        lower, upper = check_box(arr[0], arr[1])
    except ValueError as err:
        raise ValueError(f"Case {name!r}: {err}") from err
    return tuple(float(v) for v in lower), tuple(float(v) for v in upper)


_BUILTIN_CASES: dict[str, Case] = {
    case.name: case
    for case in (
        Case(
            name="kite",
            gdim=2,
            box=((-1.6, -1.6), (2.1, 1.6)),
            t_end=0.5,
            levelset=case_functions.kite_phi,
            levelset_gradient=case_functions.kite_grad,
            solution=case_functions.kite_u,
            h0=0.9,
            dt0=0.125,
            blending_width=0.3,  # w_b >= h from level 2 on, |phi| < 2 w_b away from r = 0
            velocity=case_functions.kite_w,
            alpha=1.0,
        ),
        Case(
            name="sphere3d",
            gdim=3,
            box=((-1.0, -1.0, -1.0), (1.4, 1.0, 1.0)),
            t_end=0.5,
            levelset=case_functions.sphere_phi,
            levelset_gradient=case_functions.sphere_grad,
            solution=case_functions.sphere_u,
            h0=0.5,
            dt0=0.125,
            velocity=case_functions.sphere_w,
            alpha=1.0,
        ),
        Case(
            name="circle_updown",
            gdim=2,
            box=((-0.6, -1.0), (0.6, 1.0)),
            t_end=0.5,
            levelset=case_functions.updown_phi,
            solution=case_functions.updown_u,
            h0=0.5,
            dt0=0.5,
            distance_limiter=0.5,  # ngsxfem's demo threshold: level 0 needs it
            velocity=case_functions.updown_w,
            alpha=1.0,
            refine=True,
        ),
    )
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
        ``["circle_updown", "kite", "sphere3d"]``.
    """
    return sorted(_BUILTIN_CASES)


def load_case(name_or_path: str | os.PathLike[str]) -> Case:
    r"""Return a built-in case by name, or load a case from a Python file.

    A case file defines

    - ``GDIM``: 2 or 3;
    - ``BOX``: ``(lower, upper)``, two ``GDIM``-tuples, ``upper > lower``;
    - ``T_END``: the final time, ``> 0``;
    - ``phi(x, t)`` or ``phi(x, t, m)``: the level set, ``x`` of shape ``(3, n)``, returns
      ``(n,)``;

    and optionally ``H0``, ``DT0``, ``LIMITER`` (the distance limiter :math:`\alpha_0` the
    studies use by default; default None), ``grad_phi(x, t)`` (returns ``(GDIM, n)``),
    ``u(x, t)`` or ``u(x, t, m)``, and for the convection–diffusion study ``w(x, t, m)``
    (``GDIM`` components) with ``ALPHA``, ``f(x, t, m)`` and ``u0(x, m)``. ``H0`` defaults
    to 0.25 times the shortest box edge and ``DT0`` to ``T_END / 4``, but 0.5 and 0.125 in
    a file that defines ``w`` (the defaults of the former DG case files). The file is
    executed as a module (it may import numpy etc.).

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
        box = _case_box(module.BOX, int(gdim), path.stem)
    except ValueError as err:
        raise ValueError(f"Case file {str(path)!r}: {err}") from err
    velocity = getattr(module, "w", None)
    if velocity is not None and not hasattr(module, "ALPHA"):
        raise ValueError(f"Case file {str(path)!r} defines w but not the diffusion ALPHA.")
    if velocity is None:
        h0 = 0.25 * min(u - lo for lo, u in zip(*box, strict=True))
        dt0 = float(t_end) / 4.0
    else:  # the defaults of the former convection-diffusion case files
        h0, dt0 = 0.5, 0.125
    try:
        return Case(
            name=path.stem,
            gdim=int(gdim),
            box=box,
            t_end=float(t_end),
            levelset=module.phi,
            levelset_gradient=getattr(module, "grad_phi", None),
            solution=getattr(module, "u", None),
            h0=getattr(module, "H0", h0),
            dt0=getattr(module, "DT0", dt0),
            distance_limiter=getattr(module, "LIMITER", None),
            blending_width=getattr(module, "BLENDING_WIDTH", None),
            velocity=velocity,
            alpha=getattr(module, "ALPHA", None),
            source=getattr(module, "f", None),
            initial=getattr(module, "u0", None),
        )
    except (TypeError, ValueError) as err:
        raise ValueError(f"Case file {str(path)!r}: {err}") from err


# --- names of the former convection-diffusion case type (issue 21) --------------------


def _convection_diffusion_case(**fields: Any) -> Case:
    """A :class:`Case` with the defaults of the former ``ConvectionDiffusionCase``."""
    fields.setdefault("h0", 0.5)
    fields.setdefault("dt0", 0.125)
    return Case(**fields).check_convection_diffusion()


MOVED_NAMES: dict[str, tuple[str, Any]] = {
    "ConvectionDiffusionCase": ("Case", _convection_diffusion_case),
    "available_dg_cases": ("available_cases", available_cases),
    "load_dg_case": ("load_case", load_case),
}
"""Old name -> (its new name here, the object the old name gives): the old names stay
importable from here, :mod:`dolfinx_st` and
:mod:`dolfinx_st.discretisation.convection_diffusion` with a DeprecationWarning."""


def moved_name(module: str, name: str, stacklevel: int = 3) -> Any:
    """The object of an old name of :data:`MOVED_NAMES`, after a DeprecationWarning."""
    new, value = MOVED_NAMES[name]
    warnings.warn(
        f"{module}.{name} is deprecated: use dolfinx_st.app.cases.{new}",
        DeprecationWarning,
        stacklevel=stacklevel,
    )
    return value


def __getattr__(name: str) -> Any:
    """The old names of :data:`MOVED_NAMES`, with a DeprecationWarning."""
    if name in MOVED_NAMES:
        return moved_name(__name__, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
