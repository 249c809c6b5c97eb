"""The exact step (docs/method.md §4): the cubic of the volume along a direction, its root, the no-flip
safeguard and the float32 floor, against NumPy float64 on closed and open meshes."""

import numpy as np
import pytest
import warp as wp
from conftest import one_ulp_nudge
from hypothesis import given, settings
from hypothesis import strategies as st

import wvp
from wvp.kernels import correction as ck
from wvp.kernels import terms as tk
from wvp.scenes import capped_cylinder, lbs_bend, uv_sphere
from wvp.tolerances import tol


def two_shells(open_tube: bool):
    """A UV sphere and a cylinder (capped, or an open tube whose two boundary loops are closed virtually)."""
    sp, sc, si = uv_sphere(12, 10, radius=0.8)
    cp, cc, ci = capped_cylinder(12, 16)
    if open_tube:
        tri = ci.reshape(-1, 3)[: 2 * 12 * 15]
        cc, ci = np.full(len(tri), 3), tri.ravel()
    cp = cp + np.array([3.0, 0.0, 0.0])
    points = np.r_[sp, cp].astype(np.float64)
    topo = wvp.Topology.from_faces(np.r_[sc, cc], np.r_[si, ci + len(sp)], point_count=len(points))
    return points, topo


def np_capped_volume(points, topo):
    """float64 [shells]: each shell's volume, open shells closed by fans to their loops' centroids."""
    p = np.asarray(points, np.float64)[topo.weld_representative]
    origin = np.stack([p[topo.shell_of_vertex == s].mean(axis=0) for s in range(topo.shell_count)])
    tri = topo.triangles
    o = origin[topo.shell_of_triangle]
    terms = np.einsum("ij,ij->i", p[tri[:, 0]] - o, np.cross(p[tri[:, 1]] - o, p[tri[:, 2]] - o)) / 6.0
    vol = np.bincount(topo.shell_of_triangle, weights=terms, minlength=topo.shell_count)
    for loop, s in zip(topo.boundary_loops, topo.loop_shell):
        ring = p[np.asarray(loop)] - origin[s]
        centre = ring.mean(axis=0)
        vol[s] += np.sum(np.einsum("j,ij->i", centre, np.cross(np.roll(ring, -1, axis=0), ring))) / 6.0
    return vol


def smooth_directions(points, seed):
    """A smooth random direction field [V, 3] (a random affine map plus a low-frequency wave)."""
    rng = np.random.default_rng(seed)
    m = rng.standard_normal((3, 3)) * 0.05
    return (points @ m.T + 0.02 * np.sin(points @ rng.standard_normal((3, 3)))).astype(np.float64)


def device_cubic(points, topo, d, device):
    """The per-shell ``(a₁, a₂, a₃)`` the frame-major kernels (``ck.cubic``, ``ck.cap_cubic``) accumulate for
    the direction field ``d`` [V, 3] (the caps' sums combined by :func:`wvp.kernels.terms.cubic_cap`'s
    formula): float64 [shells, 3]."""
    vc = wvp.VolumeCorrector(topo, points, device=device, max_frames=1, schedule="split")
    dt, shells = vc.dt, topo.shell_count
    x = vc.upload(points[None])
    grads = wp.array(dt.to_slots(d[None].astype(np.float32)), dtype=wp.vec3, device=device)
    weight = wp.ones((1, dt.slot_count), dtype=wp.float32, device=device)
    factor = wp.ones((1, dt.slot_count), dtype=wp.float32, device=device)
    vc.active.fill_(1)  # stepping cells: the whole cubic (a cell that does not step sums |c₀| alone)
    wp.launch(ck.cubic, dim=(1, dt.layout.triangle_slot_count),
              inputs=[x, grads, weight, x, dt.triangle_slots, dt.triangle_block_shell, vc.origin, vc.active,
                      vc.coefficient, 0, 1, shells],
              outputs=[vc.cubic_sum, vc.bound_neg, vc.bound_pos, factor, vc.flagged], block_dim=256, device=device)
    vc.cap_cubic(x, grads, weight, 1.0, 1)
    sums = vc.cubic_sum.numpy()[: 4 * shells].reshape(shells, 4)[:, :3].copy()
    caps = vc.cap_sums.numpy()[0]
    for loop, s in enumerate(topo.loop_shell):
        n = len(topo.boundary_loops[loop])
        m, dm, s0, s1, s2 = caps[loop, 0] / n, caps[loop, 1] / n, caps[loop, 2], caps[loop, 3], caps[loop, 4]
        sums[s] += [m @ s1 + dm @ s0, m @ s2 + dm @ s1, dm @ s2]
    return sums / 6.0


