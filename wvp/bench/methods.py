"""``wvp bench methods``: volume error, iterations and shape error per method and option, on scenes with a
known answer. Benchmarks measure and print; they never assert."""

from __future__ import annotations

import sys

import numpy as np

__all__ = ["bench_methods"]


METHOD_CONFIGS = [
    ("global", "paper", "frobenius", "complement"),
    ("global", "wvp", "frobenius", "complement"),
    ("deformation", "paper", "frobenius", "complement"),
    ("deformation", "wvp", "frobenius", "complement"),
    ("deformation", "wvp", "frobenius", "direct"),
    ("deformation", "wvp", "strain", "complement"),
    ("deformation", "wvp", "strain", "direct"),
]


def max_normal_turn(before, after, topo) -> float:
    """The largest angle, in degrees, between a triangle's normal before and after, over the frames and the
    triangles that are not degenerate before."""
    tri, rep = topo.triangles, topo.weld_representative
    worst = 0.0
    for a, b in zip(np.asarray(before, np.float64), np.asarray(after, np.float64)):
        a, b = a[rep], b[rep]
        na = np.cross(a[tri[:, 1]] - a[tri[:, 0]], a[tri[:, 2]] - a[tri[:, 0]])
        nb = np.cross(b[tri[:, 1]] - b[tri[:, 0]], b[tri[:, 2]] - b[tri[:, 0]])
        la, lb = np.linalg.norm(na, axis=1), np.linalg.norm(nb, axis=1)
        ok = la > 1e-9 * la.max()
        cos = np.einsum("ij,ij->i", na, nb)[ok] / np.maximum(la * lb, 1e-300)[ok]
        worst = max(worst, float(np.degrees(np.arccos(np.clip(cos.min(), -1.0, 1.0)))))
    return worst


def _scenes():
    """``(name, frames, topo, rest, far mask or None, analytic frames or None)`` of every scene."""
    from .. import scenes
    from ..mesh import Topology

    pts, counts, idx = scenes.capped_cylinder(32, 100)
    topo = Topology.from_faces(counts, idx)
    theta = np.linspace(0, np.pi / 2, 7)
    _, joint, width = scenes.bend_rig(pts, width=2.0)
    far = (pts[:, 2] < joint - 0.5) | (pts[:, 2] > joint + width + 0.5)
    truth = np.stack([scenes.analytic_bend(pts, t, width=2.0) for t in theta])
    fine_pts, fine_counts, fine_idx = scenes.capped_cylinder(128, 600)
    sphere, sphere_counts, sphere_idx = scenes.uv_sphere(128, 120)
    sphere_topo = Topology.from_faces(sphere_counts, sphere_idx)
    out = [("arc bend", scenes.lbs_bend(pts, frames=7, angle=np.pi / 2, width=2.0, pivot="arc"), topo, pts, far,
            truth),
           ("elbow", scenes.lbs_bend(pts, frames=7, angle=np.pi / 2, width=2.0, pivot="axis"), topo, pts, far, None),
           ("175° twist", scenes.lbs_twist(pts, frames=7, width=2.0), topo, pts, far, None),
           ("128×600 elbow", scenes.lbs_bend(fine_pts, frames=4, angle=np.pi / 2, width=2.0, pivot="axis"),
            Topology.from_faces(fine_counts, fine_idx), fine_pts, None, None)]
    for height in (0.9, 0.6):
        squashed = sphere.copy()
        squashed[:, 2] *= height
        out.append((f"sphere squashed to {height:.0%}", squashed[None], sphere_topo, sphere, None, None))
    return out


def bench_methods(*, iterations=8, device="cpu", out=None):
    """Quality per method and option on scenes with a known answer, with the default tolerance.

    Scenes: the arc-pivot LBS bend of the 32×100 cylinder (its volume-exact twin is
    :func:`wvp.scenes.analytic_bend`, so the RMS distance to it measures shape), the classic elbow and the
    175° twist (7 frames each), the elbow on the 128×600 cylinder (4 frames), and the 128×120 UV sphere
    squashed to 90 % and 60 % of its height. Columns: the input's and the result's worst relative volume error,
    the mean iterations per frame (frames that start within the tolerance take 0), the largest turn of a
    triangle's normal against the input, the RMS displacement away from the joint (volume put back where
    nothing deformed) and, for the arc bend, the RMS distance to the analytic bend (LBS input in brackets)."""
    from ..dispatch import correct_points

    rms = lambda a, b: float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))
    rows = []
    scenes = _scenes()
    for method, mode, measure, weighting in METHOD_CONFIGS:
        for name, frames, topo, rest, far, truth in scenes:
            res = correct_points(frames, topo, rest_points=rest, method=method, mode=mode, iterations=iterations,
                                 deformation_measure=measure, deformation_weighting=weighting, device=device)
            row = {"method": method, "mode": mode, "measure": measure, "weighting": weighting, "scene": name,
                   "error_before": float(res.relative_error_before.max()), "error": float(res.relative_error.max()),
                   "mean_iterations": float(res.iterations.mean()), "max_iterations": int(res.iterations.max()),
                   "max_normal_turn": max_normal_turn(frames, res.points, topo)}
            if far is not None:
                row["far_motion"] = rms(res.points[:, far], frames[:, far])
            if truth is not None:
                row["rms_to_analytic"], row["rms_input"] = rms(res.points, truth), rms(frames, truth)
            rows.append(row)
    lines = [("| method | mode | DG measure | weighting | scene | input error | vol. error | iterations (mean / max) | "
             "max normal turn | motion away from joint | RMS to analytic (LBS input) |"),
             "|---|---|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        dg = r["method"] == "deformation"
        far = f"{r['far_motion']:.2e}" if "far_motion" in r else ""
        shape = f"{r['rms_to_analytic']:.4f} ({r['rms_input']:.4f})" if "rms_to_analytic" in r else ""
        lines.append(
            f"| {r['method']} | {r['mode']} | {r['measure'] if dg else '–'} | {r['weighting'] if dg else '–'} | "
            f"{r['scene']} | {r['error_before']:.2e} | {r['error']:.1e} | {r['mean_iterations']:.2f} / "
            f"{r['max_iterations']} | {r['max_normal_turn']:.1f}° | {far} | {shape} |")
    print(f"at most {iterations} iterations, default tolerance; device {device}", file=out or sys.stdout)
    print("\n".join(lines), file=out or sys.stdout)
    return rows
