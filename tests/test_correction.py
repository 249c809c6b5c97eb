"""correct_points: the acceptance bend, thesis paper mode step by step, wvp invariants, shells, masks, errors."""

import numpy as np
import pytest
from conftest import numpy_triangle_volumes
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import wvp
from wvp.scenes import capped_cylinder, lbs_bend, lbs_twist, sphere_press, uv_sphere
from wvp.tolerances import tol


@pytest.fixture(scope="module")
def bent_cylinder():
    """A 32×100 capped cylinder bent 90° by two-bone linear blend skinning (classic elbow), 9 frames."""
    pts, counts, idx = capped_cylinder(32, 100)
    topo = wvp.Topology.from_faces(counts, idx)
    return topo, pts, lbs_bend(pts, frames=9, angle=np.pi / 2, width=2.0, pivot="axis")


@pytest.mark.parametrize("method", ["global", "deformation"])
def test_bend_restored_to_1e6_within_4_iterations(device, bent_cylinder, method):
    """Every frame of the LBS 90° bend ends within 1e-6 of the rest volume in at most 4 iterations."""
    topo, _pts, frames = bent_cylinder
    res = wvp.correct_points(frames, topo, method=method, mode="wvp", device=device)
    assert res.relative_error_before.max() > 0.03, "the input should have lost volume"
    assert res.relative_error.max() <= tol.volume, f"errors {res.relative_error.ravel()}"
    assert res.iterations.max() <= 4, f"iterations {res.iterations}"
    assert res.points.shape == frames.shape and res.points.dtype == np.float32
    after = numpy_triangle_volumes(res.points, topo.triangles).sum(1)
    np.testing.assert_allclose(after, res.target_volume[0], rtol=2 * tol.volume)


def numpy_paper_step(rest, frame, tris, weights=None):
    """The thesis's Eq. 2.1 / 2.3 / 3.4 transcribed in float64: one correction step of one frame."""
    def prism(p):
        a, b, c = p[tris[:, 0]], p[tris[:, 1]], p[tris[:, 2]]
        return ((a[:, 2] + b[:, 2] + c[:, 2]) * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / 6.0).sum()

    dv = prism(rest) - prism(frame)
    n_t = np.cross(frame[tris[:, 1]] - frame[tris[:, 0]], frame[tris[:, 2]] - frame[tris[:, 0]])
    ring = np.zeros_like(frame)
    for k in range(3):
        np.add.at(ring, tris[:, k], n_t)
    n_v = ring / np.linalg.norm(ring, axis=1, keepdims=True)
    g_v = ring / 6.0
    ndg = np.einsum("vi,vi->v", n_v, g_v)
    w = np.ones(len(frame)) if weights is None else weights
    p_v = w * dv * ndg / np.sum(ndg**2)
    return frame + p_v[:, None] * n_v


@pytest.mark.parametrize("method", ["global", "deformation"])
def test_paper_mode_is_the_thesis_step(device, bent_cylinder, method):
    """mode='paper' with one iteration equals the NumPy transcription of Eq. 2.3 (global) / Eq. 3.4 (DG)."""
    topo, pts, frames = bent_cylinder
    frame = frames[6].astype(np.float64)
    res = wvp.correct_points(frames[6], topo, rest_points=pts, method=method, mode="paper", iterations=1,
                             tolerance=0.0, device=device)
    weights = None
    if method == "deformation":
        weights = wvp.deformation_weights(pts, frame, topo)[0].astype(np.float64)
    oracle = numpy_paper_step(pts, frame, topo.triangles, weights)
    np.testing.assert_allclose(res.points[0], oracle, atol=1e-5)
    assert res.iterations[0] == 1


def test_paper_deformation_undershoots_and_wvp_is_exact(bent_cylinder):
    """Eq. 3.4's unweighted denominator undershoots; the exact weighted Lagrange step meets the linearised
    constraint Σ g·u = ΔV (the wvp default) and so needs fewer iterations."""
    topo, pts, frames = bent_cylinder
    paper = wvp.correct_points(frames, topo, method="deformation", mode="paper", iterations=4)
    exact = wvp.correct_points(frames, topo, method="deformation", mode="wvp", iterations=4)
    assert exact.relative_error.max() < 1e-6 < paper.relative_error.max()
    one = wvp.correct_points(frames[2], topo, rest_points=pts, method="deformation", iterations=1, tolerance=0.0)
    _, grads = wvp.vertex_normals(frames[2], topo)
    u = one.points[0].astype(np.float64) - frames[2]
    dv = one.target_volume[0] - one.volume_before[0, 0]
    np.testing.assert_allclose(np.sum(grads[0] * u), dv, rtol=1e-3)


