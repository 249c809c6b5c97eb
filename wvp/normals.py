"""Hard-edged normals of corrected frames: authored face-corner normals carried by their face's rotation.

A faceVarying normal belongs to one corner of one face. Recomputing it as the smooth vertex normal erases
the hard edges the artist authored (a cube's corners come out 54.7° off its faces). wvp keeps them instead:

    n_c(t) = R_f(t) · n_c(rest),     R_f = polar part of F_f, the face's deformation gradient rest -> t

``F_f`` is the least-squares linear map of the face's corner offsets from its centroid, rest pose to frame
``t``, with the unit area normal mapped to the frame's unit area normal (for a triangle this is the exact
deformation gradient). In each pose's tangent frame ``(t1, t2, n)`` it is ``diag(M, 1)``, ``M`` the 2×2
in-plane map, so its polar part is ``R_f = [t1' t2' n'] · diag(R(θ), 1) · [t1 t2 n]ᵀ`` with
``θ = atan2(M10 − M01, M00 + M11)``, closed form, no SVD (:mod:`wvp.kernels.corner_normals`). Consequences:

- at the rest pose ``F = I``: the authored normals come back unchanged;
- a rigid motion of a face rotates its normals with it; a face's own normal maps exactly onto the
  deformed face's normal (``R n = n'``; exact for a face that stays planar, to the quad's non-planarity
  otherwise), so a hard edge stays as sharp as it was authored;
- a face that is degenerate (zero area) in either pose keeps its corners' rest normals.

Vertex normals are recomputed smooth (:func:`wvp.pipeline.compute_normals`); this module is for corners.
:class:`CornerNormals` computes the rest-pose half once per mesh on the host and launches the kernel on
the CPU for each batch of frames (the frames are host data; Warp's CPU kernels release the GIL, so the
pipeline's correction workers carry their chunks' normals concurrently).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels import corner_normals as ck
from .runtime import init_warp

__all__ = ["CornerNormals", "carry_corner_normals"]

#: A face whose area normal is shorter than this fraction of its rest size (sum of squared corner offsets
#: from the rest centroid) is degenerate: its corners keep their rest normals.
DEGENERATE_FACE = 1e-12


def _tangent_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NumPy twin of :func:`wvp.kernels.corner_normals.tangent_basis`: ``t1, t2`` [faces, 3] for unit
    ``n`` [faces, 3] (host side, rest pose only)."""
    axis = np.zeros_like(n)
    use_y = np.abs(n[:, 0]) > 0.9
    axis[:, 0], axis[:, 1] = ~use_y, use_y
    t1 = np.cross(n, axis)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


class CornerNormals:
    """Carry a mesh's rest faceVarying normals onto frames (module docstring); the rest-pose half is
    computed once, here, and kept on the CPU device.

    Args:
        rest_points: [V, 3] rest pose. face_vertex_counts, face_vertex_indices: USD polygon topology (any
            winding; every face has at least one corner).
        rest_normals: [len(face_vertex_indices), 3] faceVarying normals of the rest pose.
    Raises ValueError for a face without corners or normals of the wrong length.
    """

    def __init__(self, rest_points, face_vertex_counts, face_vertex_indices, rest_normals):
        counts = np.asarray(face_vertex_counts, dtype=np.int64)
        indices = np.asarray(face_vertex_indices, dtype=np.int64)
        if counts.size and counts.min() < 1:
            raise ValueError(f"face {int(np.argmin(counts))} has no corners")
        normals = np.asarray(rest_normals, dtype=np.float64)
        if normals.shape != (len(indices), 3):
            raise ValueError(f"rest normals must have shape [{len(indices)}, 3], got {normals.shape}")
        first = np.cumsum(counts) - counts
        corner_face = np.repeat(np.arange(len(counts)), counts)
        rest = np.asarray(rest_points, dtype=np.float64)
        corners = rest[indices]
        centre = np.add.reduceat(corners, first, axis=0) / counts[:, None]
        d = corners - centre[corner_face]
        following = np.arange(len(indices)) + 1
        last = following - first[corner_face] == counts[corner_face]
        following[last] = first[corner_face][last]
        area = np.add.reduceat(np.cross(d, d[following]), first, axis=0)
        length = np.linalg.norm(area, axis=1)
        size = np.add.reduceat(np.sum(d * d, axis=1), first, axis=0)
        valid = length > DEGENERATE_FACE * size
        n = np.where(valid[:, None], area / np.where(length > 0, length, 1.0)[:, None], (0.0, 0.0, 1.0))
        t1, t2 = _tangent_basis(n)
        a = np.stack([np.sum(d * t1[corner_face], 1), np.sum(d * t2[corner_face], 1)], 1)
        s00, s01, s11 = (np.add.reduceat(x, first) for x in (a[:, 0] ** 2, a[:, 0] * a[:, 1], a[:, 1] ** 2))
        det = s00 * s11 - s01**2
        valid &= det > 0
        det = np.where(valid, det, 1.0)
        inverse = np.where(valid[:, None], np.stack([s11, -s01, s00], 1) / det[:, None], 0.0)
        coefficients = np.stack([np.sum(normals * v[corner_face], 1) for v in (t1, t2, n)], 1)
        init_warp()
        self.device = "cpu"
        wp.load_module(ck, device=self.device)  # compiled here, not by concurrent first launches

        def on_device(values, dtype):
            return wp.array(np.ascontiguousarray(values), dtype=dtype, device=self.device)

        self.corner_count, self.face_count = len(indices), len(counts)
        self.inputs = [
            on_device(indices.astype(np.int32), wp.int32),
            on_device(first.astype(np.int32), wp.int32),
            on_device(counts.astype(np.int32), wp.int32),
            on_device(a.astype(np.float32), wp.vec2),
            on_device(coefficients.astype(np.float32), wp.vec3),
            on_device(inverse.astype(np.float32), wp.vec3),
            on_device(np.stack([t1, t2, n], 2).astype(np.float32), wp.mat33),  # columns t1, t2, n
            on_device(size.astype(np.float32), wp.float32),
            float(DEGENERATE_FACE),
        ]

    def __call__(self, points) -> np.ndarray:
        """float32 [F, corners, 3] (or [corners, 3]) unit corner normals of ``points`` [F, V, 3] (or
        [V, 3]); zero where the rest normal is zero."""
        frames = np.asarray(points, dtype=np.float32)
        single = frames.ndim == 2
        frames = np.ascontiguousarray(frames[None] if single else frames)
        out = wp.empty((len(frames), self.corner_count), dtype=wp.vec3, device=self.device)
        wp.launch(ck.carry_corner_normals, dim=(len(frames), self.face_count),
                  inputs=[wp.array(frames, dtype=wp.vec3, device=self.device), *self.inputs], outputs=[out],
                  device=self.device)
        result = out.numpy()
        return result[0] if single else result


def carry_corner_normals(rest_points, points, face_vertex_counts, face_vertex_indices, rest_normals):
    """Face-corner normals of ``points``: each corner's rest normal rotated by its face's rotation.

    Args:
        rest_points: [V, 3]. points: [F, V, 3] or [V, 3].
        rest_normals: [len(face_vertex_indices), 3] faceVarying normals of the rest pose.
    Returns float32 [F, corners, 3] (or [corners, 3]) unit normals (zero where the rest normal is zero).
    For many calls on one mesh build a :class:`CornerNormals` once instead.
    """
    return CornerNormals(rest_points, face_vertex_counts, face_vertex_indices, rest_normals)(points)
