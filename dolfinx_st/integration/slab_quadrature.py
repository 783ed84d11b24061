r"""The quadrature of one slab: per measure part its cells, times, fitted weights and samples.

:meth:`SpaceTimeFunctionSpace.update() <dolfinx_st.integration.space.SpaceTimeFunctionSpace.update>`
makes a :class:`SlabQuadrature`: one frozen :class:`PartQuadrature` per measure and
:class:`~dolfinx_st.integration.forms.Part`, holding

- the owned cells of the part;
- its :class:`~dolfinx_st.integration.time_factorisation.TimeTable` (Gauss–Legendre
  points in time on inside cells, the fitted rule's times on cut cells, one time for
  ``start`` / ``end``);
- on cut cells the fitted weight factors (:mod:`~dolfinx_st.integration.fitted_weights`),
  computed on first use;
- the physical quadrature points :math:`\Theta_h(\hat x_q, t_j)` and the samples of the
  callables at them, computed once per slab and shared by every form.

:class:`RuleSet` is the plain rule of one spatial degree on the parts (quadrature spaces,
reference points, UFL measures); :class:`TimePointConstants` are the Constants that
:meth:`SlabQuadrature.prepare` sets for one time point before an assembly.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import basix
import basix.ufl
import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem

from dolfinx_st._parallel import raise_on_every_rank
from dolfinx_st.geometry.slab import TimeSlab, gauss_legendre
from dolfinx_st.integration.fitted_weights import (
    fit_weights_to_rule,
    moment_exponents,
    weight_statistics,
    weights_from_moments,
)
from dolfinx_st.integration.forms import Part, SpaceTimeMeasure
from dolfinx_st.integration.rules import cut_cell_moments, interface_rule, spatial_rule_at
from dolfinx_st.integration.time_factorisation import TimeBasisConstants, TimeTable

if TYPE_CHECKING:
    from dolfinx_st.geometry.space import BackgroundSpace
    from dolfinx_st.integration.space import SpaceTimeFunctionSpace

__all__ = [
    "MeasureRule",
    "PartQuadrature",
    "QuadratureCoefficient",
    "QuadratureSettings",
    "RuleSet",
    "SlabQuadrature",
    "TimePointConstants",
]


@dataclass(frozen=True)
class QuadratureSettings:
    r"""The rules of a space (see :class:`~dolfinx_st.integration.space.SpaceTimeFunctionSpace`).

    Attributes:
        quadrature_degree: Spatial degree of exactness in :math:`\hat x`.
        time_points: Gauss–Legendre points in time on deformed inside cells.
        fixed_time_points: The same on undeformed inside cells.
        cut_time_points: Times of the fitted rule on cut cells (exact for degree
            ``cut_time_points - 1`` in :math:`\tau`).
        moment_time_points: Gauss points per time piece for the cut parts' moments.
        interface_time_points: Times of the fitted rule of ``dGamma``.
        interface_moment_time_points: Gauss points per time piece for its moments.
    """

    quadrature_degree: int
    time_points: int
    fixed_time_points: int
    cut_time_points: int
    moment_time_points: int
    interface_time_points: int
    interface_moment_time_points: int

    @classmethod
    def with_defaults(
        cls, degree: int, time_degree: int, geometry_degree: int, **given: int | None
    ) -> QuadratureSettings:
        r"""The given settings, the others by their defaults for :math:`k_s, k_t, q_t`."""

        def value(name: str, default: int) -> int:
            return int(default if given.get(name) is None else given[name])  # type: ignore[arg-type]

        unknown = set(given) - set(cls.__dataclass_fields__)
        if unknown:
            raise TypeError(f"unknown quadrature settings {sorted(unknown)}")
        qt = geometry_degree
        cut = value("cut_time_points", 2 * time_degree + 1)
        interface = value("interface_time_points", cut + 2)
        settings = cls(
            quadrature_degree=value("quadrature_degree", 2 * degree + 2),
            time_points=value("time_points", time_degree + qt + 2),
            fixed_time_points=value("fixed_time_points", time_degree + 2),
            cut_time_points=cut,
            moment_time_points=value("moment_time_points", cut + qt),
            interface_time_points=interface,
            interface_moment_time_points=value("interface_moment_time_points", interface + qt),
        )
        for name in cls.__dataclass_fields__:
            if getattr(settings, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(settings, name)}")
        return settings

    def rule_of(self, measure: SpaceTimeMeasure, geometry_degree: int) -> MeasureRule:
        """The rule of a measure: its own degrees or these settings."""
        if measure.time_degree is None:
            interface = measure.base == "interface"
            cut = self.interface_time_points if interface else self.cut_time_points
            moment = self.interface_moment_time_points if interface else self.moment_time_points
            inside, fixed = self.time_points, self.fixed_time_points
        else:
            cut, moment = measure.time_degree + 1, measure.time_degree + 1 + geometry_degree
            inside = fixed = measure.time_degree // 2 + 1
        degree = self.quadrature_degree if measure.degree is None else measure.degree
        return MeasureRule(degree, cut, moment, inside, fixed)


@dataclass(frozen=True)
class MeasureRule:
    """Spatial degree and time points of one measure.

    Attributes:
        degree: Spatial degree of exactness.
        cut: Times of the fitted rule on cut cells.
        moment: Gauss points per time piece for the moments.
        inside: Gauss–Legendre times on deformed inside cells.
        fixed: Gauss–Legendre times on undeformed inside cells.
    """

    degree: int
    cut: int
    moment: int
    inside: int
    fixed: int


@dataclass(frozen=True)
class RuleSet:
    r"""The plain rule of spatial degree :math:`q` on the parts of a measure.

    Inside cells: basix's rule of degree :math:`q`; cut cells: the points of basix's rule of
    degree :math:`2q`, which carry the fitted weight factors (:attr:`weight`).

    Attributes:
        degree: :math:`q`.
        spaces: Quadrature spaces of the inside and the cut parts.
        points: Reference points per part, ``(n_q, tdim)``.
        weights: Reference weights per part, ``(n_q,)``.
        dx: UFL measures per part.
        weight: The fitted weight factors on the cut part's points (a quadrature Function).
    """

    degree: int
    spaces: dict[Part, fem.FunctionSpace]
    points: dict[Part, npt.NDArray[np.float64]]
    weights: dict[Part, npt.NDArray[np.float64]]
    dx: dict[Part, ufl.Measure]
    weight: fem.Function

    @classmethod
    def make(cls, mesh: Any, degree: int, weight_name: str) -> RuleSet:
        """The rule set of ``degree`` on ``mesh``."""
        cell = mesh.basix_cell()
        spaces: dict[Part, fem.FunctionSpace] = {}
        points: dict[Part, npt.NDArray[np.float64]] = {}
        weights: dict[Part, npt.NDArray[np.float64]] = {}
        dx: dict[Part, ufl.Measure] = {}
        for part, deg in ((Part.INSIDE, degree), (Part.CUT, 2 * degree)):
            element = basix.ufl.quadrature_element(
                cell, value_shape=(), scheme="default", degree=deg
            )
            spaces[part] = fem.functionspace(mesh, element)
            x, w = basix.make_quadrature(getattr(basix.CellType, mesh.topology.cell_type.name), deg)
            points[part], weights[part] = np.asarray(x), np.asarray(w)
            dx[part] = ufl.Measure(
                "dx", domain=mesh, metadata={"quadrature_degree": deg, "quadrature_rule": "default"}
            )
        points[Part.FIXED], weights[Part.FIXED] = points[Part.INSIDE], weights[Part.INSIDE]
        dx[Part.FIXED] = dx[Part.INSIDE]
        weight = fem.Function(spaces[Part.CUT], name=weight_name)
        return cls(degree, spaces, points, weights, dx, weight)

    def space_of(self, part: Part) -> fem.FunctionSpace:
        """The quadrature space of a part (inside parts share one)."""
        return self.spaces[Part.CUT if part == Part.CUT else Part.INSIDE]


@dataclass(frozen=True)
class TimePointConstants:
    r"""The Constants of the forms that change from one time point to the next.

    Attributes:
        t: The time :math:`t_j`.
        time_weight: :math:`\omega_j\Delta t` (1 for a measure at one time).
        function_basis: :math:`\psi_m(\tau_j)`, :math:`\partial_t\psi_m` of functions.
        trial: The same, carried by the trial function (for the time factorisation).
        test: The same, carried by the test function.
        geometry: :math:`\ell_i(\tau_j)`, :math:`\partial_t\ell_i` of :math:`\Theta_h`.
    """

    t: fem.Constant
    time_weight: fem.Constant
    function_basis: TimeBasisConstants
    trial: TimeBasisConstants
    test: TimeBasisConstants
    geometry: TimeBasisConstants

    def assign(self, table: TimeTable, j: int, scale: float | None = None) -> None:
        """Set all to time point ``j`` of ``table`` (``scale`` overrides the time weight)."""
        for basis in (self.function_basis, self.trial, self.test):
            basis.assign(table.psi[j], table.dpsi[j])
        self.geometry.assign(table.geometry[j], table.geometry_derivative[j])
        self.t.value = float(table.t[j])  # type: ignore[assignment]
        self.time_weight.value = float(  # type: ignore[assignment]
            table.scale[j] if scale is None else scale
        )

    def time_dependent(self) -> set[Any]:
        """The Constants whose values differ between the time points of a slab."""
        return {
            self.t,
            self.function_basis.value,
            self.function_basis.derivative,
            self.geometry.value,
            self.geometry.derivative,
        }


class QuadratureCoefficient:
    """Values at the quadrature points of each part, from ``evaluate(cells, X, y, t)``.

    ``sample_all(cells, X, y, t)`` (optional, replaces ``evaluate``) takes the points of
    all time points of a part at once, ``y`` of shape ``(n_t, n, q, gdim)`` and ``t`` of
    shape ``(n_t,)``. ``cache_key``: the values are a function of the points and times
    alone, so they are kept per slab and part and shared by every form that uses them.
    """

    def __init__(
        self,
        evaluate: Any,
        rules: Callable[[int | None], RuleSet],
        sample_all: Any = None,
        cache_key: Any = None,
    ):
        """One quadrature Function per rule set and part kind (inside, cut)."""
        self.evaluate = evaluate
        self.sample_all = sample_all
        self.cache_key = cache_key
        self._rules = rules
        self._functions: dict[tuple[int | None, Part], fem.Function] = {}
        self.placeholder = self.function(None, Part.CUT)
        """The Function that stands for the coefficient in the user's forms."""

    def function(self, degree: int | None, part: Part) -> fem.Function:
        """The Function of a part on the rule set of ``degree`` (None: the space's own)."""
        key = (degree, Part.CUT if part == Part.CUT else Part.INSIDE)
        if key not in self._functions:
            self._functions[key] = fem.Function(self._rules(degree).space_of(key[1]))
        return self._functions[key]

    def all_functions(self) -> list[fem.Function]:
        """Every Function of the coefficient (all rules)."""
        self.function(None, Part.INSIDE)
        return list(self._functions.values())

    def sample(self, cells, reference_points, physical_points, times) -> npt.NDArray:
        """Values at all time points of a part, shape ``(n_t, n, q)``."""
        if self.sample_all is not None:
            return np.asarray(
                self.sample_all(cells, reference_points, physical_points, times), dtype=np.float64
            )
        return np.stack(
            [
                np.asarray(self.evaluate(cells, reference_points, y, float(t)), dtype=np.float64)
                for y, t in zip(physical_points, times, strict=True)
            ]
        )


