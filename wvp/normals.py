"""Hard-edged normals of corrected frames: authored face-corner normals carried by their face's rotation.

A faceVarying normal belongs to one corner of one face. Recomputing it as the smooth vertex normal erases
the hard edges the artist authored (a cube's corners come out 54.7° off its faces). wvp keeps them instead:

    n_c(t) = R_f(t) · n_c(rest),     R_f = polar part of F_f, the face's deformation gradient rest -> t

``F_f`` is the least-squares linear map of the face's corner offsets from its centroid, rest pose to frame
``t``, with the unit area normal mapped to the frame's unit area normal (for a triangle this is the exact
deformation gradient). In each pose's tangent frame ``(t1, t2, n)`` it is ``diag(M, 1)``, ``M`` the 2×2
in-plane map, so its polar part is ``R_f = [t1' t2' n'] · diag(R(θ), 1) · [t1 t2 n]ᵀ`` with
``θ = atan2(M10 − M01, M00 + M11)``, closed form, no SVD. Consequences:

- at the rest pose ``F = I``: the authored normals come back unchanged;
- a rigid motion of a face rotates its normals with it; a face's own normal maps exactly onto the
  deformed face's normal (``R n = n'``; exact for a face that stays planar, to the quad's non-planarity
  otherwise), so a hard edge stays as sharp as it was authored;
- a face that is degenerate (zero area) in either pose keeps its corners' rest normals.

Vertex normals are recomputed smooth (:func:`wvp.pipeline.compute_normals`); this module is for corners.
"""

from __future__ import annotations

import numpy as np

__all__ = ["carry_corner_normals", "face_rotations"]

#: A face whose area normal is shorter than this fraction of its squared size (max corner offset²) is
#: degenerate: its corners keep their rest normals.
DEGENERATE_FACE = 1e-12


