"""``wvp bench opencl``: frames/s of the thesis OpenCL design, the improved OpenCL path and Warp (Fig. 5.8).

Models: the thesis's capped cylinders LD 32x100, MD 64x201, HD 128x402, UHD 128x600 (3202 / 12866 / 51458
/ 76802 vertices), bent by two-bone linear blend skinning (``wvp.scenes.lbs_bend``). Paths:

- ``thesis``: :func:`wvp.opencl.thesis_correct_points` -- one frame at a time, host loop, the appendix-B
  one-work-group volume kernel read back every iteration, the correction vector computed on the host;
- ``improved``: :func:`wvp.opencl.correct_points` -- all frames of a chunk in one launch, data on the device,
  the stop test in a kernel (one int read back per iteration);
- ``warp``: :func:`wvp.correct_points` on Warp's ``cpu`` and, when present, ``cuda:0``.

Every path runs on every OpenCL device found (pocl's CPU device; NVIDIA's OpenCL on a GPU host). By default
the three run the same work: paper mode with tolerance 0, i.e. exactly ``--iterations`` steps per frame.
Frames/s = frames / wall time of one call (upload, setup, iterations and download included), after one
warm-up call (program build, Warp module load). A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from .timing import best_of

__all__ = ["MODELS", "main", "run"]

#: Fig. 5.8 models, ``name: (segments, rings)``.
MODELS = {"LD": (32, 100), "MD": (64, 201), "HD": (128, 402), "UHD": (128, 600)}


def _parse_sizes(text: str) -> list[tuple[str, int, int]]:
    out = []
    for item in (s.strip() for s in text.split(",") if s.strip()):
        if item.upper() in MODELS:
            seg, rings = MODELS[item.upper()]
            out.append((item.upper(), seg, rings))
            continue
        try:
            seg, rings = (int(v) for v in item.lower().split("x"))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"size {item!r}: expected LD|MD|HD|UHD or SEGMENTSxRINGS"
            ) from None
        name = next((k for k, v in MODELS.items() if v == (seg, rings)), f"{seg}x{rings}")
        out.append((name, seg, rings))
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wvp bench opencl", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--sizes",
        type=_parse_sizes,
        default=_parse_sizes("LD,MD,HD,UHD"),
        help="comma list of LD|MD|HD|UHD or SEGMENTSxRINGS (default LD,MD,HD,UHD)",
    )
    p.add_argument("--frames", type=int, default=16, help="animation frames per model (default 16)")
    p.add_argument("--iterations", type=int, default=3, help="correction steps per frame (default 3)")
    p.add_argument("--method", choices=["global", "deformation"], default="global")
    p.add_argument(
        "--mode",
        choices=["paper", "wvp"],
        default="paper",
        help="mode of the improved and Warp paths (the thesis design is always paper)",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.0,
        help="stop tolerance (default 0: every frame runs --iterations steps)",
    )
    p.add_argument("--paths", default="thesis,improved,warp", help="comma list of thesis,improved,warp")
    p.add_argument("--opencl-devices", default="all",
                   help="'all', 'none', or a comma list of opencl:P:D and device types (cpu, gpu)")
    p.add_argument(
        "--warp-devices", default="auto", help="'auto' (cpu, cuda:0 when present), 'none' or a list"
    )
    p.add_argument("--repeat", type=int, default=1, help="timed calls per entry; the fastest counts")
    p.add_argument("--json", dest="json_out", metavar="OUT", help="also write the records as JSON")
    return p


def _scene(segments: int, rings: int, frames: int):
    from .. import scenes
    from ..mesh import Topology

    points, counts, indices = scenes.capped_cylinder(segments, rings)
    topo = Topology.from_faces(counts, indices, weld_points=points)
    return topo, scenes.lbs_bend(points, frames=frames)


def _warp_devices(spec: str) -> list[str]:
    if spec == "none":
        return []
    if spec != "auto":
        return [d.strip() for d in spec.split(",") if d.strip()]
    try:
        import warp as wp

        wp.init()
        return ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
    except Exception as exc:  # noqa: BLE001 - a benchmark reports what it cannot run
        print(f"wvp bench opencl: Warp unavailable ({exc})", file=sys.stderr)
        return []


def run(argv=None) -> int:
    """Run the benchmark; ``argv`` as after ``wvp bench`` (a leading ``opencl`` is accepted). Returns 0."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "opencl":
        argv = argv[1:]
    args = build_parser().parse_args(argv)
    from .. import opencl as cl

    paths = [p.strip() for p in args.paths.split(",") if p.strip()]
    try:
        ocl = cl.devices()
    except RuntimeError as exc:
        print(f"wvp bench opencl: {exc}", file=sys.stderr)
        ocl = []
    ocl = cl.select_devices(ocl, args.opencl_devices)
    warp_devs = _warp_devices(args.warp_devices) if "warp" in paths else []
    correct_warp = None
    if warp_devs:
        from ..dispatch import correct_points as correct_warp

    jobs = []  # (path, device label, device kind, callable(topo, frames))
    common = {"method": args.method, "iterations": args.iterations, "tolerance": args.tolerance}
    # tolerance 0 means "run every step"; the float32 thesis volume can hit the target exactly, so say so
    thesis_opts = {**common, "tolerance": args.tolerance if args.tolerance > 0 else -1.0}
    for d in ocl:
        label = f"{d['device']} {d['type']} ({d['name']})"
        if "thesis" in paths:
            jobs.append(
                (
                    "thesis",
                    label,
                    d["device"],
                    lambda t, f, dev=d["device"]: cl.thesis_correct_points(f, t, device=dev, **thesis_opts),
                )
            )
        if "improved" in paths:
            jobs.append(
                (
                    "improved",
                    label,
                    d["device"],
                    lambda t, f, dev=d["device"]: cl.correct_points(
                        f, t, device=dev, mode=args.mode, **common
                    ),
                )
            )
    for dev in warp_devs:
        jobs.append(
            (
                "warp",
                f"warp {dev}",
                dev,
                lambda t, f, dev=dev: correct_warp(f, t, device=dev, mode=args.mode, **common),
            )
        )
    if not jobs:
        print("wvp bench opencl: nothing to run (no OpenCL device and no Warp device)", file=sys.stderr)
        return 1

    records = []
    print(
        f"# wvp bench opencl: method={args.method} mode={args.mode} (thesis design: paper) "
        f"iterations={args.iterations} tolerance={args.tolerance:g} frames={args.frames}"
    )
    header = f"{'model':<5} {'vertices':>8} {'path':<9} {'device':<48} {'frames/s':>9} {'ms/frame':>9} {'iters':>5} {'max err':>9}"
    print(header)
    print("-" * len(header))
    for name, seg, rings in args.sizes:
        topo, frames = _scene(seg, rings, args.frames)
        for path, label, dev, call in jobs:
            rec = {
                "model": name,
                "segments": seg,
                "rings": rings,
                "vertices": int(topo.vertex_count),
                "triangles": len(topo.triangles),
                "frames": args.frames,
                "path": path,
                "device": dev,
                "device_label": label,
                "method": args.method,
                "mode": "paper" if path == "thesis" else args.mode,
                "iterations_max": args.iterations,
            }
            try:
                call(topo, frames[:2])  # warm-up: program build / module load, buffers
                seconds, res = best_of(lambda c=call, t=topo, f=frames: c(t, f), args.repeat)
                err = _volume_error(res.points, topo, frames[0])
                rec.update(
                    seconds=seconds,
                    fps=args.frames / seconds,
                    ms_per_frame=1e3 * seconds / args.frames,
                    iterations_mean=float(np.mean(res.iterations)),
                    max_rel_error=float(err.max()),
                    timings={k: float(v) for k, v in res.timings.items()},
                )
                print(
                    f"{name:<5} {rec['vertices']:>8} {path:<9} {label[:48]:<48} {rec['fps']:>9.1f} "
                    f"{rec['ms_per_frame']:>9.2f} {rec['iterations_mean']:>5.2f} {rec['max_rel_error']:>9.1e}",
                    flush=True,
                )
            except Exception as exc:  # noqa: BLE001 - one failing device must not end the benchmark
                rec["error"] = f"{type(exc).__name__}: {exc}"
                print(
                    f"{name:<5} {rec['vertices']:>8} {path:<9} {label[:48]:<48} failed: {rec['error']}",
                    flush=True,
                )
            records.append(rec)
    _print_speedups(records)
    if args.json_out:
        with open(args.json_out, "w", encoding="utf-8") as fh:
            json.dump({"argv": argv, "records": records}, fh, indent=2)
        print(f"# wrote {args.json_out}")
    return 0


def _volume_error(points, topo, rest):
    """max |Vol/V0 - 1| of the corrected frames, float64 divergence form on the host (the same yardstick for
    every path; the thesis design's own float32 volume would flatter it)."""
    from ..geometry import signed_volume

    target = signed_volume(rest, topo)[0]
    return np.array([np.abs(signed_volume(np.concatenate([rest[None], p[None]]), topo)[1] / target - 1.0)
                     for p in points])


def _print_speedups(records):
    """improved / thesis frames/s per model and OpenCL device (the issue asks >= 10x on the GPU)."""
    fps = {(r["model"], r["path"], r["device"]): r.get("fps") for r in records}
    lines = []
    for (model, path, dev), value in fps.items():
        if path != "improved" or not value:
            continue
        base = fps.get((model, "thesis", dev))
        if base:
            lines.append(f"#   {model:<5} {dev:<12} improved/thesis = {value / base:6.1f}x")
    if lines:
        print("# speed-up of the improved OpenCL path over the thesis design:")
        print("\n".join(lines))


def main(argv=None) -> int:
    return run(argv)


if __name__ == "__main__":
    sys.exit(main())
