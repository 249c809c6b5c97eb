"""The local method (thesis Ch. 4, ``method="local"``): what it restores, where it moves points, and its
device terms against NumPy float64 transcriptions."""

import argparse

import numpy as np
import pytest
import warp as wp
from conftest import one_ulp_nudge

import wvp
from wvp import cluster as cl
from wvp import scenes
from wvp.core.corrector import VolumeCorrector
from wvp.core.local import grouped_threads, tile_threads
from wvp.core.settings import add_correction_args, settings_from_args
from wvp.kernels import cluster as clk
from wvp.kernels import cluster_blocks as cbk
from wvp.kernels import cluster_solve as csk
from wvp.tolerances import BLOCK_DIM, tol

JOINT = 4.0  # the classic elbow's joint, the middle of its joint region (scenes.bend_rig on a length-8 cylinder)


@pytest.fixture(scope="module")
def elbow():
    pts, counts, idx = scenes.capped_cylinder(32, 48)
    topo = wvp.Topology.from_faces(counts, idx, weld_points=pts)
    return pts, topo, scenes.lbs_bend(pts, frames=7, pivot="axis")


def _far(points):
    """Vertices more than 2.5 radii (radius 1) from the joint."""
    return np.abs(np.asarray(points)[:, 2] - JOINT) > 2.5


@pytest.mark.parametrize("solver", ["joint", "cluster"])
def test_elbow_is_restored_per_cluster_and_stays_local(elbow, solver):
    """Classic elbow, 14 clusters, S = 0: every shell within 1e-6, every cluster within 1e-5 of its assigned
    volume, and the vertices more than 2.5 radii from the joint move < 1e-5 × radius, where the global
    method moves them visibly (> 1e-3). Each frame in at most two steps: each cluster's step solved on its own
    cubic (``cluster_solve.curved_correction``; the linear model alone took 2–3)."""
    pts, topo, frames = elbow
    res = wvp.correct_points(frames, topo, method="local", clusters=14, solver=solver)
    far = _far(pts)
    moved = np.linalg.norm(res.points - frames, axis=-1)
    assert res.iterations[1:].max() <= 2, res.iterations
    assert res.relative_error.max() <= 1e-6, res.relative_error.max(axis=1)
    assert res.cluster_error.max() <= 1e-5, res.cluster_error.max(axis=1)
    assert moved[:, far].max() < 1e-5, moved[:, far].max()
    global_moved = np.linalg.norm(wvp.correct_points(frames, topo).points - frames, axis=-1)
    assert global_moved[:, far].max() > 1e-3, global_moved[:, far].max()
    assert res.clusters.count == 14 and res.cluster_volume_after.shape == (7, 14)


def test_deterministic_for_a_fixed_seed(elbow):
    """The same settings (random seeding, a fixed cluster_seed) give the same clusters and points."""
    _, topo, frames = elbow
    a = wvp.correct_points(frames, topo, method="local", seeding="random", cluster_seed=3)
    b = wvp.correct_points(frames, topo, method="local", seeding="random", cluster_seed=3)
    np.testing.assert_array_equal(a.clusters.labels, b.clusters.labels)
    np.testing.assert_array_equal(a.points, b.points)


def _quad_cylinder(segments=32, rings=48, length=8.0):
    """A cylinder of quads along +z with an n-gon cap at each end (radius 1)."""
    theta = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(theta), np.sin(theta), np.zeros(segments)], 1)
    pts = np.concatenate([ring + [0, 0, z] for z in np.linspace(0, length, rings)])
    i, j = np.meshgrid(np.arange(segments), np.arange(rings - 1))
    a = (j * segments + i).ravel()
    b = (j * segments + (i + 1) % segments).ravel()
    quads = np.stack([a, b, b + segments, a + segments], 1)
    bottom = np.arange(segments)[::-1]
    top = (rings - 1) * segments + np.arange(segments)
    counts = [4] * len(quads) + [segments, segments]
    return pts, np.array(counts), np.concatenate([quads.ravel(), bottom, top])


def test_quad_mesh_with_a_static_second_shell():
    """A quad cylinder (n-gon caps) bent by the elbow next to a static box (a second shell), 14 clusters,
    S = 0: both shells within 1e-6, every cluster within 1e-5 of its assigned volume with no frame falling
    back to the shell-level step, the box does not move, and the far ends of the cylinder move < 1e-5 ×
    radius, where the global method moves them visibly (> 1e-3)."""
    pts, counts, idx = _quad_cylinder()
    box = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) + [4.0, 0.0, 0.0]
    box_faces = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
    n = len(pts)
    all_pts = np.concatenate([pts, box])
    topo = wvp.Topology.from_faces(np.concatenate([counts, [4] * 6]), np.concatenate([idx, (box_faces + n).ravel()]),
                                   weld_points=all_pts)
    assert topo.shell_count == 2
    bent = scenes.lbs_bend(pts, frames=5, pivot="axis")
    frames = np.concatenate([bent, np.broadcast_to(box.astype(np.float32), (5, 8, 3))], axis=1)
    settings = wvp.CorrectionSettings(method="local", clusters=14)
    clusters = cl.shot_clusters(topo, all_pts, frames, settings=settings)
    vc = VolumeCorrector(topo, all_pts, settings=settings, clusters=clusters, max_frames=len(frames))
    res = vc.correct(frames)
    moved = np.linalg.norm(res.points - frames, axis=-1)
    far = _far(pts)
    assert res.relative_error.max() <= 1e-6, res.relative_error.max(axis=0)
    assert not vc.schedule.fallback.numpy()[: len(frames)].any(), vc.schedule.fallback.numpy()[: len(frames)]
    assert res.cluster_error.max() <= 1e-5, res.cluster_error.max(axis=1)
    assert moved[:, n:].max() < 1e-6, moved[:, n:].max()
    assert moved[:, :n][:, far].max() < 1e-5, moved[:, :n][:, far].max()
    global_moved = np.linalg.norm(wvp.correct_points(frames, topo).points - frames, axis=-1)
    assert global_moved[:, :n][:, far].max() > 1e-3, global_moved[:, :n][:, far].max()


@pytest.mark.parametrize("shape", ["closed", "open"])
def test_a_frame_that_stops_early_keeps_its_results(elbow, shape):
    """Frames that stop at different passes, corrected in one chunk, give each frame exactly what it gives
    alone: a stopped frame is not measured again (its sums, error and assigned volumes stay as its last stop
    test left them) while the others step on. ``open``: a tube without caps, whose virtual caps are added to
    the shell volume per pass."""
    if shape == "closed":
        pts, topo, frames = elbow
    else:
        pts, counts, idx = _quad_cylinder()
        n_cap = 2 * len(pts) // 48  # the two n-gon caps close the tube: drop them
        topo = wvp.Topology.from_faces(counts[:-2], idx[:-n_cap], weld_points=pts)
        assert topo.loop_count == 2
        frames = scenes.lbs_bend(pts, frames=7, pivot="axis")
    # a tolerance tighter than the default, so that the frames stop at different passes (at the default the
    # exact cluster steps restore every frame of these elbows in the same number)
    settings = wvp.CorrectionSettings(method="local", clusters=14, smooth=2, tolerance=1e-8)
    clusters = cl.shot_clusters(topo, pts, frames, settings=settings)
    vc = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames))
    batch = vc.correct(frames)
    assert len(np.unique(batch.iterations[1:])) > 1, batch.iterations  # they stop at different passes
    for f in range(len(frames)):
        alone = vc.correct(frames[f:f + 1])
        assert alone.iterations[0] == batch.iterations[f]
        np.testing.assert_array_equal(alone.points[0], batch.points[f])
        np.testing.assert_array_equal(alone.volume_after[0], batch.volume_after[f])
        np.testing.assert_array_equal(alone.cluster_volume_after[0], batch.cluster_volume_after[f])
        np.testing.assert_array_equal(alone.cluster_assigned_volume[0], batch.cluster_assigned_volume[f])


def _vrg_clusters(topo, pts, frames, settings):
    """VRG's clusters with their enclaves kept (``enclaves="keep"``): the lens on the inside of a bend that
    makes big-bend frames fall back to the shell-level step (wvp mode merges it into its host)."""
    d = cl.mean_deformation(pts, frames, topo, measure=settings.deformation_measure)
    return cl.build_clusters(topo, pts, d, clusters=settings.clusters, enclaves="keep")


