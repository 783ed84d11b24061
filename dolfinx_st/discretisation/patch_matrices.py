r"""Direct (facet-patch) ghost penalty :math:`J` of the stabilised L² projection.

The paper's projection (section "Interpolation Quality", table ``num_res2``) solves
:math:`(u_h, v_h)_{Q_h^n} + J(u_h, v_h) = (u, v_h)_{Q_h^n}`; this module builds the spatial
part of :math:`J`.

For an interior facet :math:`F` with neighbouring cells :math:`T_1, T_2` and the patch
:math:`\omega_F = T_1 \cup T_2`, the spatial part of the direct ghost penalty is

.. math::
    J_s(u, v) = \sum_F \int_{\omega_F} (\mathcal{E}_1 u - \mathcal{E}_2 u)
    (\mathcal{E}_1 v - \mathcal{E}_2 v)\,dx,

where :math:`\mathcal{E}_j u` is the polynomial of :math:`u|_{T_j}` (degree :math:`k`)
extended to all of :math:`\omega_F`. The integrals are evaluated per patch with a
basix Gauss-type rule (positive weights) on each of :math:`T_1, T_2`; the extension is
evaluated by pulling the points back with the other cell's (affine or deformed) element
map, since basix tabulates the polynomial basis outside the reference cell too. On the
deformed patch (the patch integral lives on :math:`\Theta_h(\omega_F)`) the points of
one cell are mapped into the other through the deformed element maps :math:`F_j + D_j`.
The factor :math:`\gamma` and the time integral are left to the caller.

The pull-back :math:`\Phi_o^{-1}(\Phi_j(\hat x_q))` is found by Newton started at the affine
pull-back :math:`F_o^{-1}(F_j(\hat x_q))`; where that Newton fails, by continuation from
the affine map (:mod:`dolfinx_st._inverse_map`). Where the neighbour's deformed map folds
(no inverse exists), the half of the patch on that cell is left out and the other half
integrated alone (scaled to the patch); only where both halves fold the affine pull-back
is used. Both are counted in the :class:`PullBackReport
<dolfinx_st.discretisation.penalty_report.PullBackReport>` returned with the matrices.

Everything is vectorised over facets with NumPy; the local matrices are a dense
``(n, 2 ndofs, 2 ndofs)`` array, added per dof pair by the caller
(:class:`~dolfinx_st.discretisation.ghost_penalty.PatchGhostPenalty`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Literal

from mpi4py import MPI

import basix
import numpy as np
import numpy.typing as npt

from dolfinx_st._inverse_map import (
    Element,
    continued_pull_back,
    det_small,
    invert_deformed_maps,
    values_and_gradients,
)
from dolfinx_st.discretisation.penalty_report import (
    PatchNewtonError,
    PenaltyMatrices,
    PullBackReport,
)
from dolfinx_st.geometry.space import BackgroundSpace

__all__ = [
    "PatchNewtonError",
    "PenaltyMatrices",
    "PullBackReport",
    "compute_patch_matrices",
    "patch_penalty_matrices",
]

# float64 entries of a chunk's point/basis arrays (facets x points x 2 ndofs): 32 MiB each
_CHUNK_ENTRIES = 2**22


def _affine_maps(
    vertices: npt.NDArray[np.float64],
) -> tuple[
    npt.NDArray[np.float64],
    npt.NDArray[np.float64],
    npt.NDArray[np.float64],
    npt.NDArray[np.float64],
]:
    """Origins, Jacobians, inverses and ``|det J|`` of the cells, shapes ``(..., gdim)`` etc."""
    origin = vertices[..., 0, :]
    jac = np.swapaxes(vertices[..., 1:, :] - vertices[..., :1, :], -1, -2)
    return origin, jac, np.linalg.inv(jac), np.abs(np.linalg.det(jac))


def _positive_quadrature(
    cell: basix.CellType, degree: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Return the basix default rule of the smallest degree >= ``degree`` with positive weights.

    Some Xiao-Gimbutas tetrahedron rules (degrees 3, 7, 8) have a negative weight; a
    positive rule makes every :math:`A_F` a sum of positive semi-definite terms.
    """
    for d in range(max(degree, 0), degree + 10):
        points, weights = basix.make_quadrature(cell, d)
        if np.all(np.asarray(weights) > 0):
            return np.asarray(points, dtype=np.float64), np.asarray(weights, dtype=np.float64)
    raise ValueError(f"no positive basix quadrature rule of degree {degree}..{degree + 9}")


