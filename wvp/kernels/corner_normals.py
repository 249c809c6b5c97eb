"""Face-corner normals carried by their face's rotation (hard edges kept; see :mod:`wvp.normals`).

For face ``f`` of frame ``t`` with corners ``p_j`` (centroid ``c``), unit area normal
``n' = Σ (p_j − c) × (p_{j+1} − c) / |…|`` and tangent basis ``(u1, u2, n')`` (:func:`tangent_basis`):

    b_j = ((p_j − c)·u1, (p_j − c)·u2)            in-plane corner coordinates of the frame
    M   = (Σ_j b_j a_jᵀ) · (Σ_j a_j a_jᵀ)⁻¹        the in-plane least-squares deformation gradient
    θ   = atan2(M10 − M01, M00 + M11)             its polar angle
    R t1 = cos θ u1 + sin θ u2,  R t2 = cos θ u2 − sin θ u1,  R n = n'

``a_j`` are the rest corner coordinates in the rest basis ``(t1, t2, n)`` and ``(Σ a aᵀ)⁻¹`` their inverse,
both computed once per mesh by :func:`rest_half`. A corner's rest normal ``α t1 + β t2 + γ n`` becomes
``α R t1 + β R t2 + γ R n``: at the rest pose the authored normal, under a rigid motion its rotation, and a
face's own normal maps exactly onto ``n'``. A face degenerate in either pose (area below
``degenerate × Σ_j |a_j|²``, or a singular ``Σ a aᵀ``) keeps its rest normals. Winding does not matter:
rest and frame normals come from the same corner order.
"""

import warp as wp

from . import KERNEL_OPTIONS

wp.set_module_options(KERNEL_OPTIONS)


@wp.func
def tangent_basis(n: wp.vec3) -> wp.mat33:
    """Columns ``(t1, t2, n)``, right-handed orthonormal, for unit ``n``: ``t1 = n × x̂`` (``n × ŷ`` where
    ``|n_x| > 0.9``), ``t2 = n × t1``."""
    axis = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(n[0]) > 0.9:
        axis = wp.vec3(0.0, 1.0, 0.0)
    t1 = wp.normalize(wp.cross(n, axis))
    t2 = wp.cross(n, t1)
    return wp.mat33(t1[0], t2[0], n[0], t1[1], t2[1], n[1], t1[2], t2[2], n[2])


@wp.func
def face_centre_and_area(points: wp.array2d(dtype=wp.vec3), corner_point: wp.array(dtype=wp.int32),
                         t: int, first: int, count: int):
    """Centroid ``c`` of a face's corners in frame ``t`` and ``Σ (p_j − c) × (p_{j+1} − c)`` (twice the
    area normal, in the corner winding)."""
    centre = wp.vec3()
    for j in range(count):
        centre += points[t, corner_point[first + j]]
    centre = centre / float(count)
    area = wp.vec3()
    for j in range(count):
        following = j + 1
        if following == count:
            following = 0
        area += wp.cross(points[t, corner_point[first + j]] - centre,
                         points[t, corner_point[first + following]] - centre)
    return centre, area


