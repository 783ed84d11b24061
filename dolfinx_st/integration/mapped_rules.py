r"""Space-time rules pushed forward through :math:`\Theta_h`: volume and interface (Nanson).

.. math::
    \int_{I_n}\int_{\Omega_h(t)} f\,dy\,dt
    = \int_{I_n}\int_{\Omega^{lin}(t)} f(\Theta_h(x,t), t)\,|\det\nabla\Theta_h(x,t)|\,dx\,dt,

and on the mapped interface (Nanson's formula)
:math:`ds_y = |\det\nabla\Theta_h|\,|\nabla\Theta_h^{-T} n^{lin}|\,ds_x`.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from dolfinx_st.geometry.space import BackgroundSpace
from dolfinx_st.integration.rules import CellRule, InterfaceRule

__all__ = [
    "map_interface_rule",
    "map_rule",
]


def _mapped_jacobian(
    space: BackgroundSpace,
    rule: CellRule,
    basis_in_time: npt.NDArray[np.float64],
    deformation: npt.NDArray[np.float64],
    *,
    chunk: int = 1 << 15,
) -> tuple[tuple[npt.NDArray[np.intp], ...], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r""":math:`D(x, t)` and :math:`\nabla\Theta_h = I + \nabla D` where they differ from 0, I.

    Only cells with a nonzero :math:`D_i` dof are evaluated, and for per-cell points only
    those with a nonzero weight (padding is skipped), in chunks of ``chunk`` points.

    Returns:
        ``(index, displacement, jacobian)``: ``index`` selects the evaluated entries of a
        ``(n, p, ...)`` array (``(cells,)`` for shared points, ``(cells, points)``
        otherwise); :math:`D` and :math:`\nabla\Theta_h` there, of shapes
        ``(*selected, gdim)`` and ``(*selected, gdim, gdim)``.
    """
    tdim, gdim = space.tdim, space.gdim
    local = deformation[:, space.cell_dofs[rule.cells]]  # (T, n, ndofs, gdim)
    moved = np.any(local != 0.0, axis=(0, 2, 3))
    inverse_jacobians = space.inverse_jacobians[rule.cells]
    shared = rule.shared_points
    if shared is not None:
        c = np.flatnonzero(moved)
        loc = local[:, c]
        q = rule.points_per_time
        p = shared.shape[0]
        if (
            q
            and p % q == 0
            and np.array_equal(
                shared.reshape(-1, q, tdim), np.broadcast_to(shared[:q], (p // q, q, tdim))
            )
        ):
            # space-time tensor rule: the same q spatial points at every time, so D_i and
            # its gradient are tabulated at q points, not p = m q
            m = p // q
            tab = np.asarray(space.element.tabulate(1, shared[:q]))[..., 0]  # (1+tdim, q, ndofs)
            values = np.einsum("qa,tcag->tcqg", tab[0], loc, optimize=True)
            grads = np.einsum("kqa,tcag->tcqgk", tab[1:], loc, optimize=True)
            b = basis_in_time[:, c].reshape(basis_in_time.shape[0], c.size, m, q)[..., 0]
            disp = np.einsum("tcm,tcqg->cmqg", b, values).reshape(c.size, p, gdim)
            grad_ref = np.einsum("tcm,tcqgk->cmqgk", b, grads).reshape(c.size, p, gdim, tdim)
            jac = np.einsum("cpgk,cki->cpgi", grad_ref, inverse_jacobians[c]) + np.eye(gdim)
            return (c,), disp, jac
        tab = np.asarray(space.element.tabulate(1, shared))[..., 0]  # (1+tdim, p, ndofs)
        b = basis_in_time[:, c]  # (T, nc, p)
        values = np.einsum("pa,tcag->tcpg", tab[0], loc, optimize=True)
        grads = np.einsum("kpa,tcag->tcpgk", tab[1:], loc, optimize=True)
        disp = np.einsum("tcp,tcpg->cpg", b, values)
        grad_ref = np.einsum("tcp,tcpgk->cpgk", b, grads)
        jac = np.einsum("cpgk,cki->cpgi", grad_ref, inverse_jacobians[c]) + np.eye(gdim)
        return (c,), disp, jac
    cells, points = np.nonzero(moved[:, None] & (rule.weights != 0.0))
    disp = np.empty((cells.size, gdim))
    jac = np.empty((cells.size, gdim, gdim))
    for start in range(0, cells.size, chunk):
        part = slice(start, start + chunk)
        c, q = cells[part], points[part]
        tab = np.asarray(space.element.tabulate(1, rule.points[c, q].reshape(-1, tdim)))[..., 0]
        loc = np.einsum("tN,tNag->Nag", basis_in_time[:, c, q], local[:, c], optimize=True)
        disp[part] = np.einsum("Na,Nag->Ng", tab[0], loc)
        grad_ref = np.einsum("kNa,Nag->Ngk", tab[1:], loc)
        jac[part] = np.einsum("Ngk,Nki->Ngi", grad_ref, inverse_jacobians[c]) + np.eye(gdim)
    return (cells, points), disp, jac


def map_rule(
    space: BackgroundSpace,
    rule: CellRule,
    basis_in_time: npt.NDArray[np.float64],
    deformation: npt.NDArray[np.float64] | None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Push a rule on :math:`Q^{lin}` to :math:`Q_h`: points :math:`\Theta_h(x,t)` and weights.

    Args:
        space: Background space of the deformation.
        rule: Rule on reference cells.
        basis_in_time: :math:`\ell_i(\tau)` at the rule's times, shape ``(T, n, p)``.
        deformation: :math:`D_i` dof values, shape ``(T, num_dofs, gdim)``, or None for
            :math:`\Theta_h = \mathrm{id}`.

    Returns:
        ``(points, weights)``: physical points :math:`y = \Theta_h(x, t)` of shape
        ``(n, p, gdim)`` and weights times :math:`|\det\nabla\Theta_h|`, shape ``(n, p)``.
        Padding points (weight 0) stay at :math:`F_T(\hat x)`.
    """
    shared = rule.shared_points
    x = space.push_forward(rule.cells, rule.points if shared is None else shared)
    if deformation is None:
        return x, rule.weights
    index, disp, jac = _mapped_jacobian(space, rule, basis_in_time, deformation)
    x[index] += disp
    weights = np.array(rule.weights, dtype=np.float64)
    weights[index] *= np.abs(np.linalg.det(jac))
    return x, weights


