r"""A mesh distribution that balances the moving domain over the ranks at every time.

The work of a slab :math:`I_n` lives on the active cells :math:`\mathcal{T}^n` (cut or
inside at some time of the slab), a band that moves through the fixed background mesh.
A graph partition of the whole box balances cells, not that band: for a domain moving
along the cut between two ranks one rank owns most of :math:`\mathcal{T}^n` for part of
the run and each slab waits for it. :func:`rebalance_mesh` redistributes a mesh into
strips across one coordinate axis, with the strips' boundaries at quantiles of the
active-cell counts summed over sample times, and takes the axis whose strips are best
balanced at the sample times (for a domain moving along ``x``: strips across ``y``).
The mesh is never gathered: the quantiles come from histograms reduced over the ranks,
and the ghost cells (``GhostMode.shared_facet``) from the dual graph, as dolfinx's own
partitioners do.
"""

from __future__ import annotations

from mpi4py import MPI

import dolfinx
import dolfinx.graph
import dolfinx.mesh
import numpy as np
import numpy.typing as npt

from dolfinx_st._typing import SpaceTimeCallable
from dolfinx_st.geometry.levelset import evaluate_levelset

__all__ = ["active_cell_samples", "rebalance_mesh"]

_BINS = 4096
_INACTIVE_WEIGHT = 0.05  # per cell (one sample time counts 1): outside cells cost a little


def active_cell_samples(
    mesh: dolfinx.mesh.Mesh, levelset: SpaceTimeCallable, times: npt.ArrayLike
) -> npt.NDArray[np.bool_]:
    r"""Which owned cells meet :math:`\{\phi(\cdot, t_s) < 0\}` at sample times :math:`t_s`.

    A cell counts at :math:`t_s` if :math:`\phi < 0` at one of its vertices (cut or
    inside). Collective: a NaN from ``levelset`` raises on every rank.

    Returns:
        Shape ``(num_samples, num_owned_cells)``.
    """
    tdim = mesh.topology.dim
    owned = mesh.topology.index_map(tdim).size_local
    nv = tdim + 1
    dofs = mesh.geometry.dofmaps[0][:owned, :nv]
    gdim = mesh.geometry.dim
    vertices = mesh.geometry.x[:, :gdim]
    times = np.atleast_1d(np.asarray(times, dtype=np.float64))
    out = np.zeros((times.size, owned), dtype=np.bool_)
    for s, t in enumerate(times):
        values = evaluate_levelset(levelset, vertices, float(t), comm=mesh.comm)
        out[s] = np.any(values[dofs] < 0.0, axis=1)
    return out


def _strip_owners(
    comm: MPI.Comm, coordinate: npt.NDArray, weight: npt.NDArray, nparts: int
) -> npt.NDArray[np.int32]:
    """Owner rank per cell: strips of equal total ``weight`` along ``coordinate``."""
    lo = comm.allreduce(float(coordinate.min(initial=np.inf)), op=MPI.MIN)
    hi = comm.allreduce(float(coordinate.max(initial=-np.inf)), op=MPI.MAX)
    span = max(hi - lo, 1e-300)
    bins = np.minimum(((coordinate - lo) / span * _BINS).astype(np.int64), _BINS - 1)
    local = np.bincount(bins, weights=weight, minlength=_BINS)
    histogram = np.zeros(_BINS)
    comm.Allreduce(local, histogram, op=MPI.SUM)
    cumulative = np.cumsum(histogram)
    total = cumulative[-1]
    # strip r holds the bins whose cumulative weight is in (r/n, (r+1)/n] of the total
    strip_of_bin = np.minimum(
        (nparts * (cumulative - 0.5 * histogram) / max(total, 1e-300)).astype(np.int64), nparts - 1
    )
    return strip_of_bin[bins].astype(np.int32)


def _imbalance(comm: MPI.Comm, owners: npt.NDArray, active: npt.NDArray, nparts: int) -> float:
    """Time average of (largest rank load / mean rank load) of the active cells."""
    load = np.zeros((active.shape[0], nparts))
    for r in range(nparts):
        load[:, r] = active[:, owners == r].sum(axis=1)
    total = np.zeros_like(load)
    comm.Allreduce(load, total, op=MPI.SUM)
    mean = total.mean(axis=1)
    busy = mean > 0
    if not busy.any():
        return 1.0
    return float(np.mean(total[busy].max(axis=1) / mean[busy]))


