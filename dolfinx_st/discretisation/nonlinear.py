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
Gateaux derivative :func:`~dolfinx_st.discretisation.linearisation.derivative`
(time-factorised like any bilinear form).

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
from typing import Any

from petsc4py import PETSc

import dolfinx
import numpy as np
import numpy.typing as npt
from dolfinx import fem

from dolfinx_st._deprecation import moved_names
from dolfinx_st.discretisation.assembly import SpaceTimeLinearProblem
from dolfinx_st.discretisation.ghost_penalty import PatchGhostPenalty
from dolfinx_st.discretisation.linearisation import depends_on, expanded_terms, split_by_dependence
from dolfinx_st.discretisation.solvers import (
    MatrixType,
    newton_options,
    release_quietly,
    remove_options,
    set_options,
)
from dolfinx_st.integration.forms import SpaceTimeForm
from dolfinx_st.integration.space import SpaceTimeFunction, SpaceTimeFunctionSpace

__all__ = ["DEFAULT_PETSC_OPTIONS", "SpaceTimeNonlinearProblem"]

__getattr__ = moved_names(
    __name__,
    {
        name: "dolfinx_st.discretisation.linearisation"
        for name in (
            "derivative",
            "_Linearisation",
            "_Substitute",
            "_blocked_trial",
            "_is_zero",
            "_value_nodes",
        )
    },
)

_counter = itertools.count()

DEFAULT_PETSC_OPTIONS: dict[str, Any] = newton_options()
"""Defaults of :class:`SpaceTimeNonlinearProblem`'s ``petsc_options``: Newton with line
search to a relative residual of 1e-10, each step by MUMPS LU
(:func:`~dolfinx_st.discretisation.solvers.newton_options`)."""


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