def _patch_matrices_chunk(
    element: Element,
    vertices: npt.NDArray[np.float64],
    points: npt.NDArray[np.float64],
    weights: npt.NDArray[np.float64],
    geometry_element: Element | None,
    deformation: npt.NDArray[np.float64] | None,
    *,
    tolerance: float,
    max_iterations: int,
    reject_folded: bool = False,
    override: tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.float64]]
    | None = None,
    one_sided: npt.NDArray[np.intp] | None = None,
) -> tuple[npt.NDArray[np.float64], dict[str, npt.NDArray], int]:
    r"""Local matrices of :math:`J_s` for one chunk of patches.

    Args:
        element: Element of :math:`u` (P^k).
        vertices: Shape ``(n, 2, tdim + 1, gdim)``.
        points: Reference quadrature points, ``(nq, tdim)``.
        weights: Reference quadrature weights, ``(nq,)``.
        geometry_element: Element of the deformation, or ``None`` (undeformed).
        deformation: Deformation dofs per cell, ``(n, 2, ngdofs, gdim)``, or ``None``.
        tolerance: Newton tolerance relative to the cell diameter.
        max_iterations: Newton step limit.
        reject_folded: Treat converged points on a folded sheet as failed.
        override: ``(sides, points, X)``: pull-back points that replace those of Newton
            (``sides`` indexes the flattened ``(n, 2)`` pairs of patch and cell).
        one_sided: Sides ``2 p + j`` (flattened as ``override``'s) whose half
            :math:`\Phi_j(T_j)` of the patch is left out: the other half is integrated alone,
            scaled by :math:`|\omega_F| / |\Phi_o(T_o)|` (see :func:`compute_patch_matrices`).

    Returns:
        ``(matrices, failures, num_folded)``: matrices of shape ``(n, 2 ndofs, 2 ndofs)``,
        with the affine pull-back where Newton failed; ``failures`` the data of those
        points for :func:`~dolfinx_st._inverse_map.continued_pull_back` (empty without a
        deformation);
        ``num_folded`` the converged points where :math:`\Phi_o` is folded.
    """
    n = vertices.shape[0]
    nq, tdim = points.shape
    nd = element.dim
    # Work relative to the first vertex of T_1: all coordinates are O(h).
    local = vertices - vertices[:, :1, :1, :]
    origin, jac, inv_jac, det = _affine_maps(local)  # (n,2,g), (n,2,g,t), (n,2,t,g), (n,2)
    edges = local[:, :, :, None, :] - local[:, :, None, :, :]
    h = np.sqrt(np.max(np.sum(edges**2, axis=-1), axis=(2, 3)))  # (n, 2)
    basis_q = element.tabulate(0, points)[0, :, :, 0]  # (nq, nd)

    # Physical points x = F_j(X_q) and weights on T_j.
    x = origin[:, :, None, :] + points @ jac.swapaxes(-1, -2)  # (n, 2, nq, g)
    w = np.broadcast_to(weights[None, None, :] * det[:, :, None], (n, 2, nq))
    other = [1, 0]
    # affine correspondence F_o^{-1}(F_j(X_q)): the Newton start on the deformed patch
    # (D is continuous across F, so Phi_o^{-1}(Phi_j(X_q)) is close to it)
    x_affine_other = (x - origin[:, other, None, :]) @ inv_jac[:, other].swapaxes(-1, -2)
    if deformation is not None:
        assert geometry_element is not None
        gtab = geometry_element.tabulate(1, points)[..., 0]  # (tdim+1, nq, ngdofs)
        x = x + gtab[0] @ deformation
        grad = np.stack([gtab[1 + t] @ deformation for t in range(tdim)], axis=-1)
        w = weights[None, None, :] * np.abs(det_small(jac[:, :, None] + grad))
    if one_sided is not None and one_sided.size:
        # the half of T_j has no pull-back into T_o: integrate over Phi_o(T_o) only, scaled
        # to the measure of the patch (the same scale as the two halves)
        w = np.array(w)
        p, j = one_sided // 2, one_sided % 2
        volume = w.sum(axis=2)  # (n, 2)
        w[p, 1 - j] *= ((volume[p, 0] + volume[p, 1]) / volume[p, 1 - j])[:, None]
        w[p, j] = 0.0

    # Reference points of x in the other cell o = 1 - j (affine pull-back, then Newton).
    rel = x - origin[:, other, None, :]
    x_other = rel @ inv_jac[:, other].swapaxes(-1, -2)  # (n, 2, nq, t)
    failures: dict[str, npt.NDArray] = {}
    num_folded = 0
    if deformation is not None:
        assert geometry_element is not None
        jac_o = jac[:, other].reshape(n * 2, *jac.shape[2:])
        def_o = deformation[:, other].reshape(n * 2, *deformation.shape[2:])
        rel_o = rel.reshape(n * 2, nq, -1)
        h_o = h[:, other].reshape(n * 2)
        x_new, converged, _, folded = invert_deformed_maps(
            geometry_element,
            jac_o,
            def_o,
            rel_o,
            x_affine_other.reshape(n * 2, nq, tdim),
            h_o,
            tolerance=tolerance,
            max_iterations=max_iterations,
        )
        failed = ~converged
        if reject_folded:
            failed |= folded  # a preimage on a folded sheet is no inverse: continue instead
            folded[:] = False
        num_folded = int(folded.sum())
        # points where Newton failed keep the affine pull-back here; the caller continues
        # them from the affine map (all chunks at once) and passes ``override`` back
        sides, at = np.nonzero(failed)
        x_new[sides, at] = x_other.reshape(n * 2, nq, tdim)[sides, at]
        failures = {
            "sides": sides,
            "points": at,
            "jac": jac_o[sides],
            "deformation": def_o[sides],
            "target": rel_o[sides, at],
            "start": x_affine_other.reshape(n * 2, nq, tdim)[sides, at],
            "affine": x_new[sides, at],
            "h": h_o[sides],
        }
        if override is not None:
            x_new[override[0], override[1]] = override[2]
        x_other = x_new.reshape(n, 2, nq, tdim)
    basis_other = element.tabulate(0, x_other.reshape(-1, tdim))[0, :, :, 0].reshape(n, 2, nq, nd)

    # Difference vectors d = [N^{(1)}, -N^{(2)}] at the points of T_1 and of T_2.
    diff = np.empty((n, 2, nq, 2 * nd))
    diff[:, 0, :, :nd] = basis_q
    diff[:, 0, :, nd:] = -basis_other[:, 0]
    diff[:, 1, :, :nd] = basis_other[:, 1]
    diff[:, 1, :, nd:] = -basis_q
    diff = diff.reshape(n, 2 * nq, 2 * nd)
    diff *= np.sqrt(w).reshape(n, 2 * nq, 1)
    matrices = np.matmul(diff.transpose(0, 2, 1), diff)
    matrices = 0.5 * (matrices + matrices.transpose(0, 2, 1))  # exactly symmetric
    return matrices, failures, num_folded