@dataclass(frozen=True)
class PartQuadrature:
    r"""The quadrature of one measure part of one slab.

    Attributes:
        measure, part: Which part.
        own_degree: The measure's own spatial degree (None: the space's).
        cells: Owned cells of the part, ``(n,)``.
        table: Its time points and the time bases there.
        rules: The rule set of its spatial degree.
        fit: Computes the fitted weight factors ``(n_t, n, n_q)`` (cut parts), or None.
        mapping_space: :math:`\Theta_h`'s background space (push-forward, dofs).
        deformation: :math:`D_i` at the dofs, ``(q_t + 1, num_dofs, gdim)``.
    """

    measure: SpaceTimeMeasure
    part: Part
    own_degree: int | None
    cells: npt.NDArray[np.int32]
    table: TimeTable
    rules: RuleSet
    fit: Callable[[], npt.NDArray[np.float64]] | None
    mapping_space: BackgroundSpace
    deformation: npt.NDArray[np.float64]
    samples: dict[Any, npt.NDArray[np.float64]] = field(default_factory=dict)

    @property
    def reference_points(self) -> npt.NDArray[np.float64]:
        r"""The rule's reference points :math:`\hat x_q`, ``(n_q, tdim)``."""
        return self.rules.points[self.part]

    @functools.cached_property
    def weights(self) -> npt.NDArray[np.float64] | None:
        """The fitted weight factors ``(n_t, n, n_q)`` (None on the plain-rule parts)."""
        return None if self.fit is None else self.fit()

    @functools.cached_property
    def quadrature_dofs(self) -> npt.NDArray[np.int32]:
        """Dofs of the part's cells in its quadrature space, ``(n * n_q,)``."""
        return self.rules.space_of(self.part).dofmap.list[self.cells].ravel()

    @functools.cached_property
    def _points(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64] | None]:
        ref = self.reference_points
        x = self.mapping_space.push_forward(self.cells, ref)
        tab = np.asarray(self.mapping_space.element.tabulate(0, ref))[0, :, :, 0]  # (q, ndofs)
        d = self.deformation[:, self.mapping_space.cell_dofs[self.cells]]
        return x, (np.matmul(tab, d) if np.any(d) else None)  # (T, n, q, g)

    def physical_points(self) -> npt.NDArray[np.float64]:
        r"""Physical points :math:`\hat x_q + D(\hat x_q, t_j)`, ``(n_t, n, q, gdim)``."""
        x, d_points = self._points
        geometry = self.table.geometry  # (n_t, q_t + 1)
        if d_points is None:
            return np.broadcast_to(x, (geometry.shape[0], *x.shape))
        n_g = d_points.shape[0]
        moved = (geometry @ d_points.reshape(n_g, -1)).reshape(geometry.shape[0], *x.shape)
        return x[None] + moved