def test_a_frame_that_falls_back_is_measured_against_its_targets():
    """The per-cluster (diagonal) solve on the classic 32×48 elbow with 14 clusters: a frame that falls back to
    the shell-level step takes no cluster step, so its clusters' assigned volumes are their targets ``T_c``
    (not ``T_c + λ s_c`` with the ``λ`` of the diagonal solve it does not take) and its shell is still
    restored. VRG's enclaves kept (:func:`_vrg_clusters`), so that frames fall back."""
    pts, counts, idx = scenes.capped_cylinder(32, 48)
    topo = wvp.Topology.from_faces(counts, idx, weld_points=pts)
    frames = scenes.lbs_bend(pts, frames=7, pivot="axis")
    settings = wvp.CorrectionSettings(method="local", clusters=14, solver="cluster")
    clusters = _vrg_clusters(topo, pts, frames, settings)
    vc = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames))
    res = vc.correct(frames)
    sch, k = vc.schedule, clusters.count
    fell = np.flatnonzero(sch.fallback.numpy()[: len(frames)])
    assert len(fell), "no frame fell back"
    target = sch.target.numpy()[: len(frames) * k].reshape(-1, k)
    np.testing.assert_array_equal(res.cluster_assigned_volume[fell], target[fell])
    assert res.relative_error[fell].max() <= 1e-6
    assert res.cluster_error[fell].max() < 0.05, res.cluster_error[fell].max(axis=1)


def test_a_frame_that_falls_back_late_still_restores_its_shell():
    """The joint solve on an 8-frame 32×96 elbow with 14 clusters and 8 passes: a frame whose
    step raises its merit with no more than ``csk.SHELL_PASSES`` passes left switches to the shell-level
    step at once instead of halving that step (``csk.past_deadline``; halved, it fell back with no pass
    left, shell error 1e-4), so every frame's shell, that one's included, ends within 1e-6. VRG's enclaves
    kept (:func:`_vrg_clusters`), so that frames fall back."""
    pts, counts, idx = scenes.capped_cylinder(32, 96)
    topo = wvp.Topology.from_faces(counts, idx, weld_points=pts)
    frames = scenes.lbs_bend(pts, frames=8, pivot="axis")
    settings = wvp.CorrectionSettings(method="local", clusters=14, iterations=8)
    clusters = _vrg_clusters(topo, pts, frames, settings)
    vc = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames))
    res = vc.correct(frames)
    fell = np.flatnonzero(vc.schedule.fallback.numpy()[: len(frames)])
    assert len(fell), "no frame fell back"
    assert res.relative_error.max() <= 1e-6, res.relative_error.max(axis=1)


def test_the_shell_level_step_is_not_clipped():
    """``clk.apply_step``: a cluster step's move is clipped to ``cap``; the same move of a frame on the
    shell-level fallback is not (bounded by the no-flip factors alone, here 1: no incident triangle)."""
    dev = "cpu"
    a = lambda x, dtype: wp.array(np.asarray(x), dtype=dtype, device=dev)
    g = a([[[1.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]]], wp.vec3)
    ones = lambda dtype: a([[1], [1]], dtype)
    points, base = a(np.zeros((2, 1, 3)), wp.vec3), a(np.zeros((2, 1, 3)), wp.vec3)
    wp.launch(clk.apply_step, dim=(2, 1),
              inputs=[g, ones(wp.float32), a([[0], [0]], wp.int32), a([2.0, 2.0], wp.float64),
                      a(np.full((2, 1), 1e300), wp.float64), a([0, 0], wp.int32), a([0], wp.int32),
                      a([0, 0], wp.int32), 1.0, 0.5, a([0, 0], wp.int32), a([0, 1], wp.int32), 1,
                      a([0, 1], wp.int32), a([1, 1], wp.int32), a([1], wp.int32)], outputs=[points, base], device=dev)
    np.testing.assert_allclose(points.numpy()[:, 0, 0], [0.5, 2.0])


def test_a_fine_mesh_restores_every_shell_and_cluster_with_the_default_passes():
    """The 128×600 elbow, 8 frames, 35 clusters asked for, the defaults: VRG grows three enclaves inside the
    bend's cluster, merged into it (32 clusters), and then every shell and every cluster ends within 1e-5
    (shells 1e-6), the far ends staying put. With the enclaves kept, three frames fell back to the
    shell-level step and their worst cluster ended at 6e-3 (:func:`_vrg_clusters`)."""
    pts, counts, idx = scenes.capped_cylinder(128, 600)
    topo = wvp.Topology.from_faces(counts, idx, weld_points=pts)
    frames = scenes.lbs_bend(pts, frames=8, pivot="axis")
    settings = wvp.CorrectionSettings(method="local", clusters=35)
    clusters = cl.shot_clusters(topo, pts, frames, settings=settings)
    assert clusters.count == 32
    vc = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames))
    res = vc.correct(frames)
    assert res.relative_error.max() <= 1e-6, res.relative_error.max(axis=1)
    assert res.cluster_error.max() <= 1e-5, res.cluster_error.max(axis=1)
    _, joint, width = scenes.bend_rig(pts)
    far = np.abs(pts[:, 2] - (joint + 0.5 * width)) > 2.5
    moved = np.linalg.norm(res.points - frames, axis=-1)
    assert moved[:, far].max() < 1e-5, moved[:, far].max()


def test_local_passes_default_to_more_than_the_global_methods():
    """``iterations`` None resolves per method: 8, and 24 for the local method (its fallback frames' budget);
    an explicit value is kept; the CLI's default is None, so ``--method local`` gets 24."""
    assert wvp.CorrectionSettings().iterations == 8
    assert wvp.CorrectionSettings(method="deformation").iterations == 8
    assert wvp.CorrectionSettings(method="local").iterations == 24
    assert wvp.CorrectionSettings(method="local", iterations=3).iterations == 3
    parser = argparse.ArgumentParser()
    add_correction_args(parser)
    assert settings_from_args(parser.parse_args(["--method", "local"])).iterations == 24
    assert settings_from_args(parser.parse_args([])).iterations == 8


def _corrector(frames, topo, pts, **options):
    """A local corrector after the first (measuring) pass only: its buffers hold the input's terms."""
    settings = wvp.CorrectionSettings(method="local", iterations=0, **options)
    clusters = cl.shot_clusters(topo, pts, frames, settings=settings)
    vc = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames))
    return vc, vc.correct(frames)