class _NewtonSystems:
    r"""The slab systems of :math:`R(x) = (A + P)x + b + F_{nl}(x)` and :math:`R'(x)`.

    ``affine``: :math:`A + P` and :math:`b` (the derivative of the affine terms, the
    penalty, the terms free of u); ``base``: the user's Jacobian's terms free of u (None:
    ``affine``'s matrix is the Jacobian's part of the slab); ``nonlinear``: the terms of
    :math:`F_{nl}` and :math:`F_{nl}'` assembled at every iteration (None where there are
    none). All are :class:`~dolfinx_st.discretisation.assembly.SpaceTimeLinearProblem` of
    the same pattern and active dofs.
    """

    def __init__(
        self,
        F: SpaceTimeForm,
        u: SpaceTimeFunction,
        J: SpaceTimeForm | None,
        penalty: PatchGhostPenalty | None,
        petsc_options: dict[str, Any],
        jit_options: dict[str, Any] | None,
        matrix_type: MatrixType,
    ):
        space = u.space
        self.space = space
        shared = _SlabPenalty(penalty) if penalty is not None else None
        parts = split_by_dependence(F, u)

        def system(a: dict[str, Any], L: dict[str, Any], keep: bool) -> SpaceTimeLinearProblem:
            bilinear = SpaceTimeForm(a) if a else _zero_bilinear(space)
            return SpaceTimeLinearProblem(
                bilinear,
                SpaceTimeForm(L),
                space,
                penalty=shared,  # type: ignore[arg-type]
                u=u,
                petsc_options=petsc_options,
                jit_options=jit_options,
                matrix_type=matrix_type,
                keep_blocks=keep,
                reuse_slab_patterns=True,
            )

        # residual R(x) = (A + P) x + b + F_nl(x)
        self.affine = system(parts["linear"], parts["constant"], J is None)
        self.base: SpaceTimeLinearProblem | None = None
        jacobian_terms = parts["jacobian"]
        if J is not None:  # the user's Jacobian: its terms free of u once per slab
            constant = {}
            jacobian_terms = {}
            for kind, e in J.integrands.items():
                for term in expanded_terms(e):
                    group = jacobian_terms if depends_on(term, u) else constant
                    group[kind] = group[kind] + term if kind in group else term
            self.base = system(constant, {}, True)
        self.nonlinear: SpaceTimeLinearProblem | None = None
        self.has_jacobian_terms = bool(jacobian_terms)
        self.has_residual_terms = bool(parts["nonlinear"])
        if self.has_jacobian_terms or self.has_residual_terms:
            self.nonlinear = system(jacobian_terms, parts["nonlinear"], False)
        self.num_iteration_forms = {
            "residual": len(parts["nonlinear"]),
            "jacobian": len(jacobian_terms),
        }
        self._work: dolfinx.la.MatrixCSR | None = None
        self._work_vector: Any = None
        self._base_data: npt.NDArray[np.float64] | None = None

    def assemble(self) -> tuple[PETSc.Mat, PETSc.Mat, dict[str, float]]:
        """Once per slab: ``(A + P, b)``, the Jacobian's slab part and the work matrix.

        Returns:
            ``(A + P, the Jacobian's slab part, seconds per stage)``.
        """
        st = self.space
        A, _ = self.affine.assemble()
        seconds = dict(self.affine.seconds)
        base = self.affine
        if self.base is not None:
            self.base.assemble()
            for key, value in self.base.seconds.items():
                seconds[key] = seconds.get(key, 0.0) + value
            base = self.base
            if not np.array_equal(base.active_dofs, self.affine.active_dofs):
                raise RuntimeError("the Jacobian's and the residual's active dofs differ")
        self._base_data = base.layout.data
        tic = time.perf_counter()
        if self.nonlinear is not None:
            assembler = self.nonlinear.assembler
            self._work = assembler.create_block_matrix()
            blocks = int(self._work.indptr[st.V.dofmap.index_map.size_local])
            if blocks != self.affine.layout.blocks:
                raise RuntimeError("the nonlinear terms' sparsity differs; report this bug")
            self._work_vector = dolfinx.la.vector(st.V.dofmap.index_map, bs=st.num_time_dofs)
        seconds["nonlinear_pattern"] = time.perf_counter() - tic
        assert base.A is not None
        return A, base.A, seconds

    def residual(self, x: PETSc.Vec, f: PETSc.Vec) -> None:
        r""":math:`R(x) = (A + P)x + b + F_{nl}(x)` into ``f`` (``u`` holds ``x``)."""
        assert self.affine.A is not None and self.affine.b is not None
        self.affine.A.mult(x, f)
        f.axpy(1.0, self.affine.b)
        if self.has_residual_terms:
            assert self.nonlinear is not None
            nt = self.space.num_time_dofs
            w = self._work_vector
            w.array[:] = 0.0
            self.nonlinear.assembler.assemble_vector_into(w)
            w.scatter_reverse(dolfinx.la.InsertMode.add)
            f.array[:] += w.array.reshape(-1, nt)[self.affine.active_dofs].ravel()

    def jacobian(self, J: PETSc.Mat) -> None:
        r"""The iteration's terms :math:`F_{nl}'(x)` plus the slab part into ``J``."""
        if not self.has_jacobian_terms:
            return
        assert self.nonlinear is not None and self._work is not None
        work = self._work
        work.data[:] = 0.0
        self.nonlinear.assembler.assemble_matrix_into(work)
        work.scatter_reverse()
        layout = self.affine.layout
        data = layout.blocks_of(work.data, self.space.num_time_dofs) + self._base_data
        J.setValuesBlockedCSR(layout.indptr, layout.indices, np.ascontiguousarray(data).ravel())
        J.assemble()

    def destroy(self) -> None:
        """Destroy the systems' PETSc objects and remove their options."""
        for problem in (self.affine, self.base, self.nonlinear):
            if problem is not None:
                problem.destroy()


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
            :func:`~dolfinx_st.discretisation.linearisation.derivative` ``(F, u)``. Its
            terms free of ``u`` are assembled once per slab, the others at every
            iteration.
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
        jit_options: dict[str, Any] | None = None,
        matrix_type: MatrixType = "auto",
        petsc_options: dict[str, Any] | None = None,
        petsc_options_prefix: str | None = None,
        penalty: PatchGhostPenalty | None = None,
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
        options = dict(DEFAULT_PETSC_OPTIONS)
        options.update(petsc_options or {})
        self.petsc_options = options
        self.petsc_options_prefix = petsc_options_prefix or f"dolfinx_st_snes_{next(_counter)}_"
        linear_options = {k: v for k, v in options.items() if not k.startswith("snes_")}
        self._systems = _NewtonSystems(F, u, J, penalty, linear_options, jit_options, matrix_type)
        self.matrix_type = self._systems.affine.matrix_type
        self.num_iteration_forms = self._systems.num_iteration_forms
        """Measures whose terms are assembled at every Newton iteration."""
        set_options(self.petsc_options_prefix, options)
        self.solver: PETSc.SNES | None = None
        self.A: PETSc.Mat | None = None
        self.b: PETSc.Vec | None = None
        self._x: PETSc.Vec | None = None
        self._state: Any = None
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
        A, jacobian, seconds = self._systems.assemble()
        self.A = jacobian.duplicate(copy=True)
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
        return self._systems.affine.active_dofs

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
        x.array[:] = values[self._systems.affine.active_dofs].ravel()

    def vector_to_function(self, x: PETSc.Vec) -> None:
        """Write ``x`` (active dofs, the layout of :attr:`x`) into ``u``.

        The ghosts are updated; the inactive dofs are zero.
        """
        nt = self.space.num_time_dofs
        values = self.u.coefficients.x.array.reshape(-1, nt)
        values[:] = 0.0
        values[self._systems.affine.active_dofs] = x.array_r.reshape(-1, nt)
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
        self._systems.residual(x, f)
        self._record("residual", time.perf_counter() - tic)

    def _jacobian(self, snes: Any, x: PETSc.Vec, J: PETSc.Mat, P: PETSc.Mat) -> None:
        r""":math:`R'(x) = A + P + F_{nl}'(x)`: the iteration's terms into the slab's matrix."""
        tic = time.perf_counter()
        if self._systems.has_jacobian_terms:
            self.vector_to_function(x)
            self._systems.jacobian(J)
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
        return self._systems.affine.num_active_dofs

    def _remove_options(self) -> None:
        remove_options(self.petsc_options_prefix, self.petsc_options)

    def destroy(self) -> None:
        """Destroy the PETSc objects of the problem and its systems; remove the options."""
        self._destroy_slab_objects()
        self._systems.destroy()
        self._remove_options()

    def __del__(self) -> None:  # pragma: no cover - best effort
        """Remove the options and destroy the slab's PETSc objects."""
        release_quietly(self._remove_options, self._destroy_slab_objects)