@pytest.mark.parametrize("open_tube", [False, True], ids=["closed", "open"])
def test_cubic_coefficients_match_float64(device, open_tube):
    """The accumulated cubic ``V(t) = V + a₁t + a₂t² + a₃t³`` of every shell along a random direction field
    equals the float64 volume of ``p + t d`` (fitted at four ``t``), caps of the open tube included."""
    points, topo = two_shells(open_tube)
    points = points.astype(np.float32).astype(np.float64)  # the kernels see float32 points
    d = smooth_directions(points, 3).astype(np.float32).astype(np.float64)
    ts = np.array([0.0, 0.5, -0.5, 1.0])
    vols = np.stack([np_capped_volume(points + t * d, topo) for t in ts])
    fit = np.linalg.solve(np.vander(ts, 4, increasing=True), vols)[1:].T  # [shells, (a1, a2, a3)]
    got = device_cubic(points, topo, d, device)
    np.testing.assert_allclose(got, fit, rtol=1e-6, atol=1e-9 * np.abs(vols).max())


@pytest.mark.parametrize("open_tube", [False, True], ids=["closed", "open"])
def test_exact_step_restores_a_random_direction_in_one_pass(device, open_tube):
    """Along a random direction field, the exact step (the first root of the cubic) restores each shell's
    target volume, 5 % away, to 1e-6 in one pass (float32 points)."""
    points, topo = two_shells(open_tube)
    points = points.astype(np.float32).astype(np.float64)
    d = smooth_directions(points, 5).astype(np.float32).astype(np.float64)
    a = device_cubic(points, topo, d, device)
    volume = np_capped_volume(points, topo)
    target = volume * np.array([1.05, 0.95])

    @wp.kernel
    def solve(coeff: wp.array2d(dtype=wp.float64), out: wp.array(dtype=wp.float64)):
        i = wp.tid()
        out[i] = tk.exact_step(coeff[i, 0], coeff[i, 1], coeff[i, 2], coeff[i, 3], wp.float64(-1.0e300),
                               wp.float64(1.0e300), wp.float64(0.5))

    coeff = np.c_[target - volume, a]
    t = wp.zeros(topo.shell_count, dtype=wp.float64, device=device)
    wp.launch(solve, dim=topo.shell_count, inputs=[wp.array(coeff, dtype=wp.float64, device=device)], outputs=[t],
              device=device)
    shell = topo.shell_of_vertex[topo.weld_map]
    moved = (points + t.numpy()[shell][:, None] * d).astype(np.float32)
    err = np.abs(np_capped_volume(moved, topo) / target - 1.0)
    assert err.max() <= tol.volume, err


def max_normal_turn(before, after, topo) -> float:
    """Largest angle (degrees) between a triangle's normal before and after, over non-degenerate triangles."""
    tri, rep = topo.triangles, topo.weld_representative
    worst = 0.0
    for a, b in zip(np.asarray(before, np.float64), np.asarray(after, np.float64)):
        na = np.cross(a[rep][tri[:, 1]] - a[rep][tri[:, 0]], a[rep][tri[:, 2]] - a[rep][tri[:, 0]])
        nb = np.cross(b[rep][tri[:, 1]] - b[rep][tri[:, 0]], b[rep][tri[:, 2]] - b[rep][tri[:, 0]])
        la, lb = np.linalg.norm(na, axis=1), np.linalg.norm(nb, axis=1)
        ok = la > 1e-9 * la.max()
        cos = np.einsum("ij,ij->i", na, nb)[ok] / np.maximum(la * lb, 1e-300)[ok]
        worst = max(worst, float(np.degrees(np.arccos(np.clip(cos.min(), -1.0, 1.0)))))
    return worst


