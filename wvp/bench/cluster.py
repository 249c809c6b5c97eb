"""The clustering benchmark: time and shape of the thesis Ch. 4 clusters (:mod:`wvp.cluster`) on the host.

``wvp bench cluster`` (or ``python -m wvp.bench.cluster``) bends each capped cylinder of
``--sizes`` by the classic two-bone LBS elbow (or twists it) over ``--frames`` frames and times, best of
``--repeat``:

1. ``features``: Eq. 4.1 streamed over the shot, ``--chunk-frames`` frames at a time (Warp, ``--device``);
2. ``clustering``: the triangle graph plus :func:`wvp.cluster.build_clusters` (VRG, wvp mode's enclave
   merge, cluster graph, vertex owners, centres, radii) — the figure the issue's target (≤ 1 s for 102,912
   triangles and 35 clusters on the 2-core CPU) is about;
3. ``volumes``: the clusters' virtual-cap loops and ``ΔV_c`` (mode ``wvp``) of every frame.

It prints one row per size: the times, the VRG rounds kept and why they stopped, the smallest and
largest cluster (triangles) and the clusters that own no vertex. Benchmarks measure and print; they
never assert.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys

import numpy as np

from .timing import best_of

__all__ = ["bench_cluster", "main"]


def bench_cluster(*, sizes=((128, 402),), clusters: int = 35, frames: int = 16, chunk_frames: int = 8,
                  shot: str = "elbow", seeding: str = "farthest", repeat: int = 3, device: str = "cpu",
                  out=sys.stdout) -> list:
    """Run the benchmark (module docstring); returns one dict per size."""
    from .. import cluster as cl
    from .. import scenes
    from ..mesh import Topology

    rows = []
    for segments, rings in sizes:
        pts, counts, idx = scenes.capped_cylinder(segments, rings)
        topo = Topology.from_faces(counts, idx, weld_points=pts)
        if shot == "elbow":
            cache = scenes.lbs_bend(pts, frames=frames, pivot="axis")
        else:
            cache = scenes.lbs_twist(pts, frames=frames)
        cl.mean_deformation(pts, cache[:1], topo, device=device)  # load the kernels before timing
        t_feat, d = best_of(lambda: cl.mean_deformation(pts, cache, topo, chunk_frames=chunk_frames,  # noqa: B023
                                                      device=device), repeat)

        def clustering():
            graph = cl.triangle_graph(topo, pts)  # noqa: B023
            return cl.build_clusters(topo, pts, d, clusters=clusters, seeding=seeding, enclaves="merge",  # noqa: B023
                                     graph=graph)

        t_clu, c = best_of(clustering, repeat)

        def volumes():
            loops = cl.cluster_loops(topo, c.labels, c.count)  # noqa: B023
            return cl.cluster_volume_change(pts, cache, topo, c.labels, c.count, loops=loops)  # noqa: B023

        t_vol, dv = best_of(volumes, repeat)
        rows.append({
            "size": f"{segments}x{rings}", "triangles": topo.triangle_count, "clusters": c.count, "shot": shot,
            "frames": frames, "seeding": seeding, "features_s": t_feat, "clustering_s": t_clu, "volumes_s": t_vol,
            "rounds": c.rounds, "stop": c.stop, "smallest": int(c.triangle_counts.min()),
            "largest": int(c.triangle_counts.max()), "no_vertex": int((c.vertex_counts == 0).sum()),
            "max_abs_dv": float(np.abs(dv).max()),
        })
    cpu = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    print(f"wvp bench cluster — host NumPy/SciPy clustering on {cpu}; features on Warp {device}; "
          f"best of {repeat}", file=out)
    print("| size | triangles | k | shot, frames | features (s) | clustering (s) | volumes ΔV (s) | rounds (stop) "
          "| smallest / largest cluster | clusters owning no vertex |", file=out)
    print("|---|---:|---:|---|---:|---:|---:|---|---:|---:|", file=out)
    for r in rows:
        print(f"| {r['size']} | {r['triangles']:,} | {r['clusters']} | {r['shot']}, {r['frames']} | "
              f"{r['features_s']:.3f} | {r['clustering_s']:.3f} | {r['volumes_s']:.3f} | {r['rounds']} ({r['stop']}) "
              f"| {r['smallest']:,} / {r['largest']:,} | {r['no_vertex']} |", file=out)
    return rows


def main(argv=None) -> int:
    """``wvp bench cluster [options]``; returns the exit status."""
    from ..cluster import SEEDINGS
    from .kernels import _parse_sizes

    parser = argparse.ArgumentParser(prog="wvp bench cluster", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--sizes", type=_parse_sizes, default="128x402", help="capped cylinders SEGMENTSxRINGS,…")
    parser.add_argument("--clusters", type=int, default=35, help="clusters k")
    parser.add_argument("--frames", type=int, default=16, help="frames of the shot")
    parser.add_argument("--chunk-frames", type=int, default=8, help="frames per Eq. 4.1 chunk")
    parser.add_argument("--shot", choices=["elbow", "twist"], default="elbow")
    parser.add_argument("--seeding", choices=list(SEEDINGS), default="farthest")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--device", default="cpu", help="Warp device of the Eq. 4.1 measure kernels")
    parser.add_argument("--json", default=None, help="also write the rows as JSON")
    args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
    rows = bench_cluster(sizes=args.sizes, clusters=args.clusters, frames=args.frames, chunk_frames=args.chunk_frames,
                         shot=args.shot, seeding=args.seeding, repeat=args.repeat, device=args.device)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
