"""Benchmarks behind ``wvp bench …``: kernel throughput, method quality, and the OpenCL / USD suites.

Benchmarks measure and print; they never assert. Every table says the device it ran on.

    wvp bench kernels [--sizes 32x100,128x402,128x600] [--frames N] [--devices cpu,cuda] [--json OUT]
    wvp bench passes [--sizes 128x600] [--devices …]   # µs per frame of each vertex-major pass
    wvp bench methods [--json OUT]       # volume error, iterations and shape error per method / option
    wvp bench opencl …                   # see wvp.bench_cl
    wvp bench usd …                      # see wvp.bench_usd
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from functools import partial

import numpy as np

__all__ = ["main", "bench_kernels", "bench_methods", "bench_passes"]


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
    from . import scenes
    from .mesh import Topology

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
        z = lambda dtype: wp.zeros(frames, dtype=dtype, device=dev)  # noqa: E731
        self.volume, self.den, self.coef = z(wp.float64), z(wp.float64), z(wp.float64)
        self.prev, self.now, self.first = z(wp.float64), z(wp.float64), z(wp.float64)
        self.active, self.iters = z(wp.int32), z(wp.int32)
        self.flag = wp.zeros(1, dtype=wp.int32, device=dev)

    def __call__(self, x):
        import warp as wp

        from .kernels import baseline as bk
        from .kernels import correction as ck

        c, dev, F = self.c, self.c.device, x.shape[0]
        dt = c.dt
        wp.copy(self.points, x)
        self.active.fill_(1)
        self.grads.zero_()
        for k in range(c.iterations + 1):
            wp.launch(bk.atomic_volume, dim=(F, len(c.topo.triangles)),
                      inputs=[self.points, self.triangles, self.origin], outputs=[self.volume], device=dev)
            wp.launch(bk.atomic_normals, dim=(F, len(c.topo.triangles)), inputs=[self.points, self.triangles],
                      outputs=[self.grads], device=dev)
            wp.launch(bk.atomic_denominator, dim=(F, dt.slot_count), inputs=[self.grads], outputs=[self.den],
                      device=dev)
            wp.launch(ck.step_control, dim=(F, 1),
                      inputs=[self.volume, self.den, 1.0, c.loop_sum, c.loop_cross, dt.loop_offsets,
                              dt.shell_loop_offsets, dt.loop_order, 0, c.target, c.tolerance, 0, k,
                              1 if k == c.iterations else 0, 1],
                      outputs=[self.active, self.prev, self.coef, self.now, self.first, self.iters, self.flag],
                      device=dev)
            wp.launch(bk.atomic_update, dim=(F, dt.slot_count), inputs=[self.points, self.grads, self.coef],
                      device=dev)
        return self.points


def bench_kernels(*, sizes, frames=None, devices=None, iterations=3, repeat=5, baseline=True, use_graph=True,
                  schedule=None, threads=1, out=sys.stdout):
    """frames/s of the global and deformation methods, all frames batched, next to the atomic baseline.

    On the CPU ``threads`` correctors run concurrently on their own batches (as ``correct_points`` does);
    the baseline always runs on one thread.

    Returns a list of row dicts (also printed as a Markdown table)."""
    from .correction import VolumeCorrector

    rows = []
    for dev in _devices(devices):
        for seg, rings in sizes:
            pts, topo, bend = _bent_cylinder(seg, rings, frames, dev)
            F = len(bend)
            base_fps = None
            for method in ("global", "deformation"):
                vc = VolumeCorrector(topo, pts, method=method, iterations=iterations, tolerance=0.0, device=dev,
                                     max_frames=F, schedule=schedule, early_exit=False)
                x = vc.upload(bend)
                run = _graph_or_plain(lambda vc=vc, x=x: vc.correct_slots(x, frames=F), dev, use_graph)
                # tile reductions (split / fused) cannot run from two CPU threads: only serial is threaded
                workers = threads if dev == "cpu" and vc.schedule == "serial" else 1
                pool = None
                if workers > 1:
                    # as correct_points does on the CPU: one corrector per thread, each on its own batch
                    extra = [VolumeCorrector(topo, pts, method=method, iterations=iterations, tolerance=0.0,
                                             device=dev, max_frames=F, schedule=schedule, early_exit=False)
                             for _ in range(workers - 1)]
                    batches = [(vc, x)] + [(c, c.upload(bend)) for c in extra]
                    pool = ThreadPoolExecutor(max_workers=workers)
                    run = lambda: [f.result() for f in [pool.submit(c.correct_slots, b, frames=F)  # noqa: E731
                                                        for c, b in batches]]
                seconds = _time(run, repeat=repeat, device=dev) / workers
                if pool is not None:
                    pool.shutdown()
                _, after, _ = vc.results(F)
                err = float(np.max(np.abs(after - vc.target_volume) / np.abs(vc.target_volume)))
                row = {"device": dev, "device_name": _device_name(dev), "model": f"{seg}x{rings}",
                       "vertices": len(pts), "triangles": topo.triangle_count, "frames": F, "method": method,
                       "iterations": iterations, "schedule": vc.schedule, "threads": workers, "seconds": seconds,
                       "fps": F / seconds, "max_rel_error": err}
                if baseline and method == "global":
                    bl = _AtomicBaseline(vc, F)
                    frame_major = vc.dt.upload(bend)  # the baseline reads [frames, slots]
                    brun = _graph_or_plain(lambda bl=bl, x=frame_major: bl(x), dev, use_graph)
                    base_fps = F / _time(brun, repeat=repeat, device=dev)
                    row["baseline_fps"] = base_fps
                rows.append(row)
                print(f"  {dev} {seg}x{rings} {method}: {F / seconds:,.0f} frames/s "
                      f"(max rel. error {err:.1e})" + (f", atomic baseline {base_fps:,.0f}" if "baseline_fps" in row
                                                        else ""), file=sys.stderr)
                del vc, x
    print(_table(rows), file=out)
    return rows


def _table(rows) -> str:
    lines = ["| device | model | vertices | triangles | frames | method | schedule | threads | frames/s | "
             "atomic baseline frames/s | speed-up |", "|---|---|---:|---:|---:|---|---|---:|---:|---:|---:|"]
    for r in rows:
        base = r.get("baseline_fps")
        base_text = "" if base is None else f"{base:,.0f}"
        speedup = "" if base is None else f"{r['fps'] / base:.1f}×"
        lines.append(
            f"| {r['device_name']} | {r['model']} | {r['vertices']:,} | {r['triangles']:,} | {r['frames']} | "
            f"{r['method']} | {r['schedule']} | {r['threads']} | {r['fps']:,.0f} | {base_text} | {speedup} |")
    return "\n".join(lines)


def bench_passes(*, sizes=((128, 600),), frames=None, devices=None, repeat=20, out=sys.stdout):
    """µs per frame of each pass of the vertex-major schedule (global method), launched one by one.

    Three iterations are one ``measure_radius`` pass, two ``measure``, three ``apply_step`` and one
    ``volume`` pass (plus tiny ``step_control`` launches); ``wvp bench kernels`` runs them on two halves of
    the frames, each half's step in the same launch as the other half's measuring pass.
    Returns a list of row dicts (also printed as a Markdown table)."""

    from .correction import VolumeCorrector

    rows = []
    for dev in _devices(devices):
        for seg, rings in sizes:
            pts, topo, bend = _bent_cylinder(seg, rings, frames, dev)
            F = len(bend)
            vc = VolumeCorrector(topo, pts, method="global", iterations=3, tolerance=0.0, device=dev,
                                 max_frames=F, schedule="vertex", early_exit=False)
            x = vc.upload(bend)
            weight, stepped = vc.mask.reshape((vc.dt.slot_count, 1)), vc._view(vc.p_a, x.shape[1])
            passes = {"measure_radius": partial(vc.launch_measure, x, weight, kind="radius"),
                      "measure": partial(vc.launch_measure, x, weight),
                      "apply_step": partial(vc.launch_apply, x, weight, stepped),
                      "volume": partial(vc.launch_measure, x, weight, kind="volume")}
            vc.coefficient.fill_(1e-4)  # every cell steps
            for name, run in passes.items():
                us = _time(run, repeat=repeat, device=dev) * 1e6 / F
                rows.append({"device": dev, "device_name": _device_name(dev), "model": f"{seg}x{rings}",
                             "frames": F, "pass": name, "us_per_frame": us})
            del vc, x
    lines = ["| device | model | frames | pass | µs/frame |", "|---|---|---:|---|---:|"]
    lines += [f"| {r['device_name']} | {r['model']} | {r['frames']} | {r['pass']} | {r['us_per_frame']:.2f} |"
              for r in rows]
    print("\n".join(lines), file=out)
    return rows


METHOD_CONFIGS = [
    ("global", "paper", "frobenius", "complement"),
    ("global", "wvp", "frobenius", "complement"),
    ("deformation", "paper", "frobenius", "complement"),
    ("deformation", "wvp", "frobenius", "complement"),
    ("deformation", "wvp", "frobenius", "direct"),
    ("deformation", "wvp", "strain", "complement"),
    ("deformation", "wvp", "strain", "direct"),
]


def bench_methods(*, iterations=8, device="cpu", out=sys.stdout):
    """Quality per method and option on cylinders with a known answer.

    Scenes: the arc-pivot LBS bend (its volume-exact twin is :func:`wvp.scenes.analytic_bend`, so the RMS
    distance to it measures shape), the classic-elbow bend and the 175° twist. Columns: worst relative volume
    error after correction, mean iterations, RMS distance to the analytic bend (input: LBS), and the RMS
    displacement outside the joint region (volume put back where nothing deformed)."""
    from . import scenes
    from .correction import correct_points
    from .mesh import Topology

    pts, counts, idx = scenes.capped_cylinder(32, 100)
    topo = Topology.from_faces(counts, idx)
    theta = np.linspace(0, np.pi / 2, 7)
    arc = scenes.lbs_bend(pts, frames=7, angle=np.pi / 2, width=2.0, pivot="arc")
    truth = np.stack([scenes.analytic_bend(pts, t, width=2.0) for t in theta])
    elbow = scenes.lbs_bend(pts, frames=7, angle=np.pi / 2, width=2.0, pivot="axis")
    twist = scenes.lbs_twist(pts, frames=7, width=2.0)
    fine_pts, fine_counts, fine_idx = scenes.capped_cylinder(128, 600)
    fine_topo = Topology.from_faces(fine_counts, fine_idx)
    fine_elbow = scenes.lbs_bend(fine_pts, frames=4, angle=np.pi / 2, width=2.0, pivot="axis")
    _, joint, width = scenes.bend_rig(pts, width=2.0)
    far = (pts[:, 2] < joint - 0.5) | (pts[:, 2] > joint + width + 0.5)
    rms = lambda a, b: float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))  # noqa: E731
    rows = []
    for method, mode, measure, weighting in METHOD_CONFIGS:
        row = {"method": method, "mode": mode, "measure": measure, "weighting": weighting}
        for name, frames in (("arc", arc), ("elbow", elbow), ("twist", twist)):
            res = correct_points(frames, topo, method=method, mode=mode, iterations=iterations,
                                 deformation_measure=measure, deformation_weighting=weighting, device=device)
            row[f"{name}_error"] = float(res.relative_error.max())
            row[f"{name}_error_before"] = float(res.relative_error_before.max())
            row[f"{name}_iterations"] = float(res.iterations[1:].mean())
            row[f"{name}_far_motion"] = rms(res.points[:, far], frames[:, far])
            if name == "arc":
                row["arc_rms_to_analytic"] = rms(res.points, truth)
                row["arc_rms_input"] = rms(arc, truth)
        # The same elbow on the 128×600 cylinder, 4 iterations: does the method still converge when edges
        # (and so the step clamp) are 6× shorter?
        res = correct_points(fine_elbow, fine_topo, method=method, mode=mode, iterations=4,
                             deformation_measure=measure, deformation_weighting=weighting, device=device)
        row["fine_elbow_error"] = float(res.relative_error.max())
        rows.append(row)
    lines = ["| method | mode | DG measure | weighting | bend: vol. error | iters | RMS to analytic (LBS input) | "
             "motion away from joint | elbow: vol. error | iters | twist: vol. error | iters | motion away | "
             "128×600 elbow, 4 iters: vol. error |",
             "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        dg = r["method"] == "deformation"
        lines.append(
            f"| {r['method']} | {r['mode']} | {r['measure'] if dg else '–'} | {r['weighting'] if dg else '–'} | "
            f"{r['arc_error']:.1e} | {r['arc_iterations']:.1f} | {r['arc_rms_to_analytic']:.4f} "
            f"({r['arc_rms_input']:.4f}) | {r['arc_far_motion']:.2e} | {r['elbow_error']:.1e} | "
            f"{r['elbow_iterations']:.1f} | {r['twist_error']:.1e} | {r['twist_iterations']:.1f} | "
            f"{r['twist_far_motion']:.2e} | {r['fine_elbow_error']:.1e} |")
    print(f"input volume loss: arc bend {rows[0]['arc_error_before']:.2%}, elbow {rows[0]['elbow_error_before']:.2%}, "
          f"twist {rows[0]['twist_error_before']:.2%}; 32x100 cylinder, 7 frames, {iterations} iterations max",
          file=out)
    print("\n".join(lines), file=out)
    return rows


def main(argv=None) -> int:
    """``wvp bench SUITE [options]``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="wvp bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="suite", required=True)
    k = sub.add_parser("kernels", help="frames/s of the Warp correction kernels vs the atomic baseline")
    k.add_argument("--sizes", type=_parse_sizes, default="32x100,128x402,128x600",
                   help="capped cylinders SEGMENTSxRINGS,…")
    k.add_argument("--frames", type=int, default=None, help="frames per batch (default 512 on CUDA, 8 on CPU)")
    k.add_argument("--devices", default=None, help="comma-separated Warp devices (default: cpu and cuda:0)")
    k.add_argument("--iterations", type=int, default=3)
    k.add_argument("--repeat", type=int, default=5)
    k.add_argument("--no-baseline", action="store_true", help="skip the per-triangle-atomic baseline")
    k.add_argument("--no-cuda-graph", action="store_true", help="launch kernels one by one instead of a graph")
    k.add_argument("--schedule", choices=["auto", "vertex", "split", "fused", "serial"], default="auto",
                   help="how the iteration is launched (auto: vertex on CUDA from 16k vertices, else split; serial on CPU)")
    k.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                   help="CPU: correctors running concurrently (default: one per core, as correct_points)")
    k.add_argument("--json", default=None, help="also write the rows as JSON")
    m = sub.add_parser("methods", help="volume error, iterations and shape error per method and option")
    m.add_argument("--iterations", type=int, default=8)
    m.add_argument("--device", default="cpu")
    m.add_argument("--json", default=None)
    p = sub.add_parser("passes", help="µs per frame of each vertex-major pass (what limits `bench kernels`)")
    p.add_argument("--sizes", type=_parse_sizes, default="128x600", help="capped cylinders SEGMENTSxRINGS,…")
    p.add_argument("--frames", type=int, default=None, help="frames per batch (default 512 on CUDA, 8 on CPU)")
    p.add_argument("--devices", default=None, help="comma-separated Warp devices (default: cpu and cuda:0)")
    p.add_argument("--repeat", type=int, default=20)
    p.add_argument("--json", default=None, help="also write the rows as JSON")
    sub.add_parser("opencl", help="OpenCL thesis design vs improved OpenCL vs Warp (see wvp.bench_cl)",
                   add_help=False)
    sub.add_parser("usd", help="end-to-end `wvp correct` on a generated 1,000-frame cache (see wvp.bench_usd)",
                   add_help=False)
    sub.add_parser("batch", help="`wvp batch` on Dask, 1 vs 2 workers, vs a plain loop (see wvp.bench_batch)",
                   add_help=False)
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "batch":
        from .bench_batch import run

        return int(run(argv[1:]) or 0)
    if argv and argv[0] in ("opencl", "usd"):
        if argv[0] == "opencl":
            from .bench_cl import run
        else:
            from .bench_usd import run
        return int(run(argv[1:]) or 0)
    args = parser.parse_args(argv)
    if args.suite == "kernels":
        rows = bench_kernels(sizes=args.sizes, frames=args.frames,
                             devices=args.devices.split(",") if args.devices else None,
                             iterations=args.iterations, repeat=args.repeat, baseline=not args.no_baseline,
                             use_graph=not args.no_cuda_graph,
                             schedule=None if args.schedule == "auto" else args.schedule, threads=args.threads)
    elif args.suite == "passes":
        rows = bench_passes(sizes=args.sizes, frames=args.frames, repeat=args.repeat,
                            devices=args.devices.split(",") if args.devices else None)
    else:
        rows = bench_methods(iterations=args.iterations, device=args.device)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0