_CYLINDER = capped_cylinder(16, 24)
_CYLINDER_TOPO = wvp.Topology.from_faces(_CYLINDER[1], _CYLINDER[2])


@settings(max_examples=12, deadline=None)
@given(squash=st.floats(0.3, 1.0), angle=st.floats(0.0, 2.4), method=st.sampled_from(["global", "deformation"]),
       weighting=st.sampled_from(["complement", "direct"]))
def test_safeguard_never_flips_a_triangle(squash, angle, method, weighting):
    """Random squashes (to 30–100 % of the height) and LBS bends (up to 137°): the correction restores the
    volume and no triangle's normal turns 90° or more against the input."""
    pts = _CYLINDER[0]
    frames = lbs_bend(pts, frames=2, angle=angle, width=2.0, pivot="axis")[1:].astype(np.float64)
    mid = frames[..., 2].mean()
    frames[..., 2] = mid + (frames[..., 2] - mid) * squash
    res = wvp.correct_points(frames, _CYLINDER_TOPO, rest_points=pts, method=method,
                             deformation_measure="strain" if weighting == "direct" else None,
                             deformation_weighting=weighting, device="cpu")
    assert max_normal_turn(frames, res.points, _CYLINDER_TOPO) < 90.0
    assert res.relative_error.max() <= tol.volume


def test_float32_floor_is_small_and_honoured(device):
    """The float32 floor (ε₃₂ Σ|vol_t| / |V⁰|) is at most 1e-6 on the test meshes, and with tolerance 0 the
    stop test stops each frame at its floor in a few passes instead of running every iteration."""
    pts, counts, idx = capped_cylinder(32, 40)
    topo = wvp.Topology.from_faces(counts, idx)
    frames = lbs_bend(pts, frames=6, angle=np.pi / 2, width=2.0, pivot="axis")
    points, two = two_shells(True)
    for frames_, topo_, rest in ((frames, topo, pts), (points[None] * 1.02, two, points)):
        res = wvp.correct_points(frames_, topo_, rest_points=rest, tolerance=0.0, iterations=8, device=device)
        assert res.float32_floor.max() <= 1e-6, res.float32_floor
        assert res.float32_floor.min() > 0.0
        assert res.iterations.max() <= 3, res.iterations
        assert np.all(res.relative_error <= 2 * np.maximum(res.float32_floor, tol.float32_volume)), (
            res.relative_error, res.float32_floor)


def _count_flagged(vc) -> list:
    """A list that receives, at each launch of the corrector's direction scaling, the cells flagged for it (the
    corrector must run without a CUDA graph: this reads the flags back)."""
    scale, seen = vc.schedule.launch_scale, []

    def counting():
        seen.append(int(vc.flagged.numpy().sum()))
        scale()

    vc.schedule.launch_scale = counting
    return seen


def test_schedules_agree_where_the_safeguard_scales_directions(device):
    """A squash to 30 % with a 137° bend under strain / direct weights: stage 0 flags the cell (a sliver
    would hold the linear step back), the schedule scales the flagged cell's directions and stage 1 solves
    again; every schedule gives the same points (float32 rounding; float16 directions for vertex-major)."""
    from wvp.core.schedules import SCHEDULES

    pts = _CYLINDER[0]
    frames = lbs_bend(pts, frames=2, angle=2.4, width=2.0, pivot="axis")[1:].astype(np.float64)
    mid = frames[..., 2].mean()
    frames[..., 2] = mid + (frames[..., 2] - mid) * 0.3
    out, flagged = {}, {}
    for schedule in SCHEDULES:
        # no CUDA graph: the hook reads the flags back, which a graph capture cannot do
        vc = wvp.VolumeCorrector(_CYLINDER_TOPO, pts, device=device, max_frames=1, schedule=schedule,
                                 method="deformation", deformation_measure="strain", deformation_weighting="direct",
                                 cuda_graph=False)
        seen = _count_flagged(vc)
        res = vc.correct(frames)
        assert res.relative_error.max() <= tol.volume, schedule
        out[schedule], flagged[schedule] = res.points, seen
    assert all(max(seen) > 0 for seen in flagged.values()), flagged
    moved = np.abs(out["split"] - frames).max()
    for schedule, points in out.items():
        np.testing.assert_allclose(points, out["split"], atol=max(1e-5, 1e-3 * moved) if schedule == "vertex"
                                   else 1e-5 * max(1.0, moved), err_msg=schedule)


