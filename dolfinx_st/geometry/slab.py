"""Time slabs I_n = (t_{n-1}, t_n] and the nodal Lagrange basis in time."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

__all__ = [
    "TimeSlab",
    "gauss_legendre",
    "gauss_lobatto_nodes",
    "roots_in_unit_interval",
    "time_slabs",
]


def gauss_lobatto_nodes(degree: int) -> npt.NDArray[np.float64]:
    r"""Gauss–Lobatto nodes on the reference time interval [0, 1].

    The nodes :math:`\tau_0 = 0 < \tau_1 < \dots < \tau_q = 1` contain both slab ends, so
    that :math:`\Theta_h` at :math:`t_n` is a stored node value: they are the nodes
    :math:`t_i` of the nodal time basis :math:`\ell_i` of eq. ``eq:decomp_phi_h``.

    Args:
        degree: Polynomial degree ``q_t >= 1``; ``q_t + 1`` nodes are returned.

    Returns:
        Nodes of shape ``(degree + 1,)`` in reference time ``tau``.
    """
    if degree < 1:
        raise ValueError(f"time degree must be >= 1, got {degree}")
    legendre = np.polynomial.legendre.Legendre.basis(degree)
    interior = np.sort(np.real(legendre.deriv().roots()))
    nodes = np.concatenate([[-1.0], interior, [1.0]])
    return 0.5 * (nodes + 1.0)


def gauss_legendre(num_points: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Gauss–Legendre rule on the reference time interval [0, 1].

    The one time rule of the package (time pieces of the space-time rules, interval facets
    in 2D, the sample times of dist*): exact for polynomials of degree ``2 num_points - 1``.

    Args:
        num_points: Number of points ``n >= 1``.

    Returns:
        ``(points, weights)`` of shapes ``(n,)`` and ``(n,)``; the weights sum to 1.
    """
    if num_points < 1:
        raise ValueError(f"a Gauss–Legendre rule needs >= 1 point, got {num_points}")
    g, w = np.polynomial.legendre.leggauss(int(num_points))
    return 0.5 * (g + 1.0), 0.5 * w


