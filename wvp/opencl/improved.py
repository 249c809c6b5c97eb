"""The improved OpenCL path: every frame of a chunk in one launch, data kept on the device, the stop test in a kernel.

2D NDRanges over (padded vertices or triangles, frames); per-work-group partial sums are added in double by a
tiny per-frame kernel (``shell_step``) that also runs the stop test, so the host reads back one int per
iteration. The formulas are those of ``kernels_cl/terms.cl`` (the twins of :mod:`wvp.kernels.terms`); the
host side reuses the Warp stack's validation (:func:`wvp.geometry.as_frames`,
:func:`wvp.core.corrector.check_encloses_volume`, ``mask_weights``), its shell origins
(:func:`wvp.geometry.shell_centroids`) and its layout builder (:mod:`wvp.opencl.layout`); the targets are the
rest pose's volumes measured by the same kernels as every frame.
"""

from __future__ import annotations

import time
import types

import numpy as np

from ..core.corrector import CorrectionResult, check_encloses_volume, count_degenerate, mask_weights
from ..core.settings import CorrectionSettings
from ..geometry import as_frames, min_triangle_area, shell_centroids
from ..tolerances import tol
from .layout import cl_layout, to_slots
from .runtime import get_backend, pyopencl

__all__ = ["correct_points"]

#: Bytes of device memory one chunk may use (points, gradients, weights, ... of all its frames).
CHUNK_BYTES = 256 << 20


