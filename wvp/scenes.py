"""Procedural test scenes: the thesis's capped cylinders and UV sphere, their animations and analytic twin.

Every generator returns plain NumPy (points float64, USD-style face arrays) so tests, benchmarks and the
USD scene writer share one definition. Units are scene units (a unit-radius cylinder by default).

The thesis's models (Tables 5.1–5.2) are :data:`THESIS_MODELS`; the animated scenes of ``wvp scenes``
(and of ``wvp bench thesis``) are :data:`SCENES`, built by :func:`build_scene` and written as a USD point
cache by :func:`write_scene`. Everything is deterministic (no random numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "SCENES",
    "THESIS_MODELS",
    "Scene",
    "SceneData",
    "analytic_bend",
    "bend_rig",
    "build_scene",
    "capped_cylinder",
    "lbs_bend",
    "lbs_bend_twist",
    "lbs_s_bend",
    "lbs_twist",
    "model_mesh",
    "sphere_press",
    "sphere_squash",
    "uv_sphere",
    "write_scene",
]

#: Thesis models as ``name: (shape, segments, rings)``: Table 5.1 (Multi, Cylinder 1, Sphere, Cylinder 2)
#: and Table 5.2 (the resolutions LD–UHD). ``shape`` is ``"cylinder"`` (:func:`capped_cylinder`, 2 cap
#: centres) or ``"sphere"`` (:func:`uv_sphere`, 2 poles): both give ``segments·rings + 2`` points and
#: ``2·segments·rings`` triangles (Multi 1538 / 3072 … UHD 76802 / 153600). Cylinder 2 and HD are one mesh.
THESIS_MODELS = {
    "multi": ("cylinder", 32, 48),
    "cylinder1": ("cylinder", 32, 64),
    "sphere": ("sphere", 128, 120),
    "cylinder2": ("cylinder", 128, 402),
    "LD": ("cylinder", 32, 100),
    "MD": ("cylinder", 64, 201),
    "HD": ("cylinder", 128, 402),
    "UHD": ("cylinder", 128, 600),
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
        out[f] = _skin(points, (1.0 - w2, w2), ((np.eye(3), np.zeros(3)), (rot, trans)))
    return out


def lbs_twist(points, *, frames: int = 16, angle: float = np.pi * 0.97, joint=None, width=None):
    """Linear-blend-skinned twist about z of the upper bone (the "candy wrapper"); float32 [F, V, 3]."""
    points = np.asarray(points, dtype=np.float64)
    w2, joint, width = bend_rig(points, joint=joint, width=width)
    out = np.empty((frames, len(points), 3), dtype=np.float32)
    for f, phi in enumerate(np.linspace(0.0, angle, frames)):
        c, s = np.cos(phi), np.sin(phi)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        out[f] = _skin(points, (1.0 - w2, w2), ((np.eye(3), np.zeros(3)), (rot, np.zeros(3))))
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


def _skin(points, weights, motions):
    """Linear blend skinning: ``Σ_b w_b (R_b p + t_b)`` for rest points float64 [V, 3], per-bone weights
    ``weights`` (B arrays [V], summing to 1) and bone motions ``motions`` (B pairs ``(R [3, 3], t [3])``)."""
    out = None
    for w, (rot, trans) in zip(weights, motions):
        term = w[:, None] * (points @ rot.T + trans)
        out = term if out is None else out + term
    return out


def _rotation(axis: str, angle: float) -> np.ndarray:
    """Right-handed rotation by ``angle`` radians about the x, y or z axis."""
    c, s = np.cos(angle), np.sin(angle)
    return {
        "x": np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]),
        "y": np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]),
        "z": np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
    }[axis]


def lbs_bend_twist(points, *, frames: int = 16, bend: float = np.pi / 2, twist: float = np.pi * 2 / 3,
                   joint=None, width=None):
    """Two-bone LBS of a z-aligned cylinder: bone 2 twists by up to ``twist`` about its own axis and bends
    by up to ``bend`` (the arc-pivot motion of :func:`lbs_bend`), both growing linearly from the rest pose
    (frame 0). float32 [frames, V, 3]; loses more volume than either motion alone."""
    points = np.asarray(points, dtype=np.float64)
    w2, joint, width = bend_rig(points, joint=joint, width=width)
    out = np.empty((frames, len(points), 3), dtype=np.float32)
    for f, a in enumerate(np.linspace(0.0, 1.0, frames)):
        rot_b, trans_b = _bone2_transform(a * bend, joint, width)
        rot = rot_b @ _rotation("z", a * twist)  # twist in the bone's rest frame, then bend
        out[f] = _skin(points, (1.0 - w2, w2), ((np.eye(3), np.zeros(3)), (rot, trans_b)))
    return out


def _s_bend_rig(points, width: float | None):
    """Three bones along z for :func:`lbs_s_bend`: joints centred at 1/3 and 2/3 of the length, each
    blending linearly over ``width`` (default 1/8 of the length). Returns ``(weights (3 × [V]), centres,
    width)``."""
    zmin, zmax = points[:, 2].min(), points[:, 2].max()
    length = zmax - zmin
    width = length / 8.0 if width is None else float(width)
    centres = [zmin + length / 3.0, zmin + 2.0 * length / 3.0]
    a = np.clip((points[:, 2] - centres[0] + 0.5 * width) / width, 0.0, 1.0)
    b = np.clip((points[:, 2] - centres[1] + 0.5 * width) / width, 0.0, 1.0)
    return (1.0 - a, a - b, b), centres, width


def lbs_s_bend(points, *, frames: int = 16, angle: float = np.pi / 3, width=None):
    """An S-bend by LBS with two joints (thesis "Multi"): bone 2 turns by ``angle`` about +y at the first
    joint, bone 3 back by ``-angle`` at the second (relative to bone 2), each about the axis point at its
    joint's centre, growing linearly from the rest pose (frame 0). float32 [frames, V, 3]."""
    points = np.asarray(points, dtype=np.float64)
    weights, centres, _ = _s_bend_rig(points, width)
    c1, c2 = (np.array([0.0, 0.0, c]) for c in centres)
    out = np.empty((frames, len(points), 3), dtype=np.float32)
    for f, theta in enumerate(np.linspace(0.0, angle, frames)):
        r1, r2 = _rotation("y", theta), _rotation("y", -theta)
        t1 = c1 - r1 @ c1
        rot3, trans3 = r1 @ r2, r1 @ (c2 - r2 @ c2) + t1  # bone 3 = bone 2 ∘ (its own joint's rotation)
        out[f] = _skin(points, weights, ((np.eye(3), np.zeros(3)), (r1, t1), (rot3, trans3)))
    return out


