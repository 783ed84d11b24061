"""Old import paths of names that moved: a module ``__getattr__`` that warns and forwards."""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable
from typing import Any

__all__ = ["moved_names"]


def moved_names(module: str, homes: dict[str, str]) -> Callable[[str], Any]:
    """A module-level ``__getattr__`` serving names that moved out of ``module``.

    Args:
        module: The old module (``__name__``).
        homes: ``{old name: "new.module"}``, or ``"new.module:new_name"`` for a renamed one.

    Returns:
        The ``__getattr__``: a moved name warns (``DeprecationWarning`` naming the new home)
        and returns the object of the new home; any other name raises ``AttributeError``.
    """

    def __getattr__(name: str) -> Any:
        home = homes.get(name)
        if home is None:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        new_module, _, new_name = home.partition(":")
        new_name = new_name or name
        warnings.warn(
            f"{module}.{name} moved to {new_module}.{new_name}; import it from there",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module(new_module), new_name)

    return __getattr__
