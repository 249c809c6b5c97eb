"""The demo scene of ``wvp demo``: two linear-blend-skinned cylinders that lose volume, as one USD stage.

``scenes/demo.usda`` is this stage, committed (regenerate it with ``python scenes/make_scenes.py``);
``wvp demo`` generates it on the fly when the committed file is not installed.

- ``/Demo/SkinnedBend``: a UsdSkel rig — a 24×32 capped cylinder (770 points) with two joints, bent 100°
  at its middle over time codes 1–24 and straightened again by 48 (1 and 48 are the rest pose);
- ``/Demo/TwistCache``: a point cache (time-sampled ``points``) of a 16×24 cylinder twisted 175° about its
  axis over time codes 1–24, the "candy wrapper" that LBS is known for.

Geometry and skinning come from :mod:`wvp.scenes`, shared with the tests and benchmarks.
24 time codes per second, Z up, metres.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import scenes

__all__ = ["bend_motions", "make_demo"]


def bend_motions(frames: int = 48, angle: float = np.radians(100.0), *, joint: float, width: float):
    """Bone-2 rigid motions ``(R, t)`` of a bend that goes 0 -> ``angle`` over the first half and back."""
    half = frames // 2
    thetas = np.concatenate([np.linspace(0.0, angle, half), np.linspace(angle, 0.0, frames - half)])
    return [scenes._bone2_transform(float(t), joint, width) for t in thetas]


def make_demo(path) -> Path:
    """Write the demo stage to ``path`` (see the module docstring); returns the path."""
    from .usd import write_skinned_bend

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    points, counts, indices = scenes.capped_cylinder(24, 32, radius=0.5, length=4.0)
    w2, joint, width = scenes.bend_rig(points)
    motions = bend_motions(48, joint=joint, width=width)
    tpoints, tcounts, tindices = scenes.capped_cylinder(16, 24, radius=0.5, length=4.0)
    twist = scenes.lbs_twist(tpoints, frames=24, angle=np.radians(175.0))
    return write_skinned_bend(
        path,
        points,
        counts,
        indices,
        w2,
        motions,
        joint_z=joint + width,
        fps=24.0,
        root_name="Demo",
        cache_frames=np.round(twist, 5),
        cache_counts=tcounts,
        cache_indices=tindices,
    )