def test_rest_frames_unchanged_and_ordered(bent_cylinder):
    """The rest frame is left exactly as given (0 iterations) and the frame order is kept."""
    topo, pts, frames = bent_cylinder
    res = wvp.correct_points(frames[::-1], topo, rest_points=pts)
    assert res.iterations[-1] == 0
    np.testing.assert_array_equal(res.points[-1], frames[0])


@pytest.mark.parametrize("early_exit", [True, False])
def test_a_chunk_with_nothing_to_correct_comes_back_as_given(device, bent_cylinder, early_exit):
    """The wvp schedules do not copy the input before the first pass; their first move writes every frame's
    points from it. A chunk of rest frames (no frame steps), and any chunk with ``iterations=0``, comes back
    exactly as given on every schedule, reused after a chunk that did move."""
    from wvp import VolumeCorrector
    from wvp.core.schedules import SCHEDULES

    topo, pts, frames = bent_cylinder
    rest = np.repeat(pts[None], len(frames), axis=0).astype(np.float32)
    for schedule in SCHEDULES:
        vc = VolumeCorrector(topo, pts, device=device, max_frames=len(frames), schedule=schedule,
                             early_exit=early_exit)
        assert vc.correct(frames).relative_error.max() <= tol.volume
        res = vc.correct(rest)
        np.testing.assert_array_equal(res.points, rest, err_msg=schedule)
        assert not res.iterations.any() and res.float32_floor.min() > 0.0
        still = VolumeCorrector(topo, pts, device=device, max_frames=len(frames), schedule=schedule,
                                early_exit=early_exit, iterations=0).correct(frames)
        np.testing.assert_array_equal(still.points, frames.astype(np.float32), err_msg=schedule)


@settings(max_examples=8, deadline=None)
@given(scale=st.floats(0.9, 1.1))
def test_uniform_shrink_is_restored(scale):
    """A uniformly scaled sphere (±10 %) is restored to its rest volume, its points moved back towards the
    rest radius (the min-norm step is ∝ each vertex's area-weighted normal, so not a uniform rescale)."""
    pts, counts, idx = uv_sphere(24, 16)
    topo = wvp.Topology.from_faces(counts, idx)
    res = wvp.correct_points(pts * scale, topo, rest_points=pts)
    assert res.relative_error.max() <= tol.volume
    radii = np.linalg.norm(res.points[0], axis=1)
    assert abs(radii.mean() - 1.0) < 0.25 * abs(scale - 1.0) + 1e-6, (scale, radii.mean())


@settings(max_examples=8, deadline=None)
@given(
    quat=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    shift=st.lists(st.floats(-5, 5), min_size=3, max_size=3),
    method=st.sampled_from(["global", "deformation"]),
)
def test_rigid_motion_changes_nothing(quat, shift, method):
    """A rigidly moved mesh has its rest volume already: the correction leaves every point where it was.

    Rounding the moved points to float32 changes this coarse mesh's volume by up to ~1e-7, so the test
    stops at tol.volume (1e-6), above that representation noise."""
    pts, counts, idx = capped_cylinder(12, 8)
    topo = wvp.Topology.from_faces(counts, idx)
    moved = (Rotation.from_quat(quat).apply(pts) + np.asarray(shift)).astype(np.float32)
    res = wvp.correct_points(moved, topo, rest_points=pts, method=method, tolerance=tol.volume)
    np.testing.assert_array_equal(res.points[0], moved)
    assert res.iterations[0] == 0


