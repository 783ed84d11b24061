r"""Nonlinear space-time problems :math:`F(u_h; v) = 0` on a slab, solved by PETSc SNES.

Per slab :math:`I_n` find :math:`u_h \in V_h^n` with

.. math::
    F(u_h; v) + J_n(u_h, v) = 0 \qquad \forall v \in V_h^n,

:math:`F` a :class:`~dolfinx_st.integration.forms.SpaceTimeForm` linear in the test function
and (possibly nonlinear) in the :class:`~dolfinx_st.integration.forms.SpaceTimeFunction`
:math:`u_h`, :math:`J_n` the ghost penalty :class:`PatchGhostPenalty` (a matrix
:math:`P`, so that the residual is :math:`R(x) = F(x) + P x` on the active dofs :math:`x`).
Newton's method (PETSc SNES, ``newtonls`` with a back-tracking line search by default)
solves :math:`R(x) = 0` with the Jacobian :math:`F'(x) + P`, where :math:`F'` is the
Gateaux derivative :func:`derivative` (time-factorised like any bilinear form).

What changes from one Newton iteration to the next is assembled, the rest once per slab:
the terms of :math:`F` are sorted into those without :math:`u_h`, those affine in
:math:`u_h` and the others,

.. math::
    R(x) = \underbrace{(A + P)}_{\text{once per slab}} x + \underbrace{b}_{\text{once}}
    + F_{nl}(x), \qquad R'(x) = A + P + F_{nl}'(x),

with :math:`A` the derivative of the affine terms and :math:`b` their value at
:math:`u_h = 0` plus the terms without :math:`u_h`. Per iteration only :math:`F_{nl}` and
:math:`F_{nl}'` are assembled, into a matrix of the slab's pattern whose values are written
into the same PETSc matrix, so that MUMPS keeps its symbolic analysis.
"""

from __future__ import annotations

import itertools
import time
from typing import Any, Literal

from petsc4py import PETSc

import dolfinx
import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem
from ufl.algorithms.apply_algebra_lowering import apply_algebra_lowering
from ufl.algorithms.apply_derivatives import apply_derivatives
from ufl.classes import Division, Product, Sum
from ufl.corealg.map_dag import map_expr_dag
from ufl.corealg.multifunction import MultiFunction

from dolfinx_st.discretisation.assembly import PatchGhostPenalty, SpaceTimeLinearProblem
from dolfinx_st.integration.forms import SpaceTimeForm
from dolfinx_st.integration.space import SpaceTimeFunction, SpaceTimeFunctionSpace

__all__ = ["DEFAULT_PETSC_OPTIONS", "SpaceTimeNonlinearProblem", "derivative"]

_counter = itertools.count()

DEFAULT_PETSC_OPTIONS: dict[str, Any] = {
    "snes_type": "newtonls",
    "snes_linesearch_type": "bt",
    "snes_rtol": 1e-10,
    "snes_atol": 1e-14,
    "snes_max_it": 25,
    "ksp_type": "preonly",
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
}
"""Defaults of :class:`SpaceTimeNonlinearProblem`'s ``petsc_options``: Newton with line
search to a relative residual of 1e-10, each step by MUMPS LU."""


class _Substitute(MultiFunction):
    """Replace sub-expressions (not only terminals) of a UFL expression."""

    def __init__(self, mapping: dict[Any, Any]):
        super().__init__()
        self.mapping = mapping

    def expr(self, o: Any, *operands: Any) -> Any:
        hit = self.mapping.get(o)
        return hit if hit is not None else self.reuse_if_untouched(o, *operands)

    def terminal(self, o: Any) -> Any:
        return self.mapping.get(o, o)


def _value_nodes(u: SpaceTimeFunction) -> tuple[Any, Any]:
    r"""The UFL nodes :math:`\sum_m \psi_m \hat u_m`, :math:`\sum_m \partial_t\psi_m \hat u_m`.

    Returns:
        ``(value, time derivative)`` as ``u.value`` and ``st.dt`` write them.
    """
    st = u.space
    return (
        ufl.dot(st.time_basis_values, u.coefficients),
        ufl.dot(st.time_basis_derivatives, u.coefficients),
    )


