"""Topology: triangulation, winding, edges, shells, boundary loops, welding and bad input."""

import numpy as np
import pytest
from conftest import real_asset, unit_cube

import wvp
from wvp.scenes import capped_cylinder
from wvp.slots import block_layout
from wvp.tolerances import BLOCK_DIM


def test_fan_triangulation_and_face_map():
    """A quad and a pentagon fan from their first vertex; triangle_face names the source polygon."""
    topo = wvp.Topology.from_faces([4, 5], [0, 1, 2, 3, 4, 5, 6, 7, 8])
    np.testing.assert_array_equal(topo.triangles, [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [4, 7, 8]])
    np.testing.assert_array_equal(topo.triangle_face, [0, 0, 1, 1, 1])


def test_left_handed_reverses_winding():
    """orientation='leftHanded' reverses every triangle, so the same cube still has volume +1."""
    pts, counts, idx = unit_cube()
    flipped = idx.reshape(6, 4)[:, ::-1].ravel()
    topo = wvp.Topology.from_faces(counts, flipped, orientation="leftHanded")
    assert wvp.signed_volume(pts, topo)[0, 0] == pytest.approx(1.0, rel=1e-12)


def test_cube_edges_shells_closed():
    """A triangulated cube has 18 edges, one closed shell, no boundary and no non-manifold edge."""
    _pts, counts, idx = unit_cube()
    topo = wvp.Topology.from_faces(counts, idx)
    assert len(topo.edges) == 18
    assert topo.shell_count == 1 and topo.is_closed
    assert topo.boundary_loops == [] and len(topo.nonmanifold_edges) == 0
    assert topo.vertex_triangle_offsets[-1] == 3 * topo.triangle_count


def test_two_shells_numbered_by_lowest_vertex():
    """Two disjoint cubes are two shells, numbered in vertex order."""
    _pts, counts, idx = unit_cube()
    topo = wvp.Topology.from_faces(np.r_[counts, counts], np.r_[idx + 8, idx])
    assert topo.shell_count == 2
    np.testing.assert_array_equal(topo.shell_of_vertex, [0] * 8 + [1] * 8)