class SlabQuadrature:
    r"""The :class:`PartQuadrature` of every measure part of one slab.

    Args:
        space: The space-time space (its settings, rule sets and mapping).
        slab: The slab :math:`I_n` (the mapping's current one).
        measures: The measures to set up (more are added by :meth:`add`).
    """

    def __init__(
        self, space: SpaceTimeFunctionSpace, slab: TimeSlab, measures: list[SpaceTimeMeasure]
    ):
        """Classify the owned cells and set up each measure's parts."""
        self.space = space
        self.slab = slab
        mapping = space.mapping
        gdim = space.gdim
        owned = np.arange(space.space.num_owned_cells, dtype=np.int32)
        self.cut = owned[mapping.cut_cells[owned]]
        self.inside = owned[(mapping.inside_cells & ~mapping.cut_cells)[owned]]
        self.band = owned[(mapping.cut_cells | mapping.inside_cells)[owned]]
        self.deformation = np.stack([d.x.array.reshape(-1, gdim) for d in mapping.deformation])
        dofs = mapping.space.cell_dofs
        self.deformed = np.any(self.deformation[:, dofs] != 0.0, axis=(0, 2, 3))
        self.parts: dict[tuple[SpaceTimeMeasure, Part], PartQuadrature] = {}
        for measure in measures:
            self.add(measure)

    def __getitem__(self, key: tuple[SpaceTimeMeasure, Part]) -> PartQuadrature:
        """The quadrature of ``(measure, part)``."""
        return self.parts[key]

    def _part(self, measure, part, cells, tau, scale, fit=None) -> None:
        space = self.space
        own = space.own_degree(measure)
        self.parts[(measure, part)] = PartQuadrature(
            measure=measure,
            part=part,
            own_degree=own,
            cells=cells,
            table=TimeTable.make(self.slab, space.time_degree, tau, scale),
            rules=space.rule_set(own),
            fit=fit,
            mapping_space=space.mapping.space,
            deformation=self.deformation,
        )

    def add(self, measure: SpaceTimeMeasure) -> None:
        """Set up the parts of a measure on this slab: cells, times and the weight fits."""
        space = self.space
        phi = space.mapping.levelset
        rule = space.rule_of(measure)
        own = space.own_degree(measure)
        rules = space.rule_set(own)
        alphas = moment_exponents(space.space.tdim, rule.degree)
        points, reference_weights = rules.points[Part.CUT], rules.weights[Part.CUT]
        cut, inside, deformed, band = self.cut, self.inside, self.deformed, self.band

        def fitted(point_rule, cells, tau):
            det = np.abs(np.linalg.det(space.space.jacobians[cells]))
            return fit_weights_to_rule(point_rule, det, tau, points, reference_weights, alphas)

        if measure.base in ("Q", "interface"):
            tau_cut, _ = gauss_legendre(rule.cut)
            if measure.base == "Q":

                def fit() -> npt.NDArray[np.float64]:
                    # moments straight from the subdivision (compiled)
                    if cut.size == 0:
                        return np.zeros((tau_cut.size, 0, points.shape[0]))
                    moments = cut_cell_moments(
                        phi, cut, alphas, tau_cut.size, degree=rule.degree, time_points=rule.moment
                    )
                    return weights_from_moments(moments, points, reference_weights, alphas, tau_cut)

            else:

                def fit() -> npt.NDArray[np.float64]:
                    point_rule = interface_rule(
                        phi, cut, degree=rule.degree, time_points=rule.moment
                    )
                    return fitted(point_rule, cut, tau_cut)

            self._part(measure, Part.CUT, cut, tau_cut, np.ones_like(tau_cut), fit)
        if measure.base == "Q":
            dt = self.slab.dt
            for part, cells, n in (
                (Part.INSIDE, inside[deformed[inside]], rule.inside),
                (Part.FIXED, inside[~deformed[inside]], rule.fixed),
            ):
                tau, w = gauss_legendre(n)
                self._part(measure, part, cells, tau, w * dt)
        elif measure.base in ("start", "end"):
            tau_at = 0.0 if measure.base == "start" else 1.0
            values = phi.vertex_values_at([tau_at])[0][band]
            full = np.all(values < 0.0, axis=1)
            partial = np.any(values < 0.0, axis=1) & ~full
            tau, one = np.array([tau_at]), np.ones(1)
            self._part(measure, Part.INSIDE, band[full & deformed[band]], tau, one)
            self._part(measure, Part.FIXED, band[full & ~deformed[band]], tau, one)
            cells = band[partial]
            self._part(
                measure,
                Part.CUT,
                cells,
                tau,
                one,
                lambda: fitted(
                    spatial_rule_at(phi, tau_at, degree=rule.degree, cells=cells)[0], cells, None
                ),
            )

    def active_cells(self) -> npt.NDArray[np.int32]:
        """Owned cells that carry unknowns in this slab (cut or inside at some time)."""
        q = SpaceTimeMeasure("Q")
        return np.unique(np.concatenate([self.parts[(q, p)].cells for p in q.parts]))

    def weight_statistics(self) -> dict[str, float]:
        """Signs and sizes of all fitted weight factors of the slab (collective)."""
        weights = [pq.weights for pq in self.parts.values() if pq.fit is not None]
        return weight_statistics(self.space.mesh.comm, [w for w in weights if w is not None])

    def sample(
        self, pq: PartQuadrature, coefficients: list[QuadratureCoefficient]
    ) -> list[npt.NDArray[np.float64]]:
        r"""Values of quadrature coefficients at all time points of a part (collective).

        Coefficients with a ``cache_key`` are sampled once per slab and part and shared;
        the others are evaluated at every call. A callable that raises or gives NaN/inf on
        one rank raises a ValueError on every rank.

        Returns:
            Per coefficient an array ``(n_t, n, q)`` (owned cells of the part).
        """
        if not coefficients:
            return []
        out: list[npt.NDArray[np.float64] | None] = []
        todo = []
        for c in coefficients:
            out.append(pq.samples.get(c.cache_key) if c.cache_key is not None else None)
            if out[-1] is None:
                todo.append((len(out) - 1, c))
        if not todo:
            return out  # type: ignore[return-value]
        cells, t, ref = pq.cells, pq.table.t, pq.reference_points
        error = ""
        y = pq.physical_points() if cells.size else None
        for index, c in todo:
            values = np.zeros((t.size, 0, ref.shape[0]))
            if cells.size and not error:
                try:
                    values = c.sample(cells, ref, y, t).reshape(t.size, cells.size, ref.shape[0])
                    if not np.all(np.isfinite(values)):
                        raise ValueError("NaN or inf")
                except Exception as exc:  # reported on every rank below
                    error = f"{type(exc).__name__}: {exc}"
            out[index] = values
            if c.cache_key is not None:
                pq.samples[c.cache_key] = values

        # every rank samples the same parts: decide together, so that a bad value on one
        # rank raises on all of them instead of leaving the others waiting
        def failed(rank: int, message: str) -> ValueError:
            for _, c in todo:
                pq.samples.pop(c.cache_key, None)
            return ValueError(
                f"a coefficient callable f(x, t) failed in slab [{self.slab.t_start:g}, "
                f"{self.slab.t_end:g}] on rank {rank}: {message}; check the callable for "
                "NaN/inf and its (3, n) input"
            )

        raise_on_every_rank(self.space.mesh.comm, error or None, failed)
        return out  # type: ignore[return-value]

    def prepare(
        self,
        pq: PartQuadrature,
        j: int,
        coefficients: list[QuadratureCoefficient],
        samples: list[npt.NDArray[np.float64]] | None = None,
        scale: float | None = None,
    ) -> None:
        """Set the Constants, fitted weights and coefficient values of time point ``j``.

        ``coefficients`` with their ``samples`` from :meth:`sample` (sampled here if not
        given); ``scale`` overrides the time weight.
        """
        self.space.constants.assign(pq.table, j, scale)
        if not pq.cells.size:
            return
        dofs = pq.quadrature_dofs
        if pq.weights is not None:
            pq.rules.weight.x.array[dofs] = pq.weights[j].ravel()
        if samples is None:
            samples = self.sample(pq, coefficients)
        for c, values in zip(coefficients, samples, strict=True):
            c.function(pq.own_degree, pq.part).x.array[dofs] = values[j].ravel()