class _Linearisation:
    r"""One integrand written in two scalar placeholders :math:`U = \hat u(\tau)`, :math:`U_t`.

    ``u.value`` and ``st.dt(u.value)`` (and their ``st.grad``) enter every form through the
    nodes :math:`\psi\cdot\hat u` and :math:`\psi'\cdot\hat u`; with these replaced by two
    scalar coefficients the Gateaux derivative is one in two scalar directions, which are
    then replaced by the trial function's value and time derivative, so that the
    derivative is time-factorised like a bilinear form written by hand.
    """

    def __init__(self, e: Any, u: SpaceTimeFunction):
        st = u.space
        self.u = u
        self.placeholders = [ufl.Coefficient(st.scalar_space) for _ in range(2)]
        self.directions = [ufl.Coefficient(st.scalar_space) for _ in range(2)]
        value, rate = _value_nodes(u)
        self.nodes = (value, rate)
        substituted = map_expr_dag(
            _Substitute({value: self.placeholders[0], rate: self.placeholders[1]}), ufl.as_ufl(e)
        )
        coefficients = ufl.algorithms.extract_coefficients(substituted)
        # u enters otherwise (e.g. through u.coefficients itself): the blocked derivative
        self.blocked = u.coefficients in coefficients
        self.expression = apply_algebra_lowering(substituted if not self.blocked else e)
        self.depends = self.blocked or any(p in coefficients for p in self.placeholders)

    def derivative(self, direction: SpaceTimeFunction | None) -> Any:
        """The Gateaux derivative along the trial function (None) or a function."""
        st = self.u.space
        if self.blocked:
            if direction is None:
                argument: Any = ufl.TrialFunction(st.V)
            else:
                argument = direction.coefficients
            return apply_derivatives(
                ufl.derivative(
                    apply_algebra_lowering(self.expression), self.u.coefficients, argument
                )
            )
        d = sum(
            ufl.derivative(self.expression, p, w)
            for p, w in zip(self.placeholders, self.directions, strict=True)
        )
        d = apply_derivatives(d)
        if direction is None:
            trial = ufl.TrialFunction(st.V)
            targets = (
                ufl.dot(st.trial_basis.value, trial),
                ufl.dot(st.trial_basis.derivative, trial),
            )
        else:
            targets = _value_nodes(direction)
        return ufl.replace(
            d,
            {
                **dict(zip(self.placeholders, self.nodes, strict=True)),
                **dict(zip(self.directions, targets, strict=True)),
            },
        )

    def affine(self, d: Any) -> bool:
        """Whether the integrand is affine in u: its derivative ``d`` is free of u."""
        if self.blocked:
            return self.u.coefficients not in ufl.algorithms.extract_coefficients(d)
        return not any(
            c in ufl.algorithms.extract_coefficients(d)
            for c in (self.u.coefficients, *self.placeholders)
        )

    def at_zero(self) -> Any:
        """The integrand at u = 0 (for an affine integrand: its part without u)."""
        if self.blocked:
            zero = ufl.as_vector([0.0] * self.u.space.num_time_dofs)
            return apply_derivatives(ufl.replace(self.expression, {self.u.coefficients: zero}))
        zero = ufl.as_ufl(0.0)
        return apply_derivatives(
            ufl.replace(self.expression, dict.fromkeys(self.placeholders, zero))
        )


def _terms(e: Any, limit: int = 64) -> list[Any]:
    """The terms of an integrand: its sums split and products of sums multiplied out."""
    if isinstance(e, Sum):
        return [t for o in e.ufl_operands for t in _terms(o, limit)]
    if isinstance(e, Product):
        left, right = (_terms(o, limit) for o in e.ufl_operands)
        if len(left) * len(right) <= limit and len(left) * len(right) > 1:
            return [a * b for a in left for b in right]
    if isinstance(e, Division):
        numerator, denominator = e.ufl_operands
        parts = _terms(numerator, limit)
        if len(parts) > 1:
            return [t / denominator for t in parts]
    return [e]