def test_cluster_volumes_and_targets_match_numpy(elbow):
    """The first pass's terms against float64 transcriptions: the additive cluster volumes (cones to the shell
    origin), the §4.3 volumes (each cluster closed by its virtual caps, the host's ``cluster_volumes`` in
    mode "wvp"; a rigid bone cluster keeps its volume), and the frame targets: changes against the shell's dropped, Eq. 4.3 with S = 2, then the
    shell-level rest shared by |ΔV_c|."""
    pts, topo, frames = elbow
    vc, res = _corrector(frames, topo, pts, smooth=2)
    sch, C = vc.schedule, res.clusters
    k, F = C.count, len(frames)
    origin = vc.origin.numpy()[0]
    x = frames.astype(np.float64)[:, topo.weld_representative]
    a, b, c = (x[:, topo.triangles[:, i]] - origin for i in range(3))
    cones = np.einsum("fti,fti->ft", a, np.cross(b, c)) / 6.0
    additive = np.stack([np.bincount(C.labels, weights=row, minlength=k) for row in cones])
    np.testing.assert_allclose(res.cluster_volume_before, additive, rtol=0, atol=1e-9 * np.abs(additive).max())
    capped = cl.cluster_volumes(frames, topo, C.labels, k, mode="wvp")
    measured = sch.measured.numpy()[: F * k].reshape(F, k)
    np.testing.assert_allclose(measured, capped, rtol=0, atol=1e-9 * np.abs(capped).max())
    rest_rigid = sch.rest_cluster_volume
    rest32 = pts.astype(np.float32)  # the corrector's rest pose is float32
    np.testing.assert_allclose(rest_rigid, cl.cluster_volumes(rest32, topo, C.labels, k, mode="wvp")[0], rtol=0,
                               atol=1e-9 * np.abs(capped).max())
    bone = (C.centres[:, 2] > 6.6) | (C.centres[:, 2] < 1.4)  # clusters of one bone only
    assert bone.any()
    assert np.abs(rest_rigid[bone] - measured[:, bone]).max() < 1e-6 * abs(res.target_volume[0])
    # changes against the shell's are not put back; Eq. 4.3 (S = 2); the shell's rest in proportion to |ΔV|
    shell_change = res.target_volume[0] - res.volume_before[:, 0]
    dv = rest_rigid - measured
    dv = np.where(dv * shell_change[:, None] < 0, 0.0, dv)
    degree = np.diff(C.neighbour_offsets)
    for _ in range(2):
        dv = np.stack([(dv[:, j] + dv[:, C.neighbours(j)].sum(axis=1)) / (degree[j] + 1) for j in range(k)], 1)
    rest_of_shell = shell_change - dv.sum(axis=1)
    total = np.abs(dv).sum(axis=1, keepdims=True)
    share = np.where(total > 0, np.abs(dv) / np.where(total > 0, total, 1.0), 1.0 / k)
    expected = dv + rest_of_shell[:, None] * share
    change = sch.change.numpy()[: F * k].reshape(F, k)
    np.testing.assert_allclose(change[1:], expected[1:], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(change.sum(axis=1), shell_change, atol=1e-9)


def _block_sums(sch, kind, F, name, count, inputs, shapes):
    """Launch ``cluster_blocks.<kind>_<name>`` on the CPU into fresh float64 outputs (``(dtype, length)``s)."""
    outs = [wp.zeros(n, dtype=dtype, device="cpu") for dtype, n in shapes]
    if kind == "tile":
        wp.launch(getattr(cbk, "tile_" + name), dim=(F, tile_threads(name, count)), inputs=inputs,
                  outputs=outs, block_dim=BLOCK_DIM, device="cpu")
    else:
        wp.launch(getattr(cbk, "serial_" + name), dim=(F, count // BLOCK_DIM), inputs=inputs, outputs=outs,
                  device="cpu")
    return [o.numpy().copy() for o in outs]


def test_step_bounds_kernels_agree(elbow):
    """The no-flip bounds of ``clk.step_bounds`` (a thread per triangle of each of ``GROUP`` blocks, CUDA's: the
    quadratic in float32 with the horizon) and ``clk.serial_step_bounds`` (a thread per block, the CPU's:
    float64) along the same steps:
    the same triangles get no bound (a cluster with no step sets none), a float32 bound is the float64 one to
    the float32 root's rounding (99 % within 2e-5, every one within the √ε₃₂ of a double root), and where it is
    the horizon the float64 root lies no nearer."""
    pts, topo, frames = elbow
    vc, res = _corrector(frames, topo, pts)
    sch, F, k = vc.schedule, len(frames), res.clusters.count
    rng = np.random.default_rng(3)
    steps = rng.normal(scale=2e3, size=(F, k)) * (rng.random((F, k)) < 0.7)
    sch.step.assign(steps.ravel())
    sch.stepping.fill_(1)
    out = []
    for kernel, count in ((clk.step_bounds, grouped_threads(sch.triangle_count)),
                          (clk.serial_step_bounds, sch.triangle_count // BLOCK_DIM)):
        sch.bound.fill_(-1.0)
        wp.launch(kernel, dim=(F, count), inputs=[sch.x, sch.p[:F], sch.g, sch.w, sch.step_owner, sch.step,
                                                  sch.tri_slots, sch.tri_slot_id, k, *sch._live()],
                  outputs=[sch.bound], device=vc.device)
        out.append(sch.bound.numpy()[:F].copy())
    single, double = out
    real = vc.dt.layout.triangle_of_slot >= 0
    single, double = single[:, real], double[:, real]
    assert (single > 0).all() and (double > 0).all()
    horizon = float(tol.flip_horizon)
    at_horizon = single == np.float32(horizon)
    solved = (single < 1e300) & ~at_horizon
    assert ((single[double == 1e300] == 1e300) | at_horizon[double == 1e300]).all()
    assert (double[single == 1e300] >= horizon).all()  # none in float32: none, or far, in float64
    assert (double[at_horizon] >= horizon * (1 - 1e-5)).all()
    # a root of the float32 quadratic carries its coefficients' rounding divided by its slope: a few ulps for a
    # simple root, up to √ε₃₂ relative near a double root (b² ≈ 4 q0 q2), which random steps produce
    rel = np.abs(single[solved] - double[solved]) / np.abs(double[solved])
    assert rel.max() < 4.0 * np.sqrt(np.finfo(np.float32).eps), rel.max()
    assert np.quantile(rel, 0.99) < 2e-5, np.quantile(rel, 0.99)
    unbounded_by_step = np.zeros_like(single, dtype=bool)
    for f in range(F):  # every triangle all of whose corners' clusters take no step: no bound in either
        owner = sch.step_owner.numpy()[f]
        moving = np.concatenate([steps[f] != 0, [False]])[np.where(owner >= 0, owner, k)]
        tri = vc.dt.layout.triangle_slots[real]
        unbounded_by_step[f] = ~moving[tri].any(axis=1)
    assert unbounded_by_step.any() and (single[unbounded_by_step] == 1e300).all()
    assert (double[unbounded_by_step] == 1e300).all()
    assert solved.any() and at_horizon.any() and (single == 1e300).any()


@pytest.mark.parametrize("kind", ["tile", "serial"])
def test_block_sums_match_numpy(elbow, kind):
    """The block-reduced sums (tiled: CUDA's kernels, run here on the CPU; serial: the CPU's) against float64
    transcriptions from the same points, gradients, weights and step owners: the additive cluster and shell
    volumes, every entry of the Jacobian ``J[a, c] = Σ_{v stepped by c} ⟨∂Vol_a/∂p_v, w_v g_v⟩`` (border
    triangles add off-diagonal entries; float32 terms, to their rounding), each cluster's ``t_a²``, ``t_a³``
    coefficients along its own step (``curvature``), the gradients ``g_v = 1/6 Σ n_t``, the shell rates ``G_c`` and Eq. 4.2's
    denominators, Eq. 4.4's weight sums and Eq. 4.5's largest value."""
    pts, topo, frames = elbow
    vc, res = _corrector(frames, topo, pts)
    sch, C, lay = vc.schedule, res.clusters, vc.dt.layout
    k, F, shells = C.count, len(frames), vc.shell_count
    p32, w32, owner = sch.p.numpy()[:F].copy(), sch.w_step.numpy()[:F].copy(), sch.step_owner.numpy()[:F].copy()
    g32 = sch.g.numpy()[:F].copy()
    assert vc.pass_index.numpy()[0] == 0  # every frame is worked on
    assert (owner != C.vertex_cluster[np.maximum(lay.vertex_of_slot, 0)][None]).any()  # border steps exist
    p, w = p32.astype(np.float64), w32.astype(np.float64)
    tos = lay.triangle_of_slot
    tri = lay.triangle_slots[tos >= 0]
    lab = C.labels[tos[tos >= 0]]
    o = vc.origin.numpy()[C.shell[lab]]
    r = [p[:, tri[:, j]] - o for j in range(3)]
    vol = np.einsum("fti,fti->ft", r[0], np.cross(r[1], r[2])) / 6.0
    volume = np.stack([np.bincount(lab, weights=row, minlength=k) for row in vol])
    jac, jac_abs = np.zeros((F, k, k)), np.zeros((F, k, k))
    for j in range(3):
        c = owner[:, tri[:, j]]
        d = (w32[:, tri[:, j], None] * g32[:, tri[:, j]]).astype(np.float64)  # w g in float32, as the kernel
        term = np.einsum("fti,fti->ft", np.cross(r[(j + 1) % 3], r[(j + 2) % 3]), d) / 6.0
        f_idx = np.broadcast_to(np.arange(F)[:, None], c.shape)
        keep = c >= 0
        at = (f_idx[keep], np.broadcast_to(lab, c.shape)[keep], c[keep])
        np.add.at(jac, at, term[keep])
        size = (np.linalg.norm(r[(j + 1) % 3], axis=-1) * np.linalg.norm(r[(j + 2) % 3], axis=-1)
                * np.linalg.norm(d, axis=-1) / 6.0)  # what a float32 term's rounding is relative to
        np.add.at(jac_abs, at, size[keep])
    args = [sch.p[:F], sch.g, sch.w_step, sch.step_owner, sch.tri_slots, sch.tri_cluster, sch.cluster_shell,
            sch.cluster_origin, 0, 1, 1, k, shells, *sch._live()]
    cv, sv, jv, hv = _block_sums(sch, kind, F, "triangle_terms", sch.triangle_count, args,
                                 [(wp.float64, F * k), (wp.float64, F * shells), (wp.float64, F * k * k),
                                  (wp.float64, 2 * F * k)])
    np.testing.assert_allclose(cv.reshape(F, k), volume, rtol=0, atol=1e-12 * np.abs(volume).max())
    np.testing.assert_allclose(sv.reshape(F, shells)[:, 0], volume.sum(axis=1), rtol=1e-13)
    assert np.count_nonzero(jac * (1 - np.eye(k))) > 0
    jv = jv.reshape(k, k, F).transpose(2, 0, 1)  # frame-minor: J[a, c] of frame f at (a k + c) F + f
    # the Jacobian's terms are float32 (summed in float64): each within a few float32 ulps of |r₁||r₂||d| / 6
    assert np.all(np.abs(jv - jac) <= 8 * np.finfo(np.float32).eps * jac_abs + 1e-300), np.abs(jv - jac).max()
    # the t_a², t_a³ coefficients of each cluster's volume along its own step: each triangle of cluster a with
    # the directions of the corners a steps (the others' 0), det(r + t e) expanded (float32 terms: to 1e-5 of
    # each and 1e-7 of the frame's largest)
    e = [np.where((owner[:, tri[:, j]] == lab)[..., None],
                  (w32[:, tri[:, j], None] * g32[:, tri[:, j]]).astype(np.float64), 0.0) for j in range(3)]
    det = lambda x, y, z: np.einsum("fti,fti->ft", x, np.cross(y, z))
    per = lambda v: np.stack([np.bincount(lab, weights=row, minlength=k) for row in v])
    c2 = per(det(e[0], e[1], r[2]) + det(e[0], r[1], e[2]) + det(r[0], e[1], e[2])) / 6.0
    c3 = per(det(e[0], e[1], e[2])) / 6.0
    hv = hv.reshape(F, k, 2)
    for got, want in ((hv[..., 0], c2), (hv[..., 1], c3)):
        assert np.abs(want).max() > 0
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7 * np.abs(want).max())
    # gradients, rates along w_step, Eq. 4.2's denominators (denominators on)
    normal = np.cross(r[1] - r[0], r[2] - r[0])
    grad = np.zeros_like(p)
    for j in range(3):
        for f in range(F):
            np.add.at(grad[f], tri[:, j], normal[f] / 6.0)
    slot_owner = sch.slot_owner.numpy()
    gg = np.einsum("fsi,fsi->fs", grad, grad)
    rate = np.stack([np.bincount(owner[f][owner[f] >= 0], weights=(w[f] * gg[f])[owner[f] >= 0], minlength=k)
                     for f in range(F)])
    den = np.stack([np.bincount(slot_owner[slot_owner >= 0], weights=gg[f][slot_owner >= 0], minlength=k)
                    for f in range(F)])
    g_out = wp.zeros_like(sch.g)
    args = [sch.p[:F], vc.dt.incidence_offsets, vc.dt.incidence_pairs, sch.w_step, sch.step_owner, sch.vertex_slot,
            sch.vertex_cluster, 1, 1, k, *sch._live(), g_out]
    rv, dv = _vertex_sums(sch, kind, F, args, k)
    np.testing.assert_allclose(g_out.numpy()[:F], grad, rtol=0, atol=1e-5 * np.abs(grad).max())
    np.testing.assert_allclose(rv.reshape(F, k), rate, rtol=1e-5)
    np.testing.assert_allclose(dv.reshape(F, k), den, rtol=1e-5)
    # Eq. 4.4's per-cluster weight sums and counts, Eq. 4.5's per-frame largest value
    ws, wc = _block_sums(sch, kind, F, "weight_sums", sch.vertex_count,
                         [sch.w_step, sch.vertex_slot, sch.vertex_cluster, k], [(wp.float64, F * k)] * 2)
    own = slot_owner >= 0
    np.testing.assert_allclose(ws.reshape(F, k), np.stack([np.bincount(slot_owner[own], weights=w[f][own],
                                                                       minlength=k) for f in range(F)]), rtol=1e-12)
    np.testing.assert_array_equal(wc.reshape(F, k), np.broadcast_to(np.bincount(slot_owner[own], minlength=k), (F, k)))
    (top,) = _block_sums(sch, kind, F, "frame_max", vc.dt.slot_count, [sch.w_step[:F]], [(wp.float32, F)])
    np.testing.assert_array_equal(top, w32.max(axis=1))
    # the trust region's longest move of each frame, max_v |t_c w_v g_v| over the stepped vertices (0 for a
    # frame going back half way, retry)
    steps = np.random.default_rng(5).normal(size=(F, k))
    retry = np.zeros(F, dtype=np.int32)
    retry[-1] = 1
    sch.step.assign(steps.ravel())
    sch.retry.assign(retry)
    (longest,) = _block_sums(sch, kind, F, "longest_steps", vc.dt.slot_count,
                             [sch.g, sch.w_step, sch.step_owner, sch.step, sch.retry, k, *sch._live()],
                             [(wp.float32, F)])
    move = np.linalg.norm(g32.astype(np.float64) * w[..., None], axis=-1)
    move = np.where(owner >= 0, move * np.abs(np.take_along_axis(steps, np.maximum(owner, 0), axis=1)), 0.0)
    np.testing.assert_allclose(longest, np.where(retry != 0, 0.0, move.max(axis=1)), rtol=1e-6)
    assert longest[:-1].min() > 0.0
    sch.retry.zero_()


def test_rescaled_terms_are_the_sums_along_the_scaled_weights(elbow):
    """``cbk.rescaled_terms`` turns the sums along ``w`` (J, the shell rates G, each cluster's own cubic) into those
    along the safeguard's scaled weights ``w'`` from the scaled vertices alone: the same as summing along ``w'``
    again, to the order of the float64 additions, with scaled vertices on cluster borders, one scaled to 0 and
    the frames ``live_frame`` leaves out untouched."""
    pts, topo, frames = elbow
    vc, res = _corrector(frames, topo, pts)
    sch, F, k, shells, dt = vc.schedule, len(frames), res.clusters.count, vc.shell_count, vc.dt
    w = sch.w.numpy()[:F].copy()
    owner = sch.step_owner.numpy()[:F]
    rng = np.random.default_rng(11)
    factor = np.where(rng.random(w.shape) < 0.05, rng.uniform(0.0, 1.0, w.shape), 1.0).astype(np.float32)
    factor[:, np.flatnonzero(owner[0] >= 0)[0]] = 0.0
    scaled = wp.array(w * factor, dtype=wp.float32, device="cpu")
    changed = (w * factor != w) & (owner >= 0)
    tri = dt.layout.triangle_slots[dt.layout.triangle_of_slot >= 0]
    lab = res.clusters.labels[dt.layout.triangle_of_slot[dt.layout.triangle_of_slot >= 0]]
    assert (changed[:, tri] & (owner[:, tri] != lab[None, :, None])).any()  # a border corner stepped by another
    stepping = np.ones(F, dtype=np.int32)
    stepping[1] = 0
    sch.stepping.assign(stepping)
    later = wp.ones(1, dtype=wp.int32, device="cpu")
    live = (sch.live_list.frames, sch.stepping, later)

    def sums(weight):
        """J, G and the curvature along ``weight`` of the stepping frames (the serial kernels)."""
        _, _, jv, hv = _block_sums(sch, "serial", F, "triangle_terms", sch.triangle_count,
                                   [sch.p[:F], sch.g, weight, sch.step_owner, sch.tri_slots, sch.tri_cluster,
                                    sch.cluster_shell, sch.cluster_origin, 0, 0, 1, k, shells, *live],
                                   [(wp.float64, F * k), (wp.float64, F * shells), (wp.float64, F * k * k),
                                    (wp.float64, 2 * F * k)])
        rv, _ = _vertex_sums(sch, "serial", F, [sch.p[:F], dt.incidence_offsets, dt.incidence_pairs, weight,
                                                sch.step_owner, sch.vertex_slot, sch.vertex_cluster, 0, 0, k, *live,
                                                sch.g], k)
        return jv, rv, hv

    jac, rate, curv = (wp.array(v, dtype=wp.float64, device="cpu") for v in sums(sch.w))
    wp.launch(cbk.rescaled_terms, dim=(F, grouped_threads(dt.slot_count)),
              inputs=[sch.p[:F], sch.g, sch.w, scaled, sch.step_owner, dt.incidence_offsets, dt.incidence_pairs,
                      dt.incidence_triangle, dt.triangle_slots, sch.triangle_cluster, sch.cluster_origin, k, *live],
              outputs=[jac, rate, curv], device="cpu")
    want = sums(scaled)
    before = sums(sch.w)
    for got, expect, old, size in zip((jac.numpy(), rate.numpy(), curv.numpy()), want, before, (k * k, k, 2 * k)):
        by_frame = lambda v, size=size: v.reshape(-1, F).T if size == k * k else v.reshape(F, -1)
        got, expect, old = by_frame(got), by_frame(expect), by_frame(old)
        live_rows = stepping != 0
        assert np.abs(expect[live_rows] - old[live_rows]).max() > 1e-6 * np.abs(expect).max()  # the scaling shows
        np.testing.assert_allclose(got[live_rows], expect[live_rows], rtol=0, atol=1e-13 * np.abs(expect).max())
        np.testing.assert_array_equal(got[~live_rows], old[~live_rows])


def _vertex_sums(sch, kind, F, args, k):
    """``cluster_blocks.<kind>_vertex_terms`` on the CPU: ``(shell rates, denominators)`` float64 [F k]."""
    rate, den = wp.zeros(F * k, dtype=wp.float64, device="cpu"), wp.zeros(F * k, dtype=wp.float64, device="cpu")
    count = sch.vertex_count
    if kind == "tile":
        wp.launch(cbk.tile_vertex_terms, dim=(F, tile_threads("vertex_terms", count)), inputs=args[:-1],
                  outputs=[args[-1], rate, den], block_dim=BLOCK_DIM, device="cpu")
    else:
        wp.launch(cbk.serial_vertex_terms, dim=(F, count // BLOCK_DIM), inputs=args[:-1],
                  outputs=[args[-1], rate, den], device="cpu")
    return rate.numpy().copy(), den.numpy().copy()


@pytest.mark.parametrize("joint", [1, 0])
def test_paper_step_leaves_the_jacobian_placeholder_alone(joint):
    """Paper mode, a dead cluster (Eq. 4.2's denominator 0), ``joint`` on or off: ``solve_frames`` takes
    Eq. 4.2's ``t_c = ΔV_c / Σ |g|²`` per cluster (0 for the dead one) and never touches the Jacobian, which
    the local schedule allocates as one element in paper mode: a guard after that element stays as it was
    (the joint path once wrote the dead cluster's row and column there, corrupting the heap)."""
    F, k, shells, dev = 2, 3, 1, "cpu"
    rng = np.random.default_rng(7)
    volume = rng.uniform(1.0, 2.0, (F, k))
    target = volume + rng.uniform(0.1, 0.2, (F, k))
    denominator = rng.uniform(0.5, 1.5, (F, k))
    denominator[:, 1] = 0.0  # cluster 1 steps no vertex
    a = lambda x, dtype=wp.float64: wp.array(np.ravel(x), dtype=dtype, device=dev)
    guarded = wp.full(1 + F * k * k, 7.0, dtype=wp.float64, device=dev)
    jacobian = guarded[:1]  # the paper-mode allocation; guarded[1:] is past its end
    step = wp.zeros(F * k, dtype=wp.float64, device=dev)
    i32 = lambda n: wp.zeros(n, dtype=wp.int32, device=dev)
    shell_volume = a(volume.sum(axis=1))
    wp.launch(csk.solve_frames, dim=F,
              inputs=[a(volume), shell_volume, a(target), a(np.full((F, k), 1.0 / k)), a([target.sum(axis=1).max()]),
                      a(np.zeros(k), wp.int32), a(np.zeros((F, k))), a(denominator), jacobian,
                      a(np.zeros(2 * F * k)), 1, joint, 0, 0.0, 8, i32(1), a(np.ones(F)), k, shells],
              outputs=[a(np.zeros(2 * F * k)), a(np.zeros(3 * F * shells)), a(np.full(F, np.inf)), step,
                       a(np.zeros(F)), a(np.zeros(F * k)), i32(F), i32(F), i32(F), i32(F), a(np.zeros(F * shells)),
                       a(np.zeros(F * shells)), i32(F), i32(1), a(np.ones(F)), i32(F), 0, i32(F), a(np.zeros(F * k))],
              device=dev)
    expected = np.where(denominator > 0, (target - volume) / np.where(denominator > 0, denominator, 1.0), 0.0)
    np.testing.assert_allclose(step.numpy().reshape(F, k), expected, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(guarded.numpy(), np.full(1 + F * k * k, 7.0))


@pytest.mark.parametrize("influence", ["cluster", "falloff", "paper"])
def test_influence_weights_match_eq_4_4_and_4_5(elbow, influence):
    """The step weights of each influence mode against wvp.cluster's float64 Eq. 4.4 / 4.5 (and the DG
    weights of influence="none" as their input)."""
    pts, topo, frames = elbow
    none, _ = _corrector(frames, topo, pts, influence="none")
    vc, res = _corrector(frames, topo, pts, influence=influence)
    lay = vc.dt.layout
    used = lay.slot_of_vertex >= 0
    slot = lay.slot_of_vertex[used]
    dgv = np.zeros((len(frames), topo.vertex_count))
    dgv[:, used] = none.schedule.w.numpy()[: len(frames), slot]
    C = res.clusters
    means = cl.cluster_mean_weights(dgv, C.vertex_cluster, C.count)
    if influence == "cluster":
        expected = cl.cluster_weights_at_vertices(means, C.vertex_cluster)
    else:
        rest32 = pts.astype(np.float32).astype(np.float64)  # the corrector's rest pose is float32
        inf = cl.influence_weights(rest32[topo.weld_representative], C.vertex_cluster, C.centres, C.radii,
                                   C.neighbour_offsets, C.neighbour_indices, mode=influence)
        expected = cl.blend_weights(means, inf)
    got = vc.schedule.w.numpy()[: len(frames)][:, slot]
    np.testing.assert_allclose(got, expected[:, used], rtol=1e-5, atol=1e-6)


def test_bad_arguments_are_rejected(elbow):
    """k < 1, S < 0, unknown influence / solver / seeding, k > triangles, a corrector without clusters, and
    the OpenCL backend are clear errors."""
    pts, topo, frames = elbow
    for options, text in (({"clusters": 0}, "clusters"), ({"smooth": -1}, "smooth"), ({"influence": "x"}, "influence"),
                          ({"solver": "x"}, "solver"), ({"seeding": "x"}, "seeding"),
                          ({"cluster_seed": -2}, "cluster_seed")):
        with pytest.raises(ValueError, match=text):
            wvp.CorrectionSettings(method="local", **options)
    with pytest.raises(ValueError, match="must not exceed the number of triangles"):
        wvp.correct_points(frames[:2], topo, method="local", clusters=topo.triangle_count + 1)
    with pytest.raises(TypeError, match="needs the mesh's clusters"):
        VolumeCorrector(topo, pts, method="local")
    with pytest.raises(ValueError, match="OpenCL"):
        wvp.correct_points(frames[:2], topo, method="local", device="opencl")


def test_local_chunks_are_contiguous_and_int32_indexable(elbow):
    """The triangle sums and the no-flip bounds read ``[frames, slots]`` by int32 element index
    (``wvp.kernels.access``): a strided chunk and a ``max_frames`` past 2**31 elements are clear errors, not
    misreads."""
    pts, topo, frames = elbow
    settings = wvp.CorrectionSettings(method="local", clusters=6)
    clusters = cl.shot_clusters(topo, pts, frames, settings=settings)
    vc = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, device="cpu", max_frames=4)
    x = vc.upload(frames[:4])
    wide = wp.zeros((x.shape[0], 2 * x.shape[1]), dtype=wp.vec3, device="cpu")
    wp.copy(wide, x)
    with pytest.raises(ValueError, match="contiguous"):
        vc.correct_slots(wide[:, : x.shape[1]], frames=4)
    with pytest.raises(ValueError, match="smaller max_frames"):
        VolumeCorrector(topo, pts, settings=settings, clusters=clusters, device="cpu", max_frames=2**26)


def test_stage_report_and_clusters_file(tmp_path):
    """wvp.correct_stage with method local: the report validates against the shipped schema and carries the
    labels and each frame's cluster volumes; a run of part of the frames with the whole run's clusters file
    (a farm chunk) uses the same clusters and gives the same points as the whole run."""
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is in the dev extra")
    from wvp import pipeline

    src = scenes.write_scene("multi-s-bend", tmp_path / "shot.usdc", frames=6)
    whole = pipeline.correct_stage(src, tmp_path / "whole.usda", device="cpu", method="local", clusters=14,
                                   report_path=tmp_path / "r.json")
    import json

    data = json.loads((tmp_path / "r.json").read_text())
    jsonschema.validate(data, pipeline.report_schema(), cls=jsonschema.Draft202012Validator)
    mesh = data["meshes"][0]
    assert mesh["clusters"]["count"] == 14 and len(mesh["clusters"]["labels"]) == 2 * 32 * 48
    assert len(mesh["frames"][0]["cluster_volume_after"]) == 14
    assert mesh["max_relative_error_after"] <= 1e-6
    m = whole.meshes[0]
    cl.write_clusters(tmp_path / "c.json", {m.path: m.clusters})
    part = pipeline.correct_stage(src, tmp_path / "part.usda", device="cpu", method="local", clusters=14,
                                  frames="4:6", clusters_from=tmp_path / "c.json")
    np.testing.assert_array_equal(part.meshes[0].clusters.labels, m.clusters.labels)
    a = pipeline.read_usd(str(tmp_path / "whole.usda"))[0]
    b = pipeline.read_usd(str(tmp_path / "part.usda"))[0]
    fa = {float(t): p for t, p in zip(a.time_codes, a.points)}
    for t, p in zip(b.time_codes, b.points):
        if t >= 4:
            np.testing.assert_allclose(p, fa[float(t)], atol=1e-6)


def test_cli_cluster_then_a_farm_chunk(tmp_path):
    """`wvp cluster IN -o clusters.json` then `wvp correct --method local --clusters-from clusters.json -f 4:6
    --layer-only`: the chunk job runs on the whole shot's clusters; bad local flags are usage errors (2)."""
    from wvp import cluster as clusters_module
    from wvp.cli import main

    src = scenes.write_scene("multi-s-bend", tmp_path / "shot.usdc", frames=6)
    assert main(["cluster", str(src), "-o", str(tmp_path / "c.json"), "--clusters", "14", "-q"]) == 0
    entries = clusters_module.read_clusters(tmp_path / "c.json")
    assert list(entries) == ["/Multi/Mesh"] and entries["/Multi/Mesh"]["count"] == 14
    assert main(["correct", str(src), "-o", str(tmp_path / "chunk.wvp.usdc"), "--method", "local", "--clusters",
                 "14", "--clusters-from", str(tmp_path / "c.json"), "-f", "4:6", "--layer-only", "--device", "cpu",
                 "-q"]) == 0
    assert (tmp_path / "chunk.wvp.usdc").exists()
    with pytest.raises(SystemExit) as exit_info:
        main(["correct", str(src), "-o", str(tmp_path / "x.usda"), "--method", "local", "--smooth", "-1"])
    assert exit_info.value.code == 2


def test_cli_cluster_says_how_many_enclaves_it_merged(tmp_path, capsys):
    """`wvp cluster` on the squashed sphere with 35 clusters asked: VRG's two polar caps are enclaves, merged
    in wvp mode (33 kept, the line says so); paper mode keeps all 35."""
    from wvp.cli import main

    src = scenes.write_scene("sphere-squash", tmp_path / "shot.usdc", frames=4)
    assert main(["cluster", str(src), "-o", str(tmp_path / "c.json"), "--clusters", "35"]) == 0
    assert "33 clusters of 35 asked, 2 enclave(s) merged" in capsys.readouterr().out
    assert main(["cluster", str(src), "-o", str(tmp_path / "p.json"), "--clusters", "35", "--mode", "paper"]) == 0
    out = capsys.readouterr().out
    assert "35 clusters (" in out and "asked" not in out


def test_display_writes_the_clusters_and_the_weights(tmp_path):
    """`--display cluster` puts primvars:wvp:cluster (uniform, one per authored face, the report's face labels)
    and a matching uniform displayColor in the QC layer, `--display weight` the step weights per point and
    frame; without --method local either is a usage error."""
    from pxr import Usd, UsdGeom

    from wvp.cli import main

    src = scenes.write_scene("multi-s-bend", tmp_path / "shot.usdc", frames=4)
    out = tmp_path / "o.usda"
    assert main(["correct", str(src), "-o", str(out), "--method", "local", "--display", "cluster", "--device", "cpu",
                 "--report", str(tmp_path / "r.json"), "-q"]) == 0
    import json

    mesh = json.loads((tmp_path / "r.json").read_text())["meshes"][0]
    labels = mesh["clusters"]["face_labels"]
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath(mesh["path"])
    cluster = UsdGeom.PrimvarsAPI(prim).GetPrimvar("wvp:cluster")
    color = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
    assert cluster.GetInterpolation() == "uniform" and color.GetInterpolation() == "uniform"
    assert list(cluster.Get()) == labels and len(color.Get()) == len(labels) == 32 * 48 * 2
    assert main(["correct", str(src), "-o", str(tmp_path / "w.usda"), "--method", "local", "--display", "weight",
                 "--device", "cpu", "-q"]) == 0
    weighted = Usd.Stage.Open(str(tmp_path / "w.usda"))
    weight = UsdGeom.PrimvarsAPI(weighted.GetPrimAtPath(mesh["path"])).GetPrimvar("wvp:weight")
    assert weight.GetInterpolation() == "vertex" and len(weight.GetAttr().GetTimeSamples()) == 4
    values = np.asarray(weight.Get(4.0))
    assert values.shape == (1538,) and 0.0 <= values.min() and values.max() <= 1.0 and values.max() > 0.5
    with pytest.raises(SystemExit) as exit_info:
        main(["correct", str(src), "-o", str(out), "--display", "cluster"])
    assert exit_info.value.code == 2


def test_bounds_measured_again_only_where_the_step_changed(monkeypatch):
    """A later pass measures the no-flip bounds again only for the frames whose step or directions changed
    since the safeguard measured them (resolved along scaled directions, or scaled by the trust region):
    the corrected points are bitwise those of measuring every stepping frame again, on a fine elbow whose
    big bends scale their steps as a whole (``whole`` = 1)."""
    from wvp.core import local as lc

    pts, counts, idx = scenes.capped_cylinder(64, 200)
    topo = wvp.Topology.from_faces(counts, idx, weld_points=pts)
    frames = scenes.lbs_bend(pts, frames=6, pivot="axis")[2:]
    settings = wvp.CorrectionSettings(method="local", clusters=35, tolerance=1e-6)
    clusters = cl.shot_clusters(topo, pts, frames, settings=settings)
    wholes = []

    def run(every_frame: bool):
        vc = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames))
        original = lc.Local._bounds

        def bounds(self, weight, live=()):
            wholes.append(self.whole.numpy()[: self.F].max())
            original(self, weight, () if every_frame else live)

        monkeypatch.setattr(lc.Local, "_bounds", bounds)
        res = vc.correct(frames)
        monkeypatch.setattr(lc.Local, "_bounds", original)
        return res

    fresh, skipped = run(True), run(False)
    assert max(wholes) == 1  # the trust region scaled a step (the case the skip must not miss)
    np.testing.assert_array_equal(skipped.points, fresh.points)
    np.testing.assert_array_equal(skipped.iterations, fresh.iterations)
    assert fresh.relative_error.max() < 1e-6


def test_trust_region_scales_whole_steps_and_marks_them():
    """``clk.trust_region`` (wvp mode): a frame that scales its step as a whole (``whole`` = 1) and whose longest
    move exceeds its radius takes ``α = radius / longest`` on every cluster and is marked (its no-flip bounds
    are measured again); a frame within its radius, one that clips (``whole`` = 0; it gets -1 where the clip
    can act), one on the shell-level fallback and one going back (``retry``, damping halved) keep their steps
    and are not marked."""
    k, dev = 2, "cpu"
    longest = np.array([4.0, 0.5, 4.0, 4.0, 4.0], dtype=np.float32)
    whole = np.array([1, 1, 0, 1, 1], dtype=np.int32)
    fallback = np.array([0, 0, 0, 1, 0], dtype=np.int32)
    retry = np.array([0, 0, 0, 0, 1], dtype=np.int32)
    F = len(longest)
    steps = np.arange(1.0, 1.0 + F * k).reshape(F, k)
    a = lambda x, dtype: wp.array(np.ravel(x), dtype=dtype, device=dev)
    step, damping = a(steps, wp.float64), a(np.ones(F), wp.float64)
    whole_a, marked = a(whole, wp.int32), wp.zeros(F, dtype=wp.int32, device=dev)
    wp.launch(clk.trust_region, dim=(F, k),
              inputs=[a(longest, wp.float32), a(retry, wp.int32), whole_a, a(np.ones(F), wp.float64),
                      a(fallback, wp.int32), k],
              outputs=[step, damping, marked], device=dev)
    expect = steps.copy()
    expect[0] *= 1.0 / 4.0
    np.testing.assert_allclose(step.numpy().reshape(F, k), expect, rtol=1e-15)
    np.testing.assert_array_equal(marked.numpy(), [1, 0, 0, 0, 0])
    np.testing.assert_allclose(damping.numpy(), [0.25, 1.0, 1.0, 1.0, 0.5])
    np.testing.assert_array_equal(whole_a.numpy(), [1, 1, -1, 1, 1])


def test_step_weights_gathered_only_when_asked(elbow, tmp_path, monkeypatch):
    """A local corrector built with ``step_weights=False`` returns no step weights (the same points); the
    pipeline gathers them only for a QC layer that shows them (``--display weight``)."""
    pts, topo, frames = elbow
    settings = wvp.CorrectionSettings(method="local")
    clusters = cl.shot_clusters(topo, pts, frames, settings=settings)
    kept, dropped = (VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames),
                                     step_weights=keep).correct(frames) for keep in (True, False))
    assert kept.step_weights.shape == (len(frames), len(pts)) and dropped.step_weights is None
    np.testing.assert_array_equal(kept.points, dropped.points)

    from wvp.cli import main
    from wvp.core.local import Local

    calls = []
    gather = Local.step_weights
    monkeypatch.setattr(Local, "step_weights", lambda self, F: calls.append(F) or gather(self, F))
    src = scenes.write_scene("multi-s-bend", tmp_path / "shot.usdc", frames=4)
    for display, gathered in ((None, False), ("cluster", False), ("weight", True)):
        calls.clear()
        args = ["correct", str(src), "-o", str(tmp_path / f"{display}.usda"), "--method", "local", "--device", "cpu",
                "-q"] + (["--display", display] if display else [])
        assert main(args) == 0
        assert bool(calls) == gathered, display