def test_each_shell_keeps_its_own_volume():
    """Two spheres, only one squashed: each returns to its own rest volume; the other does not move."""
    pts, counts, idx = uv_sphere(16, 12)
    topo = wvp.Topology.from_faces(np.r_[counts, counts], np.r_[idx, idx + len(pts)])
    rest = np.vstack([pts, pts * 0.3 + 4.0])
    frame = rest.copy()
    frame[: len(pts), 2] *= 0.7
    res = wvp.correct_points(frame, topo, rest_points=rest)
    assert res.relative_error.max() <= tol.volume
    np.testing.assert_array_equal(res.points[0, len(pts):], frame[len(pts):].astype(np.float32))


def test_open_shell_corrected_and_reported():
    """An uncapped bent tube is closed virtually, corrected to its rest volume, and reported open."""
    pts, _counts, idx = capped_cylinder(24, 40)
    side = idx.reshape(-1, 3)[: 2 * 24 * 39]
    topo = wvp.Topology.from_faces(np.full(len(side), 3), side.ravel(), point_count=len(pts))
    frames = lbs_bend(pts, frames=4, angle=np.pi / 2, width=2.0, pivot="axis")
    res = wvp.correct_points(frames, topo, rest_points=pts)
    assert res.open_shells == [0]
    assert res.relative_error.max() <= tol.volume, res.relative_error
    np.testing.assert_array_equal(res.points[:, -2:], frames[:, -2:])  # cap centres: in no triangle


def test_mask_pins_vertices(bent_cylinder):
    """Vertices with mask 0 do not move; the others still restore the volume."""
    topo, pts, frames = bent_cylinder
    mask = (pts[:, 2] > 4.0).astype(np.float32)
    res = wvp.correct_points(frames, topo, mask=mask, method="global")
    pinned = mask == 0
    np.testing.assert_array_equal(res.points[:, pinned], frames[:, pinned])
    assert res.relative_error.max() <= tol.volume


def test_welded_copies_move_together():
    """A cube split into 24 points (one per face corner, as glTF stores it) welds closed; every copy of a
    corner gets the same displacement, so the seams stay shut."""
    from conftest import unit_cube

    pts, counts, idx = unit_cube()
    split = pts[idx]
    topo = wvp.Topology.from_faces(counts, np.arange(24), weld_points=split)
    assert topo.is_closed
    frame = (split * np.array([1.0, 1.0, 0.7])).astype(np.float32)
    res = wvp.correct_points(frame, topo, rest_points=split)
    assert res.relative_error.max() <= tol.volume
    corrected = res.points[0]
    for v in range(topo.vertex_count):
        copies = corrected[topo.weld_map == v]
        np.testing.assert_array_equal(copies, np.broadcast_to(copies[0], copies.shape))


def test_chunks_and_previous_reference_are_seamless(bent_cylinder):
    """Chunked processing gives the same result as one batch, pose-to-pose reference included."""
    topo, _pts, frames = bent_cylinder
    for reference in ("previous", "rest", 3):
        whole = wvp.correct_points(frames, topo, method="deformation", reference=reference)
        parts = wvp.correct_points(frames, topo, method="deformation", reference=reference, chunk_frames=2)
        np.testing.assert_array_equal(whole.points, parts.points)
        np.testing.assert_array_equal(whole.iterations, parts.iterations)


def test_twist_and_strain_options_converge():
    """The 175° candy-wrapper twist (−17 % volume) converges with every DG measure / weighting option given
    enough iterations (the step clamp spreads a large correction over several steps)."""
    pts, counts, idx = capped_cylinder(32, 60)
    topo = wvp.Topology.from_faces(counts, idx)
    frames = lbs_twist(pts, frames=5, width=2.0)
    for measure in ("frobenius", "strain"):
        for weighting in ("complement", "direct"):
            res = wvp.correct_points(frames, topo, method="deformation", deformation_measure=measure,
                                     deformation_weighting=weighting, iterations=16)
            assert res.relative_error.max() <= tol.volume, (measure, weighting, res.relative_error.max())


