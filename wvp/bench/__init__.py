"""Benchmarks behind ``wvp bench …``: kernel throughput, method quality, and the OpenCL / USD suites.

Benchmarks measure and print; they never assert. Every table says the device it ran on.

    wvp bench kernels [--sizes 32x100,128x402,128x600] [--frames N] [--devices cpu,cuda] [--json OUT]
    wvp bench passes [--sizes 128x600] [--devices …]   # µs per frame of each vertex-major pass
    wvp bench methods [--json OUT]       # volume error, iterations and shape error per method / option
    wvp bench opencl …                   # see wvp.bench.opencl
    wvp bench usd …                      # see wvp.bench.usd
    wvp bench cluster …                  # see wvp.bench.cluster
    wvp bench local …                    # see wvp.bench.local
    wvp bench batch …                    # see wvp.bench.batch (wvp[dask])
    wvp bench thesis [--quick] --out DIR # the thesis's Ch. 5 with figures: see wvp.bench.thesis
    wvp bench registers [--arch 90]      # registers / local memory of every CUDA kernel, no GPU needed
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from .kernels import _parse_sizes, bench_kernels, bench_passes
from .methods import bench_methods
from .timing import best_of

__all__ = ["bench_kernels", "bench_methods", "bench_passes", "best_of", "main"]


def main(argv=None) -> int:
    """``wvp bench SUITE [options]``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="wvp bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="suite", required=True)
    k = sub.add_parser("kernels", help="frames/s of the Warp correction kernels vs the atomic baseline")
    k.add_argument("--sizes", type=_parse_sizes, default="32x100,128x402,128x600",
                   help="capped cylinders SEGMENTSxRINGS,…")
    k.add_argument("--frames", type=int, default=None, help="frames per batch (default 512 on CUDA, 8 on CPU)")
    k.add_argument("--devices", default=None, help="comma-separated Warp devices (default: cpu and cuda:0)")
    k.add_argument("--iterations", type=int, default=3, help="passes of the fixed-work figure (default 3)")
    k.add_argument("--to-accuracy", type=float, default=1e-6, metavar="TOL",
                   help="also time until every frame is within TOL (at most 8 iterations); 0: skip (default 1e-6)")
    k.add_argument("--repeat", type=int, default=5)
    k.add_argument("--no-baseline", action="store_true", help="skip the per-triangle-atomic baseline")
    k.add_argument("--no-cuda-graph", action="store_true", help="launch kernels one by one instead of a graph")
    k.add_argument("--schedule", choices=["auto", "vertex", "split", "serial"], default="auto",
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
    sub.add_parser("opencl", help="OpenCL thesis design vs improved OpenCL vs Warp (see wvp.bench.opencl)",
                   add_help=False)
    sub.add_parser("cluster", help="deformation clusters: features, clustering and ΔV times (see wvp.bench.cluster)",
                   add_help=False)
    sub.add_parser("local", help="the local method vs global and deformation: errors, far motion, seams, frames/s "
                   "(see wvp.bench.local)", add_help=False)
    sub.add_parser("usd", help="end-to-end `wvp correct` on a generated 1,000-frame cache (see wvp.bench.usd)",
                   add_help=False)
    sub.add_parser("batch", help="`wvp batch` on Dask, 1 vs 2 workers, vs a plain loop (see wvp.bench.batch)",
                   add_help=False)
    sub.add_parser("thesis", help="the thesis's Ch. 5 figures with wvp's numbers: report.md, report.json, PNGs "
                   "(see wvp.bench.thesis)", add_help=False)
    sub.add_parser("registers", help="registers and local memory a thread of every CUDA kernel, compiled with "
                   "NVRTC, no GPU needed (see wvp.bench.registers)", add_help=False)
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "batch":
        from .batch import run

        return int(run(argv[1:]) or 0)
    if argv and argv[0] in ("opencl", "usd", "cluster", "local", "thesis", "registers"):
        if argv[0] == "opencl":
            from .opencl import run
        elif argv[0] == "cluster":
            from .cluster import main as run
        elif argv[0] == "local":
            from .local import main as run
        elif argv[0] == "thesis":
            from .thesis import main as run
        elif argv[0] == "registers":
            from .registers import main as run
        else:
            from .usd import run
        return int(run(argv[1:]) or 0)
    args = parser.parse_args(argv)
    if args.suite == "kernels":
        rows = bench_kernels(sizes=args.sizes, frames=args.frames,
                             devices=args.devices.split(",") if args.devices else None,
                             iterations=args.iterations, accuracy=args.to_accuracy, repeat=args.repeat,
                             baseline=not args.no_baseline,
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