@pytest.mark.parametrize("schedule", ["serial", "vertex"])
def test_stage_one_recomputes_only_the_changed_blocks(schedule):
    """The block-serial and the vertex-major cubic's stage 1 add the kept stage-0 sums of the triangle blocks
    (chunks) no scaled direction touches and recompute the others: on a scene where the safeguard scales
    directions, the correction is bit for bit the one that recomputes every block, and it did reuse some."""
    pts = _CYLINDER[0]
    frames = lbs_bend(pts, frames=2, angle=2.4, width=2.0, pivot="axis")[1:].astype(np.float64)
    mid = frames[..., 2].mean()
    frames[..., 2] = mid + (frames[..., 2] - mid) * 0.3
    out, kept = {}, {}
    for every in (False, True):
        vc = wvp.VolumeCorrector(_CYLINDER_TOPO, pts, device="cpu", max_frames=1, schedule=schedule,
                                 method="deformation", deformation_measure="strain", deformation_weighting="direct")
        sched, scale, seen = vc.schedule, vc.schedule.launch_scale, []

        def scaling(sched=sched, scale=scale, every=every, seen=seen):
            scale()
            changed = sched.changed.numpy()
            seen.append((int(changed.sum()), changed.size))
            if every:
                sched.changed.fill_(1)

        sched.launch_scale = scaling
        out[every] = vc.correct(frames).points
        kept[every] = seen
    assert any(0 < n < size for n, size in kept[False]), kept
    np.testing.assert_array_equal(out[False], out[True])


def test_float32_floor_of_frames_that_step_and_frames_that_do_not(device):
    """The float32 floor ``ε₃₂ Σ_t |vol_t| / |V⁰|`` (real triangles) is the same formula whether the first
    pass solves the frame's step (the whole cubic) or the frame needs none (its ``|c₀|`` alone): both against
    a NumPy float64 transcription."""
    points, topo = two_shells(True)
    frames = np.stack([points, points * 1.02]).astype(np.float32)
    res = wvp.correct_points(frames, topo, rest_points=points, device=device)
    assert res.iterations.tolist() == [0, 1]
    p = frames.astype(np.float64)[:, topo.weld_representative]
    rest = points[topo.weld_representative]
    origin = np.stack([rest[topo.shell_of_vertex == s].mean(axis=0) for s in range(topo.shell_count)])
    tri, o = topo.triangles, origin[topo.shell_of_triangle]
    for f in range(2):
        terms = np.abs(np.einsum("ij,ij->i", p[f, tri[:, 0]] - o, np.cross(p[f, tri[:, 1]] - o, p[f, tri[:, 2]] - o)))
        want = 2.0**-23 * np.bincount(topo.shell_of_triangle, weights=terms) / 6.0 / np.abs(res.target_volume)
        np.testing.assert_allclose(res.float32_floor[f], want, rtol=1e-5, err_msg=f"frame {f}")


@pytest.mark.parametrize("method", ["global", "deformation"])
def test_a_one_ulp_change_of_the_input_barely_moves_the_correction(method):
    """The 7-frame LBS elbow (32×48) with half its coordinates moved by one float32 ulp is corrected to within
    2e-5 of the largest move (9.5e-7 here). The deepest bend collapses a triangle to float32 rounding: before
    such a triangle set no no-flip bound (``terms.normal_resolved``), it got one against its rounding's
    direction, or none, at random: 4.6e-4 apart."""
    pts, counts, idx = capped_cylinder(32, 48)
    topo = wvp.Topology.from_faces(counts, idx, weld_points=pts)
    frames = lbs_bend(pts, frames=7, pivot="axis").astype(np.float32)
    nudged = one_ulp_nudge(frames)
    vc = wvp.VolumeCorrector(topo, pts, settings=wvp.CorrectionSettings(method=method), max_frames=len(frames))
    base = vc.correct(frames).points.copy()
    assert np.abs(vc.correct(nudged).points - base).max() <= 2e-5 * np.abs(base - frames).max()


