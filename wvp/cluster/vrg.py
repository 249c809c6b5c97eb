"""Algorithm 1, Variational Region Growing: the triangle graph, seeding, growth and seed update."""

from __future__ import annotations

import heapq
import operator
from dataclasses import dataclass

import numpy as np

from ..core.settings import SEEDINGS
from ..mesh import Topology
from ..tolerances import tol

#: VRG stops when the mean squared seed-to-mean distance falls below ``DEFAULT_ERR × var(d)``.
DEFAULT_ERR = 1e-2


#: Most VRG rounds (grow + update) by default.
DEFAULT_MAX_ROUNDS = 4


#: Most times one triangle enters the growth queue (Algorithm 1: a triangle has three edge neighbours).
QUEUE_LIMIT = 3


@dataclass(frozen=True, eq=False)
class TriangleGraph:
    """Edge adjacency of a topology's triangles (built once per mesh).

    Attributes:
        offsets: int32 [T + 1], indices: int32 [nnz]: CSR of the triangles sharing an edge with each
            triangle (sorted; an edge shared by more than two triangles joins them all).
        pairs: int32 [P, 2], every adjacent pair once, ``pairs[:, 0] < pairs[:, 1]``.
        component: int32 [T], edge-connected component, numbered by lowest triangle.
        component_count: number of components.
        centroids: float64 [T, 3] or None: reference-pose triangle centroids (for seeding).
        triangles: int32 [T, 3] welded vertex ids; vertex_count: welded vertices (for vertex owners).
    """

    offsets: np.ndarray
    indices: np.ndarray
    pairs: np.ndarray
    component: np.ndarray
    component_count: int
    centroids: np.ndarray | None
    triangles: np.ndarray
    vertex_count: int


