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

__all__ = ["CornerNormals", "carry_corner_normals", "face_rotations"]

#: Frames rotated at once by :class:`CornerNormals` (bounds its float64 [frames, corners] temporaries).
FRAMES_PER_BLOCK = 8
#: A face whose area normal is shorter than this fraction of its rest size (sum of squared corner offsets
#: from the rest centroid) is degenerate: its corners keep their rest normals.
DEGENERATE_FACE = 1e-12


def _unit(x, y, z, valid):
    """(x, y, z) / |(x, y, z)| where ``valid``, else (0, 0, 1); components [..., n]."""
    length = np.sqrt(x * x + y * y + z * z)
    ok = valid & (length > 0)
    inv = np.divide(1.0, length, out=np.zeros_like(length), where=ok)
    return np.where(ok, x * inv, 0.0), np.where(ok, y * inv, 0.0), np.where(ok, z * inv, 1.0)


def _tangents(nx, ny, nz):
    """Unit ``t1, t2`` (component triples) with ``(t1, t2, n)`` right-handed orthonormal, for unit ``n``:
    ``t1 = n × x̂`` (``n × ŷ`` where n is near x̂), ``t2 = n × t1``."""
    use_y = np.abs(nx) > 0.9
    ax, ay = (~use_y).astype(np.float64), use_y.astype(np.float64)
    t1x, t1y, t1z = -nz * ay, nz * ax, nx * ay - ny * ax  # n × (ax, ay, 0)
    inv = 1.0 / np.sqrt(t1x * t1x + t1y * t1y + t1z * t1z)
    t1x, t1y, t1z = t1x * inv, t1y * inv, t1z * inv
    return (t1x, t1y, t1z), (ny * t1z - nz * t1y, nz * t1x - nx * t1z, nx * t1y - ny * t1x)