@pytest.mark.parametrize("method", ["global", "deformation"])
def test_the_cpu_lane_kernels_give_the_frame_by_frame_correction(method):
    """On the CPU the block-serial schedule's measuring pass, cubic stage 0, move and volume check take four
    frames a thread (``serial_scatter_lanes``, ``serial_vertex_sums_lanes``, ``serial_cubic_lanes``,
    ``serial_step_lanes``, ``serial_volume_lanes``): the same points, volumes, passes, floors, cubic sums and
    bounds bit for bit as the frame-by-frame kernels, with frames that do not fill the last lane group, a rest
    frame that does not step, an open shell (its loop sums), a static second shell, and, on a squash to 30 %
    with a 137° bend (the deformation method under strain / direct weights), the safeguard scaling directions
    and passes after the first."""
    pts = _CYLINDER[0]
    bend = lbs_bend(pts, frames=6, angle=2.4, width=2.0, pivot="axis").astype(np.float64)
    squash = bend.copy()
    mid = squash[..., 2].mean()
    squash[..., 2] = mid + (squash[..., 2] - mid) * 0.3
    options = {"deformation_measure": "strain", "deformation_weighting": "direct"} if method == "deformation" else {}
    side = _CYLINDER[2].reshape(-1, 3)[: 2 * 16 * 23]  # the tube without its caps: an open shell's loop sums
    tube = wvp.Topology.from_faces(np.full(len(side), 3), side.ravel(), point_count=len(pts))
    # two shells, the second static: its cells never step (the lanes of inactive cells)
    counts, idx = _CYLINDER[1], _CYLINDER[2]
    pair = wvp.Topology.from_faces(np.concatenate([counts, counts]), np.concatenate([idx, idx + len(pts)]))
    pair_frames = np.concatenate([bend, np.broadcast_to(pts + [5.0, 0.0, 0.0], bend.shape)], axis=1)
    cases = ((tube, pts, bend[:5], {}), (_CYLINDER_TOPO, pts, bend, {}), (_CYLINDER_TOPO, pts, squash[1:], options),
             (pair, pair_frames[0], pair_frames, {}))
    for topo, rest, frames, extra in cases:
        out, flagged = [], []
        for lanes in (False, True):
            vc = wvp.VolumeCorrector(topo, rest, device="cpu", max_frames=len(frames), schedule="serial",
                                     method=method, **extra)
            assert vc.schedule.lanes is not None
            if not lanes:
                vc.schedule.lanes = None
            seen = _count_flagged(vc)
            res = vc.correct(frames)
            # the last pass's cubic sums and no-flip bounds, and stage 0's kept block sums and bounds
            res.kept = [a.numpy().copy() for a in (vc.cubic_sum, vc.bound_neg, vc.bound_pos, vc.schedule.block_sums,
                                                   vc.schedule.block_bounds)]
            out.append(res)
            flagged.append(seen)
        plain, lane = out
        for a, b in zip(lane.kept, plain.kept):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(lane.points, plain.points)
        np.testing.assert_array_equal(lane.volume_after, plain.volume_after)
        np.testing.assert_array_equal(lane.iterations, plain.iterations)
        np.testing.assert_array_equal(lane.float32_floor, plain.float32_floor)
        assert flagged[0] == flagged[1]
        if method == "deformation" and extra is options:  # the squash
            assert plain.iterations.max() >= 2 and max(flagged[1]) > 0, (plain.iterations, flagged)
        if topo is pair:
            static = pair_frames[:, len(pts):].astype(np.float32)
            assert plain.iterations.max() >= 1 and np.array_equal(plain.points[:, len(pts):], static)