def _is_zero(e: Any) -> bool:
    return isinstance(e, ufl.constantvalue.Zero)


def _blocked_trial(e: Any, st: SpaceTimeFunctionSpace) -> Any:
    r"""The trial function's time factors written blocked, :math:`\psi\cdot\hat w`.

    A form's time factorisation needs the trial function to enter only through
    ``st.trial_function()``; where one term has the blocked trial function (a derivative
    along ``u.coefficients``), every term of that form is written blocked (the same values
    at every time point).
    """
    return ufl.replace(
        e,
        {
            st.trial_basis.value: st.time_basis_values,
            st.trial_basis.derivative: st.time_basis_derivatives,
        },
    )


def derivative(
    form: SpaceTimeForm, u: SpaceTimeFunction, direction: SpaceTimeFunction | None = None
) -> SpaceTimeForm:
    r"""The Gateaux derivative :math:`F'(u)[\delta u]` of a space-time form in ``u``.

    Like ``ufl.derivative`` for :class:`~dolfinx_st.integration.forms.SpaceTimeForm`:
    the derivative of each integrand along :math:`\delta u` = ``st.trial_function()``
    (``direction`` None; the result is bilinear and time-factorised like a form written
    with ``st.trial_function()``, :math:`\partial_t\delta u` included) or along a
    :class:`~dolfinx_st.integration.forms.SpaceTimeFunction` ``direction`` (the result has
    the rank of ``form``). ``u`` must enter through ``u.value`` (with ``st.grad`` and
    ``st.dt`` of it); a form that uses ``u.coefficients`` otherwise is differentiated
    along the blocked trial function (correct, but assembled without the time
    factorisation).

    Args:
        form: :math:`F(u; v)`, a space-time form in ``u``.
        u: The function :math:`u` of the linearisation point.
        direction: :math:`\delta u`; None: the trial function.

    Returns:
        The derivative as a space-time form on the same measures.
    """
    if not isinstance(form, SpaceTimeForm):
        raise TypeError(f"derivative needs a SpaceTimeForm, got {type(form).__name__}")
    if not isinstance(u, SpaceTimeFunction):
        raise TypeError(
            f"derivative is taken in a SpaceTimeFunction (st.function()), got {type(u).__name__}"
        )
    integrands = {}
    blocked = False
    for kind, e in form.integrands.items():
        lin = _Linearisation(e, u)
        blocked = blocked or lin.blocked
        d = lin.derivative(direction)
        if not _is_zero(d):
            integrands[kind] = d
    if blocked and direction is None:
        integrands = {kind: _blocked_trial(e, u.space) for kind, e in integrands.items()}
    return SpaceTimeForm(integrands)


def _split(form: SpaceTimeForm, u: SpaceTimeFunction) -> dict[str, dict[str, Any]]:
    r"""Sort the terms of :math:`F` by how they depend on u.

    Returns ``constant`` (free of u, with the affine terms at u = 0), ``linear`` (the
    derivative of the affine terms), ``nonlinear`` (the other terms) and ``jacobian``
    (their derivative), each ``{measure: integrand}``.
    """
    out: dict[str, dict[str, Any]] = {
        key: {} for key in ("constant", "linear", "nonlinear", "jacobian")
    }

    def add(key: str, kind: str, e: Any) -> None:
        if _is_zero(e):
            return
        group = out[key]
        group[kind] = group[kind] + e if kind in group else e

    blocked = {"linear": False, "jacobian": False}
    for kind, integrand in form.integrands.items():
        for term in _terms(integrand):
            lin = _Linearisation(term, u)
            if not lin.depends:
                add("constant", kind, term)
                continue
            d = lin.derivative(None)
            group = "linear" if lin.affine(d) else "jacobian"
            blocked[group] = blocked[group] or lin.blocked
            add(group, kind, d)
            if group == "linear":
                add("constant", kind, lin.at_zero())
            else:
                add("nonlinear", kind, term)
    for group, is_blocked in blocked.items():
        if is_blocked:
            out[group] = {k: _blocked_trial(e, u.space) for k, e in out[group].items()}
    return out