@wp.kernel
def rest_half(
    rest_points: wp.array2d(dtype=wp.vec3),
    corner_point: wp.array(dtype=wp.int32),
    face_first: wp.array(dtype=wp.int32),
    face_corners: wp.array(dtype=wp.int32),
    rest_normals: wp.array(dtype=wp.vec3),
    degenerate: float,
    rest_coordinates: wp.array(dtype=wp.vec2),
    rest_coefficients: wp.array(dtype=wp.vec3),
    rest_inverse: wp.array(dtype=wp.vec3),
    rest_basis: wp.array(dtype=wp.mat33),
    rest_size: wp.array(dtype=wp.float32),
):
    """The rest-pose inputs of :func:`carry_corner_normals` (its docstring) from ``rest_points`` [1, V] and
    the authored corner normals [corners]. A degenerate face (area below ``degenerate × Σ|a_j|²``, or a
    singular ``Σ a aᵀ``) gets a zero ``rest_inverse``. Launch [faces]."""
    face = wp.tid()
    first = face_first[face]
    count = face_corners[face]
    centre, area = face_centre_and_area(rest_points, corner_point, 0, first, count)
    size = wp.float32(0.0)
    for j in range(count):
        d = rest_points[0, corner_point[first + j]] - centre
        size += wp.dot(d, d)
    length = wp.length(area)
    n = wp.vec3(0.0, 0.0, 1.0)
    if length > degenerate * size:
        n = area / length
    basis = tangent_basis(n)
    t1 = wp.vec3(basis[0, 0], basis[1, 0], basis[2, 0])
    t2 = wp.vec3(basis[0, 1], basis[1, 1], basis[2, 1])
    s = wp.mat22()
    for j in range(count):
        d = rest_points[0, corner_point[first + j]] - centre
        a = wp.vec2(wp.dot(d, t1), wp.dot(d, t2))
        rest_coordinates[first + j] = a
        s += wp.outer(a, a)
        normal = rest_normals[first + j]
        rest_coefficients[first + j] = wp.vec3(wp.dot(normal, t1), wp.dot(normal, t2), wp.dot(normal, n))
    det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
    inverse = wp.vec3()
    if length > degenerate * size and det > 0.0:
        inverse = wp.vec3(s[1, 1] / det, -s[0, 1] / det, s[0, 0] / det)
    rest_inverse[face] = inverse
    rest_basis[face] = basis
    rest_size[face] = size


@wp.kernel
def carry_corner_normals(
    points: wp.array2d(dtype=wp.vec3),
    corner_point: wp.array(dtype=wp.int32),
    face_first: wp.array(dtype=wp.int32),
    face_corners: wp.array(dtype=wp.int32),
    rest_coordinates: wp.array(dtype=wp.vec2),
    rest_coefficients: wp.array(dtype=wp.vec3),
    rest_inverse: wp.array(dtype=wp.vec3),
    rest_basis: wp.array(dtype=wp.mat33),
    rest_size: wp.array(dtype=wp.float32),
    degenerate: float,
    normals: wp.array2d(dtype=wp.vec3),
):
    """normals[t, j] = the unit carried normal of corner ``j`` (zero where its rest normal is zero).

    points [frames, V]; corner_point [corners]: the point of each corner, faces' corners consecutive;
    face_first / face_corners [faces]; rest_coordinates [corners]: ``a_j``; rest_coefficients [corners]:
    ``(α, β, γ)``; rest_inverse [faces]: ``(Σaaᵀ)⁻¹`` as (i00, i01, i11), all zero for a degenerate rest
    face; rest_basis [faces]: columns ``(t1, t2, n)``; rest_size [faces]: ``Σ|a_j|²``.
    Launch [frames, faces].
    """
    t, face = wp.tid()
    first = face_first[face]
    count = face_corners[face]
    centre, area = face_centre_and_area(points, corner_point, t, first, count)
    inverse = rest_inverse[face]
    images = rest_basis[face]  # R = I: degenerate faces keep their rest normals
    length = wp.length(area)
    if inverse[0] + inverse[2] > 0.0 and length > degenerate * rest_size[face]:
        basis = tangent_basis(area / length)
        u1 = wp.vec3(basis[0, 0], basis[1, 0], basis[2, 0])
        u2 = wp.vec3(basis[0, 1], basis[1, 1], basis[2, 1])
        h = wp.mat22()
        for j in range(count):
            d = points[t, corner_point[first + j]] - centre
            h += wp.outer(wp.vec2(wp.dot(d, u1), wp.dot(d, u2)), rest_coordinates[first + j])
        m = h * wp.mat22(inverse[0], inverse[1], inverse[1], inverse[2])
        theta = wp.atan2(m[1, 0] - m[0, 1], m[0, 0] + m[1, 1])
        c = wp.cos(theta)
        s = wp.sin(theta)
        r1 = c * u1 + s * u2
        r2 = c * u2 - s * u1
        images = wp.mat33(r1[0], r2[0], basis[0, 2], r1[1], r2[1], basis[1, 2], r1[2], r2[2], basis[2, 2])
    for j in range(count):
        n = images * rest_coefficients[first + j]  # α R t1 + β R t2 + γ R n
        size = wp.length(n)
        unit = wp.vec3()
        if size > 0.0:
            unit = n / size
        normals[t, first + j] = unit
