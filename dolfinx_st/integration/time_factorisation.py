r"""The time factorisation of space-time forms: spatial forms times time blocks.

The trial function at a time point is :math:`u = \sum_m \psi_m(\tau)\hat u_m` and its time
derivative :math:`\sum_m \psi'_m(\tau)\hat u_m`, with :math:`\psi_m` the Lagrange basis of
P^{k_t} on the Gauss–Lobatto nodes; the test function likewise. So a bilinear form at
:math:`\tau_j` is

.. math::
    a_j(u, v) = \sum_{p, q \in \{0, 1\}} \sum_{l, m} g^q_l(\tau_j) f^p_m(\tau_j)\,
    a_{pq}(\hat u_m, \hat v_l), \qquad f^0 = \psi,\ f^1 = \psi'\ \text{(trial)},\
    g^0, g^1\ \text{(test)},

and the space-time matrix block :math:`(l, m)` is :math:`\sum_{pq} W^{pq}_{lm} A_{pq}`
with the spatial matrices :math:`A_{pq}` and the time weights
:math:`W^{pq} = \sum_j \omega_j\Delta t\, g^q(\tau_j) \otimes f^p(\tau_j)`. The spatial
forms :math:`a_{pq}` are the blocks of one form on P^{k_s} with a few components (one ffcx
kernel, one assembly), so the kernels have size :math:`(n_d \cdot 2)^2` at most instead of
:math:`(n_d (k_t + 1))^2`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import fem

from dolfinx_st.geometry.slab import TimeSlab

__all__ = [
    "FactorisedForm",
    "TimeBasisConstants",
    "TimeFactorisation",
    "TimeTable",
    "time_basis",
    "time_block_weights",
]


@functools.cache
def _unit_slab(degree: int) -> TimeSlab:
    return TimeSlab(0.0, 1.0, degree)


def time_basis(degree: int, tau: npt.ArrayLike) -> tuple[npt.NDArray, npt.NDArray]:
    r"""Lagrange basis :math:`\psi_m(\tau)` of P^{k_t} (Gauss–Lobatto nodes) and :math:`\psi_m'`.

    Args:
        degree: :math:`k_t \ge 0`.
        tau: Reference times in [0, 1].

    Returns:
        Values and reference derivatives (per unit :math:`\tau`), each of shape
        ``(k_t + 1, len(tau))``.
    """
    tau = np.atleast_1d(np.asarray(tau, dtype=np.float64))
    if degree == 0:
        return np.ones((1, tau.size)), np.zeros((1, tau.size))
    slab = _unit_slab(degree)
    return slab.basis(tau), slab.basis_derivative(tau)


@dataclass(frozen=True)
class TimeTable:
    r"""The time points of one measure part of a slab and the values there.

    Attributes:
        tau: Reference times :math:`\tau_j`, ``(n_t,)``.
        t: Physical times :math:`t_j`, ``(n_t,)``.
        scale: Time weights :math:`\omega_j\Delta t` (1 for a measure at one time), ``(n_t,)``.
        psi: :math:`\psi_m(\tau_j)`, ``(n_t, k_t + 1)``.
        dpsi: :math:`\partial_t\psi_m(\tau_j)` (per unit time), ``(n_t, k_t + 1)``.
        geometry: :math:`\ell_i(\tau_j)` of :math:`\Theta_h`'s time basis, ``(n_t, q_t + 1)``.
        geometry_derivative: :math:`\partial_t\ell_i(\tau_j)`, ``(n_t, q_t + 1)``.
    """

    tau: npt.NDArray[np.float64]
    t: npt.NDArray[np.float64]
    scale: npt.NDArray[np.float64]
    psi: npt.NDArray[np.float64]
    dpsi: npt.NDArray[np.float64]
    geometry: npt.NDArray[np.float64]
    geometry_derivative: npt.NDArray[np.float64]

    @classmethod
    def make(
        cls,
        slab: TimeSlab,
        time_degree: int,
        tau: npt.NDArray[np.float64],
        scale: npt.NDArray[np.float64],
    ) -> TimeTable:
        """The table of the times ``tau`` of ``slab`` for P^{k_t}, ``k_t = time_degree``."""
        psi, dpsi = time_basis(time_degree, tau)
        return cls(
            tau=tau,
            t=np.asarray(slab.to_physical(tau), dtype=np.float64),
            scale=np.asarray(scale, dtype=np.float64),
            psi=np.ascontiguousarray(psi.T),
            dpsi=np.ascontiguousarray(dpsi.T / slab.dt),
            geometry=np.ascontiguousarray(slab.basis(tau).T),
            geometry_derivative=np.ascontiguousarray(slab.basis_derivative(tau).T),
        )


@dataclass(frozen=True)
class TimeBasisConstants:
    r"""The Constants of a time basis at the current time point: :math:`\psi_m`, :math:`\psi'_m`.

    Attributes:
        value: :math:`\psi_m(\tau_j)`, shape ``(k_t + 1,)``.
        derivative: :math:`\partial_t\psi_m(\tau_j)`, shape ``(k_t + 1,)``.
    """

    value: fem.Constant
    derivative: fem.Constant

    def assign(self, value: npt.ArrayLike, derivative: npt.ArrayLike) -> None:
        """Set both (arrays of shape ``(k_t + 1,)``)."""
        self.value.value[:] = value
        self.derivative.value[:] = derivative


@dataclass(frozen=True)
class FactorisedForm:
    """A blocked form split by :meth:`TimeFactorisation.split`.

    Attributes:
        form: The spatial form on the factors' blocks (P^{k_s} with ``size`` components).
        pairs: Its pairs ``(p, q)`` (trial factor, test factor; 0 value, 1 derivative).
        columns: Per pair its entry in the row-major ``size × size`` block (``size`` for a
            linear form).
    """

    form: ufl.Form
    pairs: list[tuple[int, int]]
    columns: list[int]


class TimeFactorisation:
    r"""The split of blocked forms of :math:`V_h^n` into spatial forms (module doc).

    Args:
        mesh: The background mesh.
        degree: :math:`k_s`.
        num_time_dofs: :math:`k_t + 1`.
        trial, test: The Constants through which the trial and the test function carry
            their time basis (:meth:`SpaceTimeFunctionSpace.trial_function`).
        scalar_space: P^{k_s} (the factor space of size 1).
    """

    def __init__(
        self,
        mesh: Any,
        degree: int,
        num_time_dofs: int,
        trial: TimeBasisConstants,
        test: TimeBasisConstants,
        scalar_space: fem.FunctionSpace,
    ):
        """Keep the bases; the factor spaces are made on first use."""
        self.mesh = mesh
        self.degree = degree
        self.num_time_dofs = num_time_dofs
        self.trial = trial
        self.test = test
        self._spaces: dict[int, fem.FunctionSpace] = {1: scalar_space}

    def factors(self, ufl_form: ufl.Form, rank: int) -> tuple[list[int], list[int]]:
        r"""The time factors of the trial and the test function that occur in a form.

        Factor 0 is the value :math:`\psi_m(\tau)`, factor 1 the derivative
        :math:`\partial_t\psi_m` (absent for :math:`k_t = 0`, where it is zero). Returns
        ``(trial, test)``, each a sorted list of the factors used (``trial`` empty for
        ``rank < 2``).
        """
        used = set(ufl_form.constants())

        def occurring(basis: TimeBasisConstants) -> list[int]:
            return [
                f
                for f, c in enumerate((basis.value, basis.derivative))
                if c in used and (f == 0 or self.num_time_dofs > 1)
            ]

        test = occurring(self.test)
        if rank < 2:
            return [], test
        return occurring(self.trial), test

    def factor_space(self, size: int) -> fem.FunctionSpace:
        """P^{k_s} with ``size`` components (1: the scalar space): the time factors' blocks."""
        if size not in self._spaces:
            self._spaces[size] = fem.functionspace(self.mesh, ("Lagrange", self.degree, (size,)))
        return self._spaces[size]

    def split(
        self, ufl_form: ufl.Form, rank: int, trial: list[int], test: list[int]
    ) -> FactorisedForm | None:
        r"""The spatial form of a blocked form, or None where it does not split.

        For a bilinear form the spatial form has :math:`n` = ``max(len(trial),
        len(test))`` components (dolfinx assembles square blocks only; component ``i`` of the
        trial function stands for :math:`f^{trial[i]}\hat u`, the components beyond the
        factors are unused). ``trial`` and ``test`` come from :meth:`factors` (the union
        over a form's parts, so that its parts share one block layout). The blocked
        arguments must enter through the space's ``trial_function`` and ``test_function``
        (and ``dt`` of them).
        """
        nt = self.num_time_dofs
        if not test or (rank == 2 and not trial):
            return None
        size = max(len(trial), len(test)) if rank == 2 else len(test)
        arguments = {a.number(): a for a in ufl_form.arguments()}
        sides = [(0, test, ufl.TestFunction, self.test)]
        if rank == 2:
            sides.append((1, trial, ufl.TrialFunction, self.trial))
        mapping: dict[Any, Any] = {}
        space = self.factor_space(size)
        for number, factors, argument, basis in sides:
            w = argument(space)
            components = [w] if size == 1 else [w[i] for i in range(len(factors))]
            mapping[arguments[number]] = ufl.as_vector(components + [0.0] * (nt - len(factors)))
            for f, constant in enumerate((basis.value, basis.derivative)):
                unit = [0.0] * nt
                if f in factors:
                    unit[factors.index(f)] = 1.0
                mapping[constant] = ufl.as_vector(unit)
        scalar = ufl.replace(ufl_form, mapping)
        if any(a.ufl_function_space() != space for a in scalar.arguments()):
            return None
        if rank == 1:
            return FactorisedForm(scalar, [(0, q) for q in test], list(range(len(test))))
        pairs = [(p, q) for q in test for p in trial]
        return FactorisedForm(
            scalar, pairs, [test.index(q) * size + trial.index(p) for p, q in pairs]
        )


def time_block_weights(
    table: TimeTable, pair: tuple[int, int], rank: int, j: int | None
) -> npt.NDArray[np.float64]:
    r"""Time factors of the spatial form of ``pair`` at time point ``j`` of a part.

    With :math:`f^0 = \psi`, :math:`f^1 = \partial_t\psi` (trial, ``pair[0]``) and
    :math:`g^0, g^1` (test, ``pair[1]``): :math:`g_j \otimes f_j`, shape
    ``(k_t + 1, k_t + 1)`` (rank 2), or :math:`g_j`, shape ``(k_t + 1,)`` (rank 1). For
    ``j = None`` (a steady part, assembled once with weight 1) the sum over the time points
    with the time weights, :math:`\sum_j \omega_j\Delta t\, g_j \otimes f_j`.
    """
    factors = (table.psi, table.dpsi)
    g = factors[pair[1]]
    if rank == 1:
        return table.scale @ g if j is None else g[j]
    f = factors[pair[0]]
    if j is None:
        return np.einsum("j,jl,jm->lm", table.scale, g, f)
    return np.outer(g[j], f[j])
