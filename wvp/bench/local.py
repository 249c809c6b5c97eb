"""``wvp bench local``: the local method (thesis Ch. 4) against the global and deformation methods.

Two tables (or, with ``--sizes``, one row per capped cylinder for a throughput run):

1. per thesis model (14 clusters on Multi 32×48 and Cylinder 1 32×64, 35 on the 128×120 sphere and
   Cylinder 2 128×402; the cylinders bent by the classic two-bone LBS elbow, the sphere squashed), for
   global, deformation and local with S ∈ {0, 2}, every influence mode, and the per-cluster (thesis) and
   joint solves:

   - ``shell``: the worst relative shell volume error after correction; ``cluster``: the worst cluster
     error against its assigned volume (``CorrectionResult.cluster_error``);
   - ``far``: the largest displacement of the vertices more than 2.5 radii from the joint, in radii (the
     sphere has no joint: –);
   - ``seam``: the largest jump of displacement along a mesh edge whose ends belong to different clusters,
     in radii (the same clusters for every method, so the global methods show what a seam is measured
     against);
   - ``frames/s``: frames over the best of ``--repeat`` :meth:`VolumeCorrector.correct` calls (one chunk of
     ``--frames`` frames, one corrector, the clusters computed before; ``iterations`` at most, early exit);

2. frames/s against the number of clusters (15, 20, 25, 40, 70, 120; the thesis's figure) on one model.

``--sizes 128x600 --clusters 35 --frames 512 --device cuda:0`` runs only that case (the elbow, the default
local settings) and prints frames/s end to end (``correct``: host staging and transfers included) and of the
kernels alone (``correct_slots`` replayed as a CUDA graph, what ``wvp bench kernels`` reports for the global
method), and the worst shell error: the GPU target of the issue. Benchmarks
measure and print; they never assert.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

__all__ = ["bench_local", "main"]

MODELS = (("multi", 14), ("cylinder1", 14), ("sphere", 35), ("cylinder2", 35))
SWEEP = (15, 20, 25, 40, 70, 120)

#: (label, CorrectionSettings options) of the first table; the local rows take --iterations too.
CONFIGS = (
    ("global", {"method": "global"}),
    ("deformation", {"method": "deformation"}),
    ("local S=0 none, per-cluster", {"method": "local", "solver": "cluster"}),
    ("local S=0 none, joint", {"method": "local"}),
    ("local S=0 cluster, joint", {"method": "local", "influence": "cluster"}),
    ("local S=0 paper, joint", {"method": "local", "influence": "paper"}),
    ("local S=0 falloff, joint", {"method": "local", "influence": "falloff"}),
    ("local S=2 none, joint", {"method": "local", "smooth": 2}),
    ("local S=2 cluster, joint", {"method": "local", "smooth": 2, "influence": "cluster"}),
    ("local S=2 paper, joint", {"method": "local", "smooth": 2, "influence": "paper"}),
    ("local S=2 falloff, joint", {"method": "local", "smooth": 2, "influence": "falloff"}),
)


def _shot(model: str | None, size: tuple | None, frames: int):
    """``(rest float64 [V, 3], topo, frames float32 [F, V, 3], far bool [V] or None, radius)``."""
    from .. import scenes
    from ..mesh import Topology

    if size is not None:
        pts, counts, idx = scenes.capped_cylinder(*size)
        shape = "cylinder"
    else:
        pts, counts, idx = scenes.model_mesh(model)
        shape = scenes.THESIS_MODELS[model][0]
    topo = Topology.from_faces(counts, idx, weld_points=pts)
    if shape == "sphere":
        return pts, topo, scenes.sphere_squash(pts, frames=frames), None, 1.0
    cache = scenes.lbs_bend(pts, frames=frames, pivot="axis")
    _, joint, width = scenes.bend_rig(pts)
    return pts, topo, cache, np.abs(pts[:, 2] - (joint + 0.5 * width)) > 2.5, 1.0


def _run(pts, topo, cache, *, settings, clusters, device, repeat, corrector=None):
    """The corrected chunk and frames/s of :meth:`VolumeCorrector.correct` (end to end: staging, upload,
    the passes, download, the cluster results; best of ``repeat`` after a warm-up call). ``corrector``: a list
    that receives the corrector."""
    from ..core.corrector import VolumeCorrector

    vc = VolumeCorrector(topo, pts, settings=settings, device=device, max_frames=len(cache),
                         clusters=clusters if settings.method == "local" else None)
    res = vc.correct(cache)
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        res = vc.correct(cache)
        best = min(best, time.perf_counter() - t)
    if corrector is not None:
        corrector.append(vc)
    return res, len(cache) / best


def _kernel_fps(vc, cache, *, device, repeat) -> float:
    """frames/s of the device work alone: :meth:`VolumeCorrector.correct_slots` on the uploaded chunk,
    replayed as a CUDA graph where the corrector uses one (median of ``max(repeat, 3)``; as ``wvp bench
    kernels`` times the global method)."""
    from .kernels import _graph_or_plain, _time

    F = len(cache)
    x = vc.upload(cache)
    run = _graph_or_plain(lambda: vc.correct_slots(x, frames=F), device, vc.cuda_graph)
    return F / _time(run, repeat=max(repeat, 3), device=device)


def _seam(displacement, topo, clusters) -> float:
    """The largest ``|d_u − d_v|`` over the frames and the edges whose ends' clusters differ."""
    owner = clusters.vertex_cluster
    edges = np.asarray(topo.edges)
    border = edges[owner[edges[:, 0]] != owner[edges[:, 1]]]
    if not len(border):
        return 0.0
    d = displacement[:, topo.weld_representative]
    return float(np.linalg.norm(d[:, border[:, 0]] - d[:, border[:, 1]], axis=-1).max())