def _depends_on(e: Any, u: SpaceTimeFunction) -> bool:
    return u.coefficients in ufl.algorithms.extract_coefficients(e)


class _SlabPenalty:
    """A :class:`PatchGhostPenalty` whose blocks are computed once per slab (shared)."""

    def __init__(self, penalty: PatchGhostPenalty):
        self.penalty = penalty
        self._cache: tuple[Any, Any] | None = None

    def facets(self) -> npt.NDArray[np.int32]:
        return self.penalty.facets()

    def facet_pairs(self) -> npt.NDArray[np.int32]:
        return self.penalty.facet_pairs()

    def factored_blocks(self) -> Any:
        geometry = self.penalty.space.mapping.geometry
        if self._cache is None or self._cache[0] is not geometry:
            self._cache = (geometry, self.penalty.factored_blocks())
        return self._cache[1]


def _zero_bilinear(st: SpaceTimeFunctionSpace) -> SpaceTimeForm:
    """``0 * u * v * dQ`` that UFL does not simplify away (the pattern of a form-less matrix)."""
    return fem.Constant(st.mesh, 0.0) * st.trial_function() * st.test_function() * st.dQ


def _reason_name(reason: int) -> str:
    for name in dir(PETSc.SNES.ConvergedReason):
        if not name.startswith("_") and getattr(PETSc.SNES.ConvergedReason, name) == reason:
            return name
    return str(reason)