def test_warp_array_input():
    """Warp arrays are accepted (their device is used) and give the NumPy result."""
    import warp as wp

    pts, counts, idx = capped_cylinder(12, 8)
    topo = wvp.Topology.from_faces(counts, idx)
    frames = lbs_bend(pts, frames=3, angle=1.0, pivot="axis")
    res_np = wvp.correct_points(frames, topo)
    res_wp = wvp.correct_points(wp.array(frames, dtype=wp.float32, device="cpu"), topo)
    np.testing.assert_array_equal(res_np.points, res_wp.points)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"method": "magic"}, "method must be one of"),
        ({"mode": "fast"}, "mode must be one of"),
        ({"reference": "bind"}, "reference must be"),
        ({"reference": 99}, "reference frame 99"),
        ({"iterations": -1}, "iterations must be"),
        ({"mask": np.full(5, 0.5)}, "mask must be"),
    ],
)
def test_bad_options_raise(bent_cylinder, kwargs, message):
    """Bad options raise ValueError saying what is wrong."""
    topo, _pts, frames = bent_cylinder
    with pytest.raises(ValueError, match=message):
        wvp.correct_points(frames, topo, **kwargs)


def test_nan_input_names_the_frame(bent_cylinder):
    """NaN or Inf in the input raises ValueError naming the first bad frame; the input is untouched."""
    topo, _pts, frames = bent_cylinder
    bad = frames.copy()
    bad[5, 10, 1] = np.nan
    keep = bad.copy()
    with pytest.raises(ValueError, match="frame 5"):
        wvp.correct_points(bad, topo)
    np.testing.assert_array_equal(bad, keep)
    with pytest.raises(ValueError, match=r"shape"):
        wvp.correct_points(frames[:, :10], topo)


def step_tolerance(schedule: str, moved: float) -> float:
    """Agreement of a schedule's points with the split schedule's: float32 rounding, and for the vertex-major
    schedule, whose steps read float16 directions (relative rounding 4.9e-4), 1e-3 of the largest move."""
    return max(1e-5, 1e-3 * moved) if schedule == "vertex" else 1e-5


@pytest.mark.parametrize("method", ["global", "deformation"])
def test_schedules_agree(device, bent_cylinder, method):
    """The vertex-major, split and block-serial launch schedules give the same correction (float32
    rounding)."""
    from wvp import VolumeCorrector
    from wvp.core.schedules import SCHEDULES

    topo, pts, frames = bent_cylinder
    results = {}
    for schedule in SCHEDULES:
        vc = VolumeCorrector(topo, pts, method=method, device=device, max_frames=len(frames), schedule=schedule)
        x = vc.upload(frames)
        out = vc.correct_slots(x, frames=len(frames))
        results[schedule] = (vc.download(out, len(frames)), vc.results(len(frames)))
        with pytest.raises(ValueError, match="frames=.* must be between"):
            vc.correct_slots(x, frames=x.shape[0 if vc.schedule.frame_major else 1] + 1)
    ref_points, (ref_before, ref_after, _) = results["split"]
    moved = np.abs(ref_points - vc.dt.to_slots(frames)).max()
    for schedule, (points, (before, after, iters)) in results.items():
        np.testing.assert_allclose(points, ref_points, atol=step_tolerance(schedule, moved), err_msg=schedule)
        # float64 ring sums agree to 1e-9; the vertex-major kernels sum float32 cross products
        np.testing.assert_allclose(before, ref_before, rtol=tol.float32_volume if schedule == "vertex" else 1e-9,
                                   err_msg=schedule)
        assert np.abs(after - ref_after).max() / ref_after.max() <= tol.volume, schedule


@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_vertex_major_float16_steps_are_scale_free(device, scale):
    """The vertex-major steps' float16 directions and radii are scaled to the mesh's edge length: a bent
    cylinder in millimetres or kilometres is corrected as at unit scale (no float16 underflow or overflow).
    A 60° bend: at 90° the safeguard trims one sliver triangle's corners in the last frame, and its float32
    no-flip bound is not scale-exact under CUDA's fused multiply-adds (those three points moved 0.7 % of the
    largest move apart on an H200), which is the safeguard's rounding, not the float16 scaling tested here."""
    from wvp import VolumeCorrector

    pts, counts, idx = capped_cylinder(24, 30)
    topo = wvp.Topology.from_faces(counts, idx)
    frames = lbs_bend(pts, frames=6, angle=np.pi / 3, width=2.0, pivot="axis")
    unit = VolumeCorrector(topo, pts, device=device, max_frames=6, schedule="vertex").correct(frames)
    vc = VolumeCorrector(topo, pts * scale, device=device, max_frames=6, schedule="vertex")
    scaled = vc.correct(frames * scale)
    assert np.isclose(vc.schedule.length_scale, scale * VolumeCorrector(topo, pts, schedule="vertex").schedule.length_scale)
    assert scaled.relative_error.max() <= tol.volume
    np.testing.assert_array_equal(scaled.iterations, unit.iterations)
    moved = np.abs(unit.points - frames).max()
    np.testing.assert_allclose(scaled.points / scale, unit.points, atol=step_tolerance("vertex", moved))