@pytest.mark.parametrize("solver", ["joint", "cluster"])
def test_cuda_kernels_give_the_cpu_correction(elbow, device, solver):
    """The CUDA path of the local method (tile sums, the grouped per-pass launches, the float32 no-flip bounds
    with their horizon) against the CPU's (block-serial sums, float64 bounds) on the elbow: on the CPU by
    forcing that path (``tiled``), on CUDA as it runs. Same passes, every shell within 1e-6 and every cluster
    within 1e-5 as the must-show asks, points within float32 rounding of the moves (1e-5 of the largest;
    on CUDA, whose float32 arithmetic rounds otherwise, 1e-4: on an H100 at 275e8ab frames 1–3 were 4e-6 to
    9e-6 apart, the rest 2.4e-7, with moves up to 0.38). Before collapsed input triangles set no no-flip bound
    (``terms.normal_resolved``), the last frame was 7.8e-3 apart there."""
    pts, topo, frames = elbow
    settings = wvp.CorrectionSettings(method="local", clusters=14, solver=solver)
    clusters = cl.shot_clusters(topo, pts, frames, settings=settings)
    cpu = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames)).correct(frames)
    vc = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames), device=device)
    if device == "cpu":
        assert not vc.schedule.tiled
        vc.schedule.tiled = True  # the CUDA kernels, run here one after another
        vc.schedule.tile_solve = solver == "joint" and csk.HAS_TILE_LU
    res = vc.correct(frames)
    np.testing.assert_array_equal(res.iterations, cpu.iterations)
    assert res.relative_error.max() <= 1e-6 and res.cluster_error.max() <= 1e-5
    moved = np.abs(cpu.points - frames).max()
    np.testing.assert_allclose(res.points, cpu.points, atol=(1e-5 if device == "cpu" else 1e-4) * moved)


