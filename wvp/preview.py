"""``wvp preview``: a headless picture strip of a correction, input | corrected | displacement heat map.

One row per chosen time code, three panels a row, all meshes of the input that the corrected stage also
animates, in world space, seen by one orthographic camera fitted to every row (so rows and panels line up
pixel for pixel). Rays are cast by :mod:`wvp.kernels.render` on a ``wp.Mesh`` per panel, on the CPU or a
GPU, with no display; Pillow (the optional extra ``wvp[preview]``) writes the PNG.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["render_strip"]

#: Panel background and the grey of the shaded meshes (RGB in [0, 1]).
BACKGROUND = np.array([0.97, 0.97, 0.97])
SURFACE = np.array([0.78, 0.74, 0.69])


def _pillow():
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        raise ImportError(
            "wvp preview needs Pillow: pip install 'wvp[preview]' (or pip install pillow)"
        ) from None
    return Image, ImageDraw


def _view_basis(up_axis: str):
    """(direction, right, up) unit vectors of the camera: from the front right, a little above."""
    if up_axis == "Y":
        world_up, direction = np.array([0.0, 1.0, 0.0]), np.array([-0.5, -0.35, -1.0])
    else:
        world_up, direction = np.array([0.0, 0.0, 1.0]), np.array([-0.5, 1.0, -0.35])
    direction /= np.linalg.norm(direction)
    right = np.cross(direction, world_up)
    right /= np.linalg.norm(right)
    return direction, right, np.cross(right, direction)


def _triangles(mesh) -> np.ndarray:
    from .mesh import Topology

    topo = Topology.from_faces(
        mesh.face_vertex_counts, mesh.face_vertex_indices, orientation=mesh.orientation,
        point_count=mesh.point_count,
    )
    return np.asarray(topo.triangles, dtype=np.int32)


def _world(points, matrix) -> np.ndarray:
    """float [V, 3] local points by a row-vector 4×4 -> float64 [V, 3] world points."""
    p = np.asarray(points, dtype=np.float64)
    return p @ matrix[:3, :3] + matrix[3, :3]


def _pick_frame(inputs, corrected) -> float:
    """The time code, among those every mesh has, where some mesh moved most (largest single-point
    displacement); the first mesh's own when they share none."""
    shared = inputs[0].time_codes
    for m in inputs:
        shared = np.intersect1d(shared, np.intersect1d(m.time_codes, corrected[m.path].time_codes))
    best, best_t = -1.0, float(inputs[0].time_codes[0])
    for m in inputs if shared.size else inputs[:1]:
        fixed = corrected[m.path]
        for t in shared if shared.size else np.intersect1d(m.time_codes, fixed.time_codes):
            a = m.points[np.searchsorted(m.time_codes, t)]
            b = fixed.points[np.searchsorted(fixed.time_codes, t)]
            moved = float(np.max(np.linalg.norm(b.astype(np.float64) - a, axis=1)))
            if moved > best:
                best, best_t = moved, float(t)
    return best_t


