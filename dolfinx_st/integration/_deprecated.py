"""The slab methods of the space before the form layer was split (issue 21).

Each method of :class:`~dolfinx_st.integration.space.SpaceTimeFunctionSpace` that moved
still works, with a ``DeprecationWarning`` that names its new home.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

from dolfinx_st.integration.forms import Part, as_measure
from dolfinx_st.integration.time_factorisation import time_block_weights


def _moved(old: str, new: str) -> None:
    warnings.warn(
        f"SpaceTimeFunctionSpace.{old} is deprecated: use {new}", DeprecationWarning, stacklevel=3
    )


class DeprecatedSlabMethods:
    """The old ``(kind, part)`` methods, served by the new homes."""

    quadrature: Any
    factorisation: Any
    coefficients: Any

    def _part(self, kind: Any, part: int) -> Any:
        return self.quadrature[as_measure(kind), Part(part)]

    def time_table(self, kind: Any, part: int) -> dict[str, Any]:
        """Deprecated: ``st.quadrature[measure, part].table`` (a TimeTable)."""
        _moved("time_table", "st.quadrature[measure, part].table")
        return dataclasses.asdict(self._part(kind, part).table)

    def time_points_of(self, kind: Any, part: int) -> range:
        """Deprecated: ``range(st.quadrature[measure, part].table.t.size)``."""
        _moved("time_points_of", "st.quadrature[measure, part].table.t")
        return range(self._part(kind, part).table.t.size)

    def sample(self, kind: Any, part: int, callables: list | None = None) -> list:
        """Deprecated: ``st.quadrature.sample(st.quadrature[measure, part], coefficients)``."""
        _moved("sample", "st.quadrature.sample(part_quadrature, coefficients)")
        coefficients = self.coefficients if callables is None else callables
        return self.quadrature.sample(self._part(kind, part), coefficients)

    def prepare(self, kind: Any, part: int, j: int, callables=None, samples=None, scale=None):
        """Deprecated: ``st.quadrature.prepare(part_quadrature, j, coefficients)``."""
        _moved("prepare", "st.quadrature.prepare(part_quadrature, j, coefficients)")
        coefficients = self.coefficients if callables is None else callables
        self.quadrature.prepare(self._part(kind, part), j, coefficients, samples, scale)

    def parts(self, kind: Any) -> tuple[Part, ...]:
        """Deprecated: ``SpaceTimeMeasure.parts``."""
        _moved("parts", "SpaceTimeMeasure.parts")
        return as_measure(kind).parts

    def time_factors(self, ufl_form: Any, rank: int) -> tuple[list[int], list[int]]:
        """Deprecated: ``st.factorisation.factors``."""
        _moved("time_factors", "st.factorisation.factors")
        return self.factorisation.factors(ufl_form, rank)

    def factor_space(self, size: int) -> Any:
        """Deprecated: ``st.factorisation.factor_space``."""
        _moved("factor_space", "st.factorisation.factor_space")
        return self.factorisation.factor_space(size)

    def factorise(self, ufl_form: Any, rank: int, trial: list[int], test: list[int]) -> tuple:
        """Deprecated: ``st.factorisation.split`` (a FactorisedForm or None)."""
        _moved("factorise", "st.factorisation.split")
        split = self.factorisation.split(ufl_form, rank, trial, test)
        return (ufl_form, None, []) if split is None else (split.form, split.pairs, split.columns)

    def time_block_weights(self, kind: Any, part: int, pair, j: int, rank: int) -> Any:
        """Deprecated: ``time_factorisation.time_block_weights`` (``j = None`` for steady)."""
        _moved("time_block_weights", "dolfinx_st.integration.time_factorisation.time_block_weights")
        table = self._part(kind, part).table
        return time_block_weights(table, pair, rank, None if j < 0 else j)

    def integral(self, kind: Any, part: int, integrand: Any, *, quadrature_degree=None) -> Any:
        """Deprecated: ``dolfinx_st.integration.compiled.part_integral(st, ...)``."""
        from dolfinx_st.integration.compiled import part_integral

        _moved("integral", "dolfinx_st.integration.compiled.part_integral(st, ...)")
        return part_integral(
            self,  # type: ignore[arg-type]
            kind,
            Part(part),
            integrand,
            quadrature_degree=quadrature_degree,
        )
