"""Clusters of one mesh: VRG labels with their vertex owners, neighbour graph and bounding spheres."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..mesh import Topology, doubled_areas
from .vrg import (
    DEFAULT_ERR,
    DEFAULT_MAX_ROUNDS,
    TriangleGraph,
    _owners,
    _welded_reference,
    triangle_graph,
    variational_region_growing,
)

#: What :func:`build_clusters` does with enclaves (:func:`merge_enclaves`).
ENCLAVES = ("keep", "merge")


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


#: An enclave candidate (one neighbour) is merged when a push of the surface along its unit normals changes
#: the cluster's capped volume by less than this fraction of (its area × the push) (:func:`merge_enclaves`).
ENCLAVE_RESPONSE = 0.5


def _capped_responses(topo: Topology, reference_points, labels: np.ndarray, candidates) -> np.ndarray:
    """float64 [len(candidates)]: for each cluster, ``(dVol_c / dδ) / area_c`` on the reference pose, where
    every vertex moves by ``δ`` along its unit normal (:func:`wvp.geometry.vertex_normals`) and ``Vol_c`` is the
    cluster closed by its virtual caps (:func:`wvp.cluster.cluster_volumes`, a central difference). A closed
    surface or a cup whose loop's cap moves in its own plane answers 1; a disk whose cap moves with it (a lens)
    answers near 0 (a patch of a cylinder's side spanning ``θ`` radians: ``1 − sin θ / θ``)."""
    from ..geometry import vertex_normals
    from .volumes import cluster_loops, cluster_volumes

    welded = _welded_reference(topo, reference_points)
    double_area = doubled_areas(topo.triangles, welded)
    x = welded[topo.weld_map]
    push = vertex_normals(x, topo)[0][0].astype(np.float64)[topo.weld_map]
    out = np.zeros(len(candidates))
    for i, c in enumerate(candidates):
        alone = np.where(labels == c, 0, 1)  # the candidate as cluster 0; only its loops are needed
        area = 0.5 * float(double_area[alone == 0].sum())
        step = 1e-4 * np.sqrt(area)
        vol = cluster_volumes(np.stack([x + step * push, x - step * push]), topo, alone, 2,
                              loops=[cluster_loops(topo, alone, 1)[0], []])[:, 0]
        out[i] = (vol[0] - vol[1]) / (2.0 * step) / area if area > 0 else 0.0
    return out


def merge_enclaves(topo: Topology, reference_points, graph: TriangleGraph, labels, seeds, features):
    """Merge every enclave into the cluster around it: ``(labels int32 [T], seeds int32 [k'], values float64
    [k'])`` with ``k' = k − enclaves``, the clusters renumbered in their order, a host keeping its seed and
    taking the mean ``d`` of its merged triangles as its value.

    An enclave is a cluster with exactly one neighbour (its host), whose host has at least two, and whose
    capped volume does not answer a push along its own normals: less than :data:`ENCLAVE_RESPONSE` of its
    area (:func:`_capped_responses`, on the reference pose). That is a disk of the surface whose virtual cap
    over its one boundary loop moves with it, so its volume is a thin lens that no step of its own restores
    (docs/method.md §7, "Enclaves"): the lens VRG grows on the inside of a bend (0.05–0.34 on the 128×600
    elbow), a flat or polar cap (0–0.06). A limb's end, a cup, answers about 1 (0.97–0.99 on the thesis
    elbows) and is kept. One round on the VRG cluster graph; a shell (edge-connected component) that would be
    left with one cluster merges none.
    """
    lab = np.asarray(labels, dtype=np.int64)
    k = len(seeds)
    offsets, indices = _cluster_graph(graph, lab, k)
    degree = np.diff(offsets)
    host = np.arange(k)
    lonely = np.flatnonzero(degree == 1)
    candidates = lonely[degree[indices[offsets[lonely]]] >= 2]
    if len(candidates):
        enclave = candidates[_capped_responses(topo, reference_points, lab, candidates) < ENCLAVE_RESPONSE]
        # a shell keeps two clusters at least: where merging would leave it one, it merges none
        component = np.asarray(graph.component, dtype=np.int64)[np.asarray(seeds, dtype=np.int64)]
        left = np.bincount(component, minlength=graph.component_count) - np.bincount(
            component[enclave], minlength=graph.component_count)
        enclave = enclave[left[component[enclave]] >= 2]
        host[enclave] = indices[offsets[enclave]]
    kept = np.flatnonzero(host == np.arange(k))
    renumber = np.full(k, -1, dtype=np.int64)
    renumber[kept] = np.arange(len(kept))
    merged = renumber[host[lab]]
    d = np.asarray(features, dtype=np.float64)
    values = np.bincount(merged, weights=d, minlength=len(kept)) / np.bincount(merged, minlength=len(kept))
    return merged.astype(np.int32), np.asarray(seeds, dtype=np.int32)[kept], values


def build_clusters(topo: Topology, reference_points, features, *, clusters: int, seeding: str = "farthest",
                   cluster_seed=0, err: float = DEFAULT_ERR, max_rounds: int = DEFAULT_MAX_ROUNDS,
                   enclaves: str = "keep", graph: TriangleGraph | None = None) -> Clusters:
    """Cluster ``topo`` by the Eq. 4.1 features with VRG and derive the cluster graph, vertex owners,
    centres and radii (see the module docstring for every rule).

    Args:
        topo: the mesh topology.
        reference_points: [points, 3] reference pose, input point order (seeding, centres, radii).
        features: float [T], ``d`` (e.g. :func:`mean_deformation`).
        clusters, seeding, cluster_seed, err, max_rounds: as :func:`variational_region_growing`.
        enclaves: ``"keep"`` VRG's ``k`` clusters as grown (the thesis), or ``"merge"`` each enclave into its
            host (:func:`merge_enclaves`; ``CorrectionSettings.enclaves``: wvp mode's choice), leaving fewer.
        graph: a prebuilt :func:`triangle_graph` of ``topo`` (with centroids), to reuse across calls.

    Raises:
        ValueError: ``clusters`` < 1, > triangles or < edge-connected shells; bad features, seeding,
            err, max_rounds or enclaves; reference points of the wrong shape or not finite.
    """
    if enclaves not in ENCLAVES:
        raise ValueError(f"enclaves must be one of {ENCLAVES}, got {enclaves!r}")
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
    if enclaves == "merge":
        labels, seeds, values = merge_enclaves(topo, reference_points, graph, labels, seeds, features)
    return clusters_from_labels(topo, reference_points, labels, seeds=seeds, values=values, rounds=rounds,
                                stop=stop, graph=graph)


def clusters_from_labels(topo: Topology, reference_points, labels, *, seeds, values, rounds: int, stop: str,
                         graph: TriangleGraph | None = None) -> Clusters:
    """The :class:`Clusters` of given VRG results (``labels`` int [T], ``seeds`` int [k], ``values`` float
    [k]): the cluster graph, vertex owners, centres and radii derived as :func:`build_clusters` does (a
    clusters file read back, :mod:`wvp.cluster.files`).

    Raises:
        ValueError: labels of the wrong length, out of ``[0, k)``, or a cluster without triangles.
    """
    welded = _welded_reference(topo, reference_points)
    seeds = np.asarray(seeds, dtype=np.int32)
    k = len(seeds)
    lab = np.asarray(labels, dtype=np.int64)
    if lab.shape != (topo.triangle_count,) or (k and (lab.min() < 0 or lab.max() >= k)):
        raise ValueError(f"labels must be {topo.triangle_count} cluster ids in [0, {k})")
    if np.bincount(lab, minlength=k).min(initial=1) == 0:
        raise ValueError("every cluster needs at least one triangle")
    if graph is None:
        graph = triangle_graph(topo)
    labels = lab.astype(np.int32)
    values = np.asarray(values, dtype=np.float64)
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


def shot_clusters(topo: Topology, reference_points, frames, *, settings=None, chunk_frames: int = 16,
                  device=None) -> Clusters:
    """The clusters of ``method="local"`` for one shot, computed once per mesh: Eq. 4.1 over ``frames``
    ([F, points, 3], or an iterable of such chunks, streamed ``chunk_frames`` at a time) against
    ``reference_points`` with the settings' deformation measure, then :func:`build_clusters` with its
    ``clusters``, ``seeding``, ``cluster_seed`` and ``enclaves``.

    Args:
        settings: a :class:`wvp.CorrectionSettings` (default: the defaults).
    """
    from ..core.settings import CorrectionSettings
    from .features import mean_deformation

    s = settings if settings is not None else CorrectionSettings()
    d = mean_deformation(reference_points, frames, topo, measure=s.deformation_measure, chunk_frames=chunk_frames,
                         device=device)
    return build_clusters(topo, reference_points, d, clusters=s.clusters, seeding=s.seeding,
                          cluster_seed=s.cluster_seed, enclaves=s.enclaves)