@pytest.mark.parametrize("schedule", ["serial", "split", "vertex"])
@pytest.mark.parametrize("method", ["global", "deformation"])
def test_a_pass_where_no_cell_steps_again_launches_nothing_more(device, schedule, method, monkeypatch):
    """A later pass whose stop test leaves no cell stepping (``any_active`` 0) skips the gradients, the linear
    and the exact step (``wp.capture_if``; the stop test set every step to 0): the same points, volumes,
    iterations and floors as launching them (bitwise on the CPU, to float rounding on CUDA), with the early exit
    and with every pass run (the next pass moves by those zero steps), while fewer ``linear_step`` launches run.
    The same comparison covers the other skip (``wp.capture_if`` on ``any_flagged``): where stage 0 flagged no
    cell, no scaled directions or stage 1."""
    from wvp import VolumeCorrector
    from wvp.core import corrector as cmod
    from wvp.kernels import correction as ck

    pts, counts, idx = uv_sphere(32, 24)
    topo = wvp.Topology.from_faces(counts, idx, weld_points=pts)
    press = sphere_press(pts, frames=6).astype(np.float32)  # the deformation method steps twice on two frames
    launches = {}
    real_launch, real_if = cmod.wp.launch, cmod.wp.capture_if

    def counting(kernel, *args, **kwargs):
        if kernel is ck.linear_step:
            launches[key] = launches.get(key, 0) + 1
        return real_launch(kernel, *args, **kwargs)

    monkeypatch.setattr(cmod.wp, "launch", counting)
    for early_exit in (True, False):
        out = {}
        for skip in (True, False):
            key = (early_exit, skip)
            if not skip:  # both branches' launches: the step-again branch whatever the condition
                monkeypatch.setattr(cmod.wp, "capture_if", lambda condition, on_true: on_true())
            # plain launches: a graph's capture runs both branches' callbacks (it records the conditional)
            vc = VolumeCorrector(topo, pts, method=method, device=device, max_frames=6, schedule=schedule,
                                 early_exit=early_exit, cuda_graph=False)
            res = vc.correct(press)
            monkeypatch.setattr(cmod.wp, "capture_if", real_if)
            out[skip] = res
        np.testing.assert_array_equal(out[True].iterations, out[False].iterations)
        if device == "cpu":
            np.testing.assert_array_equal(out[True].points, out[False].points)
            np.testing.assert_array_equal(out[True].volume_after, out[False].volume_after)
            np.testing.assert_array_equal(out[True].float32_floor, out[False].float32_floor)
        else:  # CUDA's float atomics add in no fixed order (the serial scatter's gradients too): the steps differ
            # by float32 rounding, the volumes they reach by the float32 volume's own
            moved = np.abs(out[False].points - press).max()
            np.testing.assert_allclose(out[True].points, out[False].points, atol=1e-6 * moved)
            np.testing.assert_allclose(out[True].volume_after, out[False].volume_after, rtol=tol.float32_volume)
            np.testing.assert_allclose(out[True].float32_floor, out[False].float32_floor, rtol=1e-6)
        assert out[True].relative_error.max() <= 1e-6
        assert out[True].iterations.max() == (1 if method == "global" else 2)
        assert launches[(early_exit, True)] < launches[(early_exit, False)]


