"""Warp geometry kernels against NumPy float64 oracles and analytic cases, on every available device."""

import numpy as np
import pytest
from conftest import numpy_triangle_volumes, unit_cube
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import wvp
from wvp.scenes import capped_cylinder, lbs_bend, uv_sphere
from wvp.tolerances import tol

RTOL = 10 * tol.float32_points  # float32 inputs, float64 sums


@pytest.mark.parametrize("form", ["divergence", "prism"])
def test_unit_cube_volume_is_one(device, form):
    """The unit cube has volume 1 in both forms, and still 1 after a translation far from the origin."""
    pts, counts, idx = unit_cube()
    topo = wvp.Topology.from_faces(counts, idx)
    np.testing.assert_allclose(wvp.signed_volume(pts, topo, form=form, device=device), [[1.0]], rtol=1e-12)
    moved = pts + np.array([100.0, -50.0, 20.0])
    np.testing.assert_allclose(wvp.signed_volume(moved, topo, form=form, device=device), [[1.0]], rtol=1e-5)


def test_volume_matches_numpy_oracle_per_shell(device):
    """Per-shell sums of LBS-bent frames of two cylinders equal the float64 NumPy per-triangle sums."""
    pts, counts, idx = capped_cylinder(24, 40)
    frames = lbs_bend(pts, frames=5, angle=1.4, pivot="axis")
    second = frames * 0.5 + np.float32(3.0)
    both = np.concatenate([frames, second], axis=1)
    topo = wvp.Topology.from_faces(np.r_[counts, counts], np.r_[idx, idx + len(pts)])
    vols = wvp.signed_volume(both, topo, device=device)
    per_tri = numpy_triangle_volumes(both, topo.triangles)
    oracle = np.stack([per_tri[:, topo.shell_of_triangle == s].sum(1) for s in range(2)], axis=1)
    np.testing.assert_allclose(vols, oracle, rtol=RTOL)
    prism = wvp.signed_volume(both, topo, form="prism", device=device)
    np.testing.assert_allclose(prism, oracle, rtol=RTOL)


def test_sphere_volume_converges_and_scales_cubically(device):
    """A UV sphere's volume approaches 4/3 π r³ from below; scaling by s multiplies it by s³."""
    pts, counts, idx = uv_sphere(128, 120, radius=2.0)
    topo = wvp.Topology.from_faces(counts, idx)
    vol = wvp.signed_volume(pts, topo, device=device)[0, 0]
    exact = 4.0 / 3.0 * np.pi * 8.0
    assert 0.998 * exact < vol < exact, f"sphere volume {vol} vs {exact}"
    for s in (0.5, 1.7):
        np.testing.assert_allclose(wvp.signed_volume(pts * s, topo, device=device)[0, 0], s**3 * vol, rtol=RTOL)


def test_open_shell_is_closed_virtually(device):
    """A cylinder without caps measures the same volume as the capped one (caps = fans to loop centroids)."""
    pts, counts, idx = capped_cylinder(16, 6)
    tris = idx.reshape(-1, 3)
    side = tris[: 2 * 16 * 5]
    closed = wvp.Topology.from_faces(counts, idx)
    open_ = wvp.Topology.from_faces(np.full(len(side), 3), side.ravel(), point_count=len(pts))
    frames = lbs_bend(pts, frames=3, angle=0.8)
    for form in ("divergence", "prism"):
        np.testing.assert_allclose(
            wvp.signed_volume(frames, open_, form=form, device=device),
            wvp.signed_volume(frames, closed, form=form, device=device), rtol=RTOL)


@settings(max_examples=15, deadline=None)
@given(
    quat=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    shift=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
)
def test_rigid_motion_keeps_volume(quat, shift):
    """Any rotation plus translation leaves every shell's volume unchanged (cpu)."""
    pts, counts, idx = capped_cylinder(12, 8)
    topo = wvp.Topology.from_faces(counts, idx)
    moved = Rotation.from_quat(quat).apply(pts) + np.asarray(shift)
    np.testing.assert_allclose(wvp.signed_volume(moved, topo), wvp.signed_volume(pts, topo), rtol=RTOL)


