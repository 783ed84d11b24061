r"""Compiling and binding space-time forms: ffcx once, dolfinx Forms per slab.

Like dolfinx's ``compile_form`` → ``create_form``, a :class:`SpaceTimeForm
<dolfinx_st.integration.forms.SpaceTimeForm>` is compiled once into one ufcx form per
measure part (:class:`CompiledSpaceTimeForm`, time-factorised where it splits), and bound
on each slab to that slab's cells (:class:`FormFactory`). :meth:`CompiledSpaceTimeForm.evaluations`
yields each assembly of a slab as an :class:`Evaluation`, whose time weights
(:meth:`Evaluation.block_weights`, :attr:`Evaluation.time_weight`) say how the assembled
spatial value enters the space-time one; :func:`assemble_scalar` sums a functional.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from mpi4py import MPI

import dolfinx
import dolfinx.jit
import ffcx
import ffcx.codegeneration.jit
import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem

from dolfinx_st.integration.forms import Part, SpaceTimeForm, SpaceTimeMeasure, as_measure
from dolfinx_st.integration.slab_quadrature import PartQuadrature, QuadratureCoefficient
from dolfinx_st.integration.space import SpaceTimeFunctionSpace
from dolfinx_st.integration.time_factorisation import FactorisedForm, time_block_weights

__all__ = [
    "CompiledPart",
    "CompiledSpaceTimeForm",
    "Evaluation",
    "FormFactory",
    "assemble_scalar",
    "check_quadrature_degree",
    "compile_forms",
    "part_integral",
]


def check_quadrature_degree(name: str, degree: int | None) -> None:
    """ValueError unless ``degree`` is None or an integer >= 1 (a rule's spatial degree)."""
    if degree is not None and (int(degree) != degree or degree < 1):
        raise ValueError(f"{name} must be an integer >= 1, got {degree}")


def _compile_forms_locally(forms, form_compiler_options, jit_options):
    """JIT several forms by ffcx as one module (the local part of :func:`compile_forms`)."""
    return ffcx.codegeneration.jit.compile_forms(
        forms,
        options=ffcx.get_options(form_compiler_options),
        **dolfinx.jit.get_options(jit_options),
    )


_compile_forms_collectively = dolfinx.jit.mpi_jit_decorator(_compile_forms_locally)


def compile_forms(
    comm: MPI.Comm,
    forms: list[ufl.Form],
    *,
    form_compiler_options: dict | None = None,
    jit_options: dict | None = None,
) -> list[fem.forms.CompiledForm]:
    """Compile several UFL forms in one ffcx module (one JIT cache lookup for all).

    The same as ``[fem.compile_form(comm, f) for f in forms]``, but one module: under MPI,
    dolfinx's JIT compiles (or loads) on rank 0 before the other ranks load, so every
    call costs a cache lookup per rank in turn, which adds up over the many forms of a
    solver.
    """
    if form_compiler_options is None:
        form_compiler_options = {"scalar_type": dolfinx.default_scalar_type}
    if not forms:
        return []
    ufcx_forms, module, code = _compile_forms_collectively(
        comm, forms, form_compiler_options, jit_options
    )
    dtype = ffcx.get_options(form_compiler_options)["scalar_type"]
    return [
        fem.forms.CompiledForm(f, ufcx, module, code, dtype)  # type: ignore[arg-type]
        for f, ufcx in zip(forms, ufcx_forms, strict=True)
    ]


class FormFactory:
    """Dolfinx Forms of one compiled form on changing integration entities.

    ``fem.create_form`` finds the coefficients and constants by traversing the whole UFL
    expression at every call; here they are found once, because they are the form's own
    dolfinx Functions and
    Constants. Only the cells (and interior facets) change from slab to slab.

    Args:
        compiled: From :func:`compile_forms` (coefficients: dolfinx Functions).
    """

    def __init__(self, compiled: fem.forms.CompiledForm):
        """Collect the C++ objects of the coefficients, constants and spaces once."""
        ufl_form = compiled.ufl_form
        ufcx = compiled.ufcx_form
        original = ufl.algorithms.extract_coefficients(ufl_form)
        self.compiled = compiled
        self._coefficients = {
            f"w{c}": original[ufcx.original_coefficient_positions[c]]._cpp_object
            for c in range(ufcx.num_coefficients)
        }
        self._constants = {
            f"c{i}": c._cpp_object
            for i, c in enumerate(ufl.algorithms.analysis.extract_constants(ufl_form))
        }
        self._spaces = [a.ufl_function_space()._cpp_object for a in ufl_form.arguments()]
        module = compiled.module
        self._address = module.ffi.cast("uintptr_t", module.ffi.addressof(ufcx))
        self._creator = fem.forms.form_cpp_creator(compiled.dtype)

    def __call__(
        self,
        mesh: Any,
        cells: dict[int, npt.NDArray[np.int32]],
        facets: dict[int, npt.NDArray[np.int32]] | None = None,
    ) -> fem.Form:
        """The Form on the given integration entities.

        Args:
            mesh: The mesh of the form.
            cells: Subdomain id -> local cells.
            facets: Subdomain id -> ``compute_integration_domains`` data of interior facets.
        """
        subdomains: dict[Any, list] = {fem.IntegralType.cell: sorted(cells.items())}
        if facets:
            subdomains[fem.IntegralType.interior_facet] = sorted(facets.items())
        cpp = self._creator(
            self._address,
            self._spaces,
            self._coefficients,
            self._constants,
            subdomains,
            [],
            mesh._cpp_object,
        )
        return fem.Form(cpp, self.compiled.ufcx_form, self.compiled.code)


def part_integral(
    st: SpaceTimeFunctionSpace,
    measure: SpaceTimeMeasure | str,
    part: Part,
    integrand: Any,
    *,
    quadrature_degree: int | None = None,
) -> ufl.Form:
    r"""The UFL form of one measure part: integrand, Jacobian, weights and measure.

    ``quadrature_degree`` replaces the degree of the plain rule on the inside parts; the
    cut part keeps its fitted rule, exact to degree ``st.quadrature_degree`` in
    :math:`\hat x` (its points are those of basix's rule of twice that degree). A measure
    with its own rule (``st.dQ(degree=...)``) sets both.
    """
    measure = as_measure(measure)
    part = Part(part)
    own = st.own_degree(measure)
    if own is not None and quadrature_degree is not None:
        raise ValueError(
            "the measure has its own degree (st.dQ(degree=...)): do not also pass "
            "quadrature_degree to the form"
        )
    st.register(measure)
    rules = st.rule_set(own)
    factor = st.jacobian * st.constants.time_weight
    if measure.base == "interface":
        factor = factor * st.nanson
    if part == Part.CUT:
        factor = factor * rules.weight
    e = ufl.as_ufl(integrand) * factor
    if part != Part.CUT or own is not None:
        e = ufl.replace(e, {c.placeholder: c.function(own, part) for c in st.coefficients})
    if part == Part.FIXED:
        # Theta_h = id on these cells: ffcx gets the integrand without D (cheaper kernel)
        zero = ufl.as_vector([0.0] * st.gdim)
        e = ufl.replace(e, {d: zero for d in st.deformations})
    if part != Part.CUT and quadrature_degree is not None:
        metadata = {"quadrature_degree": int(quadrature_degree), "quadrature_rule": "default"}
        return e * ufl.Measure("dx", domain=st.mesh, metadata=metadata)(int(part))
    return e * rules.dx[part](int(part))


@dataclass
class CompiledPart:
    """One measure part of a :class:`CompiledSpaceTimeForm`.

    Attributes:
        measure, part: Which part.
        compiled: The ffcx-compiled form.
        coefficients: The quadrature coefficients it uses.
        factorised: The time factorisation (pairs and block columns), or None for a form
            assembled blocked.
        steady: The same at every time point but for the time weights and factors
            (undeformed cells, no coefficient or Constant that changes with t): assembled
            once per slab.
        factory: Binds it to a slab's cells.
    """

    measure: SpaceTimeMeasure
    part: Part
    compiled: Any
    coefficients: list[QuadratureCoefficient]
    factorised: FactorisedForm | None = None
    steady: bool = False
    factory: FormFactory = field(init=False)

    def __post_init__(self) -> None:
        """One :class:`FormFactory` per part."""
        self.factory = FormFactory(self.compiled)

    @property
    def pairs(self) -> list[tuple[int, int]] | None:
        """The factorisation's pairs ``(trial factor, test factor)``, None if blocked."""
        return None if self.factorised is None else self.factorised.pairs

    @property
    def columns(self) -> list[int]:
        """Per pair its entry in the row-major block of the spatial form's arguments."""
        return [] if self.factorised is None else self.factorised.columns


@dataclass(frozen=True)
class Evaluation:
    r"""One assembly of a part on a slab: the Form with the data of its time point(s) set.

    Attributes:
        part: The compiled part.
        form: Its dolfinx Form on the slab's cells.
        quadrature: The part's quadrature on the slab.
        time_point: The index :math:`j` of the time point whose data is set, or None for a
            steady part, assembled once with time weight 1 for all its time points.
    """

    part: CompiledPart
    form: fem.Form
    quadrature: PartQuadrature
    time_point: int | None

    @property
    def time_weight(self) -> float:
        r"""The factor of the assembled value: 1, or :math:`\sum_j \omega_j\Delta t` (steady)."""
        if self.time_point is None:
            return float(self.quadrature.table.scale.sum())
        return 1.0

    def block_weights(self, pair: tuple[int, int], rank: int) -> npt.NDArray[np.float64]:
        """The time block of ``pair`` (see :func:`~.time_factorisation.time_block_weights`)."""
        return time_block_weights(self.quadrature.table, pair, rank, self.time_point)


class CompiledSpaceTimeForm:
    """A :class:`SpaceTimeForm` compiled by ffcx once; per slab :meth:`forms` are its Forms."""

    def __init__(
        self,
        st: SpaceTimeFunctionSpace,
        form: SpaceTimeForm,
        *,
        jit_options=None,
        form_compiler_options=None,
        quadrature_degree: int | None = None,
    ):
        r"""JIT-compile one ufcx form per measure part.

        ``quadrature_degree`` sets the spatial degree of the plain rule on the inside parts
        (e.g. a higher one for an error functional); the cut part keeps the fitted rule, exact
        to degree ``st.quadrature_degree`` in :math:`\hat x` and ``st.cut_time_points - 1``
        in :math:`\tau` (not ``2 * st.quadrature_degree``: that is the degree of the basix
        rule whose points carry the fitted weights). To raise the cut part's degree too,
        give the measure its own rule: ``st.dQ(degree=..., time_degree=...)``. Callables
        sampled by ``st.coefficient`` live on the space's own rule, so a form with one of
        them cannot take another degree here (they can on a measure with its own rule).
        """
        check_quadrature_degree("quadrature_degree", quadrature_degree)
        self.space = st
        self.rank = form.rank
        self.parts: list[CompiledPart] = []
        integrals = [
            (
                measure,
                part,
                part_integral(st, measure, part, e, quadrature_degree=quadrature_degree),
            )
            for measure, e in form.integrands.items()
            for part in measure.parts
        ]
        # one block layout of the time factors for all parts: the union of those used
        used: tuple[set[int], set[int]] = (set(), set())
        if self.rank > 0:
            for *_, ufl_form in integrals:
                factors = st.factorisation.factors(ufl_form, self.rank)
                for union, f in zip(used, factors, strict=True):
                    union.update(f)
        trial, test = (sorted(union) for union in used)
        self.factor_size = max(len(test), len(trial))
        """Components of the arguments of the factorised parts' spatial forms."""
        time_dependent = st.constants.time_dependent()
        pending = []
        for measure, part, ufl_form in integrals:
            factorised = None
            if self.rank > 0:
                factorised = st.factorisation.split(ufl_form, self.rank, trial, test)
                if factorised is not None:
                    ufl_form = factorised.form
            present = set(ufl_form.coefficients())
            coefficients = [
                c for c in st.coefficients if any(f in present for f in c.all_functions())
            ]
            if (
                coefficients
                and part != Part.CUT
                and quadrature_degree
                not in (
                    None,
                    st.quadrature_degree,
                )
            ):
                raise ValueError(
                    "a form with a callable coefficient (st.coefficient, "
                    "st.quadrature_coefficient) is sampled on the space's rule: build a "
                    f"SpaceTimeFunctionSpace with quadrature_degree={quadrature_degree} "
                    "instead of passing it to the form"
                )
            steady = (
                part == Part.FIXED
                and (self.rank == 0 or factorised is not None)
                and not coefficients
                and not (set(ufl_form.constants()) & time_dependent)
            )
            pending.append((measure, part, ufl_form, coefficients, factorised, steady))
        compiled = compile_forms(
            st.mesh.comm,
            [p[2] for p in pending],
            form_compiler_options=form_compiler_options,
            jit_options=jit_options,
        )
        for (measure, part, _, coefficients, factorised, steady), c in zip(
            pending, compiled, strict=True
        ):
            self.parts.append(CompiledPart(measure, part, c, coefficients, factorised, steady))

    def forms(self) -> list[tuple[CompiledPart, fem.Form]]:
        """Dolfinx Forms on the current slab's cells (one per part)."""
        st = self.space
        return [
            (p, p.factory(st.mesh, {int(p.part): st.cells_of(p.measure, p.part)}))
            for p in self.parts
        ]

    def evaluations(self) -> Iterator[Evaluation]:
        """Every assembly of the current slab, the data of its time point(s) set.

        A steady part is yielded once (``time_point`` None) with time weight 1 in the form
        (:attr:`Evaluation.time_weight` and :meth:`Evaluation.block_weights` sum the time
        weights).
        """
        quadrature = self.space.quadrature
        for p, form in self.forms():
            pq = quadrature[p.measure, p.part]
            if p.steady:
                quadrature.prepare(pq, 0, p.coefficients, scale=1.0)
                yield Evaluation(p, form, pq, None)
                continue
            samples = quadrature.sample(pq, p.coefficients)
            for j in range(pq.table.t.size):
                quadrature.prepare(pq, j, p.coefficients, samples)
                yield Evaluation(p, form, pq, j)


def assemble_scalar(
    st: SpaceTimeFunctionSpace, form: SpaceTimeForm | CompiledSpaceTimeForm
) -> float:
    r"""Value of a functional (rank-0 :class:`SpaceTimeForm`) on the current slab, all ranks.

    :math:`\sum_{\text{parts}} \sum_j \omega_j\Delta t`
    :math:`\int W_j\,g(\cdot, t_j)\,|\det\nabla\Theta_h|`
    (module doc of :mod:`~dolfinx_st.integration.space`).
    """
    compiled = form if isinstance(form, CompiledSpaceTimeForm) else CompiledSpaceTimeForm(st, form)
    if compiled.rank != 0:
        raise ValueError(f"assemble_scalar needs a functional, got a form of rank {compiled.rank}")
    total = 0.0
    for evaluation in compiled.evaluations():
        total += fem.assemble_scalar(evaluation.form) * evaluation.time_weight  # type: ignore[assignment]
    return float(st.mesh.comm.allreduce(total, op=MPI.SUM))