def roots_in_unit_interval(
    values: npt.NDArray[np.float64], nodes: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    r"""Real roots in (0, 1) of many polynomials given by their values at ``nodes``.

    Used for the vertex polynomials :math:`\tau \mapsto \phi^{lin}(v, t_{n-1} + \tau\Delta t)`
    (topology changes of :math:`\Omega^{lin}(t)` inside a slab). Batched companion-matrix
    eigenvalues; polynomials whose leading coefficients vanish are handled by degree
    reduction through a tiny regularisation (the spurious roots lie far outside [0, 1]).

    Args:
        values: Polynomial values of shape ``(num_polys, q + 1)`` at the ``q + 1`` nodes.
        nodes: Interpolation nodes of shape ``(q + 1,)`` in reference time.

    Returns:
        Array of shape ``(num_polys, q)``; roots in (0, 1) sorted ascending per row, NaN
        elsewhere.
    """
    values = np.atleast_2d(np.asarray(values, dtype=np.float64))
    num, npts = values.shape
    q = npts - 1
    if q == 0:
        return np.empty((num, 0))
    vandermonde = np.vander(nodes, q + 1, increasing=True)
    coeffs = np.linalg.solve(vandermonde, values.T).T  # (num, q+1), increasing powers
    scale = np.max(np.abs(coeffs), axis=1)
    scale = np.where(scale > 0, scale, 1.0)
    lead = coeffs[:, -1].copy()
    tiny = 1e-13 * scale
    small = np.abs(lead) < tiny
    lead[small] = np.where(lead[small] >= 0, tiny[small], -tiny[small])
    if q == 1:
        roots = (-coeffs[:, 0] / lead)[:, None]
    else:
        companion = np.zeros((num, q, q))
        companion[:, np.arange(1, q), np.arange(q - 1)] = 1.0
        companion[:, :, -1] = -coeffs[:, :q] / lead[:, None]
        eig = np.linalg.eigvals(companion)
        real = np.abs(eig.imag) <= 1e-10 * np.maximum(1.0, np.abs(eig.real))
        roots = np.where(real, eig.real, np.nan)
    identically_zero = np.all(values == 0.0, axis=1)
    roots[identically_zero] = np.nan
    inside = (roots > 0.0) & (roots < 1.0)
    roots = np.where(inside, roots, np.nan)
    return np.sort(roots, axis=1)


@dataclass(frozen=True)
class TimeSlab:
    r"""One time slab :math:`I_n = (t_{n-1}, t_n]` with the nodal time basis :math:`\ell_i`.

    Reference time :math:`\tau \in [0, 1]` maps to physical time
    :math:`t = t_{n-1} + \tau \Delta t`. The time nodes are Gauss–Lobatto, so
    :math:`t_0 = t_{n-1}` and :math:`t_{q_t} = t_n` (the nodal basis of eq.
    ``eq:decomp_phi_h``, Section ``sec:levelset_geometry``).

    Args:
        t_start: Start time :math:`t_{n-1}`.
        t_end: End time :math:`t_n > t_{n-1}`.
        time_degree: :math:`q_t \ge 1`.
        index: Slab number ``n`` (informative only).
    """

    t_start: float
    t_end: float
    time_degree: int
    index: int = 0
    tau: npt.NDArray[np.float64] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        """Validate the slab and build the reference time nodes."""
        if not (np.isfinite(self.t_start) and np.isfinite(self.t_end)):
            raise ValueError(f"time slab ends must be finite, got ({self.t_start}, {self.t_end})")
        if not self.t_end > self.t_start:
            raise ValueError(
                f"time slab has length {self.t_end - self.t_start} <= 0 "
                f"(t_start={self.t_start}, t_end={self.t_end}); give t_end > t_start"
            )
        if int(self.time_degree) != self.time_degree or self.time_degree < 1:
            raise ValueError(f"time degree q_t must be an integer >= 1, got {self.time_degree}")
        object.__setattr__(self, "time_degree", int(self.time_degree))
        object.__setattr__(self, "tau", gauss_lobatto_nodes(self.time_degree))

    @property
    def dt(self) -> float:
        r"""Slab length :math:`\Delta t = t_n - t_{n-1}`."""
        return self.t_end - self.t_start

    @property
    def num_nodes(self) -> int:
        """Number of time nodes ``q_t + 1``."""
        return self.time_degree + 1

    @property
    def time_nodes(self) -> npt.NDArray[np.float64]:
        r"""Physical time nodes :math:`t_i`, shape ``(q_t + 1,)``."""
        return self.t_start + self.tau * self.dt

    def to_reference(self, t: float | npt.ArrayLike) -> npt.NDArray[np.float64]:
        r"""Reference time :math:`\tau = (t - t_{n-1}) / \Delta t`."""
        return (np.asarray(t, dtype=np.float64) - self.t_start) / self.dt

    def to_physical(self, tau: float | npt.ArrayLike) -> npt.NDArray[np.float64]:
        r"""Physical time :math:`t = t_{n-1} + \tau \Delta t`."""
        return self.t_start + np.asarray(tau, dtype=np.float64) * self.dt

    def basis(self, tau: float | npt.ArrayLike) -> npt.NDArray[np.float64]:
        r"""Nodal Lagrange basis :math:`\ell_i(\tau)`, :math:`\ell_j(\tau_i) = \delta_{ij}`.

        Args:
            tau: Reference times, scalar or shape ``(n,)``.

        Returns:
            Values of shape ``(q_t + 1, n)`` (``(q_t + 1,)`` for scalar input).
        """
        tau_arr = np.asarray(tau, dtype=np.float64)
        x = np.atleast_1d(tau_arr)
        nodes = self.tau
        vals = np.ones((nodes.size, x.size))
        for i in range(nodes.size):
            for j in range(nodes.size):
                if j != i:
                    vals[i] *= (x - nodes[j]) / (nodes[i] - nodes[j])
        return vals[:, 0] if tau_arr.ndim == 0 else vals

    def basis_derivative(self, tau: float | npt.ArrayLike) -> npt.NDArray[np.float64]:
        r"""Derivative in *physical* time :math:`\partial_t \ell_i = \ell_i'(\tau)/\Delta t`.

        Args:
            tau: Reference times, scalar or shape ``(n,)``.

        Returns:
            Values of shape ``(q_t + 1, n)`` (``(q_t + 1,)`` for scalar input), units 1/time.
        """
        tau_arr = np.asarray(tau, dtype=np.float64)
        x = np.atleast_1d(tau_arr)
        nodes = self.tau
        n = nodes.size
        vals = np.zeros((n, x.size))
        for i in range(n):
            for m in range(n):
                if m == i:
                    continue
                term = np.full(x.size, 1.0 / (nodes[i] - nodes[m]))
                for j in range(n):
                    if j not in (i, m):
                        term *= (x - nodes[j]) / (nodes[i] - nodes[j])
                vals[i] += term
        vals /= self.dt
        return vals[:, 0] if tau_arr.ndim == 0 else vals


def time_slabs(
    t_end: float, num_slabs: int, time_degree: int, *, t_start: float = 0.0
) -> Iterator[TimeSlab]:
    """Uniform slabs ``I_1, ..., I_N`` covering ``[t_start, t_end]``.

    Args:
        t_end: Final time ``T``.
        num_slabs: Number of slabs ``N >= 1``.
        time_degree: :math:`q_t` of every slab.
        t_start: Initial time.

    Yields:
        :class:`TimeSlab` objects in order; the end of one is the start of the next.
    """
    if num_slabs < 1:
        raise ValueError(f"num_slabs must be >= 1, got {num_slabs}")
    edges = np.linspace(t_start, t_end, num_slabs + 1)
    for n in range(num_slabs):
        yield TimeSlab(float(edges[n]), float(edges[n + 1]), time_degree, index=n + 1)