def rebalance_mesh(
    mesh: dolfinx.mesh.Mesh,
    levelset: SpaceTimeCallable,
    t_start: float,
    t_end: float,
    *,
    num_samples: int = 17,
    threshold: float = 1.1,
    min_gain: float = 1.05,
    ghost_mode: dolfinx.mesh.GhostMode = dolfinx.mesh.GhostMode.shared_facet,
) -> tuple[dolfinx.mesh.Mesh, dict[str, float]]:
    r"""The same mesh, distributed so that every rank owns a like share of the moving band.

    The active cells of :math:`\{\phi(\cdot, t) < 0\}` are sampled at ``num_samples``
    times of :math:`[t_0, T]` (:func:`active_cell_samples`); for each coordinate axis the
    cells are split into ``comm.size`` strips of equal summed activity (plus a small
    weight for the other cells), and the axis with the smallest time-averaged imbalance
    (largest rank load / mean load of the active cells) is used. The mesh is returned as
    it is on one rank, where its imbalance is at most ``threshold``, or where the strips
    would not divide it by ``min_gain`` (strips have longer rank interfaces than a graph
    partition, so a nearly balanced mesh runs faster as given).

    Args:
        mesh: An affine simplicial mesh (any distribution).
        levelset: :math:`\phi(x, t)`, ``x`` of shape ``(3, n)``.
        t_start: Start of the run's time interval.
        t_end: Its end, ``t_end > t_start``.
        num_samples: Sample times (``>= 2``).
        threshold: Keep a distribution whose imbalance is at most this.
        min_gain: Keep it unless the strips divide its imbalance by at least this.
        ghost_mode: Ghost mode of the new mesh (the ghost penalty needs ``shared_facet``).

    Returns:
        ``(mesh, info)``: the redistributed mesh (same cells and vertices, new
        distribution and local numbering) and ``info`` with ``axis`` (the chosen axis),
        ``imbalance`` (its time-averaged imbalance, 1 is perfect),
        ``imbalance_before`` (that of the given distribution) and ``redistributed``
        (1.0 or 0.0; with 0.0 the mesh returned is ``mesh`` and ``axis`` is -1).
    """
    comm = mesh.comm
    if not t_end > t_start:
        raise ValueError(f"rebalance_mesh needs t_end > t_start, got [{t_start}, {t_end}]")
    if int(num_samples) < 2:
        raise ValueError(f"num_samples must be >= 2, got {num_samples}")
    nparts = comm.size
    tdim = mesh.topology.dim
    gdim = mesh.geometry.dim
    cell_map = mesh.topology.index_map(tdim)
    owned = cell_map.size_local
    times = np.linspace(t_start, t_end, int(num_samples))
    active = active_cell_samples(mesh, levelset, times)
    before = _imbalance(comm, np.full(owned, comm.rank), active, nparts)
    kept = {"axis": -1.0, "imbalance": before, "imbalance_before": before, "redistributed": 0.0}
    if nparts == 1 or before <= threshold:
        return mesh, kept
    nodes = mesh.geometry.dofmaps[0][:owned]
    midpoints = mesh.geometry.x[nodes, :gdim].mean(axis=1)
    weight = active.sum(axis=0) + _INACTIVE_WEIGHT
    best = None
    for axis in range(gdim):
        owners = _strip_owners(comm, midpoints[:, axis], weight, nparts)
        score = _imbalance(comm, owners, active, nparts)
        if best is None or score < best[0] - 1e-12:
            best = (score, axis, owners)
    assert best is not None
    score, axis, owners = best
    if score > before / min_gain:
        return mesh, kept

    # the input of create_mesh: owned cells (global node numbers) and owned nodes
    geometry_map = mesh.geometry.index_map()
    cells = geometry_map.local_to_global(nodes.ravel().astype(np.int32)).reshape(nodes.shape)
    x = np.ascontiguousarray(mesh.geometry.x[: geometry_map.size_local, :gdim])

    def partition(comm_, nparts_, graph, ghosting):
        # nodes of the dual graph are the local input cells, in order
        return _destinations(comm, owners, graph, ghosting)

    partitioner = dolfinx.mesh.create_cell_partitioner(partition, ghost_mode, 2)
    domain = mesh.ufl_domain()
    assert domain is not None
    new = dolfinx.mesh.create_mesh(
        comm,
        np.ascontiguousarray(cells, dtype=np.int64),
        domain,
        x,
        partitioner=partitioner,
    )
    info = {"axis": float(axis), "imbalance": score, "imbalance_before": before}
    return new, {**info, "redistributed": 1.0}


def _destinations(
    comm: MPI.Comm,
    owners: npt.NDArray[np.int32],
    graph: dolfinx.graph.AdjacencyList,
    ghosting: bool,
) -> dolfinx.graph.AdjacencyList:
    """Owner first, then the ranks of the facet neighbours' owners (ghosts)."""
    n = owners.size
    if not ghosting:
        return dolfinx.graph.adjacencylist(owners.astype(np.int32).reshape(-1, 1))._cpp_object
    sizes = np.array(comm.allgather(n), dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    offset = int(starts[comm.rank])
    links = np.asarray(graph.array, dtype=np.int64)
    link_offsets = np.asarray(graph.offsets, dtype=np.int64)
    local = (links >= offset) & (links < offset + n)
    neighbour_owner = np.full(links.size, -1, dtype=np.int64)
    neighbour_owner[local] = owners[links[local] - offset]
    # ask the ranks holding remote neighbours for their owners
    remote = np.flatnonzero(~local)
    holder = np.searchsorted(starts, links[remote], side="right") - 1
    requests = [links[remote][holder == r] for r in range(comm.size)]
    received = comm.alltoall(requests)
    answers = comm.alltoall(
        [owners[np.asarray(q, dtype=np.int64) - offset].astype(np.int64) for q in received]
    )
    for r in range(comm.size):
        neighbour_owner[remote[holder == r]] = answers[r]
    node_of_link = np.repeat(np.arange(n), np.diff(link_offsets))
    ghosts = np.unique(np.stack([node_of_link, neighbour_owner], axis=1), axis=0)
    ghosts = ghosts[ghosts[:, 1] != owners[ghosts[:, 0]]]
    # per node: its owner first, then its ghost ranks
    nodes = np.concatenate([np.arange(n), ghosts[:, 0]])
    is_ghost = np.concatenate([np.zeros(n, dtype=np.int8), np.ones(len(ghosts), dtype=np.int8)])
    order = np.lexsort((is_ghost, nodes))
    dest = np.concatenate([owners, ghosts[:, 1]])[order].astype(np.int32)
    dest_offsets = np.concatenate([[0], np.cumsum(np.bincount(nodes, minlength=n))])
    dest_offsets = dest_offsets.astype(np.int32)
    return dolfinx.graph.adjacencylist(dest, dest_offsets)._cpp_object