def test_open_cylinder_has_two_oriented_loops():
    """A cylinder without caps has two boundary loops, each following its boundary edges' direction."""
    _pts, _counts, idx = capped_cylinder(8, 3)
    tris = idx.reshape(-1, 3)
    side = tris[: 2 * 8 * 2]
    topo = wvp.Topology.from_faces(np.full(len(side), 3), side.ravel())
    assert topo.loop_count == 2 and not topo.is_closed and topo.open_shells == [0]
    directed = {tuple(e) for t in topo.triangles for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    for loop in topo.boundary_loops:
        assert len(loop) == 8
        for a, b in zip(loop, np.roll(loop, -1)):
            assert (a, b) in directed, f"loop edge {a}->{b} does not run as in its triangle"


def test_nonmanifold_edge_detected():
    """Three triangles sharing one edge make that edge non-manifold."""
    topo = wvp.Topology.from_faces([3, 3, 3], [0, 1, 2, 1, 0, 3, 0, 1, 4])
    np.testing.assert_array_equal(topo.nonmanifold_edges, [[0, 1]])


def test_welding_closes_split_cube_and_maps_copies():
    """A cube whose six faces each own four points (24 points) welds to 8 vertices and a closed shell."""
    pts, counts, idx = unit_cube()
    split_pts = pts[idx]  # 24 points, one per face corner
    topo = wvp.Topology.from_faces(counts, np.arange(24), weld_points=split_pts)
    assert topo.vertex_count == 8 and topo.welded_point_count == 16 and topo.is_closed
    np.testing.assert_array_equal(topo.weld(split_pts), split_pts[topo.weld_representative])
    assert np.allclose(split_pts, topo.weld(split_pts)[topo.weld_map])
    unwelded = wvp.Topology.from_faces(counts, np.arange(24))
    assert unwelded.shell_count == 6 and not unwelded.is_closed


@pytest.mark.parametrize(
    "counts, indices, kwargs, message",
    [
        ([], [], {}, "empty mesh"),
        ([3, 2], [0, 1, 2, 0, 1], {}, "face 1 has 2 vertices"),
        ([3, 3], [0, 1, 2, 0, 1], {}, "add up to 6"),
        ([3], [0, -1, 2], {}, "negative point index -1"),
        ([3], [0, 1, 5], {"point_count": 4}, "point index 5"),
        ([3], [0, 1, 2], {"orientation": "sideways"}, "orientation"),
    ],
)
def test_bad_topology_raises(counts, indices, kwargs, message):
    """Malformed face data raises ValueError naming what is wrong."""
    with pytest.raises(ValueError, match=message):
        wvp.Topology.from_faces(counts, indices, **kwargs)


def test_block_layout_blocks_lie_in_one_shell():
    """Every shell's slots and triangle slots are whole blocks; every vertex and triangle has a slot."""
    _pts, counts, idx = unit_cube()
    _big, bc, bi = capped_cylinder(32, 20)
    topo = wvp.Topology.from_faces(np.r_[counts, bc], np.r_[idx, bi + 8])
    lay = block_layout(topo)
    assert lay.slot_count % BLOCK_DIM == 0 and lay.triangle_slot_count % BLOCK_DIM == 0
    used = lay.vertex_of_slot >= 0
    np.testing.assert_array_equal(np.sort(lay.vertex_of_slot[used]), np.arange(topo.vertex_count))
    per_slot_shell = topo.shell_of_vertex[lay.vertex_of_slot[used]]
    np.testing.assert_array_equal(per_slot_shell, lay.block_shell[np.flatnonzero(used) // BLOCK_DIM])
    assert np.count_nonzero(lay.triangle_of_slot >= 0) == topo.triangle_count


def test_cesium_man_is_closed_after_welding():
    """CesiumMan (glTF, split at UV seams) is open as stored and closed once welded on its bind pose."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(real_asset("usdwg/CesiumMan.usdz")))
    mesh = next(UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh))
    pts = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
    idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
    raw = wvp.Topology.from_faces(counts, idx, point_count=len(pts))
    welded = wvp.Topology.from_faces(counts, idx, weld_points=pts)
    assert not raw.is_closed
    assert welded.is_closed, f"{welded.loop_count} boundary loops remain after welding"
    assert welded.vertex_count < len(pts)


def _ring_triangles(lay):
    """The (slot, q_k, q_k+1) triangles the ordered fans of ``lay.ring`` stand for, as a sorted list."""
    from wvp.slots import RING_START

    out = []
    for a in range(lay.slot_count):
        entries = [int(e) for e in lay.ring[lay.ring_offsets[a]: lay.ring_offsets[a + 1]]]
        if entries and not entries[0] & RING_START:  # one closed fan q_0 .. q_{m-1}
            out += [(a, entries[k - 1], entries[k]) for k in range(len(entries))]
            continue
        prev = None
        for e in entries:
            q = e & (RING_START - 1)
            if not e & RING_START:
                out.append((a, prev, q))
            prev = q
    return sorted(out)


@pytest.mark.parametrize("case", ["cylinder", "open tube", "nonmanifold", "fan of an n-gon", "two shells"])
def test_ring_fans_hold_every_incident_triangle_once(case):
    """The ordered fans list each slot's incident triangles exactly once, with their winding, on closed,
    open and non-manifold meshes; an interior vertex of a closed mesh is one closed fan of valence
    unflagged entries, so each neighbour is read once; other slots start with a flagged entry."""
    from wvp.slots import RING_START

    if case == "cylinder":
        _, counts, idx = capped_cylinder(16, 6)
    elif case == "open tube":
        _, counts, idx = capped_cylinder(16, 6)
        idx = idx.reshape(-1, 3)[: 2 * 16 * 5].ravel()
        counts = np.full(len(idx) // 3, 3)
    elif case == "nonmanifold":
        counts, idx = [3, 3, 3, 3], [0, 1, 2, 1, 0, 3, 0, 1, 4, 2, 1, 5]
    elif case == "fan of an n-gon":
        counts, idx = [40], np.arange(40)
    else:
        _cube_pts, counts, idx = unit_cube()
        _, cc, ci = capped_cylinder(8, 3)
        counts, idx = np.r_[counts, cc], np.r_[idx, ci + 8]
    topo = wvp.Topology.from_faces(counts, idx)
    lay = block_layout(topo)
    tri = lay.slot_of_vertex[topo.triangles]
    corners = sorted((int(t[k]), int(t[(k + 1) % 3]), int(t[(k + 2) % 3])) for t in tri for k in range(3))
    assert _ring_triangles(lay) == corners
    used = np.diff(lay.ring_offsets) > 0
    flagged = (lay.ring[lay.ring_offsets[:-1][used]] & RING_START) > 0
    if case == "cylinder":  # closed: one unflagged fan per vertex, valence entries
        assert not np.any(lay.ring & RING_START)
        assert np.all(np.diff(lay.ring_offsets)[used] == np.diff(lay.incidence_offsets)[used])
    elif case == "open tube":  # exactly the boundary-loop vertices are open fans
        np.testing.assert_array_equal(flagged, lay.slot_loop[used] >= 0)
    elif case in ("nonmanifold", "fan of an n-gon"):  # every slot here has a boundary edge
        assert np.all(flagged)


@pytest.mark.parametrize("seed", range(6))
def test_components_match_scipy(seed):
    """The NumPy connected components equal SciPy's (as lowest member of each component) on random graphs
    with isolated nodes, long paths listed backwards, stars and self-loops."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from wvp.mesh import _components

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 400))
    m = int(rng.integers(0, 2 * n))
    a, b = rng.integers(0, n, m), rng.integers(0, n, m)
    if seed % 2:  # a path n-1 -> 0 in reverse order, the slowest case for naive label propagation
        a, b = np.r_[a, np.arange(n - 1, 0, -1)], np.r_[b, np.arange(n - 2, -1, -1)]
    _, ref = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
    lowest = np.full(ref.max() + 1, n)
    np.minimum.at(lowest, ref, np.arange(n))
    np.testing.assert_array_equal(_components(n, a, b), lowest[ref])


@pytest.mark.parametrize("seed", range(6))
def test_weld_broad_phase_never_misses_a_pair(seed):
    """The cell broad phase says "nothing to weld" only when the k-d tree finds no pair within the
    tolerance: random clouds with planted pairs just inside and just outside it, per axis and diagonal."""
    from scipy.spatial import cKDTree

    from wvp.mesh import _may_have_close_pairs

    rng = np.random.default_rng(seed)
    pts = rng.random((500, 3)) * 10.0
    tol_ = 1e-3
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    for scale in (0.999, 1.001, 1.9):
        cloud = np.r_[pts, pts[:1] + scale * tol_ * direction]
        found = len(cKDTree(cloud).query_pairs(r=tol_)) > 0
        assert found == (scale < 1)
        if found:
            assert _may_have_close_pairs(cloud, tol_)
    assert not _may_have_close_pairs(pts[:1], tol_)
    spread, _, _ = capped_cylinder(32, 10)
    assert not _may_have_close_pairs(spread, 1e-6 * 10.0)
    assert _may_have_close_pairs(np.r_[spread, spread[5:6]], 1e-6)


def test_bounding_box_by_columns_matches_numpy():
    """``mesh.bounding_box`` / ``bounding_diagonal`` (one column at a time) against NumPy's ``min(axis=0)``,
    for all rows, an index array and a boolean mask; None / 0.0 for no row."""
    from wvp.mesh import bounding_box, bounding_diagonal

    rng = np.random.default_rng(3)
    points = rng.normal(size=(1000, 3)) * [1.0, 10.0, 0.1] + [5.0, -2.0, 0.0]
    index = rng.choice(1000, 37, replace=False)
    mask = rng.random(1000) < 0.2
    for rows, ref in ((None, points), (index, points[index]), (mask, points[mask])):
        lo, hi = bounding_box(points, rows)
        np.testing.assert_array_equal(lo, ref.min(axis=0))
        np.testing.assert_array_equal(hi, ref.max(axis=0))
        assert bounding_diagonal(points, rows) == float(np.linalg.norm(ref.max(axis=0) - ref.min(axis=0)))
    assert bounding_box(points, np.zeros(1000, dtype=bool)) is None
    assert bounding_diagonal(points[:0]) == 0.0


def test_doubled_areas_are_numpys_cross_product_norms():
    """``mesh.doubled_areas`` (a coordinate at a time) gives the same floats as ``np.linalg.norm(np.cross(…))``,
    on a jittered cylinder at three scales, collapsed triangles included (0)."""
    from wvp.mesh import doubled_areas

    pts, counts, idx = capped_cylinder(16, 12)
    topo = wvp.Topology.from_faces(counts, idx)
    tri = topo.triangles
    rng = np.random.default_rng(4)
    for scale in (1e-3, 1.0, 1e3):
        welded = ((pts + rng.normal(size=pts.shape) * 0.01) * scale + 3.0)[topo.weld_representative]
        welded[tri[0]] = welded[tri[0, 0]]  # one triangle collapsed to a point
        want = np.linalg.norm(np.cross(welded[tri[:, 1]] - welded[tri[:, 0]], welded[tri[:, 2]] - welded[tri[:, 0]]),
                              axis=1)
        got = doubled_areas(tri, welded)
        np.testing.assert_array_equal(got, want)
        assert got[0] == 0.0


def test_mean_edge_length_is_numpys_norm_mean():
    """``mesh.mean_edge_length`` (a coordinate at a time, welded) gives the float of NumPy's norm over the
    [E, 3] edge vectors, float32 and float64 points; 1.0 where every point coincides."""
    from wvp.mesh import mean_edge_length

    pts, counts, idx = capped_cylinder(16, 12)
    topo = wvp.Topology.from_faces(counts, idx)
    rng = np.random.default_rng(5)
    for points in (pts * 7.0 + rng.normal(size=pts.shape) * 0.01, (pts * 1e-3).astype(np.float32)):
        ends = points[topo.weld_representative[topo.edges]].astype(np.float64)
        assert mean_edge_length(topo, points) == float(np.mean(np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1)))
    assert mean_edge_length(topo, np.zeros_like(pts)) == 1.0
