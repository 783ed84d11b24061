r"""Integration on :math:`Q^{lin}` and on the mapped space-time domain :math:`Q_h`.

Rules on cut and full cell-slabs, their push-forward through :math:`\Theta_h`, the
collective measures :math:`|Q_h|`, :math:`|\Omega_h(t)|`, :math:`|\partial\Omega_h(t)|`,
and UFL space-time forms assembled by dolfinx.
"""
