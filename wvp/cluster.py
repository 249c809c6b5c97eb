"""Deformation clusters for local volume preservation (thesis Ch. 4, Appendix A), host-side NumPy/SciPy.

This module is the reference the device implementation of ``method="local"`` mirrors: it computes the
clusters once per mesh and holds, as pure functions on arrays, every per-cluster formula of Ch. 4.
Vertex ids are welded ids (:class:`wvp.mesh.Topology`); triangle ids index ``topo.triangles``; point
arrays in input point order are ``[points, 3]`` or ``[frames, points, 3]`` in scene units.

Contracts, in thesis order:

**Eq. 4.1 — features.** ``d_i = (1/|M|) Σ_{t∈M} DG_t(i)``: the mean over the shot's frames ``M`` of
triangle ``i``'s deformation measure against the reference pose, the same measure as the
``deformation`` method (``‖Q‖_F``, Eq. 3.2, or the strain ``‖QᵀQ − I‖_F``), computed by the existing
deformation kernels (:mod:`wvp.kernels.deformation`). :class:`FeatureAccumulator` is fed frame chunks
and keeps only a float64 running sum per triangle, so a long cache never sits in memory.
(The thesis prints Eq. 4.1 per vertex; clustering uses the per-triangle value, as §4.2.3 does.)

**Algorithm 1 — Variational Region Growing** (:func:`variational_region_growing`), as the text of
§4.2.3 describes it; the printed pseudo-code of Appendix A inverts the loop test (``< Err or``), clears
the assigned set only once and never marks the seeds assigned — those slips are *not* implemented:

1. seeds ``s_j`` (see *Seeding*); round 1 uses ``D_j = d_{s_j}``;
2. grow (``D_j`` fixed during the round): every triangle unassigned except the seeds, which belong to
   their cluster and are never queued; each seed pushes its unassigned edge neighbours into one global
   priority queue with priority ``(d_i − D_j)²`` and tag ``j``; pop the minimum (ties: first pushed
   first, so equal priorities grow breadth-first); an assigned triangle is skipped, an unassigned one
   joins its tag's cluster and pushes its unassigned neighbours with that tag; a triangle is queued at
   most 3 times; the round ends when the queue is empty. A second entry for the same triangle and tag
   would carry the same priority behind the first, so it is never pushed (the result is unchanged);
3. update: ``D_j`` = mean ``d`` over cluster ``j``; the new seed is the cluster's triangle nearest
   ``D_j`` (ties: lowest id); ``D_j`` is *not* reset to the new seed's value — it is the next round's
   growth value;
4. repeat 2–3 until ``E = (1/k) Σ_j (d_{seed_j} − D_j)² < err · var(d)``, with ``seed_j`` the seed that
   round grew from and ``D_j`` the updated mean (the Lloyd reading: the seeds stand for their clusters),
   or the seeds and values repeat exactly (a fixed point), or ``max_rounds`` rounds ran.

Choices the thesis leaves open, all wvp's:

- ``err`` is relative to the variance of ``d`` over the triangles, so it is scale-free; the default
  ``1e-2`` stops once the seeds sit, in the mean square, within a tenth of a standard deviation of ``d``
  from their cluster means. ``max_rounds`` defaults to 4.
- Priorities below the measure's noise are equal: a gap ``|d_i − D_j| ≤ resolution`` (default
  ``tol.deformation_range``, the DG spread wvp already treats as constant) has priority 0. Rigidly moving
  parts have ``d`` equal up to float32 noise (``‖Q‖_F = √3 ± 4e-6``); without this the cluster whose
  value happens to be nearest that noise floods all of them and the others keep their seed alone.
- A round after the first that leaves a cluster owning no vertex (see *Vertex → cluster*) is discarded
  and ends the loop (``stop = "degenerate"``): Eq. 4.2 cannot move such a cluster. The update step's new
  seed, nearest ``D_j`` in value, often lies on the cluster's rim between two value populations, and the
  next growth leaves it a single triangle; on the thesis cylinders bent or twisted by LBS this happens in
  round 2, so the first growth is what is usually returned.

Every cluster is edge-connected (it only grows across edges), every triangle lies in exactly one
cluster (each edge-connected component has at least one seed and growth stops only when no unassigned
triangle borders an assigned one), and no cluster is empty (its seed stays in it).

**Seeding.** The ``k`` seeds are split over the edge-connected components (which refine the topology's
shells), at least one each, the rest in proportion to triangle count (largest remainder). ``k`` smaller
than the number of components is an error. ``"farthest"`` (default, deterministic): per component, the
triangle whose reference-pose centroid is farthest from the component's mean centroid, then repeatedly
the triangle farthest from the seeds chosen so far (Euclidean, ties lowest id) — the P-center seeding
the thesis mentions. ``"random"`` (the paper): distinct uniform triangles per component from
``numpy.random.default_rng(cluster_seed)``. Clusters are numbered by component (lowest triangle first),
then in seed order.

**The cluster graph.** Clusters ``a ≠ b`` are neighbours when a triangle of ``a`` shares an edge with a
triangle of ``b`` (CSR ``neighbour_offsets`` / ``neighbour_indices``, sorted). Neighbours always lie in
one shell.

**Vertex → cluster.** A vertex belongs to the cluster holding most of its triangles (ties: lowest
cluster id); a vertex no triangle uses gets -1. A cluster can own no vertex (a thin strip whose vertices
all lean to bigger neighbours): ``Clusters.vertex_counts`` says so.

**Centres and radii (§4.4).** ``centre_c`` = mean of the reference-pose positions of the vertices of the
cluster's triangles (every cluster has at least one triangle, so these are defined even where it owns no
vertex); ``radius_c`` = the largest distance from the centre to those vertices.

**Per-cluster volume (§4.3)** (:func:`cluster_volumes`). ``mode="paper"``: the sum of the thesis's prism
volume (Eq. 2.1, down to ``z = 0``) over the cluster's triangles; it changes when a cluster only
rotates. ``mode="wvp"``: the cluster closed by virtual caps — every boundary loop of the cluster
(found by :class:`wvp.mesh.Topology` on the cluster's triangles, as for open shells) fanned to the loop's
centroid — and the enclosed volume of that closed surface (float64 cones to the cluster's mean triangle
centroid). A rigid motion of the cluster leaves it unchanged, and where neighbouring clusters share a
whole loop (bands) their caps cancel, so the cluster volumes add up to the shell volume; where three
clusters meet they do not quite, and the shell-level constraint of the correction restores the rest.
``ΔV_c = Vol_c(reference) − Vol_c(frame)`` (:func:`cluster_volume_change`): positive when volume was lost.

**Eq. 4.3 — smoothing** (:func:`smooth_volume_changes`). ``S`` Jacobi rounds of
``ΔV_c ← (Σ_{j∈N_c} ΔV_j + ΔV_c) / (|N_c| + 1)``. It does not conserve the shell total ``Σ_{c∈s} ΔV_c``
when neighbour counts differ, so after the rounds the residual ``R_s`` (original minus smoothed total of
shell ``s``) is added back to the shell's clusters in proportion to their smoothed ``|ΔV_c|``
(``ΔV_c += R_s |ΔV_c| / Σ_{c∈s} |ΔV_c|``): a cluster that smoothing left at 0 still does not move; if
the whole shell smoothed to 0, the residual is shared equally.

**Eq. 4.4 — cluster weights** (:func:`cluster_mean_weights`). ``DGV_c = Σ_{v∈c} DGV_v / |c|`` over the
vertices the cluster owns (0 for a cluster that owns none); :func:`cluster_weights_at_vertices`
gives every vertex its cluster's value.

**§4.4, Eq. 4.5 — neighbour influence** (:func:`influence_weights`, then :func:`blend_weights`), on the
reference pose, computed once. The candidates for vertex ``v`` are its own cluster and that cluster's
neighbours; a candidate ``i`` counts when ``‖v − centre_i‖ < radius_i``; the own cluster always counts
(its farthest vertex fails the strict test). ``"paper"``: ``dis_vi = ‖v − centre_i‖ / Σ_j ‖v −
centre_j‖`` over the counted candidates (as printed — it weights far clusters more); ``"falloff"``
(wvp): ``w_vi ∝ (1 − ‖v − centre_i‖ / radius_i)²``, normalised to sum 1 (all-zero: the own cluster
alone). Then ``DGV_v = Σ_i dis_vi DGV_i`` (Eq. 4.5) and "normalised to unity": divided by the frame's
largest ``DGV_v`` (a scale, not a min–max shift: a shift would give the least influenced cluster zero
weight everywhere and leave its ``ΔV_c`` unrestorable); a frame whose largest value is 0 stays 0.
"""