class CornerNormals:
    """The rest-pose half of each face's rotation, computed once per mesh; calling it carries the rest
    corner normals onto frames (module docstring). Internally arrays are corner- or face-major
    (``[corners, frames]``, ``[faces, frames]``) and split into x, y, z components, so per-face sums are
    ``np.add.reduceat`` over each face's consecutive corners and gathers copy whole rows.

    Args:
        rest_points: [V, 3] rest pose. face_vertex_counts, face_vertex_indices: USD polygon topology (any
            winding: the rotation does not depend on it; every face has at least one corner).
        rest_normals: [len(face_vertex_indices), 3] faceVarying normals of the rest pose, or None (then
            only :meth:`rotations` is available).
    """

    def __init__(self, rest_points, face_vertex_counts, face_vertex_indices, rest_normals=None):
        self.counts = np.asarray(face_vertex_counts, dtype=np.int64)
        if self.counts.size and self.counts.min() < 1:
            raise ValueError(f"face {int(np.argmin(self.counts))} has no corners")
        self.indices = np.asarray(face_vertex_indices, dtype=np.int64)
        self.first = np.cumsum(self.counts) - self.counts
        cf = self.corner_face = np.repeat(np.arange(len(self.counts)), self.counts)
        corner = np.arange(len(self.indices))
        last = corner + 1 - self.first[cf] == self.counts[cf]
        self.following = np.where(last, self.first[cf], corner + 1)
        p = self._corners(np.asarray(rest_points, np.float64)[None])  # [corners, 1] each
        centroid = [self.sum(c) / self.counts[:, None] for c in p]
        d = [c - m[cf] for c, m in zip(p, centroid)]
        self.size = self.sum(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        self.n0, self.ok0 = self._normal(p)
        self.t1, self.t2 = _tangents(*self.n0)
        # 2-D rest corner coordinates and (A Aᵀ)⁻¹ = (Σ a aᵀ)⁻¹ per face
        self.a0 = sum(dk * tk[cf] for dk, tk in zip(d, self.t1))
        self.a1 = sum(dk * tk[cf] for dk, tk in zip(d, self.t2))
        s00, s01, s11 = self.sum(self.a0**2), self.sum(self.a0 * self.a1), self.sum(self.a1**2)
        det = s00 * s11 - s01**2
        self.invertible = det > 0
        det = np.where(self.invertible, det, 1.0)
        self.i00, self.i01, self.i11 = s11 / det, -s01 / det, s00 / det
        if rest_normals is not None:  # each rest corner normal in its face's rest frame (t1, t2, n)
            n = np.asarray(rest_normals, np.float64)
            self.coefficients = [sum(n[:, k, None] * v[k][cf] for k in range(3)) for v in (self.t1, self.t2, self.n0)]

    def _corners(self, frames):
        """[F, V, 3] -> x, y, z of every corner, each [corners, F]."""
        by_point = np.ascontiguousarray(np.moveaxis(frames, 0, -1))  # [V, 3, F]
        corners = by_point[self.indices]
        return [corners[:, k] for k in range(3)]

    def sum(self, values: np.ndarray) -> np.ndarray:
        """[corners, F] -> [faces, F]: the sum over each face's (consecutive) corners."""
        return np.add.reduceat(values, self.first, axis=0)

    def _normal(self, p):
        """Unit Newell normal ``Σ p_i × p_{i+1}`` of each face and its validity, from corner components."""
        q = [c[self.following] for c in p]
        area = [self.sum(p[1] * q[2] - p[2] * q[1]), self.sum(p[2] * q[0] - p[0] * q[2]),
                self.sum(p[0] * q[1] - p[1] * q[0])]
        length = np.sqrt(area[0] ** 2 + area[1] ** 2 + area[2] ** 2)
        valid = length > DEGENERATE_FACE * self.size
        return _unit(*area, valid), valid

    def _images(self, frames):
        """Images of the rest frame vectors ``t1, t2, n`` under each face's rotation: three component
        triples of [faces, F] (a degenerate face keeps its rest frame: the identity)."""
        cf = self.corner_face
        p = self._corners(frames)
        n1, ok1 = self._normal(p)
        u1, u2 = _tangents(*n1)
        # b = corner coordinates in the frame's tangent plane; Σ b aᵀ needs no centroid, as Σ a = 0
        b0 = sum(pk * uk[cf] for pk, uk in zip(p, u1))
        b1 = sum(pk * uk[cf] for pk, uk in zip(p, u2))
        h00, h01, h10, h11 = (self.sum(b * a) for b in (b0, b1) for a in (self.a0, self.a1))
        m00, m01 = h00 * self.i00 + h01 * self.i01, h00 * self.i01 + h01 * self.i11
        m10, m11 = h10 * self.i00 + h11 * self.i01, h10 * self.i01 + h11 * self.i11
        theta = np.arctan2(m10 - m01, m00 + m11)  # polar angle of M = H (A Aᵀ)⁻¹
        c, s = np.cos(theta), np.sin(theta)
        images = ([c * x + s * y for x, y in zip(u1, u2)], [c * y - s * x for x, y in zip(u1, u2)], list(n1))
        keep = ~(self.ok0 & ok1 & self.invertible)
        return [[np.where(keep, r, i) for r, i in zip(rest, image)]
                for rest, image in zip((self.t1, self.t2, self.n0), images)]

    def rotations(self, points) -> np.ndarray:
        """float64 [F, faces, 3, 3] (or [faces, 3, 3]): ``R = Σ image ⊗ rest`` over the frame vectors."""
        frames = np.asarray(points, dtype=np.float64)
        single = frames.ndim == 2
        images = self._images(frames[None] if single else frames)
        rotation = sum(np.stack(image, -1)[..., :, None] * np.stack(rest, -1)[..., None, :]
                       for image, rest in zip(images, (self.t1, self.t2, self.n0)))  # [faces, F, 3, 3]
        rotation = np.moveaxis(rotation, 1, 0)
        return rotation[0] if single else rotation

    def __call__(self, points) -> np.ndarray:
        """float32 [F, corners, 3] (or [corners, 3]) unit corner normals of ``points`` [F, V, 3] (zero
        where the rest normal is zero)."""
        frames = np.asarray(points)
        single = frames.ndim == 2
        frames = frames[None] if single else frames
        cf = self.corner_face
        out = np.empty((len(frames), len(cf), 3), dtype=np.float32)
        for start in range(0, len(frames), FRAMES_PER_BLOCK):  # bounds the float64 temporaries
            images = self._images(np.asarray(frames[start : start + FRAMES_PER_BLOCK], np.float64))
            # R_f(c) · n_c = α R t1 + β R t2 + γ R n
            n = [sum(k * image[axis][cf] for k, image in zip(self.coefficients, images)) for axis in range(3)]
            length = np.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
            inv = np.divide(1.0, length, out=np.zeros_like(length), where=length > 0)
            out[start : start + length.shape[1]] = np.stack([x * inv for x in n], -1).transpose(1, 0, 2)
        return out[0] if single else out


def face_rotations(rest_points, points, face_vertex_counts, face_vertex_indices) -> np.ndarray:
    """float64 [F, faces, 3, 3] (or [faces, 3, 3]): each face's rotation from the rest pose to each frame
    (module docstring); degenerate faces (in either pose) get the identity."""
    return CornerNormals(rest_points, face_vertex_counts, face_vertex_indices).rotations(points)


def carry_corner_normals(rest_points, points, face_vertex_counts, face_vertex_indices, rest_normals):
    """Face-corner normals of ``points``: each corner's rest normal rotated by its face's rotation.

    Args:
        rest_points: [V, 3]. points: [F, V, 3] or [V, 3].
        rest_normals: [len(face_vertex_indices), 3] faceVarying normals of the rest pose.
    Returns float32 [F, corners, 3] (or [corners, 3]) unit normals (zero where the rest normal is zero).
    For many calls on one mesh build a :class:`CornerNormals` once instead.
    """
    return CornerNormals(rest_points, face_vertex_counts, face_vertex_indices, rest_normals)(points)
