r"""Oswald averaging :math:`P_h^\Gamma` over a set of cells, MPI-aware (sum and count)."""

from __future__ import annotations

import dolfinx
import numpy as np
import numpy.typing as npt

__all__ = ["oswald_average"]


def oswald_average(
    index_map: dolfinx.common.IndexMap,
    cell_dofs: npt.NDArray[np.int32],
    cell_values: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    r"""Nodal mean of per-cell values at shared dofs: :math:`P_h^\Gamma` (``PhG_prop``).

    Every dof touched by one of the given cells gets the mean of the values of all those
    cells, over all ranks: contributions are summed on owned cells, moved to the owning
    rank by a reverse scatter, divided by the global count, and sent back to the ghosts.
    Dofs that no given cell touches get 0 (this is the extension :math:`\mathcal{E}_1`
    and :math:`\mathcal{E}_2` of the deformation).

    Args:
        index_map: Dof index map of the scalar space.
        cell_dofs: Dofs of the *owned* cells to average over, shape ``(n, num_nodes)``.
        cell_values: Per-cell nodal values, shape ``(n, num_nodes, m)``; ``m`` stacks
            any number of fields (e.g. time nodes times components) into one scatter.

    Returns:
        ``(averaged, count)`` of shapes ``(num_dofs, m)`` and ``(num_dofs,)`` (ghosts
        included and up to date).
    """
    m = cell_values.shape[2]
    size = index_map.size_local + index_map.num_ghosts
    accumulated = dolfinx.la.vector(index_map, bs=m + 1)
    data = accumulated.array.reshape(size, m + 1)
    data[:] = 0.0
    flat = cell_dofs.reshape(-1)
    flat_values = cell_values.reshape(-1, m)
    for j in range(m):
        data[:, j] = np.bincount(flat, weights=flat_values[:, j], minlength=size)
    data[:, m] = np.bincount(flat, minlength=size)
    accumulated.scatter_reverse(dolfinx.la.InsertMode.add)
    owned = data[: index_map.size_local]
    count = owned[:, m].copy()
    touched = count > 0
    owned[touched, :m] /= count[touched, None]
    accumulated.scatter_forward()
    return data[:, :m].copy(), data[:, m].copy()