from __future__ import annotations

import heapq
import operator
from dataclasses import dataclass

import numpy as np

from .mesh import Topology
from .tolerances import tol

__all__ = [
    "INFLUENCE_MODES",
    "SEEDINGS",
    "VOLUME_MODES",
    "Clusters",
    "FeatureAccumulator",
    "TriangleGraph",
    "blend_weights",
    "build_clusters",
    "cluster_loops",
    "cluster_mean_weights",
    "cluster_volume_change",
    "cluster_volumes",
    "cluster_weights_at_vertices",
    "influence_weights",
    "mean_deformation",
    "shot_clusters",
    "smooth_volume_changes",
    "triangle_graph",
    "variational_region_growing",
    "vertex_clusters",
]

SEEDINGS = ("farthest", "random")
VOLUME_MODES = ("wvp", "paper")
INFLUENCE_MODES = ("paper", "falloff")

#: VRG stops when the mean squared seed-to-mean distance falls below ``DEFAULT_ERR × var(d)``.
DEFAULT_ERR = 1e-2
#: Most VRG rounds (grow + update) by default.
DEFAULT_MAX_ROUNDS = 4
#: Most times one triangle enters the growth queue (Algorithm 1: a triangle has three edge neighbours).
QUEUE_LIMIT = 3


# --------------------------------------------------------------------------------------------- Eq. 4.1