@pytest.mark.skipif(not csk.HAS_TILE_LU, reason="wp.tile_lu needs Warp 1.20")
@wp.kernel
def _curved(rows: wp.array2d(dtype=wp.float64), out: wp.array(dtype=wp.float64)):
    i = wp.tid()
    out[i] = csk.curved_correction(rows[i, 0], rows[i, 1], rows[i, 2], rows[i, 3])


def test_curved_correction_is_the_cubic_root_nearest_the_linear_step():
    """``curved_correction``: the change ``δ`` of a linear step ``t`` that makes ``d δ + h2 (t + δ)² + h3 (t +
    δ)³ = 0`` (a cluster's own cubic), against ``numpy.roots``, on random clusters whose curvature moves the
    step by up to the limit; 0 past ``CURVED_LIMIT`` of the step, for no step or no slope."""
    rng = np.random.default_rng(5)
    n = 512
    d = rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-6, 2, n)
    t = rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-4, 1, n)
    rel = rng.uniform(-0.08, 0.08, n)  # h2 t² ≈ rel · d t: a change of about rel of the step
    h2 = rel * d / t
    h3 = rng.uniform(-0.02, 0.02, n) * d / t**2
    rows = np.stack([d, h2, h3, t], axis=1)
    rows[:8] = [[1.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 1.0], [1.0, 1.0, 0.0, 0.0], [1.0, 0.5, 0.0, 1.0],
                [1.0, -0.3, 0.0, 1.0], [2.0, 0.0, 0.1, -1.0], [1.0, 10.0, 0.0, 1.0], [-1.0, 0.05, 0.0, 2.0]]
    out = wp.zeros(n, dtype=wp.float64, device="cpu")
    wp.launch(_curved, dim=n, inputs=[wp.array(rows, dtype=wp.float64, device="cpu")], outputs=[out], device="cpu")
    got = out.numpy()
    limit = float(csk.CURVED_LIMIT)
    for i, (di, a2, a3, ti) in enumerate(rows):
        if di == 0 or ti == 0:
            assert got[i] == 0
            continue
        # d δ + h2 (t + δ)² + h3 (t + δ)³ in δ: h3 δ³ + (3 h3 t + h2) δ² + (3 h3 t² + 2 h2 t + d) δ + h2 t² + h3 t³
        roots = np.roots([a3, 3 * a3 * ti + a2, 3 * a3 * ti**2 + 2 * a2 * ti + di, a2 * ti**2 + a3 * ti**3])
        real = roots[np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))].real
        if not len(real):  # the cubic does not reach the target: no correction
            assert got[i] == 0, rows[i]
            continue
        near = real[np.argmin(np.abs(real))]
        if abs(near) > limit * abs(ti) * (1 + 1e-6):
            assert got[i] == 0, rows[i]
        elif abs(near) < limit * abs(ti) * (1 - 1e-3):
            np.testing.assert_allclose(got[i], near, rtol=1e-9, atol=1e-15 * abs(ti), err_msg=str(rows[i]))
    # no curvature; no step; past the limit (δ ≈ -0.27); no real root
    assert got[0] == 0 and got[2] == 0 and got[3] == 0 and got[4] == 0
    assert np.count_nonzero(got[8:]) > 0.9 * (n - 8)