def compute_patch_matrices(
    element: Element,
    patches: BackgroundSpace | npt.NDArray[np.float64],
    cell_pairs: npt.NDArray[np.int32] | None = None,
    *,
    penalty_degree: int | None = None,
    quadrature_degree: int | None = None,
    deformation_values: npt.NDArray[np.float64] | None = None,
    max_newton_iterations: int = 20,
    newton_tolerance: float = 1e-13,
    chunk_size: int | None = None,
    reject_folded: bool = False,
    on_fold: Literal["one_sided", "affine"] = "one_sided",
) -> tuple[npt.NDArray[np.float64], PullBackReport]:
    r"""Local matrices of the direct ghost penalty :math:`J_s` on facet patches, and their report.

    For each patch :math:`\omega_F = T_1 \cup T_2` the matrix :math:`A_F` with
    :math:`J_s(u, v)|_{\omega_F} = v_F^T A_F u_F`, dofs ordered ``[dofs of T_1, dofs of
    T_2]``:

    .. math::
        A_F = \sum_{j=1,2}\sum_q w_q\,|\det DF_j(\hat x_q)|\; d_{j,q} d_{j,q}^T,\qquad
        d_{1,q} = [N(\hat x_q), -N(\hat x^{(2)}_q)],\quad
        d_{2,q} = [N(\hat x^{(1)}_q), -N(\hat x_q)],

    with :math:`(\hat x_q, w_q)` a Gauss rule on the reference cell and
    :math:`\hat x^{(o)}_q = F_o^{-1}(F_j(\hat x_q))` the reference point of the same
    physical point in the other cell, where the P^k basis :math:`N` is evaluated outside
    the reference cell (the polynomial extension :math:`\mathcal{E}_o`).

    With ``deformation_values`` (the displacement :math:`D = \Theta_h - \mathrm{id}` at
    one time, a P^{q_s} field of ``patches``) the patch is the deformed one: the maps are
    :math:`\Phi_j = F_j + D_j` (:math:`D_j` the polynomial of :math:`D` on :math:`T_j`),
    the weights carry :math:`|\det D\Phi_j|`, and :math:`\hat x^{(o)}_q =
    \Phi_o^{-1}(\Phi_j(\hat x_q))` is found by Newton, started at the affine pull-back
    and stopped at ``|residual| <= newton_tolerance * h_{T_o}``. Where that Newton fails,
    the pull-back is continued from the affine map
    (:func:`~dolfinx_st._inverse_map.continued_pull_back`); the points where that fails
    too lie where :math:`\Phi_o` folds (:math:`\det D\Phi_o = 0` between the affine and
    the deformed preimage), so :math:`\Phi_o^{-1}` does not exist there and
    :math:`\mathcal{E}_o u` is not defined on that part of :math:`\Phi_j(T_j)`. They are
    counted in the report (``failed_points``). With ``on_fold="one_sided"`` (default) the
    half :math:`\Phi_j(T_j)` of such a patch is left out and the other half is integrated
    alone, scaled to the measure of the patch:

    .. math::
        A_F = \frac{|\Phi_1(T_1)| + |\Phi_2(T_2)|}{|\Phi_o(T_o)|}
        \int_{\Phi_o(T_o)} (\mathcal{E}_j u - u_o)(\mathcal{E}_j v - v_o),

    which stays symmetric positive semi-definite, vanishes where :math:`u` is one function
    on the deformed patch (constants included), and, as :math:`\mathcal{E}_j u - u_o` is one
    polynomial on the (background) patch, controls it on all of :math:`\omega_F` by norm
    equivalence. Only where the other half fails too (or with ``on_fold="affine"``) the
    affine pull-back :math:`F_o^{-1}(\Phi_j(\hat x_q))` is used. In 3D these folds occur
    where :math:`T_j` is cut and :math:`T_o` lies in the neighbour layer of the FE
    blending, whose zero extension gives :math:`D_o` gradients
    :math:`\sim |D|/\varrho_{T_o}` (:math:`\varrho` the inradius): on thin (sliver)
    cells the polynomial extension of :math:`\Phi_o` folds over :math:`T_j`.

    Args:
        element: basix P^k element of :math:`u` (e.g. ``V.element.basix_element``).
        patches: A :class:`BackgroundSpace` (then ``cell_pairs`` is needed), or the
            vertex coordinates of the patches, shape ``(n, 2, tdim + 1, gdim)``, in the
            vertex order that the dof numbering of ``element`` refers to.
        cell_pairs: Local cell indices :math:`(T_1, T_2)`, shape ``(n, 2)``, e.g. from
            :func:`~dolfinx_st.discretisation.ghost_penalty.band_facets`; only with a
            :class:`BackgroundSpace`.
        penalty_degree: Spatial degree of the penalty rule on each cell. Default
            :math:`2k` (exact on the undeformed patch); with a deformation
            :math:`2k + d(q_s - 1)`. The paper's rule is ``penalty_degree=2 * k`` also on
            the deformed patch. The basix default rule of the smallest degree >= this with
            positive weights is used (the tetrahedron rules of degree 3, 7, 8 have a
            negative weight).
        quadrature_degree: Former name of ``penalty_degree`` (the same meaning).
        deformation_values: Dof values of :math:`D` in ``patches.vector_space``, shape
            ``(num_dofs, gdim)`` (ghosts included), or ``None`` for the undeformed patch.
        max_newton_iterations: Newton step limit of the deformed pull-back.
        newton_tolerance: Newton tolerance relative to the cell diameter.
        chunk_size: Patches per vectorised chunk; default keeps each chunk array below
            32 MiB.
        reject_folded: Where Newton converges to a preimage at which :math:`\det D\Phi_o`
            has the wrong sign (a folded sheet of the extended map, often far outside
            the patch), treat the point as failed: continue from the affine map, else
            use the affine pull-back. Default ``False`` keeps today's values (such
            points are counted as ``folded_points``).
        on_fold: Where no pull-back exists: ``"one_sided"`` (default) integrates the patch
            over the other cell only (counted in ``one_sided_points``), ``"affine"`` uses
            the affine pull-back (the former behaviour).

    Returns:
        ``(matrices, report)``: the local matrices, shape ``(n, 2 ndofs, 2 ndofs)``,
        symmetric positive semi-definite (dimensionless reference measure times
        :math:`|\det D\Phi_j|`: units of volume), and the :class:`PullBackReport` (over all
        ranks with a deformation: the call is then collective). Failed points neither
        raise nor warn here: :meth:`PullBackReport.check` does that.

    Raises:
        ValueError: Inconsistent shapes or arguments.
    """
    data = _PatchData.create(element, patches, cell_pairs, deformation_values)
    data.set_rule(penalty_degree, quadrature_degree)
    data.tolerance, data.max_iterations = newton_tolerance, max_newton_iterations
    data.reject_folded = reject_folded
    if on_fold not in ("one_sided", "affine"):
        raise ValueError(f"on_fold must be 'one_sided' or 'affine', got {on_fold!r}")
    data.one_sided = on_fold == "one_sided"
    if max_newton_iterations < 0 or not newton_tolerance > 0:
        raise ValueError("max_newton_iterations must be >= 0 and newton_tolerance > 0")
    n = data.vertices.shape[0]
    chunk_size = data.chunk_size() if chunk_size is None else chunk_size
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    matrices = np.empty((n, 2 * element.dim, 2 * element.dim))
    num_folded = 0
    chunks = [(start, min(start + chunk_size, n)) for start in range(0, n, chunk_size)]
    failures = []
    for start, stop in chunks:
        chunk, chunk_failures, folded = data.matrices(slice(start, stop))
        matrices[start:stop] = chunk
        num_folded += folded
        if chunk_failures:
            chunk_failures["sides"] = chunk_failures["sides"] + 2 * start  # patch-global
            failures.append(chunk_failures)
    counts = np.array([0, 0, num_folded, 0], dtype=np.int64)  # failed, recovered, folded, 1-sided
    max_residual = 0.0
    failed: dict[str, npt.NDArray] = {}
    if failures:
        failed = {key: np.concatenate([f[key] for f in failures]) for key in failures[0]}
    if failed and failed["sides"].size:
        (counts[0], counts[1], counts[3]), max_residual = data.continue_failed(
            failed, chunks, matrices
        )
    if data.comm is not None:
        counts = data.comm.allreduce(counts, op=MPI.SUM)
        max_residual = data.comm.allreduce(max_residual, op=MPI.MAX)
    report = PullBackReport(
        failed_points=int(counts[0]),
        max_residual_over_h=float(max_residual),
        recovered_points=int(counts[1]),
        folded_points=int(counts[2]),
        one_sided_points=int(counts[3]),
    )
    return matrices, report