class FeatureAccumulator:
    """Streamed Eq. 4.1: the per-triangle mean over frames of the DG measure against a fixed reference.

    Feed frame chunks with :meth:`add` (any chunk sizes, in any order); :meth:`mean` returns
    ``d`` float64 [T]. Only a float64 sum [T] and the reference inverses stay between chunks.

    Args:
        topo: the mesh topology.
        reference_points: [points, 3] (or [1, points, 3]) reference pose, input point order.
        measure: ``"frobenius"`` (‖Q‖_F, Eq. 3.2, the thesis) or ``"strain"`` (‖QᵀQ − I‖_F).
        device: Warp device for the measure kernels (default: the data's, else ``"cpu"``).
    """

    def __init__(self, topo: Topology, reference_points, *, measure: str = "frobenius", device=None):
        import warp as wp

        from .geometry import as_frames, device_topology, min_triangle_area, resolve_device
        from .kernels import deformation as dk

        if measure not in ("frobenius", "strain"):
            raise ValueError(f"measure must be 'frobenius' or 'strain', got {measure!r}")
        self.topo = topo
        self.device = resolve_device(device, reference_points)
        ref = as_frames(reference_points, topo.point_count, name="reference_points")
        if ref.shape[0] != 1:
            raise ValueError(f"reference_points must be one pose, got {ref.shape[0]} frames")
        self._dt = device_topology(topo, self.device)
        lay = self._dt.layout
        self._inverse = wp.zeros(lay.triangle_slot_count, dtype=wp.mat33, device=self.device)
        wp.launch(dk.reference_inverses, dim=lay.triangle_slot_count,
                  inputs=[self._dt.upload(ref), self._dt.triangle_slots, self._dt.triangle_of_slot,
                          min_triangle_area(topo, ref[0])],
                  outputs=[self._inverse], device=self.device)
        self._code = dk.MEASURE_STRAIN if measure == "strain" else dk.MEASURE_FROBENIUS
        real = lay.triangle_of_slot >= 0
        self._real_slots = np.flatnonzero(real)
        self._triangle = lay.triangle_of_slot[real]
        self._sum = np.zeros(topo.triangle_count, dtype=np.float64)
        self.frame_count = 0

    def add(self, frames) -> None:
        """Add the measures of ``frames`` ([points, 3] or [F, points, 3], input point order).

        Raises:
            ValueError: wrong shape, or NaN/Inf (naming the frame of the chunk).
        """
        import warp as wp

        from .geometry import as_frames
        from .kernels import deformation as dk

        arr = as_frames(frames, self.topo.point_count)
        dt = self._dt
        measure = wp.zeros((arr.shape[0], dt.layout.triangle_slot_count), dtype=wp.float32, device=self.device)
        wp.launch(dk.triangle_deformation_fixed, dim=measure.shape,
                  inputs=[dt.upload(arr), dt.triangle_slots, dt.triangle_of_slot, self._inverse, self._code],
                  outputs=[measure], device=self.device)
        per_slot = measure.numpy()[:, self._real_slots].sum(axis=0, dtype=np.float64)
        np.add.at(self._sum, self._triangle, per_slot)
        self.frame_count += arr.shape[0]

    def mean(self) -> np.ndarray:
        """``d`` float64 [T], Eq. 4.1. Raises ValueError before any frame was added."""
        if self.frame_count == 0:
            raise ValueError("no frames were added: Eq. 4.1 needs at least one frame")
        return self._sum / self.frame_count