def render_strip(input_stage, corrected_stage, out, *, frames=None, width: int = 320, height: int = 240,
                 device: str = "cpu") -> Path:
    """Render the strip of ``corrected_stage`` (e.g. ``OUT.usda``) against ``input_stage`` to the PNG ``out``.

    Args:
        input_stage, corrected_stage: anything :func:`wvp.read_usd` reads.
        frames: a FrameSpec or time codes, one row each; None: the one time code where a point moved most.
        width, height: pixels of one panel; the image is ``3·width × rows·height``.
        device: the Warp device that casts the rays.
    Returns the path written (temporary name, then renamed). The heat map spans 0 (blue) .. the largest
    displacement shown (red), in world units (:func:`wvp.qc.heat_colors`).
    Raises ValueError when the two stages share no animated mesh.
    """
    import warp as wp

    from . import pipeline, usd
    from .kernels.render import cast_orthographic
    from .qc import heat_colors
    from .runtime import init_warp

    Image, ImageDraw = _pillow()
    init_warp()  # quiet unless verbose
    if frames is None:
        inputs = pipeline.read_usd(input_stage)
        corrected = {m.path: m for m in pipeline.read_usd(corrected_stage)}
        inputs = [m for m in inputs if m.path in corrected]
        if not inputs:
            raise ValueError(f"{input_stage} and {corrected_stage} share no animated mesh")
        frames = [_pick_frame(inputs, corrected)]
    inputs = pipeline.read_usd(input_stage, frames=frames)
    corrected = {m.path: m for m in pipeline.read_usd(corrected_stage, frames=frames)}
    inputs = [m for m in inputs if m.path in corrected]
    if not inputs:
        raise ValueError(f"{input_stage} and {corrected_stage} share no animated mesh")
    times = inputs[0].time_codes  # the authored samples --frames selected, one row each
    for m in inputs:
        if len(m.time_codes) != len(times) or len(corrected[m.path].time_codes) != len(times):
            raise ValueError(
                f"{m.path} has {len(m.time_codes)} authored frame(s) in --frames {frames} but "
                f"{inputs[0].path} has {len(times)}: choose frames every mesh has")
    up_axis, xforms = usd.world_transforms(input_stage, [m.path for m in inputs], times)
    triangles = [_triangles(m) for m in inputs]
    offsets = np.cumsum([0] + [m.point_count for m in inputs])
    indices = np.concatenate([tri + off for tri, off in zip(triangles, offsets)]).astype(np.int32).ravel()
    rows = []  # per time code: (input world points, corrected world points, displacement) over all meshes
    for f in range(len(times)):
        before = np.concatenate([_world(m.points[f], xforms[m.path][f]) for m in inputs])
        after = np.concatenate([_world(corrected[m.path].points[f], xforms[m.path][f]) for m in inputs])
        rows.append((before, after, np.linalg.norm(after - before, axis=1)))
    direction, right, up = _view_basis(up_axis)
    every = np.concatenate([np.concatenate([b, a]) for b, a, _ in rows])
    center = 0.5 * (every.min(axis=0) + every.max(axis=0))
    rel = every - center
    half_w, half_h = np.abs(rel @ right).max(), np.abs(rel @ up).max()
    pixel = 1.1 * max(2 * half_w / width, 2 * half_h / height, 1e-12)
    depth = float(np.linalg.norm(every.max(axis=0) - every.min(axis=0))) + 1.0
    corner = center - direction * depth - right * (0.5 * width * pixel) + up * (0.5 * height * pixel)
    scale = max(float(max(d.max() for _, _, d in rows)), 0.0)
    image = np.empty((len(times) * height, 3 * width, 3))
    index_array = wp.array(indices, dtype=wp.int32, device=device)
    shade = wp.empty((height, width), dtype=wp.float32, device=device)
    value = wp.empty((height, width), dtype=wp.float32, device=device)
    for r, (before, after, moved) in enumerate(rows):
        for c, (pts, values) in enumerate(((before, np.zeros(len(before))), (after, moved), (after, moved))):
            points = wp.array(pts.astype(np.float32), dtype=wp.vec3, device=device)
            mesh = wp.Mesh(points=points, indices=index_array)
            wp.launch(cast_orthographic, dim=(height, width), device=device, inputs=[
                mesh.id, index_array, wp.array(values.astype(np.float32), dtype=wp.float32, device=device),
                wp.vec3(*corner), wp.vec3(*(right * pixel)), wp.vec3(*(-up * pixel)), wp.vec3(*direction),
                float(4 * depth), shade, value])
            s, v = shade.numpy(), value.numpy()
            hit = s >= 0
            color = heat_colors(v.ravel(), scale).reshape(height, width, 3) * (0.45 + 0.55 * s[..., None]) \
                if c == 2 else SURFACE * s[..., None]
            panel = np.where(hit[..., None], color, BACKGROUND)
            image[r * height:(r + 1) * height, c * width:(c + 1) * width] = panel
    picture = Image.fromarray(np.clip(np.round(image * 255), 0, 255).astype(np.uint8), "RGB")
    draw = ImageDraw.Draw(picture)
    for r, t in enumerate(times):
        labels = (f"input, time code {t:g}", "corrected", f"displacement 0 .. {scale:.3g}")
        for c, label in enumerate(labels):
            draw.text((c * width + 6, r * height + 4), label, fill=(40, 40, 40))
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}.png")
    picture.save(tmp, format="PNG")
    os.replace(tmp, out)
    return out