class SpaceTimeNonlinearProblem:
    r"""Solve :math:`F(u_h; v) + J_n(u_h, v) = 0` on the active dofs of a slab by Newton (SNES).

    In the manner of dolfinx's ``fem.petsc.NonlinearProblem``.

    Args:
        F: :math:`F(u; v)`, a :class:`~dolfinx_st.integration.forms.SpaceTimeForm` linear in
            ``st.test_function()`` and written in ``u.value`` (``st.grad``, ``st.dt`` of it).
        u: The unknown :math:`u_h` (a :class:`~dolfinx_st.integration.forms.SpaceTimeFunction`
            of ``space``); its values when :meth:`solve` is called are the initial guess,
            and it holds the solution afterwards.
        space: The :class:`~dolfinx_st.integration.forms.SpaceTimeFunctionSpace`.
        J: The Jacobian :math:`F'(u)[\delta u, v]` (bilinear in ``st.trial_function()`` and
            ``st.test_function()``, through which alone the arguments may enter, as for
            :class:`~dolfinx_st.discretisation.assembly.SpaceTimeLinearProblem`); default
            :func:`derivative` ``(F, u)``. Its terms free of ``u`` are assembled once per
            slab, the others at every iteration.
        penalty: Optional :class:`PatchGhostPenalty` :math:`P`: :math:`P x` is added to the
            residual and :math:`P` to the Jacobian.
        petsc_options: SNES, KSP and PC options (defaults :data:`DEFAULT_PETSC_OPTIONS`:
            ``newtonls`` with the ``bt`` line search, ``snes_rtol`` 1e-10, MUMPS LU), under
            the options prefix.
        petsc_options_prefix: Options prefix (default a unique ``dolfinx_st_snes_N_``).
        jit_options: ffcx JIT options.
        matrix_type: PETSc type of the Jacobian (see
            :class:`~dolfinx_st.discretisation.assembly.SpaceTimeLinearProblem`; ``"auto"``
            gives BAIJ for MUMPS LU).

    Per slab: ``mapping.update(...)``, ``space.update()``, set the initial guess in ``u``,
    then :meth:`solve`. :attr:`x` (the active dofs of ``u``, a PETSc Vec), :attr:`A` (the
    Jacobian) and :attr:`b` (the residual) have the slab's layout; :attr:`active_dofs` maps
    them to ``u.coefficients``. A Newton that fails (SNES converged reason < 0) raises
    ``RuntimeError`` on every rank, naming the slab and the last residual norm.

    Attributes:
        seconds: Per-slab setup stages (``sparsity``, ``assembly``, ``ghost_penalty``,
            ``petsc_matrix``, ``nonlinear_pattern``) of the last slab, seconds on this rank.
        newton_seconds: Per Newton iteration of the last solve, its stages
            (``residual``, ``jacobian``, ``total``; ``solve`` = the rest: KSP setup, i.e.
            the MUMPS factorisation, the solve and the line search's own work).
    """

    def __init__(
        self,
        F: SpaceTimeForm,
        u: SpaceTimeFunction,
        space: SpaceTimeFunctionSpace,
        *,
        J: SpaceTimeForm | None = None,
        penalty: PatchGhostPenalty | None = None,
        petsc_options: dict[str, Any] | None = None,
        petsc_options_prefix: str | None = None,
        jit_options: dict[str, Any] | None = None,
        matrix_type: Literal["auto", "aij", "baij", "sbaij"] = "auto",
    ):
        """Split F into its once-per-slab and per-iteration parts and compile them (ffcx)."""
        if not isinstance(F, SpaceTimeForm):
            raise TypeError(f"F must be a SpaceTimeForm, got {type(F).__name__}")
        if not isinstance(u, SpaceTimeFunction) or u.space is not space:
            raise TypeError("u must be a SpaceTimeFunction of space (space.function())")
        if F.rank != 1:
            raise ValueError(
                f"F(u; v) must be linear in st.test_function() (rank 1), got rank {F.rank}"
            )
        if J is not None and J.rank != 2:
            raise ValueError(f"J must be bilinear (rank 2), got rank {J.rank}")
        self.space = space
        self.u = u
        self.penalty = penalty
        shared = _SlabPenalty(penalty) if penalty is not None else None
        parts = _split(F, u)
        options = dict(DEFAULT_PETSC_OPTIONS)
        options.update(petsc_options or {})
        self.petsc_options = options
        self.petsc_options_prefix = petsc_options_prefix or f"dolfinx_st_snes_{next(_counter)}_"
        linear_options = {k: v for k, v in options.items() if not k.startswith("snes_")}

        def system(a: dict[str, Any], L: dict[str, Any], keep: bool) -> SpaceTimeLinearProblem:
            bilinear = SpaceTimeForm(a) if a else _zero_bilinear(space)
            problem = SpaceTimeLinearProblem(
                bilinear,
                SpaceTimeForm(L),
                space,
                penalty=shared,  # type: ignore[arg-type]
                u=u,
                petsc_options=linear_options,
                jit_options=jit_options,
                matrix_type=matrix_type,
            )
            problem._keep_data = keep
            problem._reuse = True
            return problem

        # residual R(x) = (A + P) x + b + F_nl(x)
        self._affine = system(parts["linear"], parts["constant"], J is None)
        self.matrix_type = self._affine.matrix_type
        self._base: SpaceTimeLinearProblem | None = None
        jacobian_terms = parts["jacobian"]
        if J is not None:  # the user's Jacobian: its terms free of u once per slab
            constant = {}
            jacobian_terms = {}
            for kind, e in J.integrands.items():
                for term in _terms(e):
                    group = jacobian_terms if _depends_on(term, u) else constant
                    group[kind] = group[kind] + term if kind in group else term
            self._base = system(constant, {}, True)
        self._nonlinear: SpaceTimeLinearProblem | None = None
        self._has_jacobian_terms = bool(jacobian_terms)
        self._has_residual_terms = bool(parts["nonlinear"])
        if self._has_jacobian_terms or self._has_residual_terms:
            self._nonlinear = system(jacobian_terms, parts["nonlinear"], False)
        self.num_iteration_forms = {
            "residual": len(parts["nonlinear"]),
            "jacobian": len(jacobian_terms),
        }
        """Measures whose terms are assembled at every Newton iteration."""
        opts = PETSc.Options()
        for key, value in options.items():
            opts[f"{self.petsc_options_prefix}{key}"] = value
        self.solver: PETSc.SNES | None = None
        self.A: PETSc.Mat | None = None
        self.b: PETSc.Vec | None = None
        self._x: PETSc.Vec | None = None
        self._state: Any = None
        self._work: dolfinx.la.MatrixCSR | None = None
        self._work_vector: Any = None
        self._base_data: npt.NDArray[np.float64] | None = None
        self.seconds: dict[str, float] = {}
        self.newton_seconds: list[dict[str, float]] = []
        self._records: list[dict[str, float]] = []
        self._marks: list[float] = []
        self._slab: Any = None

    # -- the slab's objects ---------------------------------------------------------------
    def _destroy_slab_objects(self) -> None:
        for obj in (self.solver, self.A, self.b, self._x):
            if obj is not None:
                obj.destroy()
        self.solver = self.A = self.b = self._x = None
        self._state = None

    def _setup_slab(self) -> None:
        """Once per slab: sparsity, active set, (A + P), b, the Jacobian and the SNES."""
        st = self.space
        state = st.quadrature
        if self._state is state:
            return
        self._destroy_slab_objects()
        comm = st.mesh.comm
        A, _ = self._affine.assemble()
        seconds = dict(self._affine.seconds)
        layout = self._affine._layout
        base = self._affine
        if self._base is not None:
            self._base.assemble()
            for key, value in self._base.seconds.items():
                seconds[key] = seconds.get(key, 0.0) + value
            base = self._base
            if not np.array_equal(base.active_dofs, self._affine.active_dofs):
                raise RuntimeError("the Jacobian's and the residual's active dofs differ")
        self._base_data = base._layout["data"]
        tic = time.perf_counter()
        if self._nonlinear is not None:
            self._work = fem.create_matrix(self._nonlinear._pattern_form())
            if int(self._work.indptr[st.V.dofmap.index_map.size_local]) != layout["blocks"]:
                raise RuntimeError("the nonlinear terms' sparsity differs; report this bug")
            self._work_vector = dolfinx.la.vector(st.V.dofmap.index_map, bs=st.num_time_dofs)
        seconds["nonlinear_pattern"] = time.perf_counter() - tic
        assert base.A is not None
        self.A = base.A.duplicate(copy=True)
        self.b = A.createVecLeft()
        self._x = A.createVecRight()
        snes = PETSc.SNES().create(comm)
        snes.setOptionsPrefix(self.petsc_options_prefix)
        snes.setFunction(self._residual, self.b)
        snes.setJacobian(self._jacobian, self.A, self.A)
        snes.setMonitor(self._monitor)
        snes.setConvergenceHistory()
        snes.setFromOptions()
        self.solver = snes
        self.seconds = seconds
        self._state = state
        self._slab = st.mapping.current_slab()
        self._from_function(self._x)

    @property
    def active_dofs(self) -> npt.NDArray[np.int64]:
        """Owned local block dofs of ``u.coefficients`` of the rows of :attr:`A`.

        As :attr:`SpaceTimeLinearProblem.active_dofs`; the slab is set up on first use.
        """
        self._setup_slab()
        return self._affine.active_dofs

    @property
    def x(self) -> PETSc.Vec:
        """The active dofs of ``u`` as a PETSc Vec of the slab's layout (valid before a solve).

        Read from ``u`` when the slab is set up and by every :meth:`solve`;
        :meth:`vector_to_function` writes a Vec of this layout into ``u``.
        """
        self._setup_slab()
        assert self._x is not None
        return self._x

    def _from_function(self, x: PETSc.Vec) -> None:
        nt = self.space.num_time_dofs
        values = self.u.coefficients.x.array.reshape(-1, nt)
        x.array[:] = values[self._affine.active_dofs].ravel()

    def vector_to_function(self, x: PETSc.Vec) -> None:
        """Write ``x`` (active dofs, the layout of :attr:`x`) into ``u``.

        The ghosts are updated; the inactive dofs are zero.
        """
        nt = self.space.num_time_dofs
        values = self.u.coefficients.x.array.reshape(-1, nt)
        values[:] = 0.0
        values[self._affine.active_dofs] = x.array_r.reshape(-1, nt)
        self.u.coefficients.x.scatter_forward()

    def function_to_vector(self, x: PETSc.Vec | None = None) -> PETSc.Vec:
        """The active dofs of ``u`` in ``x`` (default :attr:`x`)."""
        self._setup_slab()
        target = self._x if x is None else x
        assert target is not None
        self._from_function(target)
        return target

    # -- SNES callbacks -------------------------------------------------------------------
    def _record(self, key: str, seconds: float) -> None:
        if self._records:
            self._records[-1][key] = self._records[-1].get(key, 0.0) + seconds

    def _residual(self, snes: Any, x: PETSc.Vec, f: PETSc.Vec) -> None:
        r""":math:`R(x) = (A + P)x + b + F_{nl}(x)` into ``f``."""
        tic = time.perf_counter()
        self.vector_to_function(x)
        assert self._affine.A is not None and self._affine.b is not None
        self._affine.A.mult(x, f)
        f.axpy(1.0, self._affine.b)
        if self._has_residual_terms:
            assert self._nonlinear is not None
            nt = self.space.num_time_dofs
            w = self._work_vector
            w.array[:] = 0.0
            self._nonlinear._assemble_vector(w)
            w.scatter_reverse(dolfinx.la.InsertMode.add)
            f.array[:] += w.array.reshape(-1, nt)[self._affine.active_dofs].ravel()
        self._record("residual", time.perf_counter() - tic)

    def _jacobian(self, snes: Any, x: PETSc.Vec, J: PETSc.Mat, P: PETSc.Mat) -> None:
        r""":math:`R'(x) = A + P + F_{nl}'(x)`: the iteration's terms into the slab's matrix."""
        tic = time.perf_counter()
        if self._has_jacobian_terms:
            assert self._nonlinear is not None and self._work is not None
            self.vector_to_function(x)
            work = self._work
            work.data[:] = 0.0
            self._nonlinear._assemble_matrix(work)
            work.scatter_reverse()
            layout = self._affine._layout
            nt2 = self.space.num_time_dofs**2
            data = work.data[: layout["blocks"] * nt2].reshape(-1, nt2)
            if layout["order"] is not None:
                data = data[layout["order"]]
            if layout["upper"] is not None:
                data = data[layout["upper"]]
            data = data + self._base_data
            indptr, cols = layout["csr"]
            J.setValuesBlockedCSR(indptr, cols, np.ascontiguousarray(data).ravel())
            J.assemble()
        self._record("jacobian", time.perf_counter() - tic)

    def _monitor(self, snes: Any, its: int, norm: float) -> None:
        if its > 0:
            self._marks.append(time.perf_counter())
            self._records.append({})

    def rebuild(self) -> None:
        """Forget the slab's once-per-slab parts: the next use assembles them again.

        The terms of F free of u (and A + P, b) are assembled once per slab, at the first
        use after ``space.update()``; call this after changing, within one slab, a Constant
        or coefficient that they contain (e.g. data of the previous slab).
        """
        self._destroy_slab_objects()

    # -- solve ----------------------------------------------------------------------------
    def residual(self) -> PETSc.Vec:
        """The residual :math:`R(x)` of the current ``u`` on the active dofs (:attr:`b`)."""
        self._setup_slab()
        assert self._x is not None and self.b is not None
        self._from_function(self._x)
        self._residual(None, self._x, self.b)
        return self.b

    def solve(self) -> SpaceTimeFunction:
        """Newton from the current ``u``; ``u`` holds the solution (collective).

        Raises:
            RuntimeError: SNES diverged (on every rank), with the slab, the converged
                reason, the iterations and the last residual norm.
        """
        self._setup_slab()
        assert self.solver is not None and self._x is not None
        snes = self.solver
        self._from_function(self._x)
        self._records = [{}]
        self._marks = [time.perf_counter()]
        snes.setConvergenceHistory(reset=True)
        snes.solve(None, self._x)
        self._marks.append(time.perf_counter())
        self.vector_to_function(self._x)
        n = max(snes.getIterationNumber(), 1)
        newton = []
        for i, record in enumerate(self._records[:n]):
            total = self._marks[i + 1] - self._marks[i]
            stages = {
                "residual": record.get("residual", 0.0),
                "jacobian": record.get("jacobian", 0.0),
            }
            stages["solve"] = total - stages["residual"] - stages["jacobian"]
            stages["total"] = total
            newton.append(stages)
        self.newton_seconds = newton
        reason = snes.getConvergedReason()
        if reason < 0:
            slab = self._slab
            norms = self.residual_norms
            initial = f" (initial {norms[0]:.3e})" if norms.size else ""
            raise RuntimeError(
                f"Newton did not converge on the slab [{slab.t_start:g}, {slab.t_end:g}]: SNES "
                f"reason {_reason_name(reason)} ({reason}) after {snes.getIterationNumber()} "
                f"iterations, last residual norm {snes.getFunctionNorm():.3e}{initial}; check "
                f"the initial guess in u and petsc_options (prefix {self.petsc_options_prefix!r}, "
                "e.g. snes_max_it, snes_linesearch_type)"
            )
        PETSc.garbage_cleanup(self.space.mesh.comm)
        return self.u

    @property
    def iterations(self) -> int:
        """Newton iterations of the last solve."""
        return int(self.solver.getIterationNumber()) if self.solver is not None else 0

    @property
    def tolerances(self) -> tuple[float, float, float, int]:
        """SNES ``(rtol, atol, stol, max_it)`` (from ``petsc_options``; set up on first use)."""
        self._setup_slab()
        assert self.solver is not None
        rtol, atol, stol, max_it = self.solver.getTolerances()
        return float(rtol), float(atol), float(stol), int(max_it)

    @property
    def linear_iterations(self) -> int:
        """KSP iterations of the last solve, summed over its Newton steps."""
        return int(self.solver.getLinearSolveIterations()) if self.solver is not None else 0

    @property
    def converged_reason(self) -> int:
        """SNES converged reason of the last solve (> 0 converged, < 0 diverged)."""
        return int(self.solver.getConvergedReason()) if self.solver is not None else 0

    @property
    def residual_norms(self) -> npt.NDArray[np.float64]:
        r""":math:`\|R(x_i)\|_2` for :math:`i = 0, \dots,` :attr:`iterations` of the last solve."""
        if self.solver is None:
            return np.zeros(0)
        history, _ = self.solver.getConvergenceHistory()
        return np.asarray(history, dtype=np.float64)[: self.iterations + 1]

    @property
    def num_active_dofs(self) -> int:
        """Active space-time dofs of the slab (all ranks)."""
        return self._affine.num_active_dofs

    def _remove_options(self) -> None:
        opts = PETSc.Options()
        for key in self.petsc_options:
            opts.delValue(f"{self.petsc_options_prefix}{key}")

    def destroy(self) -> None:
        """Destroy the PETSc objects of the problem and its systems; remove the options."""
        self._destroy_slab_objects()
        for problem in (self._affine, self._base, self._nonlinear):
            if problem is not None:
                problem.destroy()
        self._remove_options()

    def __del__(self) -> None:  # pragma: no cover - best effort
        """Remove the options and destroy the slab's PETSc objects."""
        try:
            self._remove_options()
            self._destroy_slab_objects()
        except Exception:
            pass