def mean_deformation(reference_points, points, topo: Topology, *, measure: str = "frobenius",
                     chunk_frames: int = 16, device=None) -> np.ndarray:
    """Eq. 4.1 over ``points`` ([F, points, 3] array, or an iterable of such chunks), ``chunk_frames``
    frames at a time. Returns float64 [T]."""
    chunk_frames = _whole(chunk_frames, "chunk_frames", 1)
    acc = FeatureAccumulator(topo, reference_points, measure=measure, device=device)
    chunks = [points] if isinstance(points, np.ndarray) or hasattr(points, "numpy") else points
    for chunk in chunks:
        arr = chunk.numpy() if hasattr(chunk, "numpy") else np.asarray(chunk)
        arr = arr[None] if arr.ndim == 2 else arr
        for start in range(0, arr.shape[0], chunk_frames):
            acc.add(arr[start:start + chunk_frames])
    return acc.mean()


# ------------------------------------------------------------------------------------ triangle graph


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


# ------------------------------------------------------------------------------------ Algorithm 1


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


# ------------------------------------------------------------------------------------ the clusters


@dataclass(frozen=True, eq=False)
class Clusters:
    """The clusters of one mesh and the per-cluster arrays Ch. 4 needs (built once, reused per chunk).

    Attributes:
        count: ``k``.
        labels: int32 [T], cluster of every triangle.
        seeds: int32 [k], seed triangles after the last update; values: float64 [k], ``D_j``.
        rounds, stop: VRG rounds kept and what ended them (see :func:`variational_region_growing`).
        shell: int32 [k], topology shell of each cluster.
        triangle_counts: int32 [k].
        neighbour_offsets: int32 [k + 1], neighbour_indices: int32 [nnz]: the cluster graph (CSR, sorted).
        vertex_cluster: int32 [vertex_count], owner cluster of each welded vertex (-1: no triangle).
        vertex_counts: int32 [k], vertices each cluster owns.
        centres: float64 [k, 3], radii: float64 [k]: influence spheres on the reference pose.
    """

    count: int
    labels: np.ndarray
    seeds: np.ndarray
    values: np.ndarray
    rounds: int
    stop: str
    shell: np.ndarray
    triangle_counts: np.ndarray
    neighbour_offsets: np.ndarray
    neighbour_indices: np.ndarray
    vertex_cluster: np.ndarray
    vertex_counts: np.ndarray
    centres: np.ndarray
    radii: np.ndarray

    def neighbours(self, c: int) -> np.ndarray:
        """int32 [n]: the clusters sharing an edge with cluster ``c``."""
        return self.neighbour_indices[self.neighbour_offsets[c]:self.neighbour_offsets[c + 1]]