def _reference_poses(settings: CorrectionSettings, pts: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """The DG reference poses [1 or F, point_count, 3] in input point order: the rest pose, the previous
    input frame (the rest pose for frame 0) or one frame of ``pts``."""
    frames = len(pts)
    if settings.reference == "rest":
        return rest[None]
    if settings.reference == "previous":
        return np.concatenate([rest[None], pts[:-1]])
    ref = settings.reference
    if float(ref).is_integer() and -frames <= int(ref) < frames:
        return pts[int(ref)][None]
    raise ValueError(f"reference must be 'rest', 'previous' or a frame index < {frames}, got {ref!r}")


class _Chunked:
    """The device buffers of one call, sized for ``chunk`` frames, and the launches of one chunk."""

    def __init__(self, be, topo, layout, settings, *, chunk, origin, mask, reference):
        cl = self.cl = pyopencl()
        self.be, self.topo, self.layout, self.s = be, topo, layout, settings
        self.queue, self.prg = be.queue, types.SimpleNamespace(**be.kernels)
        self.paper, self.deformation = settings.mode == "paper", settings.method == "deformation"
        vp, tp, block = layout.vp, layout.tp, be.block
        self.vt, self.tt = vp // block, tp // block
        self.shells, self.loops = int(topo.shell_count), len(layout.loop_shell)
        acc = self.acc = be.acc_dtype
        mf = cl.mem_flags

        def const(arr):
            arr = np.ascontiguousarray(arr)
            if arr.size == 0:
                arr = np.zeros(1, dtype=arr.dtype)
            return cl.Buffer(be.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=arr)

        def scratch(count, dtype):
            return cl.Buffer(be.context, mf.READ_WRITE, size=max(1, int(count)) * np.dtype(dtype).itemsize)

        b = self.b = types.SimpleNamespace()
        b.tri, b.tri_shell, b.vshell = const(layout.tri), const(layout.tri_shell), const(layout.vertex_shell)
        b.vt_off, b.vt_tri = const(layout.vt_offsets), const(layout.vt_triangles)
        b.svt, b.stt = const(layout.shell_vtile), const(layout.shell_ttile)
        b.loop_off, b.loop_v, b.loop_s = const(layout.loop_offsets), const(layout.loop_vertices), const(layout.loop_shell)
        origin4 = np.zeros((self.shells, 4), dtype=np.float32)
        origin4[:, :3] = origin
        b.origin = const(origin4)
        self._const = const
        mask_slots = np.zeros(vp, dtype=np.float32)
        real = layout.vertex_of_slot >= 0
        mask_slots[real] = mask[layout.vertex_of_slot[real]]
        b.mask = const(mask_slots)
        self.shared_reference = reference is not None and len(reference) == 1
        b.ref_shared = const(to_slots(reference, layout)) if self.deformation and self.shared_reference else None
        fc, shells = chunk, self.shells
        b.points, b.grad = scratch(fc * vp * 4, np.float32), scratch(fc * vp * 4, np.float32)
        b.input = scratch(fc * vp * 4, np.float32)  # the input points: the no-flip bounds' reference
        b.ref = scratch(fc * vp * 4, np.float32) if self.deformation and b.ref_shared is None else None
        b.weight, b.factor, b.dgv = (scratch(fc * vp, np.float32) for _ in range(3))
        b.dg = scratch(fc * tp, np.float32) if self.deformation else scratch(1, np.float32)
        b.mm_part, b.mm = scratch(fc * self.vt * 2, np.float32), scratch(fc * 2, np.float32)
        b.vol_part, b.s_part = scratch(fc * self.tt, acc), scratch(fc * self.vt, acc)
        b.caps = scratch(fc * max(self.loops, 1), acc)
        b.vol_part0 = scratch(fc * self.tt, acc) if not be.fp64 else None
        b.caps0 = scratch(fc * max(self.loops, 1), acc) if not be.fp64 else None
        b.volume, b.volume0, b.prev = scratch(fc * shells, acc), scratch(fc * shells, acc), scratch(fc * shells, acc)
        b.active, b.coef = scratch(fc * shells, np.int32), scratch(fc * shells, np.float32)
        b.iters, b.any = scratch(fc, np.int32), scratch(1, np.int32)
        b.cubic_part, b.bound_part = scratch(fc * self.tt * 4, acc), scratch(fc * self.tt * 2, acc)
        b.caps_cubic, b.floor = scratch(fc * max(self.loops, 1) * 3, acc), scratch(fc * shells, acc)
        b.tri_factor, b.flagged = scratch(fc * tp, np.float32), scratch(fc * shells, np.int32)
        cl.enqueue_copy(self.queue, b.flagged, np.zeros(fc * shells, dtype=np.int32))  # shell_solve keeps it 0

    def rest_volumes(self, rest_slots: np.ndarray) -> np.ndarray:
        """float64 [shells] volumes of the rest pose [1, vp, 4], measured by the same kernels as every frame,
        which then become the targets."""
        cl, q, b = self.cl, self.queue, self.b
        cl.enqueue_copy(q, b.points, rest_slots)
        b.target = self._const(np.zeros(self.shells, dtype=self.acc))
        self.measure(1)
        self.control(1, -1)
        volume = np.empty((1, self.shells), dtype=self.acc)
        cl.enqueue_copy(q, volume, b.volume)
        if not self.be.fp64:
            volume = self._host_volumes(b.vol_part, b.caps, 1)
        target = volume[0].astype(np.float64)
        b.target = self._const(target.astype(self.acc))
        return target

    def upload(self, slots: np.ndarray, reference_slots: np.ndarray | None) -> None:
        """The chunk's points [n, vp, 4] (and per-frame references) and a fresh stop-test state."""
        cl, q, b, n = self.cl, self.queue, self.b, len(slots)
        cl.enqueue_copy(q, b.points, slots)
        cl.enqueue_copy(q, b.input, slots)
        cl.enqueue_copy(q, b.floor, np.zeros(n * self.shells, dtype=self.acc))
        if b.ref is not None:
            cl.enqueue_copy(q, b.ref, reference_slots)
        cl.enqueue_copy(q, b.active, np.ones(n * self.shells, dtype=np.int32))
        cl.enqueue_copy(q, b.iters, np.zeros(n, dtype=np.int32))
        cl.enqueue_copy(q, b.prev, np.zeros(n * self.shells, dtype=self.acc))
        q.finish()

    def setup(self, n: int, degenerate_area) -> None:
        """Per frame, from the input points: DG (deformation), clamp radii, weights."""
        prg, q, b, lay, s = self.prg, self.queue, self.b, self.layout, self.s
        i32, f32 = np.int32, np.float32
        vp, tp, local2 = lay.vp, lay.tp, (self.be.block, 1)
        if self.deformation:
            ref_buf, ref_stride = (b.ref_shared, 0) if b.ref_shared is not None else (b.ref, 1)
            prg.triangle_dg(q, (tp, n), None, ref_buf, i32(ref_stride), b.points, b.tri, b.tri_shell, i32(vp),
                            i32(tp), degenerate_area, i32(s.deformation_measure == "strain"), b.dg)
        prg.vertex_setup(q, (vp, n), local2, b.points, b.tri, b.vt_off, b.vt_tri, b.vshell, b.dg, i32(vp), i32(tp),
                         i32(self.deformation), b.dgv, b.mm_part)
        if self.deformation:
            prg.frame_minmax(q, (n,), None, b.mm_part, i32(self.vt), b.mm)
        prg.vertex_weights(q, (vp, n), None, b.dgv, b.mm, b.mask, b.vshell, i32(vp), i32(self.deformation),
                           i32(s.deformation_weighting == "complement"), f32(tol.deformation_range), b.weight)
        q.finish()

    def measure(self, n: int) -> None:
        """Volume partials of every triangle tile and the caps of every loop."""
        prg, q, b, lay, i32 = self.prg, self.queue, self.b, self.layout, np.int32
        prg.volume_partials(q, (lay.tp, n), (self.be.block, 1), b.points, b.tri, b.tri_shell, b.origin, i32(lay.vp),
                            i32(lay.tp), i32(self.paper), b.vol_part)
        if self.loops:
            prg.cap_volumes(q, (self.loops, n), None, b.points, b.loop_off, b.loop_v, b.loop_s, b.origin,
                            i32(lay.vp), i32(self.loops), i32(self.paper), b.caps)

    def control(self, n: int, k: int) -> None:
        """``shell_step``: the volumes, the stop test and the coefficients (``k = -1``: volumes only)."""
        b, i32 = self.b, np.int32
        self.prg.shell_step(self.queue, (n,), None, b.vol_part, b.caps, b.s_part, b.stt, b.svt, b.loop_s, b.target,
                            i32(self.shells), i32(self.tt), i32(self.vt), i32(self.loops), i32(k), i32(self.paper),
                            np.float32(self.s.tolerance), b.floor, b.volume, b.volume0, b.prev, b.active, b.coef,
                            b.iters, b.any)

    def exact_step(self, n: int, k: int) -> None:
        """wvp mode, after ``control``: the cubic sums, bounds and per-triangle factors (stage 0; every frame on
        the first pass, which also gives the floors), the flagged shells' per-vertex factors and scaled
        directions, stage 1 along them, the caps' share, and ``shell_solve``."""
        prg, q, b, lay, i32, f32 = self.prg, self.queue, self.b, self.layout, np.int32, np.float32
        margin = f32(tol.flip_margin)
        for stage in (0, 1):
            prg.cubic_partials(q, (lay.tp, n), (self.be.block, 1), b.points, b.input, b.grad, b.weight, b.tri,
                               b.tri_shell, b.origin, b.active, b.coef, i32(self.shells), i32(lay.vp), i32(lay.tp),
                               i32(k == 0), i32(stage), margin, b.cubic_part, b.bound_part, b.tri_factor, b.flagged)
            if stage == 0:
                prg.vertex_factors(q, (lay.vp, n), None, b.tri_factor, b.vt_off, b.vt_tri, b.vshell, b.flagged,
                                   i32(self.shells), i32(lay.vp), i32(lay.tp), b.factor)
                prg.scale_directions(q, (lay.vp, n), None, b.factor, b.grad)
        if self.loops:
            prg.cap_cubic(q, (self.loops, n), None, b.points, b.grad, b.weight, b.loop_off, b.loop_v, b.loop_s,
                          b.origin, i32(lay.vp), i32(self.loops), b.caps_cubic)
        prg.shell_solve(q, (n,), None, b.cubic_part, b.bound_part, b.caps_cubic, b.stt, b.loop_s, b.target,
                        b.volume, b.active, i32(self.shells), i32(self.tt), i32(self.loops), i32(k), margin,
                        b.coef, b.floor, b.flagged)

    def iterate(self, n: int) -> None:
        """Up to ``iterations`` passes (measure, gradients, stop test, step); the last measurement is the one at
        which every frame stopped, else one after the last step."""
        cl, prg, q, b, lay, i32 = self.cl, self.prg, self.queue, self.b, self.layout, np.int32
        zero_int, any_host = np.zeros(1, dtype=np.int32), np.zeros(1, dtype=np.int32)
        local2 = (self.be.block, 1)  # dimension 0 = vertices/triangles: coalesced, legal where dim 1 is 1 wide
        for k in range(self.s.iterations):
            self.measure(n)
            if k == 0 and b.vol_part0 is not None:
                cl.enqueue_copy(q, b.vol_part0, b.vol_part, byte_count=n * self.tt * 4)
                if self.loops:
                    cl.enqueue_copy(q, b.caps0, b.caps, byte_count=n * self.loops * 4)
            prg.vertex_gradients(q, (lay.vp, n), local2, b.points, b.tri, b.vt_off, b.vt_tri, b.vshell, b.weight,
                                 i32(lay.vp), i32(self.paper), b.grad, b.s_part)
            cl.enqueue_copy(q, b.any, zero_int, is_blocking=False)
            self.control(n, k)
            cl.enqueue_copy(q, any_host, b.any)  # the stop test's only read-back: one int
            if not any_host[0]:  # every frame stopped: this measurement is the final one
                q.finish()
                return
            if not self.paper:
                self.exact_step(n, k)
            prg.apply_correction(q, (lay.vp, n), None, b.points, b.grad, b.weight, b.vshell, b.coef, b.active,
                                 i32(self.shells), i32(lay.vp), i32(self.paper))
        self.measure(n)
        self.control(n, -1)
        q.finish()

    def _host_volumes(self, vol_part, caps_part, n: int) -> np.ndarray:
        """Fallback without fp64: the float partials re-summed in float64 on the host."""
        cl, q, lay = self.cl, self.queue, self.layout
        parts = np.empty((n, self.tt), dtype=np.float32)
        cl.enqueue_copy(q, parts, vol_part)
        out = np.zeros((n, self.shells))
        for s in range(self.shells):
            out[:, s] = parts[:, lay.shell_ttile[s]: lay.shell_ttile[s + 1]].astype(np.float64).sum(axis=1)
        if self.loops:
            caps = np.empty((n, self.loops), dtype=np.float32)
            cl.enqueue_copy(q, caps, caps_part)
            for li, s in enumerate(lay.loop_shell):
                out[:, s] += caps[:, li]
        return out

    def download(self, slots: np.ndarray):
        """The corrected points into ``slots`` [n, vp, 4]; returns (volume_first, volume_after, iterations,
        float32 floors)."""
        cl, q, b, n = self.cl, self.queue, self.b, len(slots)
        cl.enqueue_copy(q, slots, b.points)
        after, first = np.empty((n, self.shells), dtype=self.acc), np.empty((n, self.shells), dtype=self.acc)
        iters = np.empty(n, dtype=np.int32)
        cl.enqueue_copy(q, after, b.volume)
        cl.enqueue_copy(q, first, b.volume0)
        cl.enqueue_copy(q, iters, b.iters)
        floor = np.empty((n, self.shells), dtype=self.acc)
        cl.enqueue_copy(q, floor, b.floor)
        if not self.be.fp64:
            after = self._host_volumes(b.vol_part, b.caps, n)
            first = self._host_volumes(b.vol_part0, b.caps0, n) if self.s.iterations > 0 else after
        elif self.s.iterations <= 0:
            first = after
        return first, after, iters, floor.astype(np.float64)


def correct_points(points, topo, *, settings: CorrectionSettings | None = None, rest_points=None, mask=None,
                   device="opencl", chunk_frames: int | None = None, progress=None, force_no_fp64: bool = False,
                   **options) -> CorrectionResult:
    """Restore the shell volumes of every frame on an OpenCL device (the algorithm of ``docs/method.md``).

    Arguments as :func:`wvp.correct_points` (``device`` ``"opencl"`` or ``"opencl:P:D"``; ``chunk_frames``
    default: as many frames as fit in ``CHUNK_BYTES``), and ``force_no_fp64``: run the float fallback of
    devices without ``cl_khr_fp64`` (tests). Returns a :class:`wvp.CorrectionResult`.
    """
    settings = CorrectionSettings.build(settings, **options)
    if settings.method == "local":
        raise ValueError("method='local' is not implemented on the OpenCL backend: use a Warp device "
                         "(device='cpu' or 'cuda')")
    be = get_backend(device, force_no_fp64=force_no_fp64)
    t_start = time.perf_counter()
    pts = as_frames(points, topo.point_count)
    frames = len(pts)
    rest = pts[0] if rest_points is None else as_frames(rest_points, topo.point_count, name="rest_points")[0]
    layout = cl_layout(topo, be.block)
    rep = np.asarray(topo.weld_representative)
    welded = pts[:, rep]
    origin = shell_centroids(topo, rest)
    m = mask_weights(mask, topo.point_count)
    mask_welded = np.ones(topo.vertex_count, dtype=np.float32) if m is None else m[rep]
    reference, degenerate, degenerate_area = None, 0, np.float32(0)
    if settings.method == "deformation":
        reference = _reference_poses(settings, pts, rest)
        degenerate = sum(count_degenerate(topo, pose, min_triangle_area(topo, pose)) for pose in reference)
        degenerate_area = np.float32(min_triangle_area(topo, rest))
        reference = reference[:, rep]
    if chunk_frames is None:
        chunk_frames = CHUNK_BYTES // (layout.vp * 48 + layout.tp * 8 + 64)
    fc = int(max(1, min(frames, chunk_frames)))
    run = _Chunked(be, topo, layout, settings, chunk=fc, origin=origin, mask=mask_welded, reference=reference)
    target = run.rest_volumes(to_slots(rest[rep][None], layout))
    check_encloses_volume(target, rest, topo.shell_of_vertex[topo.weld_map] >= 0)
    timings = {"upload": 0.0, "setup": 0.0, "iterate": 0.0, "download": 0.0}
    out = np.empty_like(pts)
    before, after = np.empty((frames, topo.shell_count)), np.empty((frames, topo.shell_count))
    iterations = np.zeros(frames, dtype=np.int32)
    floors = np.zeros((frames, topo.shell_count))
    slot_of_point = layout.slot_of_vertex[np.asarray(topo.weld_map)]
    moved = np.flatnonzero(slot_of_point >= 0)
    rep_of_point = rep[np.asarray(topo.weld_map)]
    for start in range(0, frames, fc):
        n = min(fc, frames - start)
        t0 = time.perf_counter()
        slots = to_slots(welded[start: start + n], layout)
        per_frame = reference is not None and len(reference) > 1
        run.upload(slots, to_slots(reference[start: start + n], layout) if per_frame else None)
        t1 = time.perf_counter()
        run.setup(n, degenerate_area)
        t2 = time.perf_counter()
        run.iterate(n)
        t3 = time.perf_counter()
        first, last, iters, floors[start: start + n] = run.download(slots)
        # every input point moves by its welded vertex's displacement (unused points stay)
        chunk = out[start: start + n]
        chunk[:] = pts[start: start + n]
        chunk[:, moved] += slots[:, slot_of_point[moved], :3] - pts[start: start + n][:, rep_of_point[moved]]
        before[start: start + n], after[start: start + n], iterations[start: start + n] = first, last, iters
        for key, seconds in (("upload", t1 - t0), ("setup", t2 - t1), ("iterate", t3 - t2),
                             ("download", time.perf_counter() - t3)):
            timings[key] += seconds
        if progress is not None:
            progress(start + n, frames)
    timings["total"] = time.perf_counter() - t_start
    return CorrectionResult(
        points=out, volume_before=before, volume_after=after, target_volume=target, iterations=iterations,
        float32_floor=floors,
        open_shells=[int(s) for s in np.flatnonzero(~np.asarray(topo.shell_closed))],
        degenerate_triangles=int(degenerate), timings=timings, settings=settings, device=be.device_name)