def numpy_ring_sums(points, tris, vertex_count):
    n_t = np.cross(points[tris[:, 1]] - points[tris[:, 0]], points[tris[:, 2]] - points[tris[:, 0]])
    acc = np.zeros((vertex_count, 3))
    for k in range(3):
        np.add.at(acc, tris[:, k], n_t)
    return acc


def test_normals_and_gradient_match_oracle_and_finite_differences(device):
    """n_v = normalize(Σ n_t), g_v = 1/6 Σ n_t (oracle), and g_v is ∂Vol/∂v (central differences)."""
    pts, counts, idx = capped_cylinder(10, 6)
    frame = lbs_bend(pts, frames=2, angle=1.0, pivot="axis")[1].astype(np.float64)
    topo = wvp.Topology.from_faces(counts, idx)
    normals, grads = wvp.vertex_normals(frame, topo, device=device)
    ring = numpy_ring_sums(frame, topo.triangles, topo.vertex_count)
    np.testing.assert_allclose(grads[0], ring / 6.0, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(normals[0], ring / np.linalg.norm(ring, axis=1, keepdims=True), atol=1e-5)
    h = 1e-4
    vol = lambda p: numpy_triangle_volumes(p[None], topo.triangles).sum()
    for v in (0, 17, len(pts) - 1):
        for axis in range(3):
            plus, minus = frame.copy(), frame.copy()
            plus[v, axis] += h
            minus[v, axis] -= h
            fd = (vol(plus) - vol(minus)) / (2 * h)
            assert abs(fd - grads[0, v, axis]) < 1e-4, f"vertex {v} axis {axis}: {fd} vs {grads[0, v, axis]}"


def test_vertex_major_measure_matches_oracle(device):
    """The vertex-major measuring pass (fans, per-thread chunk sums): g = 1/6 Σ n_t, each shell's volume and
    Σ |g|² against the float64 oracle, on two shells (a cube and a bent 40-frame cylinder) with padding frames,
    for the device's frame pairing and for pairs 4 frames apart (the CUDA pairing's shape, 32 apart, on any
    device)."""
    import warp as wp

    from wvp import VolumeCorrector
    from wvp.kernels import vertex_major as vm

    cube, cube_counts, cube_idx = unit_cube()
    pts, counts, idx = capped_cylinder(24, 30)
    points = np.r_[cube, pts]
    topo = wvp.Topology.from_faces(np.r_[cube_counts, counts], np.r_[cube_idx, idx + 8])
    bend = lbs_bend(pts, frames=40, angle=np.pi / 2, width=2.0, pivot="axis")
    frames = np.concatenate([np.broadcast_to(cube * 1.5, (40, 8, 3)), bend], axis=1).astype(np.float32)
    vc = VolumeCorrector(topo, points, device=device, max_frames=40, schedule="vertex")
    dt, S, shells = vc.dt, vc.dt.slot_count, topo.shell_count
    x = vc.upload(frames)
    padded = x.shape[1]
    tris = topo.triangles
    oracle = np.stack([np.bincount(topo.shell_of_triangle, weights=v, minlength=shells)
                       for v in numpy_triangle_volumes(frames, tris)])
    g64 = np.stack([numpy_ring_sums(fr.astype(np.float64), tris, topo.vertex_count) / 6.0 for fr in frames])
    oracle_den = np.stack([np.bincount(topo.shell_of_vertex, weights=np.sum(gf**2, axis=1), minlength=shells)
                           for gf in g64])
    L = vc.schedule.length_scale  # stored: g / L² in float16
    vc.active.fill_(1)  # every cell measures
    # the device's frame pairing, and pairs 4 frames apart (runs of 8: 40 frames are 5 runs)
    for shift in sorted({vc.schedule.pair_shift(padded), 2}):
        grads = wp.zeros(x.shape, dtype=wp.vec3h, device=device)
        volume3 = wp.zeros(padded * shells, dtype=wp.float64, device=device)
        denominator = wp.zeros_like(volume3)
        wp.launch(vm.measure, dim=vc.schedule.measure_threads(padded), block_dim=vm.MEASURE_BLOCK_DIM,
                  inputs=[x, vc.mask.reshape((S, 1)), dt.ring_offsets, dt.ring, vc.schedule.chunk_shell, vc.origin,
                          shells, 1.0 / L**2, padded, shift, vc.active],
                  outputs=[grads, volume3, denominator], device=device)
        vol = volume3.numpy().reshape(padded, shells)[:40] / 3.0
        np.testing.assert_allclose(vol, oracle, rtol=tol.float32_volume)
        den = denominator.numpy().reshape(padded, shells)[:40]
        np.testing.assert_allclose(den, oracle_den, rtol=1e-5)
        g = vc.download(grads, 40)[:, dt.layout.slot_of_vertex].astype(np.float64) * L**2  # [F, V, 3]
        for f in (0, 17, 39):
            np.testing.assert_allclose(g[f], g64[f], rtol=1e-3, atol=1e-3 * np.abs(g64[f]).max())


def test_raw_reads_match_warp_indexing(device):
    """``wvp.kernels.access``: the strided reads (``column``, ``entry``, ``float_ij``, on a transposed view
    too) and the element-index reads and writes of contiguous arrays (``vec3_at``, ``half3_at``, ``float_at``,
    ``vec3i_at``, ``store_float``, ``store_half3``) give what Warp's own indexing gives, at every element of
    random arrays."""
    import warp as wp

    from wvp.kernels import access

    @wp.kernel
    def reads(p: wp.array2d(dtype=wp.vec3), h: wp.array2d(dtype=wp.vec3h), v: wp.array2d(dtype=wp.float32),
              vt: wp.array2d(dtype=wp.float32), k: wp.array(dtype=wp.int32), t: wp.array(dtype=wp.vec3i),
              bad: wp.array(dtype=wp.int32), fo: wp.array2d(dtype=wp.float32), ho: wp.array2d(dtype=wp.vec3h)):
        i, j = wp.tid()
        e = access.element(i, j, p.shape[1])
        n = wp.int32(0)
        if wp.length_sq(access.column(p, i, j) - p[i, j]) + wp.length_sq(access.vec3_at(p, e) - p[i, j]) != 0.0:
            n += 1
        if wp.length_sq(wp.vec3(access.half3_at(h, e)) - wp.vec3(h[i, j])) != 0.0:
            n += 2
        if access.float_at(v, e) != v[i, j] or access.float_ij(vt, j, i) != vt[j, i]:
            n += 4
        tri = access.vec3i_at(t, e)
        if access.entry(k, e) != k[e] or tri[0] != t[e][0] or tri[1] != t[e][1] or tri[2] != t[e][2]:
            n += 8
        access.store_float(fo, e, v[i, j])
        access.store_half3(ho, e, h[i, j])
        if n != 0:
            wp.atomic_add(bad, 0, n)

    rng = np.random.default_rng(5)
    rows, cols = 7, 12
    p = wp.array(rng.normal(size=(rows, cols, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    h = wp.array(rng.normal(size=(rows, cols, 3)).astype(np.float16), dtype=wp.vec3h, device=device)
    v_host = rng.normal(size=(rows, cols)).astype(np.float32)
    v = wp.array(v_host, dtype=wp.float32, device=device)
    k = wp.array(rng.integers(0, 1000, rows * cols).astype(np.int32), dtype=wp.int32, device=device)
    t = wp.array(rng.integers(0, 1000, (rows * cols, 3)).astype(np.int32), dtype=wp.vec3i, device=device)
    bad = wp.zeros(1, dtype=wp.int32, device=device)
    fo = wp.zeros((rows, cols), dtype=wp.float32, device=device)
    ho = wp.zeros((rows, cols), dtype=wp.vec3h, device=device)
    wp.launch(reads, dim=(rows, cols), inputs=[p, h, v, v.transpose((1, 0)), k, t], outputs=[bad, fo, ho],
              device=device)
    assert bad.numpy()[0] == 0
    np.testing.assert_array_equal(fo.numpy(), v_host)
    np.testing.assert_array_equal(ho.numpy(), h.numpy())


def test_vertex_major_rejects_a_strided_chunk(device):
    """The vertex-major passes read their arrays by one int32 element index (``kernels.access``): a chunk that
    is a strided view, or a capacity of 2**31 elements or more, is a clear error (before any buffer is
    allocated), not a misread."""
    import warp as wp

    from wvp import VolumeCorrector

    pts, counts, idx = capped_cylinder(8, 6)
    topo = wvp.Topology.from_faces(counts, idx)
    vc = VolumeCorrector(topo, pts, device=device, max_frames=4, schedule="vertex")
    x = vc.upload(np.broadcast_to(pts, (4, len(pts), 3)))
    wide = wp.zeros((x.shape[0], 2 * x.shape[1]), dtype=wp.vec3, device=device)
    with pytest.raises(ValueError, match="contiguous"):
        vc.correct_slots(wide[:, : x.shape[1]], frames=4)
    with pytest.raises(ValueError, match="smaller max_frames"):
        VolumeCorrector(topo, pts, device=device, max_frames=2**26, schedule="vertex")


def numpy_deformation_gradients(ref, pts, tris):
    def frames(p):
        e1 = p[tris[:, 1]] - p[tris[:, 0]]
        e2 = p[tris[:, 2]] - p[tris[:, 0]]
        n = np.cross(e1, e2)
        e3 = n / np.sqrt(np.linalg.norm(n, axis=1))[:, None]
        return np.stack([e1, e2, e3], axis=2)

    return frames(pts) @ np.linalg.inv(frames(ref))


def test_deformation_gradients_match_oracle(device):
    """Q = Ṽ V⁻¹ (Eq. 3.1) equals the float64 NumPy transcription; rotation R gives Q = R; scale s gives sI."""
    pts, counts, idx = capped_cylinder(12, 10)
    topo = wvp.Topology.from_faces(counts, idx)
    frames = lbs_bend(pts, frames=3, angle=1.2, pivot="axis")
    q = wvp.deformation_gradients(pts, frames, topo, device=device)
    assert q.shape == (3, topo.triangle_count, 3, 3)
    for f in range(3):
        oracle = numpy_deformation_gradients(pts, frames[f].astype(np.float64), topo.triangles)
        np.testing.assert_allclose(q[f], oracle, atol=2e-4)
    rot = Rotation.from_euler("xyz", [0.3, -0.7, 1.1]).as_matrix()
    q = wvp.deformation_gradients(pts, [pts @ rot.T, 1.5 * pts], topo, device=device)
    np.testing.assert_allclose(q[0], np.broadcast_to(rot, q[0].shape), atol=1e-4)
    np.testing.assert_allclose(q[1], np.broadcast_to(1.5 * np.eye(3), q[1].shape), atol=1e-4)


@pytest.mark.parametrize("measure", ["frobenius", "strain"])
def test_deformation_weights_match_oracle(device, measure):
    """DGV (Eq. 3.2–3.3): vertex mean of ‖Q‖_F (or ‖QᵀQ−I‖_F), min–max normalised, complemented."""
    pts, counts, idx = capped_cylinder(12, 10)
    topo = wvp.Topology.from_faces(counts, idx)
    frame = lbs_bend(pts, frames=2, angle=1.2, pivot="axis")[1]
    w = wvp.deformation_weights(pts, frame, topo, measure=measure, device=device)[0]
    q = numpy_deformation_gradients(pts, frame.astype(np.float64), topo.triangles)
    if measure == "strain":
        q = np.swapaxes(q, 1, 2) @ q - np.eye(3)
    dg = np.linalg.norm(q, axis=(1, 2))
    acc = np.zeros(topo.vertex_count)
    np.add.at(acc, topo.triangles.ravel(), np.repeat(dg, 3))
    dgv = acc / np.bincount(topo.triangles.ravel())
    oracle = 1.0 - (dgv - dgv.min()) / (dgv.max() - dgv.min())
    np.testing.assert_allclose(w, oracle, atol=1e-3)
    assert w.min() == pytest.approx(0.0, abs=1e-6) and w.max() == pytest.approx(1.0, abs=1e-6)
    for weighting in ("complement", "direct"):  # a constant field carries no information: uniform weights
        rigid = wvp.deformation_weights(pts, pts + 1.0, topo, measure=measure, weighting=weighting, device=device)[0]
        np.testing.assert_array_equal(rigid, np.ones_like(rigid), err_msg=weighting)


@pytest.mark.parametrize("reference, measure, weighting", [("rest", "frobenius", "complement"),
                                                         ("rest", "strain", "direct"),
                                                         ("previous", "frobenius", "complement")])
def test_vertex_major_deformation_weights_equal_frame_major(device, reference, measure, weighting):
    """The vertex-major schedule's deformation weights (its own DG kernels against a fixed reference, the
    frame-major ones on a copy pose to pose) equal the split schedule's, on 7 frames padded to the device's
    frame pairs, with a mask; the padding frames get 0."""
    from wvp import VolumeCorrector

    pts, counts, idx = capped_cylinder(16, 20)
    topo = wvp.Topology.from_faces(counts, idx)
    frames = lbs_bend(pts, frames=7, angle=1.4, width=2.0, pivot="axis").astype(np.float32)
    mask = np.linspace(0.2, 1.0, len(pts))
    kw = {"method": "deformation", "reference": reference, "deformation_measure": measure,
          "deformation_weighting": weighting, "mask": mask, "device": device, "max_frames": 7}
    out = {}
    for schedule in ("split", "vertex"):
        vc = VolumeCorrector(topo, pts, schedule=schedule, **kw)
        weight = vc.schedule.deformation_weights(vc.upload(frames), 7, vc.rest_slots)
        out[schedule] = weight.numpy()
    vertex, split = out["vertex"], out["split"]  # [slots, padded frames] and [frames, slots]
    assert vertex.shape[1] >= 7 and split.shape == (7, vertex.shape[0])
    np.testing.assert_allclose(vertex[:, :7].T, split, rtol=1e-6, atol=1e-6)
    assert np.all(vertex[:, 7:] == 0.0)
    assert np.ptp(split) > 0.5  # the bend gives a real range of weights


def test_degenerate_reference_triangle_gives_identity(device):
    """A zero-area reference triangle has no Q: the identity is returned."""
    pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], float)
    topo = wvp.Topology.from_faces([3, 3], [0, 1, 2, 0, 1, 3])
    q = wvp.deformation_gradients(pts, pts * 2.0, topo, device=device)
    np.testing.assert_allclose(q[0, 0], np.eye(3), atol=1e-6)
    np.testing.assert_allclose(q[0, 1], 2.0 * np.eye(3), atol=1e-5)


def test_register_bench_sees_the_occupancy_bounds():
    """``wvp bench registers`` (NVRTC, no GPU): every kernel of ``vertex_major`` is listed, ``vm.cubic`` keeps to
    the 64 registers of ``occupancy_kernel(4)`` (76 without it), and the blocks-an-SM arithmetic."""
    import warp as wp

    from wvp.bench.registers import bench_registers, blocks_per_sm
    from wvp.kernels import vertex_major as vm

    assert [blocks_per_sm(r) for r in (94, 80, 76, 64, 48)] == [2, 3, 3, 4, 5]
    assert blocks_per_sm(96, threads=128) == 5 and (blocks_per_sm(32), blocks_per_sm(32, arch=89)) == (8, 6)
    with pytest.raises(RuntimeError, match="no module nope in wvp.kernels"):
        bench_registers(modules=["nope"])
    if "launch_bounds" not in __import__("inspect").signature(wp.kernel).parameters:
        pytest.skip("this Warp has no launch_bounds")
    try:
        rows = bench_registers(modules=["vertex_major"], arch=90)
    except RuntimeError as exc:
        pytest.skip(str(exc))  # a Warp built without CUDA
    by_kernel = {r["kernel"]: r for r in rows}
    assert set(by_kernel) == {k.key for k in vars(vm).values() if isinstance(k, wp.Kernel)}
    assert by_kernel["cubic"]["registers"] <= 64 and by_kernel["cubic"]["blocks_per_sm"] == 4
    assert all(r["registers"] > 0 and r["local_bytes"] >= 0 for r in rows)