def _row(label, res, cache, topo, clusters, far, radius, fps) -> dict:
    moved = np.asarray(res.points, dtype=np.float64) - cache
    ce = res.cluster_error
    return {
        "config": label, "shell_error": float(res.relative_error.max()),
        "cluster_error": None if ce is None else float(ce.max()),
        "far_motion": None if far is None else float(np.linalg.norm(moved[:, far], axis=-1).max() / radius),
        "seam": _seam(moved, topo, clusters) / radius, "frames_per_s": fps,
        "iterations": float(np.mean(res.iterations[1:])) if len(res.iterations) > 1 else 0.0,
    }


def bench_local(*, frames: int = 8, iterations: int | None = None, device: str = "cpu", repeat: int = 1,
                models=MODELS, sweep=SWEEP, sweep_model: str = "cylinder2", sizes=None, clusters: int | None = None,
                solver: str = "joint", out=sys.stdout) -> dict:
    """Run the benchmark (module docstring); returns ``{"models": rows, "sweep": rows}`` or, with ``sizes``,
    ``{"sizes": rows}``."""
    from ..cluster import shot_clusters
    from ..core.settings import CorrectionSettings

    if sizes:
        rows = []
        k = clusters or 35
        settings = CorrectionSettings(method="local", clusters=k, iterations=iterations, solver=solver)
        for size in sizes:
            pts, topo, cache, far, radius = _shot(None, size, frames)
            c = shot_clusters(topo, pts, cache, settings=settings, device=device)
            made = []
            res, fps = _run(pts, topo, cache, settings=settings, clusters=c, device=device, repeat=repeat,
                            corrector=made)
            device_fps = _kernel_fps(made[0], cache, device=device, repeat=repeat)
            rows.append({"size": f"{size[0]}x{size[1]}", "triangles": topo.triangle_count, "clusters": c.count,
                         "clusters_asked": k,
                         "frames": frames, **_row("local", res, cache, topo, c, far, radius, fps),
                         "kernel_frames_per_s": device_fps})
            print(f"{size[0]}x{size[1]} elbow, {c.count} clusters ({k} asked), {solver} solve, {frames} frames on "
                  f"{device}: "
                  f"{fps:,.0f} frames/s end to end, {device_fps:,.0f} frames/s kernels (correct_slots"
                  f"{', CUDA graph' if device.startswith('cuda') else ''}), worst shell error "
                  f"{rows[-1]['shell_error']:.2e}, worst cluster error {rows[-1]['cluster_error']:.2e}, "
                  f"mean iterations {rows[-1]['iterations']:.1f}, most {int(res.iterations.max())}", file=out)
        return {"sizes": rows}
    result = {"models": [], "sweep": []}
    for model, k in models:
        pts, topo, cache, far, radius = _shot(model, None, frames)
        base = CorrectionSettings(method="local", clusters=clusters or k, iterations=iterations)
        c = shot_clusters(topo, pts, cache, settings=base, device=device)
        print(f"\n{model} ({topo.triangle_count:,} triangles), {c.count} clusters, {frames} frames, "
              f"{base.iterations} iterations at most (global and deformation: "
              f"{CorrectionSettings(iterations=iterations).iterations}), {device}", file=out)
        print("| method | shell error | cluster error | far motion (radii) | seam (radii) | iterations | frames/s |",
              file=out)
        print("|---|---:|---:|---:|---:|---:|---:|", file=out)
        for label, options in CONFIGS:
            settings = CorrectionSettings.build(base, **options) if options["method"] == "local" else \
                CorrectionSettings(iterations=iterations, **options)
            res, fps = _run(pts, topo, cache, settings=settings, clusters=c, device=device, repeat=repeat)
            row = {"model": model, "clusters": c.count, **_row(label, res, cache, topo, c, far, radius, fps)}
            result["models"].append(row)
            print(f"| {label} | {row['shell_error']:.1e} | "
                  f"{'–' if row['cluster_error'] is None else format(row['cluster_error'], '.1e')} | "
                  f"{'–' if row['far_motion'] is None else format(row['far_motion'], '.1e')} | {row['seam']:.1e} | "
                  f"{row['iterations']:.1f} | {fps:,.0f} |", file=out)
    if sweep:
        pts, topo, cache, far, radius = _shot(sweep_model, None, frames)
        print(f"\nframes/s vs clusters: {sweep_model} ({topo.triangle_count:,} triangles), local S=0 joint, "
              f"{frames} frames, {device}", file=out)
        print("| clusters asked | kept | frames/s | shell error | cluster error | iterations |", file=out)
        print("|---:|---:|---:|---:|---:|---:|", file=out)
        for k in sweep:
            settings = CorrectionSettings(method="local", clusters=k, iterations=iterations)
            c = shot_clusters(topo, pts, cache, settings=settings, device=device)
            res, fps = _run(pts, topo, cache, settings=settings, clusters=c, device=device, repeat=repeat)
            row = {"model": sweep_model, "clusters": c.count, "clusters_asked": k,
                   **_row("local", res, cache, topo, c, far, radius, fps)}
            result["sweep"].append(row)
            print(f"| {k} | {c.count} | {fps:,.0f} | {row['shell_error']:.1e} | {row['cluster_error']:.1e} | "
                  f"{row['iterations']:.1f} |", file=out)
    return result