def test_cooperative_joint_solve_matches_the_serial_one(elbow):
    """CUDA's joint solve, ``solve_frames`` stage 1, ``tile_joint_solve`` (a block per frame, ``wp.tile_lu``)
    and stage 2, gives the corrections of the one-thread LU of stage 0: run here on the CPU (one worker), the
    same passes and errors and points to float64 rounding. The kernel alone: random systems against NumPy,
    and a singular one reported unsolved with its right-hand sides left as they were."""
    pts, topo, frames = elbow
    settings = wvp.CorrectionSettings(method="local", tolerance=1e-8)  # tighter than the default: a second pass
    clusters = cl.shot_clusters(topo, pts, frames, settings=settings)
    out = []
    for tile_solve in (False, True):
        vc = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames))
        vc.schedule.tile_solve = tile_solve
        out.append(vc.correct(frames))
    serial, tiled = out
    np.testing.assert_array_equal(tiled.iterations, serial.iterations)
    np.testing.assert_allclose(tiled.points, serial.points, atol=1e-9)
    np.testing.assert_allclose(tiled.cluster_volume_after, serial.cluster_volume_after, rtol=1e-9)
    assert tiled.relative_error.max() <= tol.volume and tiled.iterations.max() > 1

    for k in (5, 64):  # 64: beyond the 48 KB a CUDA block has without opting in to more shared memory
        F = 4
        rng = np.random.default_rng(11)
        A = rng.normal(size=(F, k, k)) + np.eye(k) * np.sqrt(k)
        A[3, 2] = 0.0  # frame 3 singular
        b = rng.normal(size=(F, 2, k))
        jac = wp.array(np.ascontiguousarray(A.reshape(F, k * k).T), dtype=wp.float64, device="cpu")
        rhs = wp.array(np.ascontiguousarray(b.reshape(F, 2 * k).T), dtype=wp.float64, device="cpu")
        solved = wp.zeros(F, dtype=wp.int32, device="cpu")
        threads = csk.SOLVE_TILE_THREADS
        wp.launch(csk.tile_joint_solve(k), dim=(F, threads), inputs=[jac, wp.ones(F, dtype=wp.int32, device="cpu"),
                  wp.zeros(1, dtype=wp.int32, device="cpu"), 0], outputs=[rhs, solved], block_dim=threads,
                  device="cpu")
        x = rhs.numpy().T.reshape(F, 2, k)
        np.testing.assert_array_equal(solved.numpy(), [1, 1, 1, 0])
        for f in range(3):
            np.testing.assert_allclose(x[f], np.linalg.solve(A[f], b[f].T).T, rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(x[3], b[3])
    assert csk.tile_solve_fits(120, "cpu")
    # 227 KB a block (an H100 or H200's opt-in): up to 119 clusters; 48 KB (no opt-in): up to 48
    assert csk.tile_solve_bytes(119) <= 227 * 1024 < csk.tile_solve_bytes(120)
    assert csk.tile_solve_bytes(48) <= 48 * 1024 < csk.tile_solve_bytes(55)


@pytest.mark.parametrize("solver", ["joint", "cluster"])
def test_late_passes_on_a_compacted_frame_list_give_the_same_correction(elbow, device, solver):
    """Once no more than a capacity's frames step again, the passes left launch over a list of those frames,
    shorter again at each smaller capacity (``_FrameList.passes``, ``clk.list_frames``, ``clk.live_frame``):
    the same passes and the same points as the launches over every frame: bitwise on the CPU, to float32
    rounding on CUDA (whose float atomics add in no fixed order). Forced here on the 7-frame elbow with lists
    of 5 then 3 (CUDA's default: ``local.COMPACT_FRAMES`` of larger chunks); on the CPU through CUDA's kernels
    (``tiled``)."""
    pts, topo, frames = elbow
    # tighter than the default, at which every frame of this elbow stops after one step
    settings = wvp.CorrectionSettings(method="local", clusters=14, solver=solver, tolerance=1e-8)
    clusters = cl.shot_clusters(topo, pts, frames, settings=settings)
    out, listed = [], []
    for compact in ((), (5, 3)):
        vc = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames), device=device)
        sch = vc.schedule
        if device == "cpu":
            sch.tiled = True
            sch.tile_solve = solver == "joint" and csk.HAS_TILE_LU
        sch.live_list.capacities = compact
        out.append(vc.correct(frames))
        listed.append(int(sch.live_list.count.numpy()[0]))  # the frames clk.list_frames listed, 0 if it did not run
        np.testing.assert_array_equal(sch.live_list.frames.numpy(), np.arange(len(frames)))  # every frame again
    full, compacted = out
    # the compacted loop ran, on the frames that took the most passes (0, 1, 1, 1, 1, 2, 1 here)
    assert listed == [0, np.count_nonzero(full.iterations == full.iterations.max())] and 0 < listed[1] <= 3
    np.testing.assert_array_equal(compacted.iterations, full.iterations)
    if device == "cpu":
        np.testing.assert_array_equal(compacted.points, full.points)
        np.testing.assert_array_equal(compacted.cluster_volume_after, full.cluster_volume_after)
    else:
        np.testing.assert_allclose(compacted.points, full.points, atol=1e-6 * np.abs(full.points - frames).max())
        np.testing.assert_allclose(compacted.cluster_volume_after, full.cluster_volume_after, rtol=1e-9)