@pytest.mark.parametrize("schedule", ["split", "vertex"])
def test_a_replayed_graph_of_fixed_passes_reports_the_volume_of_its_points(device, schedule):
    """``correct_slots`` with fixed passes (no early exit), captured as a CUDA graph and replayed twice (as
    ``wvp bench kernels`` times it): the volumes it reports are those of the points it returns (a float64
    NumPy volume of them, within each frame's float32 floor), as a plain call's are. Issue 12's first device runs
    printed a relative error of 2.3 for such a replay of the split schedule. CUDA only (graphs)."""
    import warp as wp

    from wvp import VolumeCorrector

    if not device.startswith("cuda"):
        pytest.skip("CUDA graphs")
    pts, counts, idx = capped_cylinder(32, 100)
    topo = wvp.Topology.from_faces(counts, idx)
    frames = lbs_bend(pts, frames=64, angle=np.pi / 2, width=2.0, pivot="axis").astype(np.float32)
    settings = wvp.CorrectionSettings(iterations=3, tolerance=0.0)
    vc = VolumeCorrector(topo, pts, settings=settings, device=device, max_frames=len(frames), schedule=schedule,
                         early_exit=False)
    x = vc.upload(frames)
    vc.correct_slots(x, frames=len(frames))  # load the modules before the capture
    with wp.ScopedCapture(device=device) as capture:
        out = vc.correct_slots(x, frames=len(frames))
    for _ in range(2):
        wp.capture_launch(capture.graph)
    _, after, _ = vc.results(len(frames))
    points = vc.download(out, len(frames))[:, vc.dt.slot_of_point]
    volume = numpy_triangle_volumes(points[:, topo.weld_representative], topo.triangles).sum(axis=1)
    np.testing.assert_array_less(np.abs(after[:, 0] - volume), vc.floors(len(frames))[:, 0] * np.abs(volume))
    assert np.abs(after[:, 0] - vc.target_volume[0]).max() / abs(vc.target_volume[0]) <= tol.volume


@pytest.mark.parametrize("method", ["global", "deformation"])
@pytest.mark.parametrize("shell", ["closed", "open"])
def test_early_exit_matches_fixed_passes(device, method, shell):
    """The loop that stops once no frame steps (``wp.capture_while``, early_exit) and the fixed loop of every
    pass give the same points, volumes and iteration counts, on a closed and an open shell (the caps' share
    of the exact step), and for a batch that needs no step."""
    from wvp import VolumeCorrector

    pts, counts, idx = capped_cylinder(24, 30)
    if shell == "open":
        side = idx.reshape(-1, 3)[: 2 * 24 * 29]
        topo = wvp.Topology.from_faces(np.full(len(side), 3), side.ravel(), point_count=len(pts))
    else:
        topo = wvp.Topology.from_faces(counts, idx)
    bend = lbs_bend(pts, frames=12, angle=np.pi / 2, width=2.0, pivot="axis").astype(np.float32)
    rest = np.broadcast_to(pts, bend.shape).astype(np.float32)
    for frames in (bend, rest):
        out = {}
        for early_exit in (True, False):
            vc = VolumeCorrector(topo, pts, method=method, device=device, max_frames=12, early_exit=early_exit)
            res = vc.correct(frames)
            out[early_exit] = (res.points, res.volume_before, res.volume_after, res.iterations)
        (p1, before1, after1, it1), (p0, before0, after0, it0) = out[True], out[False]
        np.testing.assert_allclose(p1, p0, atol=1e-6)
        np.testing.assert_allclose(before1, before0, rtol=1e-12)
        np.testing.assert_allclose(after1, after0, rtol=1e-9)
        np.testing.assert_array_equal(it1, it0)
        if frames is rest:
            assert not it1.any()
            np.testing.assert_array_equal(p1, rest)
        else:
            assert it1[1:].min() >= 1  # frame 0 of the bend is the rest pose


@pytest.mark.parametrize("method", ["global", "deformation"])
def test_fine_mesh_bend_restored_within_4_iterations(method):
    """The same 90° elbow on the 128×600 cylinder (76,802 points): ≤ 1e-6 within 4 iterations, so the
    step's safeguard does not stall the defaults on a fine mesh."""
    pts, counts, idx = capped_cylinder(128, 600)
    topo = wvp.Topology.from_faces(counts, idx)
    frames = lbs_bend(pts, frames=3, angle=np.pi / 2, width=2.0, pivot="axis")
    res = wvp.correct_points(frames, topo, method=method, iterations=4)
    assert res.relative_error.max() <= tol.volume, res.relative_error.ravel()