def map_interface_rule(
    space: BackgroundSpace,
    rule: CellRule,
    basis_in_time: npt.NDArray[np.float64],
    deformation: npt.NDArray[np.float64] | None,
    normals: npt.NDArray[np.float64] | None = None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Push an interface rule to :math:`\partial\Omega_h(t) = \Theta_h(\partial\Omega^{lin}(t))`.

    Nanson's formula for the surface measure:

    .. math::
        ds_y = |\det\nabla\Theta_h(x,t)|\,|\nabla\Theta_h(x,t)^{-T} n^{lin}(x,t)|\,ds_x,

    with :math:`n^{lin}` the unit normal of the P1 interface piece (physical coordinates).

    Args:
        space: Background space of the deformation.
        rule: Interface rule, e.g. from :func:`interface_rule` or :func:`interface_rule_at`.
        basis_in_time: :math:`\ell_i(\tau)` at the rule's times, shape ``(T, n, p)``.
        deformation: :math:`D_i` dof values, shape ``(T, num_dofs, gdim)``, or None for
            :math:`\Theta_h = \mathrm{id}`.
        normals: :math:`n^{lin}`, shape ``(n, p, gdim)``; default ``rule.normals``.

    Returns:
        ``(points, weights)``: :math:`y = \Theta_h(x, t)`, shape ``(n, p, gdim)``, and the
        weights times the Nanson factor, shape ``(n, p)``.

    Raises:
        ValueError: No normals given and the rule has none.
    """
    x = space.push_forward(rule.cells, rule.points)
    if deformation is None:
        return x, rule.weights
    if normals is None:
        normals = rule.normals if isinstance(rule, InterfaceRule) else None
    if normals is None:
        raise ValueError("map_interface_rule needs the unit normals n^lin of the P1 pieces")
    index, disp, jac = _mapped_jacobian(space, rule, basis_in_time, deformation)
    x[index] += disp
    n = np.broadcast_to(normals, (*rule.weights.shape, space.gdim))[index]
    cofactor_normal = np.linalg.solve(np.swapaxes(jac, -1, -2), n[..., None])[..., 0]
    weights = np.array(rule.weights, dtype=np.float64)
    weights[index] *= np.abs(np.linalg.det(jac)) * np.linalg.norm(cofactor_normal, axis=-1)
    return x, weights