def sphere_squash(points, *, frames: int = 16, amount: float = 0.35):
    """Squash-and-stretch of a sphere standing on its lowest point: heights scale by ``s = 1 + amount ·
    sin(2π f / frames)`` (one cycle: stretch, then squash), widths by ``s^(-1/4)`` — the animator's cheap
    approximation of the volume-keeping ``s^(-1/2)``, so the volume follows ``√s``. float32 [frames, V, 3];
    frame 0 is the rest pose."""
    points = np.asarray(points, dtype=np.float64)
    floor = points[:, 2].min()
    out = np.empty((frames, len(points), 3), dtype=np.float32)
    for f in range(frames):
        s = 1.0 + amount * np.sin(2.0 * np.pi * f / frames)
        moved = points.copy()
        moved[:, :2] *= s ** -0.25
        moved[:, 2] = floor + s * (points[:, 2] - floor)
        out[f] = moved
    return out


def _press_region(points, cone: float):
    """Angle (radians) of each point from the +z pole seen from the sphere's centre, and the unit radial
    direction; the press of :func:`sphere_press` moves the points with angle < ``cone``."""
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    radial = points - centre
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    return np.arccos(np.clip(radial[:, 2], -1.0, 1.0)), radial


def sphere_press(points, *, frames: int = 16, depth: float = 0.4, cone: float = np.radians(35.0)):
    """A ball pressed in by a finger at its top (+z): points within ``cone`` of the pole move inwards
    along their radius by ``d · (1 - (γ / cone)²)²`` (γ their angle from the pole; a smooth dent), with
    ``d = depth · radius · sin(π f / frames)`` (in, then most of the way out). float32 [frames, V, 3];
    frame 0 is the rest pose."""
    points = np.asarray(points, dtype=np.float64)
    gamma, radial = _press_region(points, cone)
    radius = 0.5 * (points[:, 2].max() - points[:, 2].min())
    profile = np.where(gamma < cone, (1.0 - (gamma / cone) ** 2) ** 2, 0.0)
    out = np.empty((frames, len(points), 3), dtype=np.float32)
    for f in range(frames):
        d = depth * radius * np.sin(np.pi * f / frames)
        out[f] = points - (d * profile)[:, None] * radial
    return out


def model_mesh(name: str, *, resolution: tuple[int, int] | None = None):
    """The mesh of thesis model ``name`` (:data:`THESIS_MODELS`): ``(points float64 [V, 3],
    face_vertex_counts, face_vertex_indices)``. ``resolution=(segments, rings)`` replaces the thesis's
    resolution (the same shape, e.g. a coarse stand-in for quick runs)."""
    if name not in THESIS_MODELS:
        raise ValueError(f"unknown thesis model {name!r}; expected one of {', '.join(THESIS_MODELS)}")
    shape, segments, rings = THESIS_MODELS[name]
    if resolution is not None:
        segments, rings = resolution
    return capped_cylinder(segments, rings) if shape == "cylinder" else uv_sphere(segments, rings)


@dataclass(frozen=True)
class Scene:
    """One animated thesis scene: a model of :data:`THESIS_MODELS` and a motion.

    ``motion`` is ``bend`` (one-joint arc-pivot bend by two-bone LBS, 90°; its volume-exact twin is
    :func:`analytic_bend`), ``bend-twist`` (:func:`lbs_bend_twist`), ``s-bend`` (:func:`lbs_s_bend`),
    ``squash`` (:func:`sphere_squash`) or ``press`` (:func:`sphere_press`)."""

    name: str
    model: str
    motion: str
    description: str