@pytest.mark.parametrize("method, reference", [("global", "rest"), ("deformation", "rest"), ("deformation", "previous")])
def test_cpu_workers_give_the_single_thread_result(bent_cylinder, method, reference):
    """CPU workers correcting chunks concurrently (threads=2) give bit-identical results to one thread."""
    topo, _pts, frames = bent_cylinder
    one = wvp.correct_points(frames, topo, method=method, reference=reference, threads=1, chunk_frames=3)
    two = wvp.correct_points(frames, topo, method=method, reference=reference, threads=2, chunk_frames=3)
    np.testing.assert_array_equal(one.points, two.points)
    np.testing.assert_array_equal(one.volume_after, two.volume_after)
    np.testing.assert_array_equal(one.iterations, two.iterations)


def test_corrector_results_survive_the_next_chunk(bent_cylinder):
    """VolumeCorrector.correct returns copies: a later call on the same corrector (its buffers reused, as in
    the streaming pipeline) leaves an earlier result as it was."""
    topo, pts, frames = bent_cylinder
    corrector = wvp.VolumeCorrector(topo, pts, max_frames=3)
    first = corrector.correct(frames[6:9])
    kept = (first.points.copy(), first.volume_before.copy(), first.volume_after.copy())
    corrector.correct(frames[0:3])
    np.testing.assert_array_equal(first.points, kept[0])
    np.testing.assert_array_equal(first.volume_before, kept[1])
    np.testing.assert_array_equal(first.volume_after, kept[2])
    assert first.relative_error.max() <= tol.volume


def test_schedules_agree_on_an_open_shell(device):
    """Every schedule agrees on an uncapped tube too (the virtual cap sums of each)."""
    from wvp import VolumeCorrector
    from wvp.core.schedules import SCHEDULES

    pts, _counts, idx = capped_cylinder(24, 40)
    side = idx.reshape(-1, 3)[: 2 * 24 * 39]
    topo = wvp.Topology.from_faces(np.full(len(side), 3), side.ravel(), point_count=len(pts))
    frames = lbs_bend(pts, frames=4, angle=np.pi / 2, width=2.0, pivot="axis")
    out = {}
    for schedule in SCHEDULES:
        vc = VolumeCorrector(topo, pts, device=device, max_frames=len(frames), schedule=schedule)
        out[schedule] = vc.correct(frames)
    moved = np.abs(out["split"].points - frames).max()
    for schedule, res in out.items():
        assert res.relative_error.max() <= tol.volume, schedule
        np.testing.assert_allclose(res.points, out["split"].points, atol=step_tolerance(schedule, moved),
                                   err_msg=schedule)


def test_paper_mode_resolves_the_solver_it_runs():
    """``mode="paper"`` has only Eq. 4.2's per-cluster step: its settings (and so every report) say
    ``solver="cluster"`` whichever was asked; wvp mode keeps the one given."""
    assert wvp.CorrectionSettings(method="local", mode="paper", solver="joint").solver == "cluster"
    assert wvp.CorrectionSettings(method="local", solver="joint").solver == "joint"
    assert wvp.CorrectionSettings(method="local", solver="cluster").solver == "cluster"


def test_one_chunk_correctors_skip_pinned_staging_and_graphs(monkeypatch):
    """``correct_points`` builds its correctors with page-locked staging and a CUDA graph only where a
    corrector runs more than one chunk (both cost more to set up than one chunk saves); the results do not
    depend on it."""
    from wvp import dispatch

    pts, counts, idx = capped_cylinder(8, 6)
    topo = wvp.Topology.from_faces(counts, idx)
    frames = lbs_bend(pts, frames=6).astype(np.float32)
    seen = []
    real = dispatch.VolumeCorrector

    def spy(*args, **kwargs):
        seen.append((kwargs["pinned"], kwargs["cuda_graph"]))
        return real(*args, **kwargs)

    monkeypatch.setattr(dispatch, "VolumeCorrector", spy)
    one = wvp.correct_points(frames, topo, threads=1)
    assert seen == [(False, False)]
    seen.clear()
    many = wvp.correct_points(frames, topo, threads=1, chunk_frames=2)
    assert seen == [(True, True)]
    seen.clear()
    wvp.correct_points(frames, topo, threads=3, chunk_frames=2)  # three workers, a chunk each
    assert seen == [(False, False)] * 3
    np.testing.assert_array_equal(one.points, many.points)