def vertex_clusters(topo: Topology, labels, count: int) -> np.ndarray:
    """int32 [vertex_count]: the cluster holding most of each vertex's triangles (ties: lowest id; -1 for
    a vertex no triangle uses)."""
    return _owners(topo.triangles, topo.vertex_count, labels, count)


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


def _cluster_graph(graph: TriangleGraph, labels: np.ndarray, k: int):
    a = labels[graph.pairs[:, 0]].astype(np.int64)
    b = labels[graph.pairs[:, 1]].astype(np.int64)
    cross = a != b
    key = np.unique(np.concatenate([a[cross] * k + b[cross], b[cross] * k + a[cross]]))
    rows, cols = key // k, key % k
    offsets = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=k))])
    return offsets.astype(np.int32), cols.astype(np.int32)


def _spheres(topo: Topology, welded: np.ndarray, labels: np.ndarray, k: int):
    key = np.unique(np.repeat(labels.astype(np.int64), 3) * topo.vertex_count + topo.triangles.ravel())
    c, v = key // topo.vertex_count, key % topo.vertex_count
    n = np.bincount(c, minlength=k)
    centres = np.stack([np.bincount(c, weights=welded[v, a], minlength=k) for a in range(3)], axis=1) / n[:, None]
    dist = np.linalg.norm(welded[v] - centres[c], axis=1)
    radii = np.zeros(k)
    np.maximum.at(radii, c, dist)
    return centres, radii


def build_clusters(topo: Topology, reference_points, features, *, clusters: int, seeding: str = "farthest",
                   cluster_seed=0, err: float = DEFAULT_ERR, max_rounds: int = DEFAULT_MAX_ROUNDS,
                   graph: TriangleGraph | None = None) -> Clusters:
    """Cluster ``topo`` by the Eq. 4.1 features with VRG and derive the cluster graph, vertex owners,
    centres and radii (see the module docstring for every rule).

    Args:
        topo: the mesh topology.
        reference_points: [points, 3] reference pose, input point order (seeding, centres, radii).
        features: float [T], ``d`` (e.g. :func:`mean_deformation`).
        clusters, seeding, cluster_seed, err, max_rounds: as :func:`variational_region_growing`.
        graph: a prebuilt :func:`triangle_graph` of ``topo`` (with centroids), to reuse across calls.

    Raises:
        ValueError: ``clusters`` < 1, > triangles or < edge-connected shells; bad features, seeding,
            err or max_rounds; reference points of the wrong shape or not finite.
    """
    welded = _welded_reference(topo, reference_points)
    if graph is None:
        graph = triangle_graph(topo, reference_points)
    elif graph.centroids is None:
        graph = TriangleGraph(graph.offsets, graph.indices, graph.pairs, graph.component,
                              graph.component_count, welded[topo.triangles].mean(axis=1), graph.triangles,
                              graph.vertex_count)
    labels, seeds, values, rounds, stop = variational_region_growing(
        graph, features, clusters=clusters, seeding=seeding, cluster_seed=cluster_seed, err=err,
        max_rounds=max_rounds)
    k = len(seeds)
    lab = labels.astype(np.int64)
    offsets, indices = _cluster_graph(graph, lab, k)
    owner = vertex_clusters(topo, lab, k)
    centres, radii = _spheres(topo, welded, lab, k)
    return Clusters(
        count=k, labels=labels, seeds=seeds, values=values, rounds=rounds, stop=stop,
        shell=topo.shell_of_triangle[seeds].astype(np.int32),
        triangle_counts=np.bincount(lab, minlength=k).astype(np.int32),
        neighbour_offsets=offsets, neighbour_indices=indices, vertex_cluster=owner,
        vertex_counts=np.bincount(owner[owner >= 0], minlength=k).astype(np.int32),
        centres=centres, radii=radii,
    )


# ------------------------------------------------------------------------------- per-cluster volume


