"""Procedural test scenes: the thesis's capped cylinders and UV sphere, skinned bends and their analytic twin.

Every generator returns plain NumPy (points float64, USD-style face arrays) so tests, benchmarks and the
USD scene writer share one definition. Units are scene units (a unit-radius cylinder by default).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "THESIS_MODELS",
    "capped_cylinder",
    "uv_sphere",
    "bend_rig",
    "lbs_bend",
    "lbs_twist",
    "analytic_bend",
]

#: Thesis models (Tables 5.1–5.2) as ``name: (segments, rings)`` capped cylinders.
THESIS_MODELS = {
    "multi": (32, 48),
    "cylinder1": (32, 64),
    "LD": (32, 100),
    "MD": (64, 201),
    "HD": (128, 402),
    "UHD": (128, 600),
}


def capped_cylinder(segments: int, rings: int, *, radius: float = 1.0, length: float | None = None):
    """A closed cylinder along +z: ``rings`` rings of ``segments`` points, plus two cap centres.

    Args:
        segments: points around each ring (≥ 3).
        rings: rings from z = 0 to z = length (≥ 2).
        radius: cylinder radius.
        length: cylinder length (default ``8 * radius``).

    Returns:
        ``(points, face_vertex_counts, face_vertex_indices)``: points float64 [segments·rings + 2, 3] and
        2·segments·rings triangles (the thesis's counts, e.g. 32×48 → 1538 / 3072), counter-clockwise seen
        from outside.
    """
    if segments < 3 or rings < 2:
        raise ValueError(f"a capped cylinder needs segments >= 3 and rings >= 2, got {segments}x{rings}")
    length = 8.0 * radius if length is None else float(length)
    theta = 2.0 * np.pi * np.arange(segments) / segments
    z = np.linspace(0.0, length, rings)
    ring = np.stack([radius * np.cos(theta), radius * np.sin(theta), np.zeros(segments)], axis=1)
    points = np.tile(ring, (rings, 1))
    points[:, 2] = np.repeat(z, segments)
    bottom, top = segments * rings, segments * rings + 1
    points = np.vstack([points, [0.0, 0.0, 0.0], [0.0, 0.0, length]])

    i = np.arange(segments)
    j = np.arange(rings - 1)
    a = (j[:, None] * segments + i[None, :]).ravel()
    b = (j[:, None] * segments + (i[None, :] + 1) % segments).ravel()
    c = b + segments
    d = a + segments
    side = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    cap_b = np.stack([np.full(segments, bottom), (i + 1) % segments, i], 1)
    top_ring = (rings - 1) * segments
    cap_t = np.stack([np.full(segments, top), top_ring + i, top_ring + (i + 1) % segments], 1)
    tris = np.concatenate([side, cap_b, cap_t]).astype(np.int32)
    return points, np.full(len(tris), 3, dtype=np.int32), tris.ravel()


def uv_sphere(segments: int, rings: int, *, radius: float = 1.0):
    """A UV sphere: ``rings`` latitude rings of ``segments`` points plus two poles (thesis "IcoSphere").

    Returns ``(points float64 [segments·rings + 2, 3], face_vertex_counts, face_vertex_indices)``, triangles,
    counter-clockwise seen from outside.
    """
    if segments < 3 or rings < 1:
        raise ValueError(f"a UV sphere needs segments >= 3 and rings >= 1, got {segments}x{rings}")
    theta = 2.0 * np.pi * np.arange(segments) / segments
    phi = np.pi * (np.arange(rings) + 1) / (rings + 1)  # polar angle, pole excluded
    sp, cp = np.sin(phi), np.cos(phi)
    pts = np.stack(
        [np.outer(sp, np.cos(theta)).ravel(), np.outer(sp, np.sin(theta)).ravel(), np.repeat(-cp, segments)], 1
    )
    south, north = segments * rings, segments * rings + 1
    points = radius * np.vstack([pts, [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    i = np.arange(segments)
    j = np.arange(rings - 1)
    a = (j[:, None] * segments + i[None, :]).ravel()
    b = (j[:, None] * segments + (i[None, :] + 1) % segments).ravel()
    c, d = b + segments, a + segments
    side = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    cap_s = np.stack([np.full(segments, south), (i + 1) % segments, i], 1)
    last = (rings - 1) * segments
    cap_n = np.stack([np.full(segments, north), last + i, last + (i + 1) % segments], 1)
    tris = np.concatenate([side, cap_s, cap_n]).astype(np.int32)
    return points, np.full(len(tris), 3, dtype=np.int32), tris.ravel()


def bend_rig(points, *, joint: float | None = None, width: float | None = None):
    """Two-bone weights for a cylinder along z: bone 1 below the joint region, bone 2 above it.

    The joint region is ``[joint, joint + width]`` (default: centred, a quarter of the length); the bone-2
    weight ramps linearly across it. Returns ``(weight2 float64 [V], joint, width)``.
    """
    points = np.asarray(points, dtype=np.float64)
    zmin, zmax = points[:, 2].min(), points[:, 2].max()
    length = zmax - zmin
    width = 0.25 * length if width is None else float(width)
    joint = zmin + 0.5 * (length - width) if joint is None else float(joint)
    w2 = np.clip((points[:, 2] - joint) / width, 0.0, 1.0)
    return w2, joint, width


def _bone2_transform(theta: float, joint: float, width: float):
    """Rotation and translation of bone 2 for a bend of ``theta`` radians about +y, bending towards +x.

    It is the rigid motion that the analytic arc bend applies beyond the joint region."""
    if abs(theta) < 1e-12:
        return np.eye(3), np.zeros(3)
    radius = width / theta
    centre = np.array([radius, 0.0, joint])
    r_hat = np.array([-np.cos(theta), 0.0, np.sin(theta)])
    t_hat = np.array([np.sin(theta), 0.0, np.cos(theta)])
    rot = np.stack([-r_hat, [0.0, 1.0, 0.0], t_hat], axis=1)  # columns: images of x, y, z
    p_ref = np.array([0.0, 0.0, joint + width])
    q = centre + radius * r_hat
    return rot, q - rot @ p_ref


def lbs_bend(points, *, frames: int = 16, angle: float = np.pi / 2, joint=None, width=None, pivot: str = "arc"):
    """Linear-blend-skinned bend of a z-aligned cylinder from 0 to ``angle`` radians over ``frames`` frames.

    ``pivot="arc"``: bone 2 moves as the analytic arc bend moves the cylinder beyond the joint region (so
    :func:`analytic_bend` is its volume-exact twin); ``pivot="axis"``: the classic elbow, bone 2 rotates
    about the axis point at the middle of the joint region (a larger loss). Returns float32 [frames, V, 3];
    frame 0 is the rest pose. LBS loses volume at the joint.
    """
    if pivot not in ("arc", "axis"):
        raise ValueError(f"pivot must be 'arc' or 'axis', got {pivot!r}")
    points = np.asarray(points, dtype=np.float64)
    w2, joint, width = bend_rig(points, joint=joint, width=width)
    out = np.empty((frames, len(points), 3), dtype=np.float32)
    for f, theta in enumerate(np.linspace(0.0, angle, frames)):
        if pivot == "arc":
            rot, trans = _bone2_transform(theta, joint, width)
        else:
            c, s = np.cos(theta), np.sin(theta)
            rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
            centre = np.array([0.0, 0.0, joint + 0.5 * width])
            trans = centre - rot @ centre
        moved = points @ rot.T + trans
        out[f] = (1.0 - w2)[:, None] * points + w2[:, None] * moved
    return out


def lbs_twist(points, *, frames: int = 16, angle: float = np.pi * 0.97, joint=None, width=None):
    """Linear-blend-skinned twist about z of the upper bone (the "candy wrapper"); float32 [F, V, 3]."""
    points = np.asarray(points, dtype=np.float64)
    w2, joint, width = bend_rig(points, joint=joint, width=width)
    out = np.empty((frames, len(points), 3), dtype=np.float32)
    for f, phi in enumerate(np.linspace(0.0, angle, frames)):
        c, s = np.cos(phi), np.sin(phi)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        moved = points @ rot.T
        out[f] = (1.0 - w2)[:, None] * points + w2[:, None] * moved
    return out


def analytic_bend(points, theta: float, *, joint=None, width=None):
    """The volume-exact bend of docs/method.md §6: the joint region becomes a circular arc of angle ``theta``.

    Cross-sections stay perpendicular to the arc (radius ``R = width / theta``); a point at bend-plane
    offset ``x`` lands at radius ``R - x``; beyond the arc the cylinder moves rigidly (the LBS bone-2
    transform). By Pappus the volume is unchanged. Returns float64 [V, 3].
    """
    points = np.asarray(points, dtype=np.float64)
    _, joint, width = bend_rig(points, joint=joint, width=width)
    if abs(theta) < 1e-12:
        return points.copy()
    radius = width / theta
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    s = np.clip(z - joint, 0.0, width)
    phi = theta * s / width
    r_hat = np.stack([-np.cos(phi), np.zeros_like(phi), np.sin(phi)], 1)
    t_hat = np.stack([np.sin(phi), np.zeros_like(phi), np.cos(phi)], 1)
    centre = np.array([radius, 0.0, joint])
    beyond = np.maximum(z - joint - width, 0.0)
    out = centre + (radius - x)[:, None] * r_hat + beyond[:, None] * t_hat
    out[:, 1] = y
    below = z < joint
    out[below] = points[below]
    return out
