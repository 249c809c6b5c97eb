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


def bench_methods(*, iterations=8, device="cpu", out=None):
    """Quality per method and option on cylinders with a known answer.

    Scenes: the arc-pivot LBS bend (its volume-exact twin is :func:`wvp.scenes.analytic_bend`, so the RMS
    distance to it measures shape), the classic-elbow bend and the 175° twist. Columns: worst relative volume
    error after correction, mean iterations, RMS distance to the analytic bend (input: LBS), and the RMS
    displacement outside the joint region (volume put back where nothing deformed)."""
    from .. import scenes
    from ..dispatch import correct_points
    from ..mesh import Topology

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
          file=out or sys.stdout)
    print("\n".join(lines), file=out or sys.stdout)
    return rows