def cluster_loops(topo: Topology, labels, count: int) -> list:
    """The boundary loops of every cluster: a list [k] of lists of int32 arrays (welded vertex ids), each
    loop running along its boundary edges as in the cluster's triangles, so the cap fan
    ``(centroid, loop[i+1], loop[i])`` faces outward (:class:`wvp.mesh.Topology`'s convention). A shell's
    own open boundary is part of the loops of the clusters along it."""
    labels = np.asarray(labels)
    out = []
    for c in range(count):
        tri = topo.triangles[labels == c]
        sub = Topology.from_faces(np.full(len(tri), 3), tri.ravel(), point_count=topo.vertex_count)
        out.append(list(sub.boundary_loops))
    return out


def _frames64(points, topo: Topology) -> np.ndarray:
    arr = np.asarray(points.numpy() if hasattr(points, "numpy") else points, dtype=np.float64)
    arr = arr[None] if arr.ndim == 2 else arr
    if arr.ndim != 3 or arr.shape[1:] != (topo.point_count, 3):
        raise ValueError(f"points must have shape [{topo.point_count}, 3] or [frames, {topo.point_count}, 3], "
                         f"got {arr.shape}")
    return arr[:, topo.weld_representative]


def cluster_volumes(points, topo: Topology, labels, count: int, *, mode: str = "wvp", loops=None) -> np.ndarray:
    """float64 [F, k]: the volume of every cluster in every frame (§4.3; module docstring for the modes).

    Args:
        points: [points, 3] or [F, points, 3], input point order.
        topo: the mesh topology; labels: int [T] clusters; count: ``k``.
        mode: ``"wvp"`` (closed by virtual caps) or ``"paper"`` (Eq. 2.1 prisms).
        loops: :func:`cluster_loops` of ``labels`` (``"wvp"``), computed when not given.
    """
    if mode not in VOLUME_MODES:
        raise ValueError(f"mode must be one of {VOLUME_MODES}, got {mode!r}")
    x = _frames64(points, topo)
    lab = np.asarray(labels, dtype=np.int64)
    if lab.shape != (topo.triangle_count,) or (len(lab) and (lab.min() < 0 or lab.max() >= count)):
        raise ValueError(f"labels must be [{topo.triangle_count}] cluster ids in [0, {count})")
    tri = topo.triangles
    out = np.zeros((x.shape[0], count))
    if mode == "wvp":
        if loops is None:
            loops = cluster_loops(topo, lab, count)
        members = [(c, loop) for c, per in enumerate(loops) for loop in per]
        length = np.array([len(loop) for _, loop in members], dtype=np.int64)
        if members:
            member = np.concatenate([loop for _, loop in members]).astype(np.int64)
            nxt = np.concatenate([np.roll(loop, -1) for _, loop in members]).astype(np.int64)
            loop_of = np.repeat(np.arange(len(members)), length)
            cap_cluster = np.array([c for c, _ in members], dtype=np.int64)[loop_of]
            starts = np.concatenate([[0], np.cumsum(length)[:-1]])
        size = np.maximum(np.bincount(lab, minlength=count), 1)
    for f, xf in enumerate(x):  # one frame at a time: memory stays O(T)
        a, b, c = xf[tri[:, 0]], xf[tri[:, 1]], xf[tri[:, 2]]
        if mode == "paper":
            prism = (a[:, 2] + b[:, 2] + c[:, 2]) * (
                (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / 6.0
            out[f] = np.bincount(lab, weights=prism, minlength=count)
            continue
        centroid = (a + b + c) / 3.0
        origin = np.stack([np.bincount(lab, weights=centroid[:, i], minlength=count) for i in range(3)],
                          axis=1) / size[:, None]
        o = origin[lab]
        cone = np.einsum("ti,ti->t", a - o, np.cross(b - o, c - o)) / 6.0
        out[f] = np.bincount(lab, weights=cone, minlength=count)
        if members:
            centre = np.add.reduceat(xf[member], starts, axis=0) / length[:, None]
            oc = origin[cap_cluster]
            fan = np.einsum("ti,ti->t", centre[loop_of] - oc, np.cross(xf[nxt] - oc, xf[member] - oc)) / 6.0
            out[f] += np.bincount(cap_cluster, weights=fan, minlength=count)  # (centroid, loop[i+1], loop[i])
    return out


def cluster_volume_change(reference_points, points, topo: Topology, labels, count: int, *,
                          mode: str = "wvp", loops=None) -> np.ndarray:
    """float64 [F, k]: ``ΔV_c = Vol_c(reference) − Vol_c(frame)`` for every frame of ``points``."""
    if mode == "wvp" and loops is None:
        loops = cluster_loops(topo, labels, count)
    ref = cluster_volumes(reference_points, topo, labels, count, mode=mode, loops=loops)
    if ref.shape[0] != 1:
        raise ValueError(f"reference_points must be one pose, got {ref.shape[0]} frames")
    return ref - cluster_volumes(points, topo, labels, count, mode=mode, loops=loops)


# ------------------------------------------------------------------------------- Eq. 4.3 – 4.5


def smooth_volume_changes(delta, neighbour_offsets, neighbour_indices, cluster_shell, smooth: int) -> np.ndarray:
    """Eq. 4.3, ``smooth`` Jacobi rounds, then each shell's total restored (module docstring).

    Args:
        delta: float [k] or [F, k], ``ΔV_c``.
        neighbour_offsets, neighbour_indices: the cluster graph (CSR).
        cluster_shell: int [k], shell of each cluster (the totals kept).
        smooth: ``S`` ≥ 0 (0 returns ``delta`` unchanged, as float64).

    Returns:
        float64, the shape of ``delta``.
    """
    smooth = _whole(smooth, "smooth", 0)
    dv = np.asarray(delta, dtype=np.float64)
    single = dv.ndim == 1
    dv = dv[None] if single else dv
    k = dv.shape[1]
    offsets = np.asarray(neighbour_offsets, dtype=np.int64)
    if offsets.shape != (k + 1,):
        raise ValueError(f"neighbour_offsets must have {k + 1} entries for {k} clusters, got {offsets.shape}")
    shell = np.asarray(cluster_shell, dtype=np.int64)
    degree = np.diff(offsets)
    rows = np.repeat(np.arange(k), degree)
    cols = np.asarray(neighbour_indices, dtype=np.int64)
    out = dv.copy()
    for _ in range(int(smooth)):
        total = out.copy()
        np.add.at(total.T, rows, out[:, cols].T)
        out = total / (degree + 1)
    if smooth:
        shells = int(shell.max()) + 1
        residual = np.zeros((dv.shape[0], shells))
        size = np.zeros((dv.shape[0], shells))
        np.add.at(residual.T, shell, (dv - out).T)
        np.add.at(size.T, shell, np.abs(out).T)
        members = np.bincount(shell, minlength=shells)
        share = np.where(size[:, shell] > 0, np.abs(out) / np.where(size > 0, size, 1.0)[:, shell],
                         1.0 / members[shell])
        out = out + residual[:, shell] * share
    return out[0] if single else out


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


def shot_clusters(topo: Topology, reference_points, frames, *, settings=None, chunk_frames: int = 16,
                  device=None) -> Clusters:
    """The clusters of ``method="local"`` for one shot, computed once per mesh: Eq. 4.1 over ``frames``
    ([F, points, 3], or an iterable of such chunks, streamed ``chunk_frames`` at a time) against
    ``reference_points`` with the settings' deformation measure, then :func:`build_clusters` with its
    ``clusters``, ``seeding`` and ``cluster_seed``.

    Args:
        settings: a :class:`wvp.CorrectionSettings` (default: the defaults).
    """
    from .core.settings import CorrectionSettings

    s = settings if settings is not None else CorrectionSettings()
    d = mean_deformation(reference_points, frames, topo, measure=s.deformation_measure, chunk_frames=chunk_frames,
                         device=device)
    return build_clusters(topo, reference_points, d, clusters=s.clusters, seeding=s.seeding,
                          cluster_seed=s.cluster_seed)