def triangle_graph(topo: Topology, reference_points=None) -> TriangleGraph:
    """The :class:`TriangleGraph` of ``topo``; ``reference_points`` ([points, 3]) adds the centroids."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    tri = topo.triangles.astype(np.int64)
    T = len(tri)
    directed = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    owner = np.tile(np.arange(T), 3)
    real = directed[:, 0] != directed[:, 1]  # a welded collapsed triangle's edge (a, a) joins nothing
    und = np.sort(directed[real], axis=1)
    _, edge = np.unique(und[:, 0] * topo.vertex_count + und[:, 1], return_inverse=True)
    incidence = coo_matrix((np.ones(len(edge)), (owner[real], edge.ravel())), shape=(T, int(edge.max(initial=-1)) + 1))
    incidence = incidence.tocsr()
    adjacency = (incidence @ incidence.T).tocoo()
    keep = adjacency.row != adjacency.col
    rows, cols = adjacency.row[keep], adjacency.col[keep]
    order = np.lexsort((cols, rows))
    rows, cols = rows[order], cols[order]
    offsets = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=T))])
    upper = rows < cols
    pairs = np.stack([rows[upper], cols[upper]], axis=1)
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(T, T))
    count, label = connected_components(graph, directed=False)
    # renumber components by their lowest triangle (connected_components already does, but say it here)
    first = np.full(count, T, dtype=np.int64)
    np.minimum.at(first, label, np.arange(T))
    rank = np.empty(count, dtype=np.int64)
    rank[np.argsort(first)] = np.arange(count)
    centroids = None
    if reference_points is not None:
        welded = _welded_reference(topo, reference_points)
        centroids = welded[topo.triangles].mean(axis=1)
    return TriangleGraph(offsets.astype(np.int32), cols.astype(np.int32), pairs.astype(np.int32),
                         rank[label].astype(np.int32), int(count), centroids, topo.triangles, topo.vertex_count)


def _welded_reference(topo: Topology, reference_points) -> np.ndarray:
    """float64 [vertex_count, 3] reference positions at the welded vertices (NaN/Inf rejected)."""
    ref = np.asarray(reference_points.numpy() if hasattr(reference_points, "numpy") else reference_points,
                     dtype=np.float64)
    if ref.ndim == 3 and ref.shape[0] == 1:
        ref = ref[0]
    if ref.shape != (topo.point_count, 3):
        raise ValueError(f"reference_points must have shape [{topo.point_count}, 3], got {ref.shape}")
    welded = ref[topo.weld_representative]
    if not np.all(np.isfinite(welded)):
        raise ValueError("reference_points have NaN or Inf values")
    return welded


def _whole(value, name: str, minimum: int) -> int:
    """``value`` as an int ≥ ``minimum`` (bools and floats refused), else a ValueError naming it."""
    try:
        whole = operator.index(value) if not isinstance(value, bool) else None
    except TypeError:
        whole = None
    if whole is None:
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if whole < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {whole}")
    return int(whole)


def _check_count(clusters, graph: TriangleGraph) -> int:
    T = len(graph.component)
    k = _whole(clusters, "clusters", 1)
    if k > T:
        raise ValueError(f"clusters ({k}) must not exceed the number of triangles ({T})")
    if k < graph.component_count:
        raise ValueError(
            f"clusters ({k}) must be at least the number of edge-connected shells ({graph.component_count}): "
            "every shell needs a seed"
        )
    return k


def _seeds_per_component(k: int, graph: TriangleGraph) -> np.ndarray:
    """int64 [components]: at least 1 each, at most the component's size, the rest by triangle count
    (largest remainder, ties lowest component)."""
    sizes = np.bincount(graph.component, minlength=graph.component_count).astype(np.int64)
    share = np.ones_like(sizes)
    extra = k - int(share.sum())
    if extra:
        room = sizes - 1
        quota = extra * room / max(int(room.sum()), 1)
        add = np.minimum(np.floor(quota).astype(np.int64), room)
        share += add
        left = k - int(share.sum())
        order = np.lexsort((np.arange(len(sizes)), -(quota - add)))
        while left:  # hand out the rest by remainder, skipping full components (k <= T bounds this)
            for c in order:
                if left and share[c] < sizes[c]:
                    share[c] += 1
                    left -= 1
    return share


def _initial_seeds(k: int, graph: TriangleGraph, seeding: str, cluster_seed) -> np.ndarray:
    share = _seeds_per_component(k, graph)
    order = np.argsort(graph.component, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(graph.component, minlength=graph.component_count))])
    rng = np.random.default_rng(cluster_seed) if seeding == "random" else None
    seeds = []
    for c in range(graph.component_count):
        members = order[starts[c]:starts[c + 1]]  # ascending triangle ids
        n = int(share[c])
        if seeding == "random":
            seeds.extend(rng.choice(members, size=n, replace=False).tolist())
            continue
        if graph.centroids is None:
            raise ValueError("farthest-point seeding needs the reference pose (triangle_graph(topo, reference_points))")
        p = graph.centroids[members]

        def squared(q, p=p):
            e = p - q
            return np.einsum("ij,ij->i", e, e)

        chosen = [int(np.argmax(squared(p.mean(axis=0))))]
        dist = squared(p[chosen[0]])
        for _ in range(n - 1):
            chosen.append(int(np.argmax(dist)))
            np.minimum(dist, squared(p[chosen[-1]]), out=dist)
        seeds.extend(members[chosen].tolist())
    return np.asarray(seeds, dtype=np.int64)


def _grow(neighbours: list, d: list, seeds: list, values: list, resolution: float) -> list:
    """One growth round of Algorithm 1 (step 2): the cluster of every triangle, Python list [T].
    ``neighbours`` [T] lists; a gap ``|d_i − D_j| ≤ resolution`` has priority 0."""
    T = len(d)
    label = [-1] * T
    last_tag = [-1] * T
    queued = [0] * T
    heap: list = []
    push, pop = heapq.heappush, heapq.heappop
    order = 0
    for j, s in enumerate(seeds):
        label[s] = j
    joined = [(s, j) for j, s in enumerate(seeds)]  # assigned, neighbours not pushed yet
    while joined:
        for i, j in joined:
            value = values[j]
            for n in neighbours[i]:
                if label[n] < 0 and last_tag[n] != j and queued[n] < QUEUE_LIMIT:
                    gap = d[n] - value
                    push(heap, (gap * gap if gap > resolution or -gap > resolution else 0.0, order, n, j))
                    order += 1
                    last_tag[n] = j
                    queued[n] += 1
        joined = []
        while heap:
            _, _, i, j = pop(heap)
            if label[i] < 0:
                label[i] = j
                joined = [(i, j)]
                break
    return label


def variational_region_growing(graph: TriangleGraph, features, *, clusters: int, seeding: str = "farthest",
                               cluster_seed=0, err: float = DEFAULT_ERR, max_rounds: int = DEFAULT_MAX_ROUNDS,
                               resolution: float | None = None):
    """Algorithm 1 (§4.2.3) as the module docstring states it.

    Args:
        graph: :func:`triangle_graph` of the mesh (with centroids for ``"farthest"`` seeding).
        features: float [T], ``d`` of Eq. 4.1 (finite).
        clusters: ``k``, 1 ≤ k ≤ T and at least one per edge-connected component.
        seeding: ``"farthest"`` (deterministic) or ``"random"`` (paper; ``cluster_seed`` seeds it).
        err: stop when the mean squared seed-to-mean distance is below ``err × var(d)`` (≥ 0).
        max_rounds: most grow + update rounds (≥ 1).
        resolution: feature gaps ``|d_i − D_j|`` at most this have priority 0 (default
            ``tol.deformation_range``; 0 keeps every float difference).

    Returns:
        ``(labels int32 [T], seeds int32 [k], values float64 [k], rounds, stop)``: the clusters of the
        last kept round's growth, the seeds and ``D_j`` of its update, the rounds kept, and what ended
        the loop: ``"err"``, ``"fixed"``, ``"max_rounds"`` or ``"degenerate"`` (see the module docstring).
    """
    d = np.asarray(features, dtype=np.float64)
    T = len(graph.component)
    if d.shape != (T,):
        raise ValueError(f"features must have shape [{T}] (one per triangle), got {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError(f"features have NaN or Inf at triangle {int(np.flatnonzero(~np.isfinite(d))[0])}")
    if seeding not in SEEDINGS:
        raise ValueError(f"seeding must be one of {SEEDINGS}, got {seeding!r}")
    if not err >= 0:
        raise ValueError(f"err must be >= 0, got {err}")
    max_rounds = _whole(max_rounds, "max_rounds", 1)
    resolution = tol.deformation_range if resolution is None else resolution
    if not resolution >= 0:
        raise ValueError(f"resolution must be >= 0, got {resolution}")
    k = _check_count(clusters, graph)
    seeds = _initial_seeds(k, graph, seeding, cluster_seed)
    values = d[seeds].copy()
    if len(graph.indices) == 3 * T and np.all(np.diff(graph.offsets) == 3):  # closed manifold: 3 each
        neighbours = graph.indices.reshape(T, 3).tolist()
    else:
        flat, bounds = graph.indices.tolist(), graph.offsets.tolist()
        neighbours = [flat[bounds[i]:bounds[i + 1]] for i in range(T)]
    d_list = d.tolist()
    threshold = err * float(d.var())
    index = np.arange(T)
    stop = "max_rounds"
    kept = None
    for rounds in range(1, int(max_rounds) + 1):
        labels = np.asarray(_grow(neighbours, d_list, seeds.tolist(), values.tolist(), float(resolution)),
                            dtype=np.int64)
        if kept is not None:
            owner = _owners(graph.triangles, graph.vertex_count, labels, k)
            if np.bincount(owner[owner >= 0], minlength=k).min() == 0:  # a cluster Eq. 4.2 cannot move
                labels, seeds, values = kept
                rounds -= 1
                stop = "degenerate"
                break
        counts = np.bincount(labels, minlength=k)
        means = np.bincount(labels, weights=d, minlength=k) / counts
        gap = (d - means[labels]) ** 2
        nearest = np.lexsort((index, gap, labels))
        first = np.concatenate([[True], labels[nearest][1:] != labels[nearest][:-1]])
        new_seeds = nearest[first]  # one per cluster, in cluster order
        error = float(np.mean((d[seeds] - means) ** 2))
        fixed = np.array_equal(new_seeds, seeds) and np.array_equal(means, values)
        seeds, values = new_seeds, means
        kept = labels, seeds, values
        if error < threshold or fixed:
            stop = "err" if error < threshold else "fixed"
            break
    return labels.astype(np.int32), seeds.astype(np.int32), values, rounds, stop


def _owners(triangles: np.ndarray, vertex_count: int, labels, count: int) -> np.ndarray:
    labels = np.asarray(labels, dtype=np.int64)
    v = triangles.astype(np.int64).ravel()
    c = np.repeat(labels, 3)
    key, votes = np.unique(v * count + c, return_counts=True)
    kv, kc = key // count, key % count
    order = np.lexsort((kc, -votes, kv))
    first = np.concatenate([[True], kv[order][1:] != kv[order][:-1]])
    out = np.full(vertex_count, -1, dtype=np.int32)
    out[kv[order][first]] = kc[order][first]
    return out
