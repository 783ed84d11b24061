r"""Space-time linear systems on the active dofs of a slab, like dolfinx's ``LinearProblem``.

:class:`SpaceTimeLinearProblem` assembles a bilinear and a linear
:class:`~dolfinx_st.integration.forms.SpaceTimeForm` with dolfinx (ffcx kernels, one
assembly per time point into one PETSc matrix of block size :math:`k_t + 1`), adds the
library's deformed-patch ghost penalty
:class:`~dolfinx_st.discretisation.ghost_penalty.PatchGhostPenalty`

.. math::
    J(u, v) = \gamma\,(1 + \Delta t/h_F)\,h_F^{-2p} \int_{I_n} \sum_{F \in \mathcal{F}^n}
    \int_{\omega_F} (\mathcal{E}_1 u - \mathcal{E}_2 u)(\mathcal{E}_1 v - \mathcal{E}_2 v),

restricts the system to the dofs of the active cells (``A``, ``b``) and solves it with a
PETSc KSP configured by ``petsc_options`` under an options prefix. One KSP is reused for
every slab and every PETSc object the problem creates is destroyed by it (in parallel
petsc4py defers the destruction of collective objects until
``PETSc.garbage_cleanup``, which runs at the end of each slab).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from petsc4py import PETSc

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import numpy.typing as npt

from dolfinx_st._deprecation import moved_names
from dolfinx_st.discretisation.active_system import ActiveLayout, restrict_to_active
from dolfinx_st.discretisation.block_assembly import SlabBlockAssembler
from dolfinx_st.discretisation.solvers import (
    MatrixType,
    SlabKSP,
    SolverChoice,
    choose_solver,
    matrix_type_for,
    release_quietly,
)
from dolfinx_st.integration.forms import SpaceTimeForm
from dolfinx_st.integration.space import SpaceTimeFunction, SpaceTimeFunctionSpace

if TYPE_CHECKING:
    from dolfinx_st.discretisation.ghost_penalty import PatchGhostPenalty

__all__ = ["SpaceTimeLinearProblem"]

__getattr__ = moved_names(
    __name__,
    {
        "PatchGhostPenalty": "dolfinx_st.discretisation.ghost_penalty",
        "_block_positions": "dolfinx_st.discretisation.ghost_penalty:block_positions",
        "_petsc_csr": "dolfinx_st.discretisation.active_system",
        "_matrix_type": "dolfinx_st.discretisation.solvers:matrix_type_for",
        "band_facets": "dolfinx_st.discretisation.ghost_penalty",
        "patch_penalty_matrices": "dolfinx_st.discretisation.patch_matrices",
        "gauss_legendre": "dolfinx_st.geometry.slab",
        "_add_patch_blocks": "dolfinx_st.discretisation.ghost_penalty:add_patch_blocks",
        "_dof_block_positions": "dolfinx_st.discretisation.ghost_penalty:dof_block_positions",
        "take_time_blocks": "dolfinx_st._kernels",
        "solver_petsc_options": "dolfinx_st.discretisation.solvers",
        "CompiledSpaceTimeForm": "dolfinx_st.integration.compiled",
        "FormFactory": "dolfinx_st.integration.compiled",
        "compile_forms": "dolfinx_st.integration.compiled",
        "_time_basis": "dolfinx_st.integration.time_factorisation:time_basis",
    },
)

INITIAL_GUESSES = ("previous_end", "zero")
"""Starts of the iterative slab solve (``initial_guess`` of :class:`SpaceTimeLinearProblem`)."""


def check_initial_guess(initial_guess: str) -> None:
    """Raise ValueError unless ``initial_guess`` is one of :data:`INITIAL_GUESSES`."""
    if initial_guess not in INITIAL_GUESSES:
        raise ValueError(f"initial_guess must be one of {INITIAL_GUESSES}, got {initial_guess!r}")


_counter = itertools.count()


@contextmanager
def _timed(seconds: dict[str, float], stage: str) -> Iterator[None]:
    """Add the wall time of the block to ``seconds[stage]``."""
    tic = time.perf_counter()
    yield
    seconds[stage] = time.perf_counter() - tic


class SpaceTimeLinearProblem:
    r"""Assemble and solve :math:`a(u, v) + J(u, v) = L(v)` on the active dofs of a slab.

    Args:
        a: Bilinear :class:`~dolfinx_st.integration.forms.SpaceTimeForm`.
        L: Linear :class:`~dolfinx_st.integration.forms.SpaceTimeForm`.
        space: Their :class:`~dolfinx_st.integration.forms.SpaceTimeFunctionSpace`.
        penalty: Optional
            :class:`~dolfinx_st.discretisation.ghost_penalty.PatchGhostPenalty` added to
            the matrix.
        u: Solution :class:`~dolfinx_st.integration.forms.SpaceTimeFunction` (created if
            None).
        petsc_options: PETSc options of the KSP; they override ``solver`` (default: the
            preset of ``solver``).
        petsc_options_prefix: Options prefix (default: a unique ``dolfinx_st_problem_N_``).
        solver: ``"direct"`` (MUMPS LU, or Cholesky where ``symmetric``), ``"iterative"``
            (GMRES with the time-point block Gauss-Seidel
            :class:`~dolfinx_st.discretisation.time_points.TimePointGaussSeidel`, or CG where
            ``symmetric`` with the nearest-Kronecker preconditioner
            :class:`~dolfinx_st.discretisation.solvers.KroneckerPreconditioner`) or
            ``"auto"`` (default): per slab, by the measured crossover in unknowns and
            dimension (:func:`~dolfinx_st.discretisation.solvers.choose_solver`; direct in
            2D). :attr:`solver_used` and :attr:`iterations` say what each slab got.
        symmetric: ``a`` is symmetric positive definite (Cholesky, CG, SBAIJ blocks).
        time_point_solver: The spatial solves at the time points of the iterative DG
            solve (:func:`~dolfinx_st.discretisation.time_points.time_point_options`):
            ``"auto"`` (default: one GAMG V-cycle in 3D at :math:`k_s \le 2`, MUMPS LU
            otherwise), ``"lu"`` or ``"amg"``.
        initial_guess: The Krylov solve's start (the iterative solver only; a direct solve
            ignores it): ``"zero"`` (default), or ``"previous_end"``: the values that ``u``
            holds at the slab's end, :math:`\hat u(\cdot, 1)` (after a solve: the last
            slab's :math:`u_h(t_{n-1}^-)`), constant in time on every active dof. The
            tolerance is relative to :math:`\|b\|` either way, so the solution is the same
            to it. Measured on the DG slabs (GMRES iterations, mean over the slabs, zero /
            previous_end): sphere3d k = 2 level 1 58.8 / 54.4, kite k = 3 level 2 25.8 / 25.6,
            circle_updown k = 2 level 3 25.1 / 27.0, hence the default.
        keep_blocks: Keep a copy of ``A``'s blocks in :attr:`layout` (``layout.data``),
            for a caller that adds them to a matrix of the same pattern.
        reuse_slab_patterns: Keep the factor matrix and the block positions while the space
            stays on one slab, for a caller that assembles the same pattern repeatedly
            (:meth:`assemble_matrix_into`).
        matrix_type: PETSc type of ``A``: ``"aij"``, ``"baij"`` or ``"sbaij"`` (blocks of the
            :math:`k_t + 1` time dofs of a spatial dof; ``"sbaij"`` keeps the blocks on and
            above the diagonal, for a symmetric ``a``). ``"auto"``: SBAIJ for MUMPS Cholesky,
            BAIJ for MUMPS LU, AIJ otherwise (what every preconditioner takes; converted from
            the blocks in PETSc).

    Per slab: ``mapping.update(...)``, ``space.update()``, then :meth:`solve` (or
    :meth:`assemble` to inspect ``A`` and ``b``). ``A`` and ``b`` are the system on the
    active dofs (dofs of cells that are cut or inside at some time of the slab); the
    other coefficients of ``u`` are zero.
    """

    def __init__(
        self,
        a: SpaceTimeForm,
        L: SpaceTimeForm,
        space: SpaceTimeFunctionSpace,
        *,
        penalty: PatchGhostPenalty | None = None,
        u: SpaceTimeFunction | None = None,
        petsc_options: dict[str, Any] | None = None,
        petsc_options_prefix: str | None = None,
        jit_options: dict[str, Any] | None = None,
        matrix_type: MatrixType = "auto",
        solver: SolverChoice = "auto",
        symmetric: bool = False,
        keep_blocks: bool = False,
        reuse_slab_patterns: bool = False,
        time_point_solver: str = "auto",
        initial_guess: str = "zero",
    ):
        """Compile the forms (ffcx, once) and create the solver."""
        choose_solver(solver, 0, 2)  # validates the name
        check_initial_guess(initial_guess)
        self.initial_guess = initial_guess
        self.space = space
        self.assembler = SlabBlockAssembler(
            space,
            a,
            L,
            penalty=penalty,
            jit_options=jit_options,
            reuse_slab_patterns=reuse_slab_patterns,
        )
        """The :class:`~dolfinx_st.discretisation.block_assembly.SlabBlockAssembler` of the
        forms (dolfinx's block CSR matrix and vector of the slab, all local dofs)."""
        self.penalty = penalty
        self.u = u if u is not None else space.function("u")
        prefix = petsc_options_prefix or f"dolfinx_st_problem_{next(_counter)}_"
        self._ksp = SlabKSP(
            space.mesh.comm,
            prefix,
            petsc_options,
            solver,
            symmetric,
            space.mesh.geometry.dim,
            time_point_solver=time_point_solver,
            space_degree=space.degree,
        )
        self.matrix_type = matrix_type_for(matrix_type, self._ksp.options)
        self.A: PETSc.Mat | None = None
        self.b: PETSc.Vec | None = None
        self.x: PETSc.Vec | None = None
        self._layout: ActiveLayout | None = None
        self._keep_blocks = bool(keep_blocks)
        self.seconds: dict[str, float] = {}

    # -- the solver's settings (SlabKSP) ---------------------------------------------------
    @property
    def solver(self) -> PETSc.KSP:
        """The one PETSc KSP of the slabs."""
        return self._ksp.ksp

    @property
    def petsc_options(self) -> dict[str, Any]:
        """The KSP's options under :attr:`petsc_options_prefix` now."""
        return self._ksp.options

    @property
    def petsc_options_prefix(self) -> str:
        """The options prefix of the KSP."""
        return self._ksp.prefix

    @property
    def solver_choice(self) -> str:
        """``solver`` as given, or ``"petsc_options"`` where those were given."""
        return self._ksp.choice

    @property
    def symmetric(self) -> bool:
        """``a`` is symmetric positive definite."""
        return self._ksp.symmetric

    @property
    def solver_used(self) -> str:
        """The solver of the last slab: ``"direct"``, ``"iterative"`` or ``"petsc_options"``."""
        return self._ksp.used

    @property
    def time_point_solver(self) -> str:
        """The iterative DG solve's spatial solves at the time points, ``"lu"`` or ``"amg"``."""
        return self._ksp.time_point_solver

    @property
    def iterations(self) -> int:
        """Krylov iterations of the last slab."""
        return self._ksp.iterations

    @property
    def iterative_fallbacks(self) -> int:
        """Slabs whose iterative solve failed and that MUMPS solved instead."""
        return self._ksp.iterative_fallbacks

    # -- assembly ----------------------------------------------------------------------------
    def _destroy_slab_objects(self) -> None:
        for obj in (self.A, self.b, self.x):
            if obj is not None:
                obj.destroy()
        self.A = self.b = self.x = None

    def _restrict(self, A: dolfinx.la.MatrixCSR, b: Any) -> None:
        """Send the ghost rows to their owners; ``A``, ``b`` on the active dofs in PETSc."""
        A.scatter_reverse()
        b.scatter_reverse(dolfinx.la.InsertMode.add)
        self.A, self.b, self._layout = restrict_to_active(
            A,
            b,
            self.space.V.dofmap.index_map.size_local,
            self.space.num_time_dofs,
            self.matrix_type,
            self.space.mesh.comm,
            keep_data=self._keep_blocks,
        )

    def assemble(self) -> tuple[PETSc.Mat, PETSc.Vec]:
        """Assemble ``A`` and ``b`` on the active dofs of the current slab (collective).

        The forms are assembled with dolfinx into its own block CSR matrix (one
        assembly per time point), the ghost penalty is added to the same blocks, ghost
        rows are sent to their owners, and the blocks of the rows and columns of the
        active dofs become one PETSc matrix of block size :math:`k_t + 1` (type
        :attr:`matrix_type`; :func:`~dolfinx_st.discretisation.active_system.restrict_to_active`).
        """
        self._destroy_slab_objects()
        seconds: dict[str, float] = {}
        assembler = self.assembler
        with _timed(seconds, "sparsity"):
            A, b = assembler.create_block_matrix(), assembler.create_block_vector()
        with _timed(seconds, "assembly"):
            assembler.assemble_forms(A, b)
        with _timed(seconds, "ghost_penalty"):
            assembler.add_penalty(A)
        with _timed(seconds, "petsc_matrix"):
            self._restrict(A, b)
        self.seconds = seconds
        assert self.A is not None and self.b is not None
        return self.A, self.b

    @property
    def layout(self) -> ActiveLayout:
        """How dolfinx's owned blocks became ``A``'s (read-only; set by :meth:`assemble`)."""
        if self._layout is None:
            raise RuntimeError("no slab assembled yet: call assemble() first")
        return self._layout

    @property
    def num_active_dofs(self) -> int:
        """Rows of ``A`` on all ranks (0 before :meth:`assemble`)."""
        return 0 if self._layout is None else self._layout.num_active_dofs

    @property
    def _active_local(self) -> npt.NDArray[np.int64]:
        """The former name of :attr:`active_dofs`."""
        return self.active_dofs

    @property
    def active_dofs(self) -> npt.NDArray[np.int64]:
        r"""Owned local (block) dofs of the rows of ``A``, in the order of ``A``'s rows.

        Block ``i`` of ``A``'s local rows (the :math:`k_t + 1` time coefficients
        :math:`(\hat u_0, \dots, \hat u_{k_t})` of one spatial dof) is the owned dof
        ``active_dofs[i]`` of ``u.coefficients``: ``u.coefficients.x.array.reshape(-1, k_t
        + 1)[active_dofs] = x.array_r.reshape(-1, k_t + 1)`` (then ``scatter_forward``) puts
        a vector of ``A``'s layout into the Function, the other owned dofs being zero. Set by
        :meth:`assemble` (empty before it).
        """
        return np.zeros(0, dtype=np.int64) if self._layout is None else self._layout.active

    # -- solve -------------------------------------------------------------------------------
    def solve(self) -> SpaceTimeFunction:
        """Assemble, solve and scatter the solution into ``u`` (all local dofs)."""
        A, b = self.assemble()
        with _timed(self.seconds, "solve"):
            x = A.createVecRight()
            nt = self.space.num_time_dofs
            guess = self.initial_guess == "previous_end"
            if guess:  # the Lagrange time basis: a constant has equal coefficients
                end = self.u.values_at(1.0)[self.active_dofs]
                x.array.reshape(-1, nt)[:] = end[:, np.newaxis]
            self._ksp.solve(A, b, x, stacklevel=2, initial_guess=guess)
            values = self.u.coefficients.x.array.reshape(-1, nt)
            values[:] = 0.0
            values[self.active_dofs] = x.array_r.reshape(-1, nt)
            self.u.coefficients.x.scatter_forward()
            self.x = x
        PETSc.garbage_cleanup(self.space.mesh.comm)
        return self.u

    def _use_preset(self, choice: str) -> None:
        """Put the preset of ``choice`` (``"direct"`` / ``"iterative"``) under the prefix."""
        self._ksp.use_preset(choice)

    def _remove_options(self) -> None:
        self._ksp.remove_options()

    def destroy(self) -> None:
        """Destroy the PETSc objects (the KSP included) and remove the options."""
        self._destroy_slab_objects()
        self._ksp.destroy()

    def __del__(self) -> None:  # pragma: no cover - best effort
        """Destroy the slab's PETSc objects and remove the options."""
        release_quietly(self._remove_options, self._destroy_slab_objects)