def test_step_owner_ties_go_to_the_owner():
    """``clk.step_owners``: a border vertex steps with the least-changed of its clusters, but changes within
    ``tolerance × |V⁰_s|`` of each other are a tie, which goes to the vertex's owner (float32 rounding, which
    differs between CPU and CUDA, must not choose between two clusters that change alike)."""
    dev = "cpu"
    i32 = lambda x: wp.array(np.asarray(x, dtype=np.int32), dtype=wp.int32, device=dev)
    change = np.array([[1e-3 - 1e-9, 1e-3], [1e-3 - 1e-5, 1e-3], [-1e-3, 1e-3 - 1e-9], [0.0, 0.0]])
    out = wp.zeros((4, 1), dtype=wp.int32, device=dev)
    wp.launch(clk.step_owners, dim=(4, 1),
              inputs=[i32([1]), i32([0, 2]), i32([0, 1]), i32([0, 1]), wp.array(change.ravel(), dtype=wp.float64,
                      device=dev), i32([0, 0]), wp.array([2.0], dtype=wp.float64, device=dev), 1e-6, 1, 2],
              outputs=[out], device=dev)
    np.testing.assert_array_equal(out.numpy()[:, 0], [1, 0, 1, 1])
    # whatever order a vertex's triangles come in: clusters 1 and 2 both within the margin (1e-3) of the least
    # change, the owner 0 not: the lower id, for both vertices (their triangles listed 2, 1 and 1, 2)
    out = wp.zeros((1, 2), dtype=wp.int32, device=dev)
    wp.launch(clk.step_owners, dim=(1, 2),
              inputs=[i32([0, 0]), i32([0, 2, 4]), i32([0, 1, 1, 0]), i32([2, 1]),
                      wp.array([10e-3, 9.8e-3, 8.9e-3], dtype=wp.float64, device=dev), i32([0, 0, 0]),
                      wp.array([1.0], dtype=wp.float64, device=dev), 1e-3, 1, 3], outputs=[out], device=dev)
    np.testing.assert_array_equal(out.numpy()[0], [1, 1])


