"""Deformation clusters (thesis Ch. 4): Eq. 4.1 features, VRG, the cluster graph, per-cluster volumes,
Eq. 4.3–4.5 — each against an independent NumPy float64 transcription."""

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

import wvp
from wvp import cluster as cl
from wvp import scenes
from wvp.cluster import build as cl_build

SEGMENTS, RINGS = 32, 48


@pytest.fixture(scope="module")
def cylinder():
    pts, counts, idx = scenes.capped_cylinder(SEGMENTS, RINGS)
    return pts, wvp.Topology.from_faces(counts, idx, weld_points=pts)


@pytest.fixture(scope="module")
def elbow(cylinder):
    pts, topo = cylinder
    frames = scenes.lbs_bend(pts, frames=6, pivot="axis")
    return frames, cl.mean_deformation(pts, frames, topo)


def _bands(topo):
    """Three bands of the capped cylinder: side rows < 12 and the bottom cap, rows 12–29, rows ≥ 30 and
    the top cap (rows are rings of 2·SEGMENTS triangles, see scenes.capped_cylinder)."""
    side = SEGMENTS * (RINGS - 1)
    row = np.concatenate([np.arange(side) // SEGMENTS] * 2)
    labels = np.where(row < 12, 0, np.where(row < 30, 1, 2))
    return np.concatenate([labels, np.zeros(SEGMENTS, int), np.full(SEGMENTS, 2)])


def test_enclaves_merge_into_their_hosts(cylinder):
    """``merge_enclaves``: a one-neighbour cluster whose neighbour has two or more and whose capped volume does
    not answer a push along its normals (a lens) joins it: the flat caps cut from their bands and two patches
    inside the middle band come back to the three bands, renumbered in order (the first patch is cluster 0),
    hosts keeping their seeds, values the mean feature of the merged triangles. The bands themselves, a chain
    whose end bands (with their caps) are cups, stay three; a shell of two clusters keeps both; a bad
    ``enclaves`` is rejected, and the settings' choice is wvp mode's "merge", paper mode's "keep"."""
    pts, topo = cylinder
    bands = _bands(topo)
    side = SEGMENTS * (RINGS - 1)
    row = np.concatenate([np.arange(side) // SEGMENTS] * 2)
    column = np.concatenate([np.arange(side) % SEGMENTS] * 2)
    labels = bands + 1  # bands 1, 2, 3
    labels[2 * side:2 * side + SEGMENTS] = 4  # bottom cap: a flat disk, inside band 1's loop
    labels[2 * side + SEGMENTS:] = 5  # top cap
    patch = np.zeros(topo.triangle_count, bool)
    patch[:2 * side] = (row >= 18) & (row <= 20) & (column >= 4) & (column <= 7)
    labels[patch] = 0  # a patch of band 2 spanning π/4: a lens
    second = np.zeros(topo.triangle_count, bool)
    second[:2 * side] = (row >= 24) & (row <= 26) & (column >= 20) & (column <= 23)
    labels[second] = 6  # another in the same host
    seeds = np.array([np.flatnonzero(labels == c)[0] for c in range(7)])
    d = np.random.default_rng(3).random(topo.triangle_count)
    graph = cl.triangle_graph(topo)
    merged, kept_seeds, values = cl.merge_enclaves(topo, pts, graph, labels, seeds, d)
    np.testing.assert_array_equal(merged, bands)
    np.testing.assert_array_equal(kept_seeds, seeds[1:4])
    np.testing.assert_allclose(values, [d[bands == c].mean() for c in range(3)], rtol=1e-12)
    chain, _, _ = cl.merge_enclaves(topo, pts, graph, bands, seeds[1:4], d)
    np.testing.assert_array_equal(chain, bands)
    halves = np.where(np.concatenate([row, np.zeros(SEGMENTS, int), np.full(SEGMENTS, RINGS)]) < RINGS // 2, 0, 1)
    two, _, _ = cl.merge_enclaves(topo, pts, graph, halves, [0, len(halves) - 1], d)
    np.testing.assert_array_equal(two, halves)
    with pytest.raises(ValueError, match="enclaves must be one of"):
        cl.build_clusters(topo, pts, d, clusters=3, enclaves="drop")
    assert wvp.CorrectionSettings(method="local").enclaves == "merge"
    assert wvp.CorrectionSettings(method="local", mode="paper").enclaves == "keep"


def test_a_limbs_ends_are_not_enclaves(cylinder, elbow):
    """The 32×96 elbow with 4 clusters and the local method's strain features: the two limbs have one neighbour
    each but are cups (their capped volume answers a push), so all four stay (the topological rule alone
    merged both, leaving 2). The 32×48 elbow with 3 clusters and the Frobenius features of 6 frames: its two
    small clusters are lens-like, but merging both would leave the shell one cluster (the global method), so
    none is merged."""
    pts, topo = cylinder
    _, d_frobenius = elbow
    assert cl.build_clusters(topo, pts, d_frobenius, clusters=3, enclaves="merge").count == 3
    long, counts, idx = scenes.capped_cylinder(32, 96)  # 4 clusters: merging both limbs would leave 2
    long_topo = wvp.Topology.from_faces(counts, idx, weld_points=long)
    strain = cl.mean_deformation(long, scenes.lbs_bend(long, frames=8, pivot="axis"), long_topo, measure="strain")
    kept = cl.build_clusters(long_topo, long, strain, clusters=4, enclaves="keep")
    limbs = cl.build_clusters(long_topo, long, strain, clusters=4, enclaves="merge")
    assert limbs.count == 4 and np.diff(kept.neighbour_offsets).tolist().count(1) == 2
    np.testing.assert_array_equal(limbs.labels, kept.labels)


def _tet_volume(x, triangles):
    """Σ (1/6) a·(b×c) over ``triangles`` of float64 points ``x`` [V, 3]."""
    a, b, c = (x[triangles[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _deformed(points):
    """float64: bone 2 (z ≥ 5) moves rigidly, the joint is blended (LBS), the lower part is squashed."""
    w2, joint, width = scenes.bend_rig(points)
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    centre = np.array([0.0, 0.0, joint + 0.5 * width])
    moved = (points - centre) @ rot.T + centre + np.array([0.3, -0.2, 0.1])
    out = (1.0 - w2)[:, None] * points + w2[:, None] * moved
    squash = 1.0 + 0.2 * np.sin(points[:, 2]) * (points[:, 2] < joint)
    out[:, :2] *= squash[:, None]
    return out


def test_vrg_deterministic_connected_and_complete(cylinder, elbow):
    """Fixed seeding gives the same clusters twice; every triangle is in exactly one cluster, every cluster
    is non-empty and edge-connected, for both seedings."""
    pts, topo = cylinder
    _, d = elbow
    graph = cl.triangle_graph(topo, pts)
    adjacency = coo_matrix((np.ones(len(graph.pairs)), (graph.pairs[:, 0], graph.pairs[:, 1])),
                           shape=(topo.triangle_count,) * 2).tocsr()
    for seeding in cl.SEEDINGS:
        a = cl.build_clusters(topo, pts, d, clusters=14, seeding=seeding, cluster_seed=7)
        b = cl.build_clusters(topo, pts, d, clusters=14, seeding=seeding, cluster_seed=7, graph=graph)
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_array_equal(a.seeds, b.seeds)
        assert a.labels.min() == 0 and a.labels.max() == 13
        assert np.all(np.bincount(a.labels, minlength=14) > 0), np.bincount(a.labels)
        for c in range(14):
            members = np.flatnonzero(a.labels == c)
            assert a.labels[a.seeds[c]] == c
            n, _ = connected_components(adjacency[members][:, members], directed=False)
            assert n == 1, f"{seeding}: cluster {c} has {n} edge-connected pieces"


def test_every_shell_gets_a_cluster():
    """A mesh of two shells gets at least one cluster in each; fewer clusters than shells is an error."""
    p1, c1, i1 = scenes.capped_cylinder(8, 6)
    p2, c2, i2 = scenes.uv_sphere(8, 5, radius=0.5)
    pts = np.vstack([p1, p2 + [5.0, 0.0, 0.0]])
    topo = wvp.Topology.from_faces(np.concatenate([c1, c2]), np.concatenate([i1, i2 + len(p1)]), weld_points=pts)
    d = np.linspace(1.0, 2.0, topo.triangle_count)
    for k in (2, 5):
        for seeding in cl.SEEDINGS:
            c = cl.build_clusters(topo, pts, d, clusters=k, seeding=seeding)
            assert set(c.shell.tolist()) == {0, 1}, (k, seeding, c.shell)
            np.testing.assert_array_equal(c.shell[c.labels], topo.shell_of_triangle)
    with pytest.raises(ValueError, match="edge-connected shells"):
        cl.build_clusters(topo, pts, d, clusters=1)


def test_bad_arguments_rejected(cylinder):
    """k < 1, k > triangles, a non-integer k, S < 0 and other bad options raise a clear ValueError."""
    pts, topo = cylinder
    d = np.ones(topo.triangle_count)
    for k, text in ((0, ">= 1"), (topo.triangle_count + 1, "must not exceed"), (2.5, "integer")):
        with pytest.raises(ValueError, match=text):
            cl.build_clusters(topo, pts, d, clusters=k)
    with pytest.raises(ValueError, match="seeding"):
        cl.build_clusters(topo, pts, d, clusters=3, seeding="kmeans")
    with pytest.raises(ValueError, match="max_rounds"):
        cl.build_clusters(topo, pts, d, clusters=3, max_rounds=0)
    with pytest.raises(ValueError, match="err"):
        cl.build_clusters(topo, pts, d, clusters=3, err=-1.0)
    with pytest.raises(ValueError, match="features"):
        cl.build_clusters(topo, pts, d[:-1], clusters=3)
    with pytest.raises(ValueError, match="NaN"):
        cl.build_clusters(topo, pts, np.where(np.arange(len(d)) == 5, np.nan, d), clusters=3)
    with pytest.raises(ValueError, match="smooth"):
        cl.smooth_volume_changes(np.zeros(2), [0, 1, 2], [1, 0], [0, 0], -1)
    with pytest.raises(ValueError, match="mode"):
        cl.cluster_volumes(pts, topo, np.zeros(topo.triangle_count, int), 1, mode="cone")
    with pytest.raises(ValueError, match="influence mode"):
        cl.influence_weights(np.zeros((1, 3)), [0], np.zeros((1, 3)), [1.0], [0, 0], [], mode="gauss")


def test_streamed_features_equal_the_all_at_once_mean(cylinder):
    """Eq. 4.1 fed in chunks of 3, 5 and 2 frames equals the mean over all frames at once of ‖Q‖_F (and
    of ‖QᵀQ − I‖_F) from wvp.deformation_gradients, transcribed in NumPy."""
    pts, topo = cylinder
    frames = scenes.lbs_twist(pts, frames=10)
    q = wvp.deformation_gradients(pts, frames, topo).astype(np.float64)
    strain = np.einsum("ftji,ftjk->ftik", q, q) - np.eye(3)
    oracle = {"frobenius": np.sqrt((q ** 2).sum(axis=(2, 3))).mean(axis=0),
              "strain": np.sqrt((strain ** 2).sum(axis=(2, 3))).mean(axis=0)}
    for measure, want in oracle.items():
        acc = cl.FeatureAccumulator(topo, pts, measure=measure)
        for a, b in ((0, 3), (3, 8), (8, 10)):
            acc.add(frames[a:b])
        assert acc.frame_count == 10
        np.testing.assert_allclose(acc.mean(), want, rtol=0, atol=1e-5 * max(1.0, want.max()),
                                   err_msg=measure)
    with pytest.raises(ValueError, match="no frames"):
        cl.FeatureAccumulator(topo, pts).mean()


def test_cluster_graph_owners_centres_and_radii(cylinder):
    """On three bands: neighbours are the adjacent bands; a ring vertex between two bands (3 triangles in
    each) belongs to the lower band id; centres and radii are the mean and farthest of the bands' vertices."""
    pts, topo = cylinder
    labels = _bands(topo)
    graph = cl.triangle_graph(topo, pts)
    offsets, indices = cl_build._cluster_graph(graph, labels, 3)
    assert [indices[offsets[c]:offsets[c + 1]].tolist() for c in range(3)] == [[1], [0, 2], [1]]
    owner = cl.vertex_clusters(topo, labels, 3)
    ring12 = np.arange(12 * SEGMENTS, 13 * SEGMENTS)  # ring 12: rows 11 (band 0) and 12 (band 1)
    assert np.all(owner[ring12] == 0), owner[ring12]
    assert np.all(owner[ring12 + SEGMENTS] == 1)
    centres, radii = cl_build._spheres(topo, pts[topo.weld_representative], labels, 3)
    for c in range(3):
        verts = np.unique(topo.triangles[labels == c])
        want = pts[verts].mean(axis=0)
        np.testing.assert_allclose(centres[c], want, atol=1e-12)
        np.testing.assert_allclose(radii[c], np.linalg.norm(pts[verts] - want, axis=1).max(), atol=1e-12)


def test_rigid_cluster_keeps_its_volume(cylinder):
    """With virtual caps (mode "wvp") the band that moves rigidly while the rest deforms has ΔV_c = 0 to
    1e-9 in float64; the thesis's prism volume (mode "paper") sees a change, and the deformed bands do too."""
    pts, topo = cylinder
    labels = _bands(topo)
    x = _deformed(pts)
    wvp_dv = cl.cluster_volume_change(pts, x, topo, labels, 3, mode="wvp")[0]
    paper_dv = cl.cluster_volume_change(pts, x, topo, labels, 3, mode="paper")[0]
    assert abs(wvp_dv[2]) < 1e-9, wvp_dv
    assert abs(paper_dv[2]) > 1e-2, paper_dv
    assert abs(wvp_dv[0]) > 1e-2 and abs(wvp_dv[1]) > 1e-3, wvp_dv


def test_band_volumes_add_up_to_the_shell_volume(cylinder):
    """Bands closed by caps over their boundary loops add up to the shell's volume to 1e-9, closed or open
    (an uncapped tube, whose own loops are fanned to their centroids as for open shells)."""
    pts, topo = cylinder
    labels = _bands(topo)
    x = _deformed(pts)
    vols = cl.cluster_volumes(x, topo, labels, 3, mode="wvp")
    assert vols.shape == (1, 3)
    np.testing.assert_allclose(vols.sum(), _tet_volume(x, topo.triangles), rtol=0, atol=1e-9)

    side = topo.triangles[: 2 * SEGMENTS * (RINGS - 1)]
    tube = wvp.Topology.from_faces(np.full(len(side), 3), side.ravel(), point_count=topo.vertex_count)
    caps = []
    for loop in tube.boundary_loops:  # fan (centroid, loop[i+1], loop[i]), written out here
        centre = x[loop].mean(axis=0)
        nxt = np.roll(loop, -1)
        caps.append(np.einsum("ij,ij->i", np.broadcast_to(centre, (len(loop), 3)),
                              np.cross(x[nxt], x[loop])).sum() / 6.0)
    shell = _tet_volume(x, side) + sum(caps)
    tube_vols = cl.cluster_volumes(x, tube, labels[: len(side)], 3, mode="wvp")
    np.testing.assert_allclose(tube_vols.sum(), shell, rtol=0, atol=1e-9)


def _smooth_transcription(dv, neighbours, shell, S):
    """Eq. 4.3 written out cluster by cluster, then each shell's total put back ∝ |ΔV_c| (equal if all 0)."""
    k = len(dv)
    cur = list(dv)
    for _ in range(S):
        cur = [(sum(cur[j] for j in neighbours[c]) + cur[c]) / (len(neighbours[c]) + 1) for c in range(k)]
    if S == 0:
        return np.array(cur)
    out = list(cur)
    for s in set(shell):
        members = [c for c in range(k) if shell[c] == s]
        residual = sum(dv[c] for c in members) - sum(cur[c] for c in members)
        size = sum(abs(cur[c]) for c in members)
        for c in members:
            out[c] = cur[c] + residual * (abs(cur[c]) / size if size > 0 else 1.0 / len(members))
    return np.array(out)


def test_smoothing_matches_eq_4_3(cylinder, elbow):
    """Eq. 4.3 with S = 0, 1, 2, 5 equals the transcription on the clusters of the elbow, frame by frame,
    and keeps every shell's total ΔV."""
    pts, topo = cylinder
    _, d = elbow
    c = cl.build_clusters(topo, pts, d, clusters=14)
    neighbours = [c.neighbours(i).tolist() for i in range(c.count)]
    rng = np.random.default_rng(0)
    dv = rng.normal(size=(3, c.count)) * (rng.random((3, c.count)) < 0.5)
    for S in (0, 1, 2, 5):
        got = cl.smooth_volume_changes(dv, c.neighbour_offsets, c.neighbour_indices, c.shell, S)
        for f in range(3):
            np.testing.assert_allclose(got[f], _smooth_transcription(dv[f], neighbours, c.shell.tolist(), S),
                                       rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(got.sum(axis=1), dv.sum(axis=1), rtol=1e-12)
    single = cl.smooth_volume_changes(dv[0], c.neighbour_offsets, c.neighbour_indices, c.shell, 2)
    np.testing.assert_allclose(single, cl.smooth_volume_changes(dv, c.neighbour_offsets, c.neighbour_indices,
                                                                c.shell, 2)[0])


def test_cluster_weights_and_influence_match_eq_4_4_and_4_5(cylinder, elbow):
    """Eq. 4.4 (cluster mean of the vertex weights) and Eq. 4.5 (influence spheres, paper and falloff
    weights, then divided by the frame's largest value) equal a vertex-by-vertex transcription."""
    pts, topo = cylinder
    frames, d = elbow
    c = cl.build_clusters(topo, pts, d, clusters=14)
    dgv = wvp.deformation_weights(pts, frames, topo).astype(np.float64)  # [F, V]
    owner = c.vertex_cluster
    means = cl.cluster_mean_weights(dgv, owner, c.count)
    for f in range(len(dgv)):
        for j in range(c.count):
            mine = dgv[f][owner == j]
            assert means[f, j] == pytest.approx(mine.mean() if len(mine) else 0.0, abs=1e-12)
    at_vertices = cl.cluster_weights_at_vertices(means, owner)
    np.testing.assert_allclose(at_vertices, means[:, owner], atol=0)

    x = pts[topo.weld_representative]
    for mode in cl.INFLUENCE_MODES:
        influence = cl.influence_weights(x, owner, c.centres, c.radii, c.neighbour_offsets,
                                         c.neighbour_indices, mode=mode)
        got = cl.blend_weights(means, influence)
        want = np.zeros_like(got)
        for v in range(topo.vertex_count):
            own = owner[v]
            cands = [own] + [j for j in c.neighbours(own).tolist()
                             if np.linalg.norm(x[v] - c.centres[j]) < c.radii[j]]
            dist = np.array([np.linalg.norm(x[v] - c.centres[j]) for j in cands])
            if mode == "paper":
                w = dist / dist.sum()
            else:
                w = np.array([(1 - dist[i] / c.radii[j]) ** 2 for i, j in enumerate(cands)])
                w = w / w.sum() if w.sum() > 0 else np.eye(len(cands))[0]
            want[:, v] = means[:, cands] @ w
        want /= want.max(axis=1, keepdims=True)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12, err_msg=mode)


def test_feature_noise_below_the_resolution_changes_nothing(cylinder):
    """Features that differ only below ``resolution`` (float32-level noise on rigid parts) grow the same
    clusters as exactly constant features (every priority 0: breadth-first from the seeds)."""
    pts, topo = cylinder
    noisy = np.sqrt(3.0) + 1e-6 * np.random.default_rng(1).standard_normal(topo.triangle_count)
    flat = np.full(topo.triangle_count, np.sqrt(3.0))
    a = cl.build_clusters(topo, pts, noisy, clusters=14, max_rounds=1)
    b = cl.build_clusters(topo, pts, flat, clusters=14, max_rounds=1)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert np.bincount(b.labels).min() > topo.triangle_count / 14 / 4, np.bincount(b.labels)
