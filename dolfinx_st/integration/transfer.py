r"""Slab-to-slab transfer: :math:`u_h^{n-1,-}` at the quadrature points of the slab start.

The upwind coupling of a space-time DG method needs, on the start of slab :math:`I_n`, the
previous slab's solution at :math:`t_{n-1}`,

.. math::
    u_h^{n-1,-}(y) = \hat u^{n-1}\big((\Theta_h^{n-1}(\cdot, t_{n-1}))^{-1}(y),\ \tau = 1\big),
    \qquad y = \Theta_h^n(\hat x_q, t_{n-1}),

at every quadrature point :math:`\hat x_q` of :math:`\Omega_h^n(t_{n-1})`. With FE blending
the two mappings differ at :math:`t_{n-1}` on the cut cells and their neighbours (by
1e-3–1e-2 on circle_updown), so :math:`\hat u^{n-1}(\hat x_q, 1)` is not the value there; the
preimage is found on the same cell by Newton in reference coordinates
(:func:`~dolfinx_st._kernels.invert_deformed_maps`, the cell's polynomial extended where
:math:`y` lies just outside it). Where the two mappings coincide on a cell (every cell
with smooth blending) the preimage is :math:`\hat x_q` itself and no Newton runs: the value
is exact at the quadrature points, no projection error.

On the first slab the value is the initial datum :math:`u_0` at :math:`y`: a callable
``u0(x)`` (``x`` of shape ``(3, n)``) or a dolfinx Function on the background mesh (a
function of the physical point, evaluated by the affine pull-back of :math:`y` on the
quadrature point's cell, the cell polynomial extended where :math:`y` leaves it).

Build it with :meth:`SpaceTimeFunctionSpace.previous
<dolfinx_st.integration.space.SpaceTimeFunctionSpace.previous>`; its :attr:`SlabTransfer.value`
goes into forms on ``st.dOmega_start``. The previous solution is taken when
``st.update()`` moves to the next slab.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal

from mpi4py import MPI

import numpy as np
import numpy.typing as npt
from dolfinx import fem

from dolfinx_st._inverse_map import invert_deformed_maps

if TYPE_CHECKING:
    from dolfinx_st.integration.space import SpaceTimeFunction, SpaceTimeFunctionSpace

__all__ = ["SlabTransfer"]

InitialValue = Callable[[npt.NDArray[np.float64]], npt.ArrayLike] | fem.Function


class SlabTransfer:
    r"""The coefficient :math:`u_h^{n-1,-}` (:math:`u_0` first) on :math:`\Omega_h^n(t_{n-1})`.

    Args:
        space: The space-time space of the forms (and of ``u``).
        u: The solution :math:`u_h` whose slab-end value is carried to the next slab.
        initial: :math:`u_0`: a callable ``u0(x)`` with ``x`` of shape ``(3, n)`` returning
            ``(n,)`` values, or a scalar dolfinx Function on the background mesh (a function
            of the physical point, see the module docstring).
        on_failure: Where Newton does not find the preimage of a point (residual above
            1e-10 h): ``"warn"`` (default: the cell's affine start point is used there, the
            points are counted in :attr:`failures` and a ``RuntimeWarning`` names them) or
            ``"raise"`` (a ValueError on every rank).

    Attributes:
        value: The UFL coefficient (a quadrature dolfinx Function): use it in integrands
            on ``st.dOmega_start`` only.
        failures: Quadrature points of this rank in the current slab where the inverse map
            was not found (see :meth:`global_failures`).
        seconds: Wall time of the evaluations on this rank, summed since the last slab.
    """

    def __init__(
        self,
        space: SpaceTimeFunctionSpace,
        u: SpaceTimeFunction,
        initial: InitialValue,
        *,
        on_failure: Literal["warn", "raise"] = "warn",
    ):
        """Register the coefficient with ``space`` (values computed per slab on first use)."""
        if u.space is not space:
            raise ValueError(
                "st.previous(u, ...): u must be a function of the same SpaceTimeFunctionSpace "
                "(st.function()); build it from this space"
            )
        if on_failure not in ("warn", "raise"):
            raise ValueError(f"on_failure must be 'warn' or 'raise', got {on_failure!r}")
        if isinstance(initial, fem.Function):
            if initial.function_space.mesh is not space.mesh:
                raise ValueError(
                    "the initial Function must live on the background mesh of the mapping "
                    "(interpolate u0 into a Lagrange space of mapping.mesh)"
                )
            if initial.function_space.value_shape != ():
                raise ValueError("the initial Function must be scalar")
        elif not callable(initial):
            raise TypeError(
                f"initial must be a callable u0(x) (x of shape (3, n)) or a dolfinx Function, "
                f"got {type(initial).__name__}"
            )
        self.space = space
        self.u = u
        self.initial = initial
        self.on_failure = on_failure
        self.failures = 0
        self.max_residual_over_h = 0.0
        self.seconds = 0.0
        self._previous: dict[str, Any] | None = None
        self._end_time: float | None = None
        self._mismatch = 0.0
        self.value = space.quadrature_coefficient(self._evaluate, cache_key=self)

    # -- called by SpaceTimeFunctionSpace.update -------------------------------------
    def end_slab(self, old_slab: Any, old_deformations: npt.NDArray[np.float64]) -> None:
        r"""Keep :math:`\hat u(\cdot, 1)` and :math:`D^{n-1}(\cdot, 1)` of the slab just ended.

        ``old_deformations``: the dof values :math:`D_i` of the ended slab, shape
        ``(q_t + 1, num_dofs, gdim)``.
        """
        basis = old_slab.basis(np.array([1.0]))
        self._previous = {
            "deformation": np.einsum("im,idg->mdg", basis, old_deformations)[0],
            "top": self.u.values_at(1.0).copy(),
        }
        self._end_time = float(old_slab.t_end)

    def start_slab(self, new_deformations: npt.NDArray[np.float64]) -> None:
        r"""Take :math:`D^n(\cdot, 0)` of the new slab; check it starts where the last ended."""
        self.failures = 0
        self.max_residual_over_h = 0.0
        self.seconds = 0.0
        if self._previous is None or self._end_time is None:
            return
        slab = self.space.mapping.current_slab()
        if abs(slab.t_start - self._end_time) > 1e-12 * max(1.0, abs(slab.t_end)):
            raise ValueError(
                f"slab [{slab.t_start}, {slab.t_end}] does not start where the last one ended "
                f"(t = {self._end_time}): st.previous carries u_h between consecutive slabs"
            )
        basis = slab.basis(np.array([0.0]))
        current = np.einsum("im,idg->mdg", basis, new_deformations)[0]
        self._previous["current"] = current
        self._mismatch = float(np.max(np.abs(current - self._previous["deformation"]), initial=0.0))

    # -- public --------------------------------------------------------------------------
    @property
    def is_initial(self) -> bool:
        """Whether the current slab is the first (the value is :math:`u_0`)."""
        return self._previous is None

    def slab_end_mismatch(self) -> float:
        r"""Slab-end mismatch of the mappings (all ranks, collective; 0 on the first slab).

        :math:`\|\Theta_h^{n-1}(\cdot, t_{n-1}) - \Theta_h^n(\cdot, t_{n-1})\|_\infty` over the
        dofs; zero with smooth blending, 1e-3–1e-2 with FE blending on circle_updown.
        """
        return float(self.space.mesh.comm.allreduce(self._mismatch, op=MPI.MAX))

    def global_failures(self) -> int:
        """:attr:`failures` summed over the ranks (collective)."""
        return int(self.space.mesh.comm.allreduce(self.failures, op=MPI.SUM))

    # -- evaluation ----------------------------------------------------------------------
    def _evaluate(self, cells, reference_points, physical_points, t):
        """Values ``(n, q)`` at the points of a part of ``st.dOmega_start``."""
        tic = time.perf_counter()
        try:
            slab = self.space.mapping.current_slab()
            if abs(t - slab.t_start) > 1e-12 * max(1.0, abs(slab.t_end)):
                raise ValueError(
                    f"st.previous(...) is u_h at t_(n-1) = {slab.t_start:g} and can only be "
                    f"integrated on st.dOmega_start, not at t = {t:g}"
                )
            if self._previous is None:
                return self._initial_values(cells, physical_points)
            return self._upwind_values(cells, reference_points, physical_points)
        finally:
            self.seconds += time.perf_counter() - tic

    def _initial_values(self, cells, physical_points) -> npt.NDArray[np.float64]:
        n, q, gdim = physical_points.shape
        if isinstance(self.initial, fem.Function):
            points = np.zeros((n * q, 3))
            points[:, :gdim] = physical_points.reshape(-1, gdim)
            values = self.initial.eval(points, np.repeat(cells, q).astype(np.int32))
            return np.asarray(values, dtype=np.float64).reshape(n, q)
        x = np.zeros((3, n * q))
        x[:gdim] = physical_points.reshape(-1, gdim).T
        values = np.asarray(self.initial(x), dtype=np.float64) + 0.0 * x[0]
        if not np.all(np.isfinite(values)):
            raise ValueError("the initial value u0 returned NaN or inf")
        return values.reshape(n, q)

    def _upwind_values(self, cells, reference_points, physical_points):
        prev = self._previous
        assert prev is not None
        n, q = physical_points.shape[:2]
        if n == 0:
            return np.zeros((0, q))
        gspace = self.space.mapping.space
        tdim = gspace.tdim
        cell_dofs = gspace.cell_dofs[cells]
        dofs_d = prev["deformation"][cell_dofs]  # (n, nd, gdim)
        xi = np.tile(reference_points, (n, 1, 1))  # (n, q, tdim)
        # where the two maps coincide on the cell (smooth blending everywhere, FE blending
        # away from the interface) the preimage is the reference point itself
        moved = np.flatnonzero(np.any(dofs_d != prev["current"][cell_dofs], axis=(1, 2)))
        if moved.size:
            target = physical_points[moved] - gspace.cell_vertices[cells[moved], 0][:, None]
            x, _, residual_over_h, _ = invert_deformed_maps(
                gspace.element,
                gspace.jacobians[cells[moved]],
                dofs_d[moved],
                target,
                xi[moved],
                gspace.cell_diameters[cells[moved]],
                tolerance=1e-13,
                max_iterations=20,
            )
            # 1e-13 h is the target; 1e-10 h where rounding stalls Newton above it
            ok = residual_over_h <= 1e-10
            bad = int(np.count_nonzero(~ok))
            if bad:
                worst = float(np.max(residual_over_h[~ok]))
                self.max_residual_over_h = max(self.max_residual_over_h, worst)
                message = (
                    f"slab transfer: the inverse of the previous mapping was not found at {bad} "
                    f"quadrature points of Omega_h(t_(n-1)) (largest residual {worst:.2e} h)"
                )
                if self.on_failure == "raise":
                    raise ValueError(message + "; refine the time step or use smooth blending")
                warnings.warn(
                    message + "; the cell's start point was used there",
                    RuntimeWarning,
                    stacklevel=2,
                )
            self.failures += bad
            xi[moved] = np.where(ok[..., None], x, xi[moved])
        xi = xi.reshape(n * q, tdim)
        cell_of = np.repeat(cells, q)
        uspace = self.space.space
        tab_u = uspace.element.tabulate(0, xi)[0, :, :, 0]  # (N, nd_u)
        values = np.einsum("mk,mk->m", tab_u, prev["top"][uspace.cell_dofs[cell_of]])
        return values.reshape(n, q)
