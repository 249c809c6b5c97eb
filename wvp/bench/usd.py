"""The USD cache benchmark: end-to-end ``wvp correct`` on a generated long point cache, time and peak memory.

``wvp bench usd`` (through :mod:`wvp.bench`) or ``python -m wvp.bench.usd`` generates (once, then reuses)
a usdc point cache of the thesis's UHD cylinder — 128 segments × 600 rings, 76,802 points — bent by
linear blend skinning over ``--frames`` frames (default 1,000), then runs, each in a fresh process so
peak RSS is its own:

1. ``io``: read every frame and write it back as the sparse override layer, no correction (the I/O floor);
2. ``correct``: ``wvp correct CACHE -o OUT --device D`` (read, correct, write; streamed in chunks).

It prints wall time and peak RSS of both and the ratio ``correct / io`` (the issue-4 target on a GPU:
≤ 1.2, correction hidden behind I/O; on a 2-core CPU: ≤ 15 s and ≤ 1.5 GB peak RSS). Warp kernels are
compiled by a warm-up run first, so the timings do not include compilation.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["generate_cache", "main", "run"]


def generate_cache(
    path, *, frames: int = 1000, segments: int = 128, rings: int = 600, angle: float = np.pi / 2
):
    """Write the benchmark cache: a capped cylinder bent 0 -> ``angle`` by LBS over ``frames`` frames.

    Time codes 1..frames at 24 per second, rest pose as the default ``points`` value. Returns the path.
    """
    from .. import scenes
    from ..usd import write_point_cache

    points, counts, indices = scenes.capped_cylinder(segments, rings)
    out = scenes.lbs_bend(points, frames=frames, angle=angle)
    return write_point_cache(
        path, out, counts, indices, rest_points=points, fps=24.0, prim_path="/Bench/Cylinder"
    )


def _io_only(cache: str, out: str, chunk_frames: int) -> None:
    """Read every frame and write it unchanged through the same reader/writer as wvp correct."""
    os.environ.setdefault("USDC_USE_PREAD", "1")  # as wvp.cli.main does
    from ..pipeline import auto_chunk_frames
    from ..usd import OverrideWriter, StageReader

    reader = StageReader(cache)
    writer = OverrideWriter(reader, out)
    for src in reader.meshes:
        writer.begin_mesh(src)
        times = src.time_codes
        chunk_frames = chunk_frames or auto_chunk_frames(src.point_count)
        for i in range(0, len(times), chunk_frames):
            chunk = times[i : i + chunk_frames]
            writer.write_frames(src, chunk, reader.read(src, chunk))
    writer.commit()


def _measure(cmd: list[str]) -> dict:
    """Run ``cmd`` in a child process; wall time [s] and its own peak RSS [bytes] (Linux: ru_maxrss KiB)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output = proc.stdout.read() if proc.stdout else ""
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    rss = usage.ru_maxrss * (1 if sys.platform == "darwin" else 1024)
    return {
        "command": " ".join(cmd),
        "wall_s": wall,
        "peak_rss_bytes": int(rss),
        "rc": proc.returncode,
        "output_tail": output[-2000:],
    }


def correct_command(cache, out, *, device: str, extra=()) -> list[str]:
    """The ``wvp correct CACHE -o OUT --device D [extra...]`` command line, run by this interpreter."""
    return [sys.executable, "-m", "wvp.cli", "correct", str(cache), "-o", str(out), "--device", device, *extra]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wvp bench usd", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1000, help="frames in the generated cache (default 1000)")
    p.add_argument("--segments", type=int, default=128)
    p.add_argument("--rings", type=int, default=600)
    p.add_argument("--device", default="auto", help="auto|cpu|cuda|cuda:N (passed to wvp correct)")
    p.add_argument("--cache-dir", default=None, help="where the cache lives (default: $TMPDIR/wvp-bench)")
    p.add_argument("--chunk-frames", type=int, default=None, help="default: wvp correct's automatic choice")
    p.add_argument("--skip-io", action="store_true", help="do not run the I/O-only baseline")
    p.add_argument("--json", default=None, metavar="OUT.json", help="write the figures as JSON")
    p.add_argument("--keep", action="store_true", help="keep the corrected outputs")
    return p


