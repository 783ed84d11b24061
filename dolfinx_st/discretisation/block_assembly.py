r"""The forms of a slab system assembled into dolfinx's block CSR matrix and block vector.

:class:`SlabBlockAssembler` assembles a bilinear :math:`a(u, v)` and a linear :math:`L(v)`
:class:`~dolfinx_st.integration.forms.SpaceTimeForm` with dolfinx (ffcx kernels, one
assembly per time point) into a block CSR matrix whose blocks are the
:math:`n_t \times n_t = (k_t + 1)^2` time coefficients of a pair of spatial dofs, and a
vector of block size :math:`n_t`, on all local dofs of the space; it adds the ghost penalty
:math:`J` to the same blocks. The pattern is that of the active cells and the penalty's
facets. :class:`~dolfinx_st.discretisation.assembly.SpaceTimeLinearProblem` then keeps the
rows and columns of the active dofs (:mod:`dolfinx_st.discretisation.active_system`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import dolfinx
import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem

from dolfinx_st._kernels import take_time_blocks
from dolfinx_st.discretisation.ghost_penalty import add_patch_blocks, dof_block_positions
from dolfinx_st.integration.compiled import CompiledSpaceTimeForm, FormFactory, compile_forms
from dolfinx_st.integration.forms import SpaceTimeForm
from dolfinx_st.integration.space import SpaceTimeFunctionSpace

if TYPE_CHECKING:
    from dolfinx_st.discretisation.ghost_penalty import PatchGhostPenalty

__all__ = ["SlabBlockAssembler"]


class SlabBlockAssembler:
    r"""Assemble :math:`a(u, v)`, :math:`L(v)` and :math:`J(u, v)` into dolfinx's block CSR.

    Args:
        space: The :class:`~dolfinx_st.integration.forms.SpaceTimeFunctionSpace` of the forms.
        a: Bilinear :class:`~dolfinx_st.integration.forms.SpaceTimeForm`.
        L: Linear :class:`~dolfinx_st.integration.forms.SpaceTimeForm`.
        penalty: Optional
            :class:`~dolfinx_st.discretisation.ghost_penalty.PatchGhostPenalty`.
        jit_options: ffcx JIT options.
        reuse_slab_patterns: Keep the factor matrix and the block positions while the space
            stays on one slab (for a caller that assembles the same pattern repeatedly).
    """

    def __init__(
        self,
        space: SpaceTimeFunctionSpace,
        a: SpaceTimeForm,
        L: SpaceTimeForm,
        *,
        penalty: PatchGhostPenalty | None = None,
        jit_options: dict[str, Any] | None = None,
        reuse_slab_patterns: bool = False,
    ):
        """Compile the forms and the zero forms of the patterns (ffcx, once)."""
        self.space = space
        self._a = CompiledSpaceTimeForm(space, a, jit_options=jit_options)
        self._L = CompiledSpaceTimeForm(space, L, jit_options=jit_options)
        if self._a.rank != 2 or (self._L.rank != 1 and self._L.parts):
            raise ValueError(
                f"need a bilinear a and a linear L, got ranks {self._a.rank}, {self._L.rank}"
            )
        self.penalty = penalty
        self._compile_patterns(jit_options)
        self._reuse = bool(reuse_slab_patterns)
        self._cache_state: Any = None
        self._cache: dict[str, Any] = {}

    def _compile_patterns(self, jit_options: dict[str, Any] | None) -> None:
        """The zero forms whose sparsity is the slab's: blocked, and of the time factors."""
        space = self.space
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

    def _pattern_form(self, factory: FormFactory | None = None) -> fem.Form:
        st = self.space
        mesh = st.mesh
        facets = self.penalty.facets() if self.penalty is not None else np.zeros(0, np.int32)
        mesh.topology.create_connectivity(mesh.topology.dim - 1, mesh.topology.dim)
        domains = fem.compute_integration_domains(
            fem.IntegralType.interior_facet, mesh.topology, facets
        )
        return (factory or self._pattern)(mesh, {1: st.active_cells()}, {2: domains})

    def create_block_matrix(self) -> dolfinx.la.MatrixCSR:
        r"""A zero dolfinx block CSR matrix of the slab's pattern (blocks :math:`n_t^2`).

        The active cells' couplings and those of the penalty's facets; the pattern of
        :meth:`assemble`'s matrix before the restriction to the active dofs.
        """
        return fem.create_matrix(self._pattern_form())

    def create_block_vector(self) -> Any:
        r"""A zero dolfinx vector of block size :math:`n_t` on the space's dofs."""
        vector = dolfinx.la.vector(self.space.V.dofmap.index_map, bs=self.space.num_time_dofs)
        vector.array[:] = 0.0
        return vector

    def assemble_forms(self, A: dolfinx.la.MatrixCSR, b: Any) -> None:
        r"""Assemble a and L into the block matrix ``A`` and the block vector ``b``.

        Time-factorised parts (:meth:`TimeFactorisation.split
        <dolfinx_st.integration.time_factorisation.TimeFactorisation.split>`) are assembled once
        per time point as spatial matrices whose blocks are the pairs of time factors, into
        a CSR matrix of the same pattern, and after each assembly the time blocks get
        :math:`\sum_{pq} (g^q_j \otimes f^p_j)\, S_{j,pq}` (one compiled pass,
        :func:`~dolfinx_st._kernels.take_time_blocks`). Other parts are assembled blocked as
        they are.
        """
        self.assemble_matrix_into(A)
        self.assemble_vector_into(b)

    def assemble_matrix_into(self, A: dolfinx.la.MatrixCSR) -> None:
        r"""Add :math:`a(u, v)` (all its parts, every time point) into the block matrix ``A``.

        ``A``: a matrix of :meth:`create_block_matrix` (dolfinx's block CSR on all local
        dofs, blocks :math:`n_t \times n_t`); the ghost rows are not sent to their owners.
        """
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
                factored = self._factor_matrix(A, cache)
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

    def _factor_matrix(
        self, A: dolfinx.la.MatrixCSR, cache: dict[str, Any]
    ) -> dolfinx.la.MatrixCSR:
        """The zeroed matrix of the time factors, of ``A``'s sparsity (kept in ``cache``)."""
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
        return factored

    def _slab_cache(self) -> dict[str, Any]:
        """A dict kept while the space stays on one slab (emptied by ``space.update()``)."""
        state = self.space.quadrature
        if self._cache_state is not state:
            self._cache_state = state
            self._cache = {}
        return self._cache

    def assemble_vector_into(self, b: Any) -> None:
        """Add :math:`L(v)` (all its parts, every time point) into the block vector ``b``.

        ``b``: a vector of :meth:`create_block_vector`; the ghosts are not sent to their
        owners.
        """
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
            cache["positions"] = dof_block_positions(A, self.space.space.cell_dofs[cache["active"]])
        active = cache["active"]
        index = np.minimum(np.searchsorted(active, cells), max(active.size - 1, 0))
        if cells.size and not np.array_equal(active[index], cells):
            raise RuntimeError("a measure part has cells outside the active cells; report this bug")
        touched = np.zeros(A.indices.size, dtype=np.bool_)
        touched[cache["positions"][index].ravel()] = True
        return np.flatnonzero(touched)

    def add_penalty(self, A: dolfinx.la.MatrixCSR) -> None:
        """Add the ghost penalty's patch matrices into the blocks of ``A`` (collective)."""
        if self.penalty is not None:
            factored = self.penalty.factored_blocks()
            if factored is not None:
                add_patch_blocks(A, *factored)