def test_a_one_ulp_change_of_the_input_barely_moves_the_correction(elbow):
    """The correction is continuous in its input: the 7-frame elbow with half its coordinates moved by one
    float32 ulp is corrected to within 5e-4 of the largest move (4.7e-5 here, in the slightly bent frames,
    whose min–max weights amplify rounding). Before collapsed input triangles set no no-flip bound
    (``terms.normal_resolved``), a triangle the bend collapsed got a bound against its rounding's direction
    in one run and none in the other: 7.8e-3 apart."""
    pts, topo, frames = elbow
    frames = frames.astype(np.float32)
    settings = wvp.CorrectionSettings(method="local", clusters=14)
    clusters = cl.shot_clusters(topo, pts, frames, settings=settings)
    nudged = one_ulp_nudge(frames)
    vc = VolumeCorrector(topo, pts, settings=settings, clusters=clusters, max_frames=len(frames))
    base = vc.correct(frames).points.copy()
    moved = vc.correct(nudged)
    assert np.abs(moved.points - base).max() <= 5e-4 * np.abs(base - frames).max()


@pytest.mark.skipif(not csk.HAS_TILE_LU, reason="wp.tile_lu needs Warp 1.20")
def test_both_joint_solves_fall_back_alike_on_a_singular_system():
    """A joint system with two equal rows (no dead cluster): the one-thread LU (``solve_frames`` stage 0) and
    the cooperative one (stages 1 and 2 around ``tile_joint_solve``) both fail on the zero pivot and take the
    diagonal solve on ``J``'s diagonal as measured, ``y_c = r_c / J_cc``, ``z_c = s_c / J_cc`` (stage 0 once
    divided by the diagonal its elimination had left), so they give the same steps."""
    F, k, shells, dev = 1, 3, 1, "cpu"
    a = lambda x, dtype=wp.float64: wp.array(np.ravel(np.asarray(x, dtype=np.float64 if dtype is wp.float64 else np.int32)),
                                             dtype=dtype, device=dev)
    J = np.array([[2.0, 1.0, 1.0], [0.5, 3.0, 0.2], [2.0, 1.0, 1.0]])
    volume, target, share = np.array([1.0, 1.2, 0.9]), np.array([1.1, 1.25, 1.0]), np.array([0.2, 0.5, 0.3])
    runs = []
    for stages in ((0,), (1, "tile", 2)):
        i32 = lambda n: wp.zeros(n, dtype=wp.int32, device=dev)
        jac, rhs, step, solved = a(J.ravel()), a(np.zeros(2 * k)), a(np.zeros(k)), i32(F)
        state = [a(np.zeros(3 * shells)), a(np.full(F, np.inf)), step, a(np.zeros(F)), a(np.zeros(k)), i32(F),
                 i32(F), i32(F), i32(F), a(np.zeros(shells)), a(np.zeros(shells)), i32(F), i32(1), a(np.ones(F)),
                 i32(F)]
        diagonal = a(np.zeros(k))
        for stage in stages:
            if stage == "tile":
                wp.launch(csk.tile_joint_solve(k), dim=(F, csk.SOLVE_TILE_THREADS),
                          inputs=[jac.reshape((k * k, F)), state[7], i32(1), 0], outputs=[rhs.reshape((2 * k, F)), solved],
                          block_dim=csk.SOLVE_TILE_THREADS, device=dev)
                continue
            wp.launch(csk.solve_frames, dim=F,
                      inputs=[a(volume), a([volume.sum()]), a(target), a(share), a([target.sum()]), a(np.zeros(k), wp.int32),
                              a(np.ones(k)), a(np.zeros(k)), jac, a(np.zeros(2 * F * k)), 0, 1, 0, 0.0, 8, i32(1),
                              a(np.ones(F)), k, shells],
                      outputs=[rhs, *state, stage, solved, diagonal], device=dev)
        runs.append((step.numpy().copy(), solved.numpy()[0], diagonal.numpy().copy()))
    (serial, _, d0), (tiled, ok, d1) = runs
    assert ok == 0  # the cooperative solve reported the zero pivot
    np.testing.assert_array_equal(d0, np.diag(J))
    np.testing.assert_array_equal(d1, np.diag(J))
    np.testing.assert_allclose(tiled, serial, rtol=1e-14, atol=0)
    assert np.abs(serial).min() > 0  # every cluster steps: none divided by an eliminated zero