@dataclass
class _PatchData:
    """The patches of one :func:`compute_patch_matrices` call, their rule and Newton settings."""

    element: Element
    vertices: npt.NDArray[np.float64]
    geometry_element: Element | None = None
    cell_deformation: npt.NDArray[np.float64] | None = None
    comm: MPI.Comm | None = None
    points: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    weights: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    tolerance: float = 1e-13
    max_iterations: int = 20
    reject_folded: bool = False
    one_sided: bool = True

    @classmethod
    def create(
        cls,
        element: Element,
        patches: BackgroundSpace | npt.NDArray[np.float64],
        cell_pairs: npt.NDArray[np.int32] | None,
        deformation_values: npt.NDArray[np.float64] | None,
    ) -> _PatchData:
        """Vertices (and deformation dofs) of the patches, checked against ``element``."""
        tdims = {basix.CellType.triangle: 2, basix.CellType.tetrahedron: 3}
        if element.cell_type not in tdims:
            raise ValueError(f"element must be on triangles or tetrahedra, got {element.cell_type}")
        tdim = tdims[element.cell_type]
        if isinstance(patches, BackgroundSpace):
            if cell_pairs is None:
                raise ValueError("cell_pairs (n, 2) is needed with a BackgroundSpace")
            pairs = np.asarray(cell_pairs, dtype=np.int32).reshape(-1, 2)
            data = cls(element, patches.cell_vertices[pairs])
            if deformation_values is not None:
                values = np.asarray(deformation_values, dtype=np.float64)
                if values.shape != (patches.num_dofs, patches.gdim):
                    raise ValueError(
                        "deformation_values must have shape "
                        f"{(patches.num_dofs, patches.gdim)}, got {values.shape}"
                    )
                data.geometry_element = patches.element
                data.cell_deformation = values[patches.cell_dofs[pairs]]  # (n, 2, ngdofs, gdim)
                data.comm = patches.mesh.comm
        else:
            if cell_pairs is not None:
                raise ValueError("cell_pairs is only used with a BackgroundSpace")
            if deformation_values is not None:
                raise ValueError("deformation_values needs a BackgroundSpace (its P^{q_s} dofs)")
            data = cls(element, np.asarray(patches, dtype=np.float64))
        vertices = data.vertices
        if vertices.ndim != 4 or vertices.shape[1:3] != (2, tdim + 1) or vertices.shape[3] != tdim:
            raise ValueError(
                f"patch vertices must have shape (n, 2, {tdim + 1}, {tdim}) for a "
                f"{element.cell_type.name} element, got {vertices.shape}"
            )
        return data

    def set_rule(self, penalty_degree: int | None, quadrature_degree: int | None) -> None:
        """The positive rule of the penalty degree (default :math:`2k + d(q_s - 1)`)."""
        if penalty_degree is not None and quadrature_degree is not None:
            if int(penalty_degree) != int(quadrature_degree):
                raise ValueError(
                    f"penalty_degree={penalty_degree} and quadrature_degree="
                    f"{quadrature_degree} name the same rule: pass only penalty_degree"
                )
        degree = penalty_degree if penalty_degree is not None else quadrature_degree
        if degree is None:
            degree = 2 * self.element.degree
            if self.geometry_element is not None:
                degree += self.vertices.shape[3] * (self.geometry_element.degree - 1)
        if int(degree) < 0:
            raise ValueError(f"penalty_degree must be >= 0 (the paper uses 2k), got {degree}")
        self.points, self.weights = _positive_quadrature(self.element.cell_type, int(degree))

    def chunk_size(self) -> int:
        """Patches per chunk that keep each per-chunk array below 32 MiB."""
        width = 2 * self.element.dim  # entries per point of the largest per-chunk arrays
        if self.geometry_element is not None:
            tdim = self.vertices.shape[3]
            width = max(width, (tdim + 1) * self.geometry_element.dim * tdim)
        return max(1, _CHUNK_ENTRIES // (2 * self.points.shape[0] * width))

    def matrices(
        self,
        patches: slice | npt.NDArray[np.intp],
        override: tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.float64]]
        | None = None,
        one_sided: npt.NDArray[np.intp] | None = None,
    ) -> tuple[npt.NDArray[np.float64], dict[str, npt.NDArray], int]:
        """:func:`_patch_matrices_chunk` of some of the patches."""
        return _patch_matrices_chunk(
            self.element,
            self.vertices[patches],
            self.points,
            self.weights,
            self.geometry_element,
            None if self.cell_deformation is None else self.cell_deformation[patches],
            tolerance=self.tolerance,
            max_iterations=self.max_iterations,
            reject_folded=self.reject_folded,
            override=override,
            one_sided=one_sided,
        )

    def continue_failed(
        self,
        failed: dict[str, npt.NDArray],
        chunks: list[tuple[int, int]],
        matrices: npt.NDArray[np.float64],
    ) -> tuple[tuple[int, int, int], float]:
        """Continue the points where Newton failed (all at once); recompute their patches.

        Returns:
            ``((failed, recovered, one_sided), max_residual)`` on this rank: the points
            where the continuation failed too (no pull-back exists), those where it found
            the pull-back, those of the first whose half of the patch is left out
            (:attr:`one_sided`, where the other half has a pull-back at every point; the
            rest keep the affine pull-back), and the largest residual / h of the affine
            pull-back at the failed points.
        """
        assert self.geometry_element is not None
        # Newton from the affine start failed: continue from the affine map, all at once
        x_cont, state = continued_pull_back(
            self.geometry_element,
            failed["jac"],
            failed["deformation"],
            failed["target"],
            failed["start"],
            failed["h"],
            tolerance=self.tolerance,
        )
        ok = state == 1
        # sides (2 p + j) with a point without pull-back: left out where the other half of
        # the patch has a pull-back everywhere
        bad_sides = np.unique(failed["sides"][~ok])
        if self.one_sided:
            dropped = bad_sides[~np.isin(bad_sides ^ 1, bad_sides)]
        else:
            dropped = bad_sides[:0]
        num_one_sided = int(np.isin(failed["sides"][~ok], dropped).sum())
        counts = (int(np.sum(~ok)), int(np.sum(ok)), num_one_sided)
        # the residual |Phi_o(X) - y| / h of the affine pull-back where it stays: how far
        # the point used is from a preimage
        affine = failed["affine"][~ok]
        values, _ = values_and_gradients(self.geometry_element, affine, failed["deformation"][~ok])
        residual = np.einsum("pgt,pt->pg", failed["jac"][~ok], affine) + values
        residual -= failed["target"][~ok]
        ratio = np.linalg.norm(residual, axis=1) / failed["h"][~ok]
        max_residual = float(ratio.max(initial=0.0))
        # recompute the patches with a continued pull-back point
        sides, qpoints, x_ok = failed["sides"][ok], failed["points"][ok], x_cont[ok]
        for start, stop in chunks:
            here = (sides >= 2 * start) & (sides < 2 * stop)
            drop = dropped[(dropped >= 2 * start) & (dropped < 2 * stop)]
            if not here.any() and not drop.size:
                continue
            patches_here = np.union1d(sides[here] // 2, drop // 2)
            local = np.searchsorted(patches_here, sides[here] // 2)
            override = (2 * local + sides[here] % 2, qpoints[here], x_ok[here])
            one_sided = 2 * np.searchsorted(patches_here, drop // 2) + drop % 2
            matrices[patches_here] = self.matrices(patches_here, override, one_sided)[0]
        return counts, max_residual


def patch_penalty_matrices(
    element: Element,
    patches: BackgroundSpace | npt.NDArray[np.float64],
    cell_pairs: npt.NDArray[np.int32] | None = None,
    *,
    on_newton_failure: Literal["raise", "affine", "affine_quiet"] = "raise",
    report: dict[str, float] | None = None,
    **options: Any,
) -> PenaltyMatrices:
    r""":func:`compute_patch_matrices` as an array that carries its report; failures raise or warn.

    The matrices :math:`A_F` of :func:`compute_patch_matrices` (``options`` are its keyword
    arguments), shape ``(n, 2 ndofs, 2 ndofs)``, as a :class:`PenaltyMatrices` array whose
    ``report`` is the :class:`PullBackReport` (``failed_points``, ... read it).

    Args:
        element: basix P^k element of :math:`u`.
        patches: A :class:`BackgroundSpace` or the patch vertices (see
            :func:`compute_patch_matrices`).
        cell_pairs: Local cell indices :math:`(T_1, T_2)`, shape ``(n, 2)``.
        on_newton_failure: ``"raise"`` (:class:`PatchNewtonError` on every rank) or
            ``"affine"``: use the affine pull-back :math:`F_o^{-1}(\Phi_j(\hat x_q))` at
            the points where :math:`\Phi_o` has no inverse (coarse meshes with large
            deformations), and raise a ``UserWarning`` (every rank) with the count and the
            largest residual (:meth:`PullBackReport.check`). ``"affine_quiet"``
            (deprecated: call :func:`compute_patch_matrices`, which returns the report and
            never warns): the same without the warnings.
        report: Deprecated (use the result's ``report``): filled with the report's fields.
        **options: Keyword arguments of :func:`compute_patch_matrices`.

    Returns:
        :class:`PenaltyMatrices` (collective with a deformation).

    Raises:
        ValueError: Inconsistent shapes or arguments.
        PatchNewtonError: With a deformation and ``on_newton_failure="raise"``, if no
            pull-back was found at some point of some rank (raised on every rank).
    """
    if on_newton_failure not in ("raise", "affine", "affine_quiet"):
        raise ValueError(f"on_newton_failure must be 'raise' or 'affine': {on_newton_failure!r}")
    if on_newton_failure == "affine_quiet" or report is not None:
        warnings.warn(
            "patch_penalty_matrices(on_newton_failure='affine_quiet') and report= are "
            "deprecated: compute_patch_matrices returns the matrices with their "
            "PullBackReport (dolfinx_st.discretisation.patch_matrices)",
            DeprecationWarning,
            stacklevel=2,
        )
    values, pull_back = compute_patch_matrices(element, patches, cell_pairs, **options)
    matrices = values.view(PenaltyMatrices)
    matrices.report = pull_back
    if report is not None:
        report.update(pull_back.as_dict())
    if on_newton_failure != "affine_quiet":
        pull_back.check(on_newton_failure, stacklevel=2)
    return matrices
