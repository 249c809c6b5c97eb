"""The farm benchmark: ``wvp batch`` on Dask distributed, 1 vs 2 workers, against a plain loop.

``wvp bench batch`` (through :mod:`wvp.bench`) or ``python -m wvp.bench.batch`` generates ``--shots`` point caches (default 8: capped
cylinders of ``--segments`` × ``--rings``, bent and twisted by LBS over ``--frames`` frames), then times,
each from a cold output folder:

1. ``loop``: the same chunk jobs and merges as ``wvp batch``, one after the other in this process
   (:func:`wvp.farm.run_chunk`, :func:`wvp.farm.merge`; ``--method local``: each shot's clusters task,
   :func:`wvp.farm.run_clusters`, before its chunks): the work without Dask;
2. ``dask 1``: :func:`wvp.farm.batch` on a ``LocalCluster`` of 1 worker process;
3. ``dask 2``: the same on 2 workers.

Each cluster is started and its workers warmed (wvp, pxr and Warp imported, ``wp.init()``) before the
clock starts; the start is printed apart. It prints the wall times, the speed-up ``dask 1 / dask 2`` (also
with the starts) and the Dask path's overhead per task, ``(dask 1 - loop) / tasks``: scheduling, sending
the task, opening the stage in the worker, the merge reading the chunk layers back. Warp kernels are
compiled by the loop first, so no timing includes compilation.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["build_parser", "generate_shots", "run"]


def generate_shots(folder, *, shots: int, frames: int, segments: int, rings: int) -> list[Path]:
    """``shots`` caches in ``folder``: even ones an LBS bend, odd ones an LBS twist (time codes 1..frames)."""
    from .. import scenes, usd

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    pts, counts, idx = scenes.capped_cylinder(segments, rings)
    paths = []
    for k in range(shots):
        path = folder / f"shot{k:02d}_{segments}x{rings}_{frames}f.usdc"
        if not path.exists():
            motion = scenes.lbs_bend if k % 2 == 0 else scenes.lbs_twist
            usd.write_point_cache(path, np.asarray(motion(pts, frames=frames), np.float32), counts, idx)
        paths.append(path)
    return paths


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wvp bench batch", description=__doc__.splitlines()[0])
    p.add_argument("--shots", type=int, default=8, help="generated shots (default 8)")
    p.add_argument("--frames", type=int, default=200, help="frames per shot (default 200)")
    p.add_argument("--segments", type=int, default=32, help="cylinder segments (default 32)")
    p.add_argument("--rings", type=int, default=100, help="cylinder rings (default 100)")
    p.add_argument("--chunk-frames", type=int, default=100, help="frames per chunk task (default 100)")
    p.add_argument("--method", choices=("global", "deformation", "local"), default="deformation",
                   help="correction method (default deformation; local: one clusters task per shot first)")
    p.add_argument("--device", default="cpu", help="device of the chunk tasks (default cpu)")
    p.add_argument("--workers", default="1,2", help="LocalCluster sizes to time (default 1,2)")
    p.add_argument("--cache-dir", default=None, help="where the shots live (default: $TMPDIR/wvp-bench-batch)")
    p.add_argument("--json", metavar="OUT.json", default=None, help="also write the figures as JSON")
    return p


def _warm_worker() -> None:
    import warp as wp

    from .. import pipeline, usd  # noqa: F401

    wp.config.quiet = True
    wp.init()


def run(argv=None) -> int:
    """Run the benchmark (see the module docstring); returns 0 when every shot was merged."""
    from .. import farm

    args = build_parser().parse_args(argv)
    distributed = farm._distributed()
    cache = Path(args.cache_dir or Path(tempfile.gettempdir()) / "wvp-bench-batch")
    shots = generate_shots(cache / "shots", shots=args.shots, frames=args.frames, segments=args.segments,
                           rings=args.rings)
    options = {"method": args.method}
    figures: dict = {"shots": args.shots, "frames": args.frames, "points": args.segments * args.rings + 2,
                     "chunk_frames": args.chunk_frames, "method": args.method, "device": args.device,
                     "cpu_count": os.cpu_count()}

    def fresh(name):
        out = cache / name
        shutil.rmtree(out, ignore_errors=True)
        return out

    # the plain loop: the same chunks and merges, no Dask (also compiles / loads the kernels)
    out = fresh("loop")
    t0 = time.perf_counter()
    tasks = [t for shot in shots for t in farm.plan_shot(shot, out, chunk_frames=args.chunk_frames)]
    run_options = dict(options, device=args.device, workers=1)
    clusters = {}
    for task in tasks:
        Path(task.layer).parent.mkdir(parents=True, exist_ok=True)
        if args.method == "local" and task.shot not in clusters:  # as wvp batch: the shot's clusters first
            ctask = farm.plan_clusters(task.shot, out)
            farm.run_clusters(ctask, run_options)
            clusters[task.shot] = ctask.path
        farm.run_chunk(task, run_options, clusters.get(task.shot))
    for shot in shots:
        layers = [t.layer for t in tasks if t.shot == str(shot)]
        farm.merge(layers, out / f"{farm.shot_name(shot)}.usda")
    figures["tasks"] = len(tasks) + len(clusters)  # chunk tasks, and with --method local a clusters task a shot
    figures["clusters_tasks"] = len(clusters)
    figures["loop_s"] = time.perf_counter() - t0
    ok = True
    for workers in (int(w) for w in args.workers.split(",")):
        out = fresh(f"dask{workers}")
        t0 = time.perf_counter()
        with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                      dashboard_address=":0", silence_logs=logging.CRITICAL) as cluster:
            with distributed.Client(cluster) as client:
                client.run(_warm_worker)
            figures[f"dask{workers}_start_s"] = time.perf_counter() - t0
            t1 = time.perf_counter()
            summary = farm.batch(shots, out, scheduler=cluster.scheduler_address, chunk_frames=args.chunk_frames,
                                 device=args.device, **options)
            figures[f"dask{workers}_s"] = time.perf_counter() - t1
        ok = ok and farm.batch_exit_status(summary) in (0, 3)
    print(f"wvp bench batch: {args.shots} shots x {args.frames} frames x {figures['points']} points "
          f"({args.method}), {len(tasks)} chunk tasks of {args.chunk_frames} frames"
          + (f" + {len(clusters)} clusters tasks" if clusters else "") + f", device {args.device}, "
          f"{os.cpu_count()} CPUs")
    print(f"  plain loop (this process)     {figures['loop_s']:7.2f} s")
    for workers in (int(w) for w in args.workers.split(",")):
        print(f"  dask, {workers} warm worker(s)         {figures[f'dask{workers}_s']:7.2f} s   (+ cluster start "
              f"{figures[f'dask{workers}_start_s']:.2f} s)")
    if "dask1_s" in figures and "dask2_s" in figures:
        figures["speedup_1_to_2"] = figures["dask1_s"] / figures["dask2_s"]
        figures["speedup_1_to_2_with_start"] = (figures["dask1_s"] + figures["dask1_start_s"]) / (
            figures["dask2_s"] + figures["dask2_start_s"])
        print(f"  speed-up 1 -> 2 workers       {figures['speedup_1_to_2']:7.2f} x   "
              f"({figures['speedup_1_to_2_with_start']:.2f} x with the cluster start)")
    if "dask1_s" in figures:
        figures["overhead_per_task_s"] = (figures["dask1_s"] - figures["loop_s"]) / figures["tasks"]
        print(f"  Dask overhead per task        {1e3 * figures['overhead_per_task_s']:7.1f} ms   "
              "((dask, 1 warm worker - plain loop) / tasks)")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(run())