def _tangent_frames(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit ``t1, t2`` [..., 3] with ``(t1, t2, n)`` right-handed orthonormal, for unit ``n`` [..., 3]."""
    axis = np.zeros_like(normal)
    use_y = np.abs(normal[..., 0]) > 0.9
    axis[..., 0] = ~use_y
    axis[..., 1] = use_y
    t1 = np.cross(normal, axis)
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    return t1, np.cross(normal, t1)


class _Faces:
    """Corner bookkeeping of a polygon topology: which face each corner belongs to, the next corner of
    its face, and per-face sums over poses."""

    def __init__(self, counts, indices):
        self.counts = np.asarray(counts, dtype=np.int64)
        self.indices = np.asarray(indices, dtype=np.int64)
        self.face_count = len(self.counts)
        self.corner_face = np.repeat(np.arange(self.face_count), self.counts)
        start = np.repeat(np.cumsum(self.counts) - self.counts, self.counts)
        corner = np.arange(len(self.indices))
        self.following = np.where(corner + 1 - start == np.repeat(self.counts, self.counts), start, corner + 1)

    def sum(self, values: np.ndarray) -> np.ndarray:
        """[P, corners] -> [P, faces]: the sum over each face's corners, per pose."""
        poses = values.shape[0]
        keys = self.corner_face[None, :] + self.face_count * np.arange(poses)[:, None]
        return np.bincount(keys.ravel(), weights=values.ravel(), minlength=poses * self.face_count).reshape(
            poses, self.face_count)

    def geometry(self, points: np.ndarray):
        """Unit area normals [P, faces, 3], corner offsets from the centroid [P, corners, 3] and the
        non-degenerate mask [P, faces], for ``points`` [P, V, 3] float64."""
        corners = points[:, self.indices]
        centroid = np.stack([self.sum(corners[..., k]) for k in range(3)], -1) / self.counts[:, None]
        offsets = corners - centroid[:, self.corner_face]
        cross = np.cross(offsets, offsets[:, self.following])  # Newell: twice the area normal, summed
        area = np.stack([self.sum(cross[..., k]) for k in range(3)], -1)
        length = np.linalg.norm(area, axis=-1)
        size = self.sum(np.sum(offsets**2, axis=-1))
        valid = length > DEGENERATE_FACE * size
        normal = np.divide(area, length[..., None], out=np.zeros_like(area), where=valid[..., None])
        normal[~valid] = (0.0, 0.0, 1.0)
        return normal, offsets, valid


def face_rotations(rest_points, points, face_vertex_counts, face_vertex_indices) -> np.ndarray:
    """float64 [F, faces, 3, 3]: each face's rotation from the rest pose to each frame (module docstring).

    Args:
        rest_points: [V, 3] rest pose. points: [F, V, 3] (or [V, 3]) frames, same topology.
        face_vertex_counts, face_vertex_indices: the USD polygon topology (any winding: the rotation does
            not depend on it).
    Degenerate faces (in either pose) get the identity.
    """
    faces = _Faces(face_vertex_counts, face_vertex_indices)
    frames = np.asarray(points, dtype=np.float64)
    single = frames.ndim == 2
    frames = frames[None] if single else frames
    n0, d0, ok0 = faces.geometry(np.asarray(rest_points, np.float64)[None])
    n1, d1, ok1 = faces.geometry(frames)
    t1a, t2a = _tangent_frames(n0)  # [1, faces, 3]
    t1b, t2b = _tangent_frames(n1)  # [F, faces, 3]
    cf = faces.corner_face
    # 2-D corner coordinates in each pose's tangent frame
    a0, a1 = np.sum(d0 * t1a[:, cf], -1), np.sum(d0 * t2a[:, cf], -1)  # [1, corners]
    b0, b1 = np.sum(d1 * t1b[:, cf], -1), np.sum(d1 * t2b[:, cf], -1)  # [F, corners]
    # M = H · (A Aᵀ)⁻¹, H = Σ b aᵀ, A Aᵀ = Σ a aᵀ (2×2 per face)
    s00, s01, s11 = faces.sum(a0 * a0), faces.sum(a0 * a1), faces.sum(a1 * a1)
    det = s00 * s11 - s01**2
    invertible = det > 0
    det = np.where(invertible, det, 1.0)
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    h00, h01 = faces.sum(b0 * a0), faces.sum(b0 * a1)
    h10, h11 = faces.sum(b1 * a0), faces.sum(b1 * a1)
    m00, m01 = h00 * i00 + h01 * i01, h00 * i01 + h01 * i11
    m10, m11 = h10 * i00 + h11 * i01, h10 * i01 + h11 * i11
    theta = np.arctan2(m10 - m01, m00 + m11)
    c, s = np.cos(theta)[..., None], np.sin(theta)[..., None]
    # R = [t1' t2' n'] · diag(Rθ, 1) · [t1 t2 n]ᵀ
    image_t1, image_t2 = c * t1b + s * t2b, -s * t1b + c * t2b
    rotation = (image_t1[..., :, None] * t1a[..., None, :] + image_t2[..., :, None] * t2a[..., None, :]
                + n1[..., :, None] * n0[..., None, :])
    rotation[~(ok0 & ok1 & invertible)] = np.eye(3)
    return rotation[0] if single else rotation


def carry_corner_normals(rest_points, points, face_vertex_counts, face_vertex_indices, rest_normals):
    """Face-corner normals of ``points``: each corner's rest normal rotated by its face's rotation.

    Args:
        rest_points: [V, 3]. points: [F, V, 3] or [V, 3].
        rest_normals: [len(face_vertex_indices), 3] faceVarying normals of the rest pose.
    Returns float32 [F, corners, 3] (or [corners, 3]) unit normals (zero where the rest normal is zero).
    """
    counts = np.asarray(face_vertex_counts, dtype=np.int64)
    rotation = face_rotations(rest_points, points, counts, face_vertex_indices)
    single = rotation.ndim == 3
    rotation = rotation[None] if single else rotation
    corner_face = np.repeat(np.arange(len(counts)), counts)
    n = np.asarray(rest_normals, dtype=np.float64)
    out = np.einsum("fcij,cj->fci", rotation[:, corner_face], n)  # R_f(c) · n_c
    length = np.linalg.norm(out, axis=-1, keepdims=True)
    out = np.divide(out, length, out=np.zeros_like(out), where=length > 0).astype(np.float32)
    return out[0] if single else out
