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
import warnings
from typing import TYPE_CHECKING, Any, Literal

from petsc4py import PETSc

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem

from dolfinx_st._deprecation import moved_names
from dolfinx_st._kernels import take_time_blocks
from dolfinx_st.discretisation.ghost_penalty import (
    _add_patch_blocks,
    _dof_block_positions,
    _petsc_csr,
)
from dolfinx_st.discretisation.solvers import (
    SolverChoice,
    choose_solver,
    solver_petsc_options,
)
from dolfinx_st.integration.forms import (
    CompiledSpaceTimeForm,
    FormFactory,
    SpaceTimeForm,
    SpaceTimeFunction,
    SpaceTimeFunctionSpace,
    compile_forms,
)

if TYPE_CHECKING:
    from dolfinx_st.discretisation.ghost_penalty import PatchGhostPenalty

__all__ = ["SpaceTimeLinearProblem"]

__getattr__ = moved_names(
    __name__,
    {
        "PatchGhostPenalty": "dolfinx_st.discretisation.ghost_penalty",
        "_block_positions": "dolfinx_st.discretisation.ghost_penalty",
        "band_facets": "dolfinx_st.discretisation.ghost_penalty",
        "patch_penalty_matrices": "dolfinx_st.discretisation.patch_matrices",
        "gauss_legendre": "dolfinx_st.geometry.slab",
    },
)

_counter = itertools.count()


def _matrix_type(matrix_type: str, options: dict[str, Any]) -> str:
    """Resolve ``"auto"``: block types where MUMPS factorises, AIJ otherwise."""
    if matrix_type not in ("auto", "aij", "baij", "sbaij"):
        raise ValueError(
            f"matrix_type must be 'auto', 'aij', 'baij' or 'sbaij', got {matrix_type!r}"
        )
    if matrix_type != "auto":
        return matrix_type
    direct = options.get("ksp_type") == "preonly"
    mumps = options.get("pc_factor_mat_solver_type") == "mumps"
    if direct and mumps and options.get("pc_type") == "cholesky":
        return "sbaij"
    if direct and mumps and options.get("pc_type") == "lu":
        return "baij"
    return "aij"