@dataclass
class SceneData:
    """A built scene. ``rest`` float64 [V, 3] (frame 0 of ``frames`` equals it), ``frames`` float32
    [F, V, 3], USD topology ``face_vertex_counts`` / ``face_vertex_indices``; ``deforming`` bool [V]: the
    points the motion deforms (with a margin; all points for ``squash``), so motion elsewhere is volume put
    back where nothing deformed; ``truth`` float64 [F, V, 3] the volume-exact twin (``bend`` only, else
    None; exact in the continuum, on the mesh within its rings' chord error: 4e-4 at 90° on Cylinder 1,
    where LBS loses 8e-3)."""

    scene: Scene
    rest: np.ndarray
    face_vertex_counts: np.ndarray
    face_vertex_indices: np.ndarray
    frames: np.ndarray
    deforming: np.ndarray
    truth: np.ndarray | None = None


_MOTIONS = {
    "bend": "one-joint bend to 90° by two-bone LBS (arc pivot; its volume-exact twin is analytic_bend)",
    "bend-twist": "bend to 90° and twist to 120° of the upper bone by two-bone LBS",
    "s-bend": "S-bend by LBS with two joints (+60° and -60°)",
    "squash": "squash-and-stretch standing on the floor, widths scaled by s^(-1/4)",
    "press": "a ball pressed in at the top by a finger (a dent to 0.4 radius, and out again)",
}


def _scene_table() -> dict[str, Scene]:
    table = {}
    for model, motions in (
        ("multi", ("s-bend",)),
        ("cylinder1", ("bend", "bend-twist")),
        ("sphere", ("squash", "press")),
        ("cylinder2", ("bend", "bend-twist")),
        ("LD", ("bend",)),
        ("MD", ("bend",)),
        ("HD", ("bend",)),
        ("UHD", ("bend",)),
    ):
        for motion in motions:
            name = f"{model}-{motion}"
            table[name] = Scene(name, model, motion, _MOTIONS[motion])
    return table


#: The animated scenes by name (``MODEL-MOTION``, e.g. ``cylinder1-bend``); see :class:`Scene`.
SCENES = _scene_table()

#: Margin around a deforming region (scene units: a tenth of the cylinder length / 10° on the sphere).
_MARGIN = 0.5
_PRESS_MARGIN = np.radians(10.0)


def build_scene(name: str, *, frames: int = 24, resolution: tuple[int, int] | None = None) -> SceneData:
    """Build scene ``name`` of :data:`SCENES` with ``frames`` frames (≥ 2; frame 0 is the rest pose).

    ``resolution=(segments, rings)`` replaces the model's resolution (same shape and motion). Deterministic:
    the same arguments give the same bytes."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; `wvp scenes list` shows {', '.join(SCENES)}")
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 2:
        raise ValueError(f"a scene needs frames >= 2 (an integer), got {frames!r}")
    scene = SCENES[name]
    rest, counts, indices = model_mesh(scene.model, resolution=resolution)
    z = rest[:, 2]
    truth = None
    if scene.motion in ("bend", "bend-twist"):
        _, joint, width = bend_rig(rest)
        deforming = (z > joint - _MARGIN) & (z < joint + width + _MARGIN)
        if scene.motion == "bend":
            anim = lbs_bend(rest, frames=frames, angle=np.pi / 2, pivot="arc")
            truth = np.stack([analytic_bend(rest, t) for t in np.linspace(0.0, np.pi / 2, frames)])
        else:
            anim = lbs_bend_twist(rest, frames=frames)
    elif scene.motion == "s-bend":
        _, centres, width = _s_bend_rig(rest, None)
        deforming = np.zeros(len(rest), dtype=bool)
        for c in centres:
            deforming |= np.abs(z - c) < 0.5 * width + _MARGIN
        anim = lbs_s_bend(rest, frames=frames)
    elif scene.motion == "squash":
        deforming = np.ones(len(rest), dtype=bool)
        anim = sphere_squash(rest, frames=frames)
    else:
        cone = np.radians(35.0)
        deforming = _press_region(rest, cone)[0] < cone + _PRESS_MARGIN
        anim = sphere_press(rest, frames=frames, cone=cone)
    return SceneData(scene, rest, counts, indices, anim, deforming, truth)


def write_scene(name: str, path, *, frames: int = 24, fps: float = 24.0,
                resolution: tuple[int, int] | None = None):
    """Build scene ``name`` (:func:`build_scene`) and write it as a USD point cache at ``path``: the mesh
    ``/<Model>/Mesh`` with time-sampled ``points`` and ``extent`` at time codes ``1..frames`` and the rest
    pose as the default ``points`` value. Written to a temporary file and renamed. Returns the path."""
    from .usd import write_point_cache

    data = build_scene(name, frames=frames, resolution=resolution)
    root = data.scene.model[0].upper() + data.scene.model[1:]
    return write_point_cache(path, data.frames, data.face_vertex_counts, data.face_vertex_indices, fps=fps,
                             prim_path=f"/{root}/Mesh", rest_points=data.rest)
