"""The line step (``step="line"``, method §4): trial moves along the first direction whose volumes fit the
cubic, the fold test of each trial, and the return to the input and the exact step when one folds."""

import numpy as np
import pytest
import warp as wp
from hypothesis import given, settings
from hypothesis import strategies as st
from test_exact_step import _CYLINDER, _CYLINDER_TOPO, max_normal_turn

import wvp
from wvp.core.schedules import SCHEDULES
from wvp.kernels import line as ln
from wvp.kernels import terms as tk
from wvp.scenes import capped_cylinder, lbs_bend
from wvp.tolerances import tol


def bent(segments=32, rings=100, frames=8):
    pts, counts, idx = capped_cylinder(segments, rings)
    return pts, wvp.Topology.from_faces(counts, idx), lbs_bend(pts, frames=frames, angle=np.pi / 2, width=2.0,
                                                               pivot="axis")


@wp.kernel
def _folds(rows: wp.array2d(dtype=wp.float32), reach: float, out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    r = rows[i]
    out[i] = tk.line_folds(wp.vec3(r[0], r[1], r[2]), wp.vec3(r[3], r[4], r[5]), wp.vec3(r[6], r[7], r[8]),
                           wp.vec3(r[9], r[10], r[11]), wp.vec3(r[12], r[13], r[14]), wp.vec3(r[15], r[16], r[17]),
                           reach)


def np_folds(x, p, reach, samples=4001):
    """Whether ``r · n(τ)`` of the triangle along ``x + τ (p − x)`` reaches 0 for ``τ`` in ``(0, reach]``
    (dense float64 sampling), ``r`` the input normal; False for a degenerate input."""
    r = np.cross(x[1] - x[0], x[2] - x[0])
    if r @ r <= 0:
        return False
    tau = np.linspace(0.0, reach, samples)[1:, None, None]
    q = x[None] + tau * (p - x)[None]
    n = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
    return bool(np.any(n @ r <= 0.0))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), shear=st.floats(0.0, 3.0))
