r"""Space-time linear systems on the active dofs of a slab, like dolfinx's ``LinearProblem``.

:class:`SpaceTimeLinearProblem` assembles a bilinear and a linear
:class:`~dolfinx_st.integration.forms.SpaceTimeForm` with dolfinx (ffcx kernels, one
assembly per time point into one PETSc matrix of block size :math:`k_t + 1`), adds the
library's deformed-patch ghost penalty :class:`PatchGhostPenalty`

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
from typing import Any, Literal

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem

from dolfinx_st._kernels import take_time_blocks
from dolfinx_st.discretisation.ghost_penalty import band_facets, patch_penalty_matrices
from dolfinx_st.discretisation.solvers import (
    SolverChoice,
    choose_solver,
    solver_petsc_options,
)
from dolfinx_st.geometry.slab import gauss_legendre
from dolfinx_st.integration.compiled import CompiledSpaceTimeForm, FormFactory, compile_forms
from dolfinx_st.integration.forms import SpaceTimeForm
from dolfinx_st.integration.space import SpaceTimeFunction, SpaceTimeFunctionSpace
from dolfinx_st.integration.time_factorisation import time_basis

__all__ = ["PatchGhostPenalty", "SpaceTimeLinearProblem"]

_counter = itertools.count()


class PatchGhostPenalty:
    r"""The direct (facet-patch) ghost penalty :math:`J` on the deformed patches.

    Args:
        space: The space-time space of the unknowns.
        gamma: :math:`\gamma` (paper: 0.05).
        h_power: :math:`p` of :math:`h_F^{-2p}` (0 for the L² projection, 1 for the
            convection–diffusion problem).
        dt_over_h_factor: Multiply by :math:`1 + \Delta t/h_F`.
        time_points: Gauss points in time (default :math:`k_t + 1`: exact for
            :math:`\psi_j\psi_l` on a fixed patch; each costs one patch assembly).
        deformed: Integrate on the deformed patch (default) or on the background patch.
        penalty_degree: Spatial degree of the patch rule (default: the library's rule).
    """

    def __init__(
        self,
        space: SpaceTimeFunctionSpace,
        gamma: float = 0.05,
        *,
        h_power: float = 0.0,
        dt_over_h_factor: bool = True,
        time_points: int | None = None,
        deformed: bool = True,
        penalty_degree: int | None = None,
    ):
        """Store the parameters; :meth:`blocks` computes the patch matrices per slab."""
        if not gamma > 0:
            raise ValueError(f"ghost-penalty gamma must be > 0, got {gamma}")
        self.space = space
        self.gamma = float(gamma)
        self.h_power = float(h_power)
        self.dt_over_h_factor = dt_over_h_factor
        self.time_points = int(time_points or space.time_degree + 1)
        self.deformed = deformed
        self.penalty_degree = penalty_degree
        self.affine_points = 0
        self.max_residual = 0.0
        self._band: tuple[Any, npt.NDArray[np.int32], npt.NDArray[np.int32]] | None = None

    def _band_facets(self) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int32]]:
        """Owned penalty facets and their cell pairs, found once per slab."""
        mapping = self.space.mapping
        geometry = mapping.geometry
        if self._band is None or self._band[0] is not geometry:
            band = mapping.cut_cells | mapping.inside_cells
            self._band = (geometry, *band_facets(mapping.mesh, mapping.cut_cells, band))
        return self._band[1], self._band[2]

    def facet_pairs(self) -> npt.NDArray[np.int32]:
        """Cell pairs ``(n, 2)`` of the penalty facets owned by this rank."""
        return self._band_facets()[1]

    def facets(self) -> npt.NDArray[np.int32]:
        """Owned facets of the penalty (local indices)."""
        return self._band_facets()[0]

    def factored_blocks(
        self,
    ) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.float64], npt.NDArray[np.float64]] | None:
        r"""The patch matrices as a sum over the penalty's time points (collective).

        :math:`A_F = \sum_q S_{F,q} \otimes T_q` with the spatial matrix :math:`S_{F,q}` of
        the patch deformed to :math:`t_q` (scaled by :math:`\gamma_J (1 + \Delta t/h)
        h^{-2p}`) and :math:`T_q = \omega_q \Delta t\, \psi(\tau_q)\psi(\tau_q)^T`; the
        undeformed patch has one term, :math:`T = \sum_q T_q`.

        Returns:
            ``(dofs, spatial, time_factors)``: dofs ``(n, 2 nd)``, :math:`S` of shape
            ``(n, 2 nd, 2 nd, Q)`` and :math:`T` of shape ``(Q, nt, nt)``; None where no rank
            has a facet.
        """
        st = self.space
        mapping = st.mapping
        slab = mapping.current_slab()
        pairs = self.facet_pairs()
        comm = mapping.mesh.comm
        self.affine_points = 0
        self.max_residual = 0.0
        if comm.allreduce(pairs.shape[0], op=MPI.SUM) == 0:
            return None
        g, gw = gauss_legendre(self.time_points)
        gw = gw * slab.dt
        psi, _ = time_basis(st.time_degree, g)
        element = st.space.element
        options: dict[str, Any] = {}
        if self.penalty_degree is not None:
            options["penalty_degree"] = self.penalty_degree
        affine = 0
        max_residual = 0.0
        time_factors = np.einsum("q,jq,lq->qjl", gw, psi, psi)
        moving = False
        if self.deformed:
            deformation = np.stack([d.x.array.reshape(-1, st.gdim) for d in mapping.deformation])
            # D = 0 on every rank (q_s = 1, IdentityMapping): the deformed patch is the affine one
            moving = bool(comm.allreduce(int(np.any(deformation != 0.0)), op=MPI.MAX))
        if moving:
            geometry_basis = slab.basis(g)
            spatial = np.empty((pairs.shape[0], 2 * element.dim, 2 * element.dim, g.size))
            for q in range(g.size):
                d_q = np.einsum("t,tdg->dg", geometry_basis[:, q], deformation)
                m = patch_penalty_matrices(
                    element,
                    mapping.space,
                    pairs,
                    deformation_values=d_q,
                    on_newton_failure="affine_quiet",
                    **options,
                )
                # the counts of the result are global (collective call)
                affine += int(getattr(m, "failed_points", 0))
                max_residual = max(max_residual, float(getattr(m, "max_residual_over_h", 0.0)))
                spatial[..., q] = m
        else:
            m = np.asarray(patch_penalty_matrices(element, mapping.space, pairs, **options))
            spatial = m[..., None]
            time_factors = time_factors.sum(axis=0, keepdims=True)
        h = np.max(mapping.space.cell_diameters[pairs], axis=1)
        scale = self.gamma * h ** (-2.0 * self.h_power)
        if self.dt_over_h_factor:
            scale = scale * (1.0 + slab.dt / h)
        spatial *= scale[:, None, None, None]
        dofs = np.concatenate(
            [st.space.cell_dofs[pairs[:, 0]], st.space.cell_dofs[pairs[:, 1]]], axis=1
        )
        self.affine_points = affine
        self.max_residual = max_residual
        if self.affine_points:
            warnings.warn(
                f"ghost penalty: the deformed-patch pull-back did not converge at "
                f"{self.affine_points} quadrature points (largest residual "
                f"{self.max_residual:.2e} h); the affine pull-back was used there",
                stacklevel=2,
            )
        return dofs, spatial, time_factors


def _petsc_csr(indptr: npt.NDArray, indices: npt.NDArray, data: npt.NDArray) -> tuple:
    """CSR arrays in PETSc's index type, the values flat and contiguous."""
    return (
        indptr.astype(PETSc.IntType),
        indices.astype(PETSc.IntType),
        np.ascontiguousarray(data, dtype=PETSc.ScalarType).ravel(),
    )


def _block_positions(A: dolfinx.la.MatrixCSR, rows: npt.NDArray, cols: npt.NDArray) -> npt.NDArray:
    """Positions of blocks ``(rows[i], cols[i])`` (local row and column numbers) in ``A``."""
    indptr = A.indptr
    num_cols = A.index_map(1).size_local + A.index_map(1).num_ghosts
    row_of = np.repeat(np.arange(indptr.size - 1, dtype=np.int64), np.diff(indptr))
    keys = row_of * num_cols + A.indices
    wanted = rows.astype(np.int64) * num_cols + cols
    position = np.searchsorted(keys, wanted)
    if np.any(position >= keys.size) or np.any(keys[np.minimum(position, keys.size - 1)] != wanted):
        raise RuntimeError("ghost-penalty block outside the sparsity pattern")
    return position


def _dof_block_positions(A: dolfinx.la.MatrixCSR, dofs: npt.NDArray) -> npt.NDArray:
    """Positions in ``A`` of the blocks coupling each row of local dofs ``(n, L)`` with itself.

    Returns shape ``(n, L * L)``, row-major over the pairs ``(dofs[i, a], dofs[i, b])``; the
    columns are translated to ``A``'s column numbering (its ghosts may differ from the rows').
    """
    n, L = dofs.shape
    local_cols = A.index_map(1).global_to_local(
        A.index_map(0).local_to_global(dofs.ravel().astype(np.int32))
    )
    rows = np.repeat(dofs, L, axis=1).ravel()
    cols = np.tile(local_cols.reshape(n, L), (1, L)).ravel()
    return _block_positions(A, rows, cols).reshape(n, L * L)


def _add_patch_blocks(
    A: dolfinx.la.MatrixCSR,
    dofs: npt.NDArray,
    spatial: npt.NDArray,
    time_factors: npt.NDArray,
) -> None:
    r"""Add :math:`\sum_q S_{F,q} \otimes T_q` (see ``factored_blocks``) into ``A``.

    The spatial entries are summed into the blocks of ``A`` per time point (one
    ``bincount`` of the ``n (2 nd)^2`` entries each), and only then multiplied by the time
    factors: the ``(n, 2 nd, 2 nd, nt, nt)`` matrices are never formed (126 MB per slab of
    the kite at k = 4, level 3).
    """
    nq = time_factors.shape[0]
    nt2 = time_factors.shape[1] * time_factors.shape[2]
    position = _dof_block_positions(A, dofs).ravel()
    blocks = A.data.reshape(-1, nt2)
    touched = np.flatnonzero(np.bincount(position, minlength=blocks.shape[0]))
    flat = spatial.reshape(-1, nq)
    summed = np.stack(
        [
            np.bincount(position, weights=flat[:, q], minlength=blocks.shape[0])[touched]
            for q in range(nq)
        ],
        axis=1,
    )
    blocks[touched] += summed @ time_factors.reshape(nq, nt2)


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
        factors = space.factorisation.factor_space(max(self._a.factor_size, 1))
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

        Time-factorised parts (:meth:`TimeFactorisation.split
        <dolfinx_st.integration.time_factorisation.TimeFactorisation.split>`) are assembled once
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
        for evaluation in self._a.evaluations():
            p, form = evaluation.part, evaluation.form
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
                    else self._cell_entries(A, st.cells_of(p.measure, p.part), positions)
                )
                columns = np.asarray(p.columns, dtype=np.int64)
            fem.assemble_matrix(factored, form)
            weights = [evaluation.block_weights(q, 2).ravel() for q in p.pairs]
            take_time_blocks(
                factored.data, self._a.factor_size**2, entries, columns, weights, blocks
            )

    def _slab_cache(self) -> dict[str, Any]:
        """A dict kept while the space stays on one slab (emptied by ``space.update()``)."""
        state = self.space.quadrature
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
        for evaluation in self._L.evaluations():
            p, form = evaluation.part, evaluation.form
            if p.pairs is None:
                fem.assemble_vector(b.array, form)
                continue
            if p is not current:
                current = p
                cells = st.cells_of(p.measure, p.part)
                rows = slice(None) if p.steady else np.unique(st.space.cell_dofs[cells])
            factor_values[rows] = 0.0
            fem.assemble_vector(vector, form)
            local[rows] += factor_values[rows][:, p.columns] @ np.asarray(
                [evaluation.block_weights(pair, 1) for pair in p.pairs]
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