def run(argv=None) -> int:
    """Run the benchmark (see the module docstring); returns 0 when every run succeeded."""
    args = build_parser().parse_args(argv)
    cache_dir = Path(args.cache_dir or Path(tempfile.gettempdir()) / "wvp-bench")
    cache_dir.mkdir(parents=True, exist_ok=True)
    cache = cache_dir / f"cylinder_{args.segments}x{args.rings}_{args.frames}f.usdc"
    figures: dict = {
        "frames": args.frames,
        "segments": args.segments,
        "rings": args.rings,
        "points": args.segments * args.rings + 2,
        "device": args.device,
        "cache": str(cache),
        "cpu_count": os.cpu_count(),
    }
    if not cache.exists():
        # in a child process: the generator holds the whole shot in memory, and a child forked from a
        # process that large would report its size as the measured runs' peak RSS
        t0 = time.perf_counter()
        script = ("import sys; from wvp.bench.usd import generate_cache; a = sys.argv; "
                  "generate_cache(a[1], frames=int(a[2]), segments=int(a[3]), rings=int(a[4]))")
        subprocess.run([sys.executable, "-c", script, str(cache), str(args.frames), str(args.segments),
                        str(args.rings)], check=True)
        figures["generate_s"] = time.perf_counter() - t0
        print(f"generated {cache} in {figures['generate_s']:.1f} s", flush=True)
    figures["cache_bytes"] = cache.stat().st_size
    work = Path(tempfile.mkdtemp(prefix="wvp-bench-out-", dir=cache_dir))
    try:
        warm = _measure(correct_command(cache, work / "warm.usda", device=args.device, extra=["-f", "1:2"]))
        if warm["rc"] != 0:
            print(warm["output_tail"], file=sys.stderr)
            return 1
        if not args.skip_io:
            script = "import sys; from wvp.bench.usd import _io_only; _io_only(sys.argv[1], sys.argv[2], int(sys.argv[3]))"
            io_run = _measure(
                [sys.executable, "-c", script, str(cache), str(work / "io.usda"), str(args.chunk_frames or 0)]
            )
            figures["io"] = io_run
        extra = ["--report", str(work / "report.json"), "--log-progress"]
        if args.chunk_frames:
            extra += ["--chunk-frames", str(args.chunk_frames)]
        cmd = correct_command(cache, work / "out.usda", device=args.device, extra=extra)
        figures["correct"] = _measure(cmd)
        if figures["correct"]["rc"] == 0:
            report = json.loads((work / "report.json").read_text())
            figures["stage_timings_s"] = report["timings_s"]
            mesh = report["meshes"][0]
            figures["max_relative_error_before"] = mesh["max_relative_error_before"]
            figures["max_relative_error_after"] = mesh["max_relative_error_after"]
            iterations = [f["iterations"] for f in mesh["frames"]]
            figures["mean_iterations"] = float(np.mean(iterations))
            figures["max_iterations"] = int(np.max(iterations))
            figures["mesh_timings_s"] = mesh["timings_s"]
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    ok = figures["correct"]["rc"] == 0 and (args.skip_io or figures["io"]["rc"] == 0)
    _print(figures)
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    if not ok:
        for key in ("io", "correct"):
            if key in figures and figures[key]["rc"] != 0:
                print(figures[key]["output_tail"], file=sys.stderr)
    return 0 if ok else 1


def _print(fig: dict) -> None:
    gib = 1024.0**3
    print(
        f"wvp bench usd: {fig['frames']} frames x {fig['points']} points ({fig['segments']}x{fig['rings']} "
        f"cylinder), cache {fig['cache_bytes'] / gib:.2f} GiB, device {fig['device']}, {fig['cpu_count']} CPUs"
    )
    for key, label in (("io", "read + write only"), ("correct", "wvp correct (end to end)")):
        if key in fig:
            r = fig[key]
            print(
                f"  {label:26s} {r['wall_s']:7.2f} s   peak RSS {r['peak_rss_bytes'] / gib:5.2f} GiB   rc {r['rc']}"
            )
    if "io" in fig and "correct" in fig and fig["io"]["wall_s"] > 0:
        print(f"  correct / io ratio         {fig['correct']['wall_s'] / fig['io']['wall_s']:7.2f}")
    if "stage_timings_s" in fig:
        t = fig["stage_timings_s"]
        print("  stages (s): " + ", ".join(f"{k} {v:.2f}" for k, v in t.items()))
        print(
            f"  volume error: before {fig['max_relative_error_before']:.3g}, after {fig['max_relative_error_after']:.3g}; "
            f"iterations per frame {fig['mean_iterations']:.2f} (max {fig['max_iterations']})"
        )
    print(f"  command: {fig['correct']['command']}")


def main(argv=None) -> int:
    return run(argv)


if __name__ == "__main__":
    sys.exit(main())
