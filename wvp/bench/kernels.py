"""``wvp bench kernels`` and ``wvp bench passes``: frames/s of the Warp correction kernels and µs per pass.

Benchmarks measure and print; they never assert. Every table says the device it ran on.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from functools import partial

import numpy as np

__all__ = ["bench_kernels", "bench_passes"]


def _parse_sizes(text: str):
    """``"32x100,128x600"`` -> [(32, 100), (128, 600)]; argparse type (a bad entry is a usage error)."""
    sizes = []
    for item in text.split(","):
        seg, _, rings = item.strip().lower().partition("x")
        if not (seg.isdigit() and rings.isdigit() and int(seg) >= 3 and int(rings) >= 1):
            raise argparse.ArgumentTypeError(
                f"expected capped-cylinder sizes SEGMENTSxRINGS (segments >= 3, rings >= 1), got {item!r}"
            )
        sizes.append((int(seg), int(rings)))
    return sizes


def _device_name(device: str) -> str:
    import warp as wp

    if device.startswith("cuda"):
        return wp.get_device(device).name
    return f"{platform.processor() or platform.machine()} CPU, {os.cpu_count()} cores (Warp)"


def _devices(devices) -> list:
    """The Warp devices to benchmark: ``devices``, else the CPU and ``cuda:0`` when there is one."""
    import warp as wp

    if devices is not None:
        return list(devices)
    return ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


def _bent_cylinder(segments: int, rings: int, frames, device: str):
    """The benchmark scene: ``(rest points, topology, frames)`` of a capped cylinder bent 90° by two-bone
    LBS over ``frames`` frames (None: 512 on CUDA, 8 on the CPU)."""
    from .. import scenes
    from ..mesh import Topology

    pts, counts, idx = scenes.capped_cylinder(segments, rings)
    count = frames or (512 if device.startswith("cuda") else 8)
    bend = scenes.lbs_bend(pts, frames=count, angle=np.pi / 2, width=2.0, pivot="axis")
    return pts, Topology.from_faces(counts, idx), bend


def _time(run, *, repeat: int, device: str) -> float:
    """Median seconds of ``run()`` over ``repeat`` calls, synchronised."""
    import warp as wp

    run()
    wp.synchronize_device(device)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        run()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def _graph_or_plain(fn, device: str, use_graph: bool):
    """A callable replaying ``fn`` as a CUDA graph where possible (no per-launch Python overhead)."""
    import warp as wp

    if not (use_graph and device.startswith("cuda")):
        return fn
    fn()  # compile/load modules before capture
    with wp.ScopedCapture(device=device) as capture:
        fn()
    return lambda: wp.capture_launch(capture.graph)


class _AtomicBaseline:
    """The thesis design on Warp: per-triangle atomics into one address per frame (global method)."""

    def __init__(self, corrector, frames: int):
        import warp as wp

        self.c = corrector
        dev = corrector.device
        dt = corrector.dt
        tri = dt.layout.slot_of_vertex[corrector.topo.triangles]
        self.triangles = wp.array(tri.astype(np.int32), dtype=wp.vec3i, device=dev)
        self.origin = wp.vec3d(*corrector.origin.numpy()[0])
        self.points = wp.zeros((frames, dt.slot_count), dtype=wp.vec3, device=dev)
        self.grads = wp.zeros_like(self.points)
        z = lambda dtype: wp.zeros(frames, dtype=dtype, device=dev)
        self.volume, self.den, self.coef = z(wp.float64), z(wp.float64), z(wp.float64)
        self.prev, self.now, self.first = z(wp.float64), z(wp.float64), z(wp.float64)
        self.active, self.iters = z(wp.int32), z(wp.int32)
        self.floor = z(wp.float64)  # the baseline has no float32 floor
        self.flag = wp.zeros(1, dtype=wp.int32, device=dev)
        self.pass_index = wp.zeros(1, dtype=wp.int32, device=dev)

    def __call__(self, x):
        import warp as wp

        from ..kernels import baseline as bk
        from ..kernels import correction as ck

        c, dev, F = self.c, self.c.device, x.shape[0]
        dt = c.dt
        wp.copy(self.points, x)
        self.active.fill_(1)
        self.grads.zero_()
        self.pass_index.zero_()
        iterations = c.settings.iterations
        for k in range(iterations + 1):
            wp.launch(bk.atomic_volume, dim=(F, len(c.topo.triangles)),
                      inputs=[self.points, self.triangles, self.origin], outputs=[self.volume], device=dev)
            wp.launch(bk.atomic_normals, dim=(F, len(c.topo.triangles)), inputs=[self.points, self.triangles],
                      outputs=[self.grads], device=dev)
            wp.launch(bk.atomic_denominator, dim=(F, dt.slot_count), inputs=[self.grads], outputs=[self.den],
                      device=dev)
            wp.launch(ck.step_control, dim=(F, 1),
                      inputs=[self.volume, self.den, 1.0, c.loop_sum, c.loop_cross, dt.loop_offsets,
                              dt.shell_loop_offsets, dt.loop_order, 0, c.target, c.settings.tolerance, self.floor, 0,
                              self.pass_index, iterations, 1],
                      outputs=[self.active, self.prev, self.coef, self.now, self.first, self.iters, self.flag],
                      device=dev)
            wp.launch(ck.advance_pass, dim=1, outputs=[self.pass_index], device=dev)
            wp.launch(bk.atomic_update, dim=(F, dt.slot_count), inputs=[self.points, self.grads, self.coef],
                      device=dev)
        return self.points


def _time_corrector(topo, pts, bend, *, settings, dev, schedule, early_exit, threads, repeat, use_graph):
    """Seconds per batch of one corrector (or ``threads`` concurrent ones on the CPU, each on its own batch, as
    ``correct_points`` runs), and the first corrector."""
    from ..core.corrector import VolumeCorrector

    F = len(bend)
    vc = VolumeCorrector(topo, pts, settings=settings, device=dev, max_frames=F, schedule=schedule,
                         early_exit=early_exit)
    x = vc.upload(bend)
    if early_exit and dev.startswith("cuda"):
        import warp as wp

        use_graph = use_graph and wp.is_conditional_graph_supported()  # the loop is a conditional node
    run = _graph_or_plain(lambda: vc.correct_slots(x, frames=F), dev, use_graph)
    # tile reductions (split) cannot run from two CPU threads: only serial is threaded
    workers = threads if dev == "cpu" and vc.schedule.name == "serial" else 1
    pool = None
    if workers > 1:
        extra = [VolumeCorrector(topo, pts, settings=settings, device=dev, max_frames=F, schedule=schedule,
                                 early_exit=early_exit) for _ in range(workers - 1)]
        batches = [(vc, x)] + [(c, c.upload(bend)) for c in extra]
        pool = ThreadPoolExecutor(max_workers=workers)

        def run():
            return [f.result() for f in [pool.submit(c.correct_slots, b, frames=F) for c, b in batches]]

    seconds = _time(run, repeat=repeat, device=dev) / workers
    if pool is not None:
        pool.shutdown()
    return seconds, workers, vc


def bench_kernels(*, sizes, frames=None, devices=None, iterations=3, accuracy=1e-6, repeat=5, baseline=True,
                  use_graph=True, schedule=None, threads=1, out=None):
    """frames/s of the global and deformation methods, all frames batched, next to the atomic baseline.

    Two figures per method: ``iterations`` passes of fixed work (tolerance 0, every pass runs), and, unless
    ``accuracy`` is 0 or None, the time until every frame is within ``accuracy`` (at most 8 iterations; the
    loop stops once no frame steps, inside a CUDA graph too), with the iterations that took. On the CPU
    ``threads`` correctors run concurrently on their own batches (as ``correct_points`` does); the baseline
    always runs on one thread.

    Returns a list of row dicts (also printed as a Markdown table)."""
    from ..core.settings import CorrectionSettings

    rows = []
    for dev in _devices(devices):
        for seg, rings in sizes:
            pts, topo, bend = _bent_cylinder(seg, rings, frames, dev)
            F = len(bend)
            for method in ("global", "deformation"):
                runs = [("fixed", CorrectionSettings(method=method, iterations=iterations, tolerance=0.0), False)]
                if accuracy:
                    runs.append(("accuracy", CorrectionSettings(method=method, iterations=8, tolerance=accuracy),
                                 True))
                for stop, settings, early_exit in runs:
                    seconds, workers, vc = _time_corrector(
                        topo, pts, bend, settings=settings, dev=dev, schedule=schedule, early_exit=early_exit,
                        threads=threads, repeat=repeat, use_graph=use_graph)
                    _, after, used = vc.results(F)
                    err = float(np.max(np.abs(after - vc.target_volume) / np.abs(vc.target_volume)))
                    row = {"device": dev, "device_name": _device_name(dev), "model": f"{seg}x{rings}",
                           "vertices": len(pts), "triangles": topo.triangle_count, "frames": F, "method": method,
                           "stop": f"{iterations} iterations" if stop == "fixed" else f"<= {accuracy:g}",
                           "iterations": settings.iterations, "mean_iterations": float(used.mean()),
                           "max_iterations": int(used.max()), "schedule": vc.schedule.name, "threads": workers,
                           "seconds": seconds, "fps": F / seconds, "max_rel_error": err}
                    if baseline and method == "global" and stop == "fixed":
                        bl = _AtomicBaseline(vc, F)
                        frame_major = vc.dt.upload(bend)  # the baseline reads [frames, slots]
                        brun = _graph_or_plain(lambda bl=bl, x=frame_major: bl(x), dev, use_graph)
                        row["baseline_fps"] = F / _time(brun, repeat=repeat, device=dev)
                    rows.append(row)
                    print(f"  {dev} {seg}x{rings} {method} ({row['stop']}): {F / seconds:,.0f} frames/s, "
                          f"max rel. error {err:.1e}, iterations {used.mean():.2f} (max {used.max()})"
                          + (f", atomic baseline {row['baseline_fps']:,.0f}" if "baseline_fps" in row else ""),
                          file=sys.stderr)
                    del vc
    print(_table(rows), file=out or sys.stdout)
    return rows


def _table(rows) -> str:
    lines = [("| device | model | vertices | triangles | frames | method | stop | iterations (mean / max) | "
             "schedule | threads | frames/s | max rel. error | atomic baseline frames/s | speed-up |"),
             "|---|---|---:|---:|---:|---|---|---:|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        base = r.get("baseline_fps")
        base_text = "" if base is None else f"{base:,.0f}"
        speedup = "" if base is None else f"{r['fps'] / base:.1f}×"
        lines.append(
            f"| {r['device_name']} | {r['model']} | {r['vertices']:,} | {r['triangles']:,} | {r['frames']} | "
            f"{r['method']} | {r['stop']} | {r['mean_iterations']:.2f} / {r['max_iterations']} | {r['schedule']} | "
            f"{r['threads']} | {r['fps']:,.0f} | {r['max_rel_error']:.1e} | {base_text} | {speedup} |")
    return "\n".join(lines)


def bench_passes(*, sizes=((128, 600),), frames=None, devices=None, repeat=20, out=None):
    """µs per frame of each pass of the vertex-major schedule (global method), launched one by one.

    The first pass is a ``measure`` pass and the exact step's ``cubic`` pass (stage 0: the cubic sums, the
    no-flip bounds and the safeguard's factors); every later one an ``apply_step``, a ``volume`` pass and, for
    the frames that step again, the same two (plus tiny ``step_control``, ``linear_step`` and ``solve_step``
    launches). Returns a list of row dicts (also printed as a Markdown table)."""

    import warp as wp

    from ..core.corrector import VolumeCorrector
    from ..core.settings import CorrectionSettings

    rows = []
    for dev in _devices(devices):
        for seg, rings in sizes:
            pts, topo, bend = _bent_cylinder(seg, rings, frames, dev)
            F = len(bend)
            vc = VolumeCorrector(topo, pts, settings=CorrectionSettings(iterations=3, tolerance=0.0), device=dev,
                                 max_frames=F, schedule="vertex", early_exit=False)
            x = vc.upload(bend)
            sched = vc.schedule
            sched.begin(x, F, None)
            wp.copy(sched.current, x)  # the corrector's first move would write them
            vc.active.fill_(1)
            vc.coefficient.fill_(1e-4)  # every cell steps
            points, weight = sched.current, sched.weight
            passes = {"measure": partial(sched.launch_measure, points, weight),
                      "volume": sched.measure_volume,
                      "cubic": partial(sched.launch_cubic, 0, False),
                      "apply_step": partial(sched.launch_apply, points)}
            for name, run in passes.items():
                us = _time(run, repeat=repeat, device=dev) * 1e6 / F
                rows.append({"device": dev, "device_name": _device_name(dev), "model": f"{seg}x{rings}",
                             "frames": F, "pass": name, "us_per_frame": us})
            del vc, x
    lines = ["| device | model | frames | pass | µs/frame |", "|---|---|---:|---|---:|"]
    lines += [f"| {r['device_name']} | {r['model']} | {r['frames']} | {r['pass']} | {r['us_per_frame']:.2f} |"
              for r in rows]
    print("\n".join(lines), file=out or sys.stdout)
    return rows