def main(argv=None) -> int:
    """``wvp bench local [options]``; returns the exit status."""
    from .kernels import _parse_sizes

    parser = argparse.ArgumentParser(prog="wvp bench local", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--frames", type=int, default=None, help="frames of the shot (default 512 on CUDA, 8 else)")
    parser.add_argument("--iterations", type=int, default=None,
                        help="most passes per frame (default: the package's, 24 for local, 8 for global and "
                        "deformation)")
    parser.add_argument("--device", default="cpu", help="Warp device (cpu, cuda:0)")
    parser.add_argument("--repeat", type=int, default=1, help="timed calls per row (the best is kept)")
    parser.add_argument("--models", default=",".join(m for m, _ in MODELS),
                        help="thesis models of the first table (their cluster counts: 14 or 35)")
    parser.add_argument("--sweep", default=",".join(map(str, SWEEP)), help="cluster counts of the second table "
                        "('' to skip)")
    parser.add_argument("--sweep-model", default="cylinder2", help="the second table's thesis model")
    parser.add_argument("--sizes", type=_parse_sizes, default=None,
                        help="only these elbow cylinders SEGMENTSxRINGS,… (throughput rows; e.g. 128x600)")
    parser.add_argument("--clusters", type=int, default=None, help="clusters k (default: the model's, 35 for --sizes)")
    parser.add_argument("--solver", choices=["joint", "cluster"], default="joint",
                        help="the --sizes rows' solve (the tables run both)")
    parser.add_argument("--json", default=None, help="also write the rows as JSON")
    args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
    frames = args.frames or (512 if args.device.startswith("cuda") else 8)
    known = dict(MODELS)
    models = [(m, known[m]) for m in args.models.split(",") if m]
    sweep = [int(k) for k in args.sweep.split(",") if k]
    result = bench_local(frames=frames, iterations=args.iterations, device=args.device, repeat=args.repeat,
                         models=models, sweep=sweep, sweep_model=args.sweep_model, sizes=args.sizes,
                         clusters=args.clusters, solver=args.solver)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
