"""Cluster influence on vertices (Eq. 4.4, §4.4 Eq. 4.5): mean weights, influence weights and their blend."""

from __future__ import annotations

import numpy as np

INFLUENCE_MODES = ("paper", "falloff")


def cluster_mean_weights(weights, vertex_cluster, count: int) -> np.ndarray:
    """Eq. 4.4: float64 [F, k], ``DGV_c`` = mean of ``weights`` [F, V] (or [V]) over the vertices each
    cluster owns (``vertex_cluster``; 0 for a cluster that owns none)."""
    w = np.asarray(weights, dtype=np.float64)
    w = w[None] if w.ndim == 1 else w
    owner = np.asarray(vertex_cluster, dtype=np.int64)
    used = owner >= 0
    n = np.bincount(owner[used], minlength=count)
    sums = np.stack([np.bincount(owner[used], weights=row[used], minlength=count) for row in w])
    return sums / np.maximum(n, 1)


def cluster_weights_at_vertices(cluster_values, vertex_cluster) -> np.ndarray:
    """float64 [F, V]: every vertex takes its cluster's value (Eq. 4.4 mode); -1 vertices get 0."""
    vals = np.asarray(cluster_values, dtype=np.float64)
    vals = vals[None] if vals.ndim == 1 else vals
    owner = np.asarray(vertex_cluster, dtype=np.int64)
    return np.where(owner >= 0, vals[:, np.maximum(owner, 0)], 0.0)


def influence_weights(vertices, vertex_cluster, centres, radii, neighbour_offsets, neighbour_indices, *,
                      mode: str = "falloff"):
    """The §4.4 influence of the clusters on every vertex (reference pose, computed once).

    Args:
        vertices: float [V, 3] reference positions at the welded vertices.
        vertex_cluster: int [V] owner cluster (-1: no influence).
        centres: float [k, 3]; radii: float [k]; neighbour_offsets / neighbour_indices: the cluster graph.
        mode: ``"paper"`` (``dis_vi``, distance over the sum of distances) or ``"falloff"``.

    Returns:
        ``(offsets int32 [V + 1], cluster int32 [nnz], weight float64 [nnz])``: CSR of each vertex's counted
        candidates (own cluster first, then its neighbours in order) and weights summing to 1.
    """
    if mode not in INFLUENCE_MODES:
        raise ValueError(f"influence mode must be one of {INFLUENCE_MODES}, got {mode!r}")
    x = np.asarray(vertices, dtype=np.float64)
    owner = np.asarray(vertex_cluster, dtype=np.int64)
    centres = np.asarray(centres, dtype=np.float64)
    radii = np.asarray(radii, dtype=np.float64)
    noff = np.asarray(neighbour_offsets, dtype=np.int64)
    nidx = np.asarray(neighbour_indices, dtype=np.int64)
    used = np.flatnonzero(owner >= 0)
    own = owner[used]
    degree = noff[own + 1] - noff[own]
    # candidate list per used vertex: own cluster, then its neighbours
    per = degree + 1
    vtx = np.repeat(used, per)
    rank = np.arange(int(per.sum())) - np.repeat(np.cumsum(per) - per, per)
    own_rep = np.repeat(own, per)
    cand = np.where(rank == 0, own_rep, nidx[np.minimum(noff[own_rep] + rank - 1, max(len(nidx) - 1, 0))])
    dist = np.linalg.norm(x[vtx] - centres[cand], axis=1)
    counted = (rank == 0) | (dist < radii[cand])
    vtx, rank, cand, dist = vtx[counted], rank[counted], cand[counted], dist[counted]
    V = len(owner)
    if mode == "paper":
        raw = dist
    else:
        raw = np.clip(1.0 - dist / np.where(radii[cand] > 0, radii[cand], 1.0), 0.0, None) ** 2
        raw = np.where(radii[cand] > 0, raw, 0.0)
    total = np.bincount(vtx, weights=raw, minlength=V)
    count = np.bincount(vtx, minlength=V)
    if mode == "paper":  # all distances 0 (a vertex at its only centre): equal shares
        weight = np.where(total[vtx] > 0, raw / np.where(total > 0, total, 1.0)[vtx], 1.0 / count[vtx])
    else:  # all weights 0: the own cluster alone
        weight = np.where(total[vtx] > 0, raw / np.where(total > 0, total, 1.0)[vtx], (rank == 0) * 1.0)
    offsets = np.concatenate([[0], np.cumsum(count)])
    return offsets.astype(np.int32), cand.astype(np.int32), weight


def blend_weights(cluster_values, influence) -> np.ndarray:
    """Eq. 4.5: float64 [F, V], ``DGV_v = Σ_i w_vi DGV_i`` over the vertex's influence (from
    :func:`influence_weights`), divided by the frame's largest value (0 stays 0)."""
    offsets, cand, weight = (np.asarray(a) for a in influence)
    vals = np.asarray(cluster_values, dtype=np.float64)
    vals = vals[None] if vals.ndim == 1 else vals
    V = len(offsets) - 1
    vtx = np.repeat(np.arange(V), np.diff(offsets))
    out = np.stack([np.bincount(vtx, weights=weight * row[cand], minlength=V) for row in vals])
    top = out.max(axis=1, keepdims=True)
    return np.where(top > 0, out / np.where(top > 0, top, 1.0), 0.0)