def test_fold_test_matches_a_dense_float64_search(seed, shear):
    """``line_folds`` (the quadratic through three samples of ``r · n``) finds a fold on the way to ``reach ×``
    the step exactly when a dense float64 search along the segment does (margins kept off the boundary)."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((64, 3, 3)).astype(np.float32)
    p = (x + shear * rng.standard_normal((64, 3, 3))).astype(np.float32)
    reach = 1.0 / tol.flip_margin
    rows = np.concatenate([x.reshape(64, 9), p.reshape(64, 9)], axis=1).astype(np.float32)
    out = wp.zeros(64, dtype=wp.int32, device="cpu")
    wp.launch(_folds, dim=64, inputs=[wp.array(rows, dtype=wp.float32, device="cpu"), reach], outputs=[out],
              device="cpu")
    got = out.numpy().astype(bool)
    for i in range(64):
        xi, pi = x[i].astype(np.float64), p[i].astype(np.float64)
        inner, outer = np_folds(xi, pi, reach * 0.999), np_folds(xi, pi, reach * 1.001)
        if inner == outer:  # not on the edge of the reach
            assert got[i] == inner, (i, x[i], p[i])


@wp.kernel
def _fit(rows: wp.array2d(dtype=wp.float64), out: wp.array2d(dtype=wp.float64)):
    i = wp.tid()
    r = rows[i]
    f = ln.line_fit(r[0], r[1], r[2], r[3], r[4], r[5], 2)
    out[i, 0] = f[0]
    out[i, 1] = f[1]


def test_two_trials_recover_the_cubic():
    """``line_fit`` after two trials returns the cubic's ``(a₂, a₃)`` from its value and slope at 0 and its
    values at the trials (float64, to rounding)."""
    rng = np.random.default_rng(1)
    v0, a1, a2, a3 = rng.standard_normal((4, 16))
    t1, t2 = rng.uniform(0.1, 1.0, 16), rng.uniform(1.1, 2.0, 16)
    value = lambda t: v0 + a1 * t + a2 * t**2 + a3 * t**3
    rows = np.stack([v0, a1, t1, value(t1), t2, value(t2)], axis=1)
    out = wp.zeros((16, 2), dtype=wp.float64, device="cpu")
    wp.launch(_fit, dim=16, inputs=[wp.array(rows, dtype=wp.float64, device="cpu")], outputs=[out], device="cpu")
    np.testing.assert_allclose(out.numpy(), np.stack([a2, a3], axis=1), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_line_step_restores_the_bend_like_the_exact_step(device, schedule):
    """On the 90° bend every frame is restored to the tolerance in at most ``LINE_STEPS`` trials by the line
    step, on every schedule, and its points are those of the exact step along the same direction (the root of
    the same cubic) wherever no trial folded."""
    pts, topo, frames = bent()
    out = {}
    for step in ("exact", "line"):
        vc = wvp.VolumeCorrector(topo, pts, device=device, max_frames=len(frames), schedule=schedule, step=step,
                                 tolerance=1e-6)
        res = vc.correct(frames)
        assert res.relative_error.max() <= 1e-6, (step, res.relative_error)
        assert res.float32_floor.min() > 0.0
        out[step] = res
    assert out["line"].iterations.max() <= int(ln.LINE_STEPS)
    moved = np.abs(out["exact"].points - frames).max()
    np.testing.assert_allclose(out["line"].points[:-1], out["exact"].points[:-1], atol=2e-3 * moved)


@settings(max_examples=12, deadline=None)
@given(squash=st.floats(0.3, 1.0), angle=st.floats(0.0, 2.4), method=st.sampled_from(["global", "deformation"]),
       weighting=st.sampled_from(["complement", "direct"]))
def test_line_step_never_folds_a_triangle(squash, angle, method, weighting):
    """The random squashes and bends of the exact step's safeguard test, by the line step: the volume is
    restored and no triangle's normal turns 90° or more against the input (a trial that folds hands the frame
    to the exact step at the input)."""
    pts = _CYLINDER[0]
    frames = lbs_bend(pts, frames=2, angle=angle, width=2.0, pivot="axis")[1:].astype(np.float64)
    mid = frames[..., 2].mean()
    frames[..., 2] = mid + (frames[..., 2] - mid) * squash
    res = wvp.correct_points(frames, _CYLINDER_TOPO, rest_points=pts, method=method, step="line",
                             deformation_measure="strain" if weighting == "direct" else None,
                             deformation_weighting=weighting, device="cpu")
    assert max_normal_turn(frames, res.points, _CYLINDER_TOPO) < 90.0
    assert res.relative_error.max() <= tol.volume


def test_a_folding_trial_falls_back_to_the_exact_step(device):
    """A squash to 30 % with a 137° bend under strain / direct weights folds the first trial: the frame moves
    back to the input, takes the exact step there, and ends where the exact step does."""
    pts = _CYLINDER[0]
    frames = lbs_bend(pts, frames=2, angle=2.4, width=2.0, pivot="axis")[1:].astype(np.float64)
    mid = frames[..., 2].mean()
    frames[..., 2] = mid + (frames[..., 2] - mid) * 0.3
    out = {}
    for step in ("exact", "line"):
        vc = wvp.VolumeCorrector(_CYLINDER_TOPO, pts, device=device, max_frames=1, step=step, method="deformation",
                                 deformation_measure="strain", deformation_weighting="direct", cuda_graph=False)
        folds = []
        wvp_pass = vc.wvp_pass

        def counting(schedule, first, vc=vc, wvp_pass=wvp_pass, folds=folds):
            wvp_pass(schedule, first)
            if not first:
                folds.append(int(vc.line.numpy()[0]))

        vc.wvp_pass = counting
        out[step] = vc.correct(frames)
        assert out[step].relative_error.max() <= tol.volume, step
        if step == "line":
            assert folds[0] == int(ln.LINE_INPUT), folds
    assert out["line"].iterations[0] == out["exact"].iterations[0] + 2  # the trial, the move back
    moved = np.abs(out["exact"].points - frames).max()
    np.testing.assert_allclose(out["line"].points, out["exact"].points, atol=1e-3 * moved)
