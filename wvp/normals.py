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
:class:`CornerNormals` computes the rest-pose half once per mesh (kernel ``rest_half``) and launches
``carry_corner_normals`` on the CPU for each batch of frames (the frames are host data; Warp's CPU kernels release the GIL, so the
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
        init_warp()
        self.device = "cpu"
        wp.load_module(ck, device=self.device)  # compiled here, not by concurrent first launches
        self.corner_count, self.face_count = len(indices), len(counts)

        def on_device(values, dtype):
            return wp.array(np.ascontiguousarray(values), dtype=dtype, device=self.device)

        topology = [on_device(indices.astype(np.int32), wp.int32),
                    on_device((np.cumsum(counts) - counts).astype(np.int32), wp.int32),
                    on_device(counts.astype(np.int32), wp.int32)]
        rest = [wp.empty(self.corner_count, dtype=wp.vec2, device=self.device),
                wp.empty(self.corner_count, dtype=wp.vec3, device=self.device),
                wp.empty(self.face_count, dtype=wp.vec3, device=self.device),
                wp.empty(self.face_count, dtype=wp.mat33, device=self.device),
                wp.empty(self.face_count, dtype=wp.float32, device=self.device)]
        wp.launch(ck.rest_half, dim=self.face_count,
                  inputs=[on_device(np.asarray(rest_points, np.float32)[None], wp.vec3), *topology,
                          on_device(normals.astype(np.float32), wp.vec3), float(DEGENERATE_FACE)],
                  outputs=rest, device=self.device)
        self.inputs = [*topology, *rest, float(DEGENERATE_FACE)]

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
