"""Deformation clusters for local volume preservation (thesis Ch. 4, Appendix A), host-side NumPy/SciPy.

This package is the reference the device implementation of ``method="local"`` mirrors: it computes the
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

**Enclaves (wvp mode).** :func:`merge_enclaves`: a cluster with exactly one neighbour, whose neighbour
has two or more and whose capped volume answers a push along its normals with less than half its area (a
lens, not a cup such as a limb's end), is merged into that neighbour, unless its shell would be left with
one cluster (one round on the cluster graph; renumbered in order, hosts keep their seeds, values the mean
``d`` of the merged triangles). Its volume closed by a virtual cap is a thin lens that no step of its own
restores (docs/method.md §7). ``build_clusters(enclaves="merge")``;
``CorrectionSettings.enclaves`` is ``"merge"`` in wvp mode and ``"keep"`` in paper mode.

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

from .build import (
    ENCLAVES,
    Clusters,
    build_clusters,
    clusters_from_labels,
    merge_enclaves,
    shot_clusters,
    vertex_clusters,
)
from .features import FeatureAccumulator, mean_deformation
from .files import read_clusters, read_clusters_file, write_clusters
from .influence import (
    INFLUENCE_MODES,
    blend_weights,
    cluster_mean_weights,
    cluster_weights_at_vertices,
    influence_weights,
)
from .volumes import (
    VOLUME_MODES,
    cluster_loops,
    cluster_volume_change,
    cluster_volumes,
    smooth_volume_changes,
)
from .vrg import SEEDINGS, TriangleGraph, triangle_graph, variational_region_growing

__all__ = [
    "ENCLAVES",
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
    "clusters_from_labels",
    "influence_weights",
    "mean_deformation",
    "merge_enclaves",
    "read_clusters",
    "read_clusters_file",
    "shot_clusters",
    "smooth_volume_changes",
    "triangle_graph",
    "variational_region_growing",
    "vertex_clusters",
    "write_clusters",
]