class SpaceTimeLinearProblem:
    r"""Assemble and solve :math:`a(u, v) + J(u, v) = L(v)` on the active dofs of a slab.

    Args:
        a: Bilinear :class:`~dolfinx_st.integration.forms.SpaceTimeForm`.
        L: Linear :class:`~dolfinx_st.integration.forms.SpaceTimeForm`.
        space: Their :class:`~dolfinx_st.integration.forms.SpaceTimeFunctionSpace`.
        penalty: Optional :class:`PatchGhostPenalty` added to the matrix.
        u: Solution :class:`~dolfinx_st.integration.forms.SpaceTimeFunction` (created if
            None).
        petsc_options: PETSc options of the KSP; they override ``solver`` (default: the
            preset of ``solver``).
        petsc_options_prefix: Options prefix (default: a unique ``dolfinx_st_problem_N_``).
        solver: ``"direct"`` (MUMPS LU, or Cholesky where ``symmetric``), ``"iterative"``
            (GMRES, or CG where ``symmetric``, with the nearest-Kronecker preconditioner
            :class:`~dolfinx_st.discretisation.solvers.KroneckerPreconditioner`) or
            ``"auto"`` (default): per slab, by the measured crossover in unknowns and
            dimension (:func:`~dolfinx_st.discretisation.solvers.choose_solver`; direct in
            2D). :attr:`solver_used` and :attr:`iterations` say what each slab got.
        symmetric: ``a`` is symmetric positive definite (Cholesky, CG, SBAIJ blocks).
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
        matrix_type: Literal["auto", "aij", "baij", "sbaij"] = "auto",
        solver: SolverChoice = "auto",
        symmetric: bool = False,
    ):
        """Compile the forms (ffcx, once) and create the solver."""
        choose_solver(solver, 0, 2)  # validates the name
        self.space = space
        self._a = CompiledSpaceTimeForm(space, a, jit_options=jit_options)
        self._L = CompiledSpaceTimeForm(space, L, jit_options=jit_options)
        if self._a.rank != 2 or (self._L.rank != 1 and self._L.parts):
            raise ValueError(
                f"need a bilinear a and a linear L, got ranks {self._a.rank}, {self._L.rank}"
            )
        self.penalty = penalty
        self.u = u if u is not None else space.function("u")
        V = space.V
        if not np.array_equal(V.dofmap.list, space.scalar_space.dofmap.list):
            raise RuntimeError("blocked and scalar dofmaps differ; cannot add the ghost penalty")
        mesh = space.mesh
        zero = fem.Constant(mesh, 0.0)
        u_, v_ = ufl.TrialFunction(V), ufl.TestFunction(V)
        pattern = zero * ufl.inner(u_, v_) * ufl.dx(1) + zero * ufl.inner(
            ufl.avg(u_), ufl.avg(v_)
        ) * ufl.dS(2)
        # the matrix of the factorised parts: blocks (test, trial) of the time factors
        factors = space.factor_space(max(self._a.factor_size, 1))
        w_, z_ = ufl.TrialFunction(factors), ufl.TestFunction(factors)
        w_, z_ = (f if f.ufl_shape == () else f[0] for f in (w_, z_))
        factor_pattern = zero * w_ * z_ * ufl.dx(1) + zero * ufl.avg(w_) * ufl.avg(z_) * ufl.dS(2)
        self._pattern, self._factor_pattern = (
            FormFactory(c)
            for c in compile_forms(mesh.comm, [pattern, factor_pattern], jit_options=jit_options)
        )
        self.petsc_options_prefix = petsc_options_prefix or f"dolfinx_st_problem_{next(_counter)}_"
        # petsc_options override everything; otherwise the preset of the choice, resolved
        # per slab for "auto" (the matrix type is that of the direct preset)
        self.solver_choice: SolverChoice | Literal["petsc_options"] = (
            "petsc_options" if petsc_options else solver
        )
        self.symmetric = bool(symmetric)
        gdim = space.mesh.geometry.dim
        options = (
            dict(petsc_options)
            if petsc_options
            else solver_petsc_options(
                "iterative" if solver == "iterative" else "direct", self.symmetric, gdim
            )
        )
        self.petsc_options = options
        self.solver_used: str = "petsc_options" if petsc_options else str(solver)
        self.iterations = 0
        # slabs whose iterative solve failed and that MUMPS solved instead
        self.iterative_fallbacks = 0
        self.matrix_type = _matrix_type(matrix_type, options)
        opts = PETSc.Options()
        for key, value in options.items():
            opts[f"{self.petsc_options_prefix}{key}"] = value
        self.solver = PETSc.KSP().create(mesh.comm)
        self.solver.setOptionsPrefix(self.petsc_options_prefix)
        self.solver.setFromOptions()
        self.A: PETSc.Mat | None = None
        self.b: PETSc.Vec | None = None
        self.x: PETSc.Vec | None = None
        self._active_local = np.zeros(0, dtype=np.int64)
        self._layout: dict[str, Any] = {}
        self._cache_state: Any = None
        self._cache: dict[str, Any] = {}
        self._keep_data = False  # keep a copy of A's blocks in _layout (nonlinear problems)
        self._reuse = False  # keep the factor matrix and block positions per slab (same)
        self.seconds: dict[str, float] = {}
        self.num_active_dofs = 0

    def _destroy_slab_objects(self) -> None:
        for obj in (self.A, self.b, self.x):
            if obj is not None:
                obj.destroy()
        self.A = self.b = self.x = None

    def _pattern_form(self, factory: FormFactory | None = None) -> fem.Form:
        st = self.space
        mesh = st.mesh
        facets = self.penalty.facets() if self.penalty is not None else np.zeros(0, np.int32)
        mesh.topology.create_connectivity(mesh.topology.dim - 1, mesh.topology.dim)
        domains = fem.compute_integration_domains(
            fem.IntegralType.interior_facet, mesh.topology, facets
        )
        return (factory or self._pattern)(mesh, {1: st.active_cells()}, {2: domains})

    def _assemble_forms(self, A: dolfinx.la.MatrixCSR, b: Any) -> None:
        r"""Assemble a and L into the block matrix ``A`` and the block vector ``b``.

        Time-factorised parts (:meth:`SpaceTimeFunctionSpace.factorise`) are assembled once
        per time point as spatial matrices whose blocks are the pairs of time factors, into
        a CSR matrix of the same pattern, and after each assembly the time blocks get
        :math:`\sum_{pq} (g^q_j \otimes f^p_j)\, S_{j,pq}` (one compiled pass,
        :func:`~dolfinx_st._kernels.take_time_blocks`). Other parts are assembled blocked as
        they are.
        """
        self._assemble_matrix(A)
        self._assemble_vector(b)

    def _assemble_matrix(self, A: dolfinx.la.MatrixCSR) -> None:
        """Add a (all its parts, every time point) into the block matrix ``A``."""
        st = self.space
        nt = st.num_time_dofs
        factored = None
        blocks = A.data.reshape(-1, nt * nt)
        entries: npt.NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        columns = entries
        # kept per slab where the same pattern is assembled repeatedly (nonlinear problems)
        cache = self._slab_cache() if self._reuse else {}
        positions: dict[str, npt.NDArray] = cache.setdefault("positions", {})
        current = None
        for p, form, j in self._a.evaluations():
            if p.pairs is None:  # not time-factorised
                fem.assemble_matrix(A, form)
                continue
            if factored is None:
                factored = cache.get("factored")
                if factored is None:
                    factored = fem.create_matrix(self._pattern_form(self._factor_pattern))
                    cache["factored"] = factored
                factored.data[:] = 0.0
                if not (
                    np.array_equal(factored.indptr, A.indptr)
                    and np.array_equal(factored.indices, A.indices)
                ):
                    raise RuntimeError("factor and block sparsity patterns differ")
            if p is not current:
                current = p
                # a part assembled at several time points works on its cells' entries only
                # (a cell integral writes nothing else), not on the whole matrix
                entries = (
                    np.arange(blocks.shape[0])
                    if p.steady
                    else self._cell_entries(A, st.cells_of(p.kind, p.part), positions)
                )
                columns = np.asarray(p.columns, dtype=np.int64)
            fem.assemble_matrix(factored, form)
            weights = [st.time_block_weights(p.kind, p.part, q, j, 2).ravel() for q in p.pairs]
            take_time_blocks(
                factored.data, self._a.factor_size**2, entries, columns, weights, blocks
            )

    def _slab_cache(self) -> dict[str, Any]:
        """A dict kept while the space stays on one slab (emptied by ``space.update()``)."""
        state = self.space._require_state()
        if self._cache_state is not state:
            self._cache_state = state
            self._cache = {}
        return self._cache

    def _assemble_vector(self, b: Any) -> None:
        """Add L (all its parts, every time point) into the block vector ``b``."""
        st = self.space
        nt = st.num_time_dofs
        local = b.array.reshape(-1, nt)
        vector = np.zeros(local.shape[0] * max(self._L.factor_size, 1))
        factor_values = vector.reshape(local.shape[0], -1)  # a view: (dofs, test factors)
        rows: slice | npt.NDArray = slice(None)
        current = None
        for p, form, j in self._L.evaluations():
            if p.pairs is None:
                fem.assemble_vector(b.array, form)
                continue
            if p is not current:
                current = p
                cells = st.cells_of(p.kind, p.part)
                rows = slice(None) if p.steady else np.unique(st.space.cell_dofs[cells])
            factor_values[rows] = 0.0
            fem.assemble_vector(vector, form)
            local[rows] += factor_values[rows][:, p.columns] @ np.asarray(
                [st.time_block_weights(p.kind, p.part, pair, j, 1) for pair in p.pairs]
            )

    def _cell_entries(
        self, A: dolfinx.la.MatrixCSR, cells: npt.NDArray[np.int32], cache: dict[str, Any]
    ) -> npt.NDArray[np.int64]:
        """Sorted positions in ``A`` of the blocks that the integrals on ``cells`` write.

        The positions of every active cell's blocks are found once per slab (``cache``).
        """
        if "active" not in cache:
            cache["active"] = self.space.active_cells()
            cache["positions"] = _dof_block_positions(
                A, self.space.space.cell_dofs[cache["active"]]
            )
        active = cache["active"]
        index = np.minimum(np.searchsorted(active, cells), max(active.size - 1, 0))
        if cells.size and not np.array_equal(active[index], cells):
            raise RuntimeError("a measure part has cells outside the active cells; report this bug")
        touched = np.zeros(A.indices.size, dtype=np.bool_)
        touched[cache["positions"][index].ravel()] = True
        return np.flatnonzero(touched)

    def assemble(self) -> tuple[PETSc.Mat, PETSc.Vec]:
        """Assemble ``A`` and ``b`` on the active dofs of the current slab (collective).

        The forms are assembled with dolfinx into its own block CSR matrix (one
        assembly per time point), the ghost penalty is added to the same blocks, ghost
        rows are sent to their owners, and the blocks of the rows and columns of the
        active dofs become one PETSc matrix of block size :math:`k_t + 1` (type
        :attr:`matrix_type`).
        """
        st = self.space
        comm = st.mesh.comm
        nt = st.num_time_dofs
        self._destroy_slab_objects()
        seconds: dict[str, float] = {}
        tic = time.perf_counter()
        A = fem.create_matrix(self._pattern_form())
        imap = st.V.dofmap.index_map
        b = dolfinx.la.vector(imap, bs=nt)
        b.array[:] = 0.0
        seconds["sparsity"] = time.perf_counter() - tic
        tic = time.perf_counter()
        self._assemble_forms(A, b)
        seconds["assembly"] = time.perf_counter() - tic
        tic = time.perf_counter()
        if self.penalty is not None:
            factored = self.penalty.factored_blocks()
            if factored is not None:
                _add_patch_blocks(A, *factored)
        seconds["ghost_penalty"] = time.perf_counter() - tic
        tic = time.perf_counter()
        A.scatter_reverse()
        b.scatter_reverse(dolfinx.la.InsertMode.add)
        # active dofs: owned rows with entries; number them contiguously across ranks
        n_owned = imap.size_local
        indptr = A.indptr[: n_owned + 1].astype(np.int64)
        indptr_owned = indptr
        counts = np.diff(indptr)
        active = np.flatnonzero(counts > 0)
        n_active = active.size
        offset = comm.exscan(n_active) or 0
        total = comm.allreduce(n_active)
        col_map = A.index_map(1)
        numbers = dolfinx.la.vector(col_map, bs=1)
        numbers.array[:] = -1.0
        numbers.array[active] = offset + np.arange(n_active)
        numbers.scatter_forward()
        col_numbers = np.rint(numbers.array).astype(np.int64)
        rows = np.repeat(np.arange(n_owned, dtype=np.int64), counts)
        cols = col_numbers[A.indices[: indptr[-1]]]
        if np.any(cols < 0):
            raise RuntimeError("a matrix entry couples to a dof without a row; report this bug")
        row_active = np.full(n_owned, -1, dtype=np.int64)
        row_active[active] = np.arange(n_active)
        data = A.data[: indptr[-1] * nt * nt].reshape(-1, nt * nt)
        # rows are sorted; columns within a row are sorted by local index, which is the
        # order of the active numbers except for ghost columns (parallel): sort only then
        order: npt.NDArray[np.int64] | None = None
        upper: npt.NDArray[np.bool_] | None = None
        if cols.size > 1 and not np.all((np.diff(cols) > 0) | (np.diff(rows) > 0)):
            # rows sorted, each row's owned columns sorted, its ghost columns behind them:
            # timsort (numpy's stable sort) runs through the sorted runs in linear time
            order = np.argsort(rows * max(total, 1) + cols, kind="stable")
            rows, cols, data = rows[order], cols[order], data[order]
        size = (n_active * nt, total * nt)
        block_rows = row_active[rows]
        # the time blocks as they are (sbaij: the blocks on and above the diagonal)
        if self.matrix_type == "sbaij":
            upper = cols >= offset + block_rows
            block_rows, cols, data = block_rows[upper], cols[upper], data[upper]
        indptr = np.concatenate([[0], np.cumsum(np.bincount(block_rows, minlength=n_active))])
        create = PETSc.Mat().createSBAIJ if self.matrix_type == "sbaij" else PETSc.Mat().createBAIJ
        self.A = create(size=(size, size), bsize=nt, csr=_petsc_csr(indptr, cols, data), comm=comm)
        self.A.assemble()
        if self.matrix_type == "aij":
            self.A.convert("aij")  # in place, in PETSc (what every preconditioner takes)
        self.b = self.A.createVecLeft()
        self.b.array[:] = b.array.reshape(-1, nt)[active].ravel()
        self._active_local = active
        # how the blocks of dolfinx's owned rows became A's (CSR) blocks: re-used by
        # SpaceTimeNonlinearProblem to refill A's values in place
        self._layout = {
            "blocks": int(indptr_owned[-1]),
            "order": order,
            "upper": upper,
            "csr": _petsc_csr(indptr, cols, np.zeros(0))[:2],
            "data": np.array(data) if self._keep_data else None,
        }
        self.num_active_dofs = total * nt
        seconds["petsc_matrix"] = time.perf_counter() - tic
        self.seconds = seconds
        return self.A, self.b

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
        return self._active_local

    def solve(self) -> SpaceTimeFunction:
        """Assemble, solve and scatter the solution into ``u`` (all local dofs)."""
        A, b = self.assemble()
        tic = time.perf_counter()
        if self.solver_choice in ("auto", "iterative"):
            gdim = self.space.mesh.geometry.dim
            self._use_preset(choose_solver(self.solver_choice, A.getSize()[0], gdim))
        # a new operator of new (local) sizes each slab: reset the one KSP, keep its options
        self.solver.reset()
        self.solver.setOptionsPrefix(self.petsc_options_prefix)
        self.solver.setFromOptions()
        self.solver.setOperators(A)
        x = A.createVecRight()
        self.solver.solve(b, x)
        self.iterations = int(self.solver.getIterationNumber())
        reason = self.solver.getConvergedReason()
        if reason < 0 and self.solver_used == "iterative":
            # the direct solve gives the same solution (to the Krylov tolerance): no silent
            # change of results, but the slab is counted and the user is told
            self.iterative_fallbacks += 1
            warnings.warn(
                f"the iterative slab solve did not converge (KSP reason {reason} after "
                f"{self.iterations} iterations, {A.getSize()[0]} unknowns); this slab was "
                "solved by MUMPS instead (solver='direct' avoids the retry)",
                UserWarning,
                stacklevel=2,
            )
            self._use_preset("direct")
            self.solver.reset()
            self.solver.setOptionsPrefix(self.petsc_options_prefix)
            self.solver.setFromOptions()
            self.solver.setOperators(A)
            self.solver.solve(b, x)
            reason = self.solver.getConvergedReason()
        if reason < 0:
            detail = ""
            try:  # MUMPS says why a factorisation failed (e.g. -9: workspace too small)
                factor = self.solver.getPC().getFactorMatrix()
                detail = (
                    f"; MUMPS INFOG(1) = {factor.getMumpsInfog(1)}, "
                    f"INFOG(2) = {factor.getMumpsInfog(2)} (-9: raise mat_mumps_icntl_14)"
                )
            except Exception:
                pass
            raise RuntimeError(
                f"space-time solve failed (KSP converged reason {reason}{detail}); check "
                f"petsc_options (prefix {self.petsc_options_prefix!r})"
            )
        nt = self.space.num_time_dofs
        values = self.u.coefficients.x.array.reshape(-1, nt)
        values[:] = 0.0
        values[self._active_local] = x.array_r.reshape(-1, nt)
        self.u.coefficients.x.scatter_forward()
        self.x = x
        self.seconds["solve"] = time.perf_counter() - tic
        PETSc.garbage_cleanup(self.space.mesh.comm)
        return self.u

    def _use_preset(self, choice: str) -> None:
        """Put the preset of ``choice`` (``"direct"`` / ``"iterative"``) under the prefix."""
        if choice == self.solver_used:
            return
        self._remove_options()
        self.petsc_options = solver_petsc_options(
            choice,  # type: ignore[arg-type]
            self.symmetric,
            self.space.mesh.geometry.dim,
        )
        opts = PETSc.Options()
        for key, value in self.petsc_options.items():
            opts[f"{self.petsc_options_prefix}{key}"] = value
        self.solver_used = choice

    def _remove_options(self) -> None:
        opts = PETSc.Options()
        for key in self.petsc_options:
            opts.delValue(f"{self.petsc_options_prefix}{key}")

    def destroy(self) -> None:
        """Destroy the PETSc objects (the KSP included) and remove the options."""
        self._destroy_slab_objects()
        self.solver.destroy()
        self._remove_options()

    def __del__(self) -> None:  # pragma: no cover - best effort
        """Destroy the slab's PETSc objects and remove the options."""
        try:
            self._remove_options()
            self._destroy_slab_objects()
        except Exception:
            pass
