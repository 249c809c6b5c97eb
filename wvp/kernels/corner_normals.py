"""Face-corner normals carried by their face's rotation (hard edges kept; see :mod:`wvp.normals`).

For face ``f`` of frame ``t`` with corners ``p_j`` (centroid ``c``), unit area normal
``n' = Σ (p_j − c) × (p_{j+1} − c) / |…|`` and tangent basis ``(u1, u2, n')`` (:func:`tangent_basis`):

    b_j = ((p_j − c)·u1, (p_j − c)·u2)            in-plane corner coordinates of the frame
    M   = (Σ_j b_j a_jᵀ) · (Σ_j a_j a_jᵀ)⁻¹        the in-plane least-squares deformation gradient
    θ   = atan2(M10 − M01, M00 + M11)             its polar angle
    R t1 = cos θ u1 + sin θ u2,  R t2 = cos θ u2 − sin θ u1,  R n = n'

``a_j`` are the rest corner coordinates in the rest basis ``(t1, t2, n)`` and ``(Σ a aᵀ)⁻¹`` their inverse,
both computed once on the host. A corner's rest normal ``α t1 + β t2 + γ n`` becomes
``α R t1 + β R t2 + γ R n``: at the rest pose the authored normal, under a rigid motion its rotation, and a
face's own normal maps exactly onto ``n'``. A face degenerate in either pose (area below
``degenerate × Σ_j |a_j|²``, or a singular ``Σ a aᵀ``) keeps its rest normals. Winding does not matter:
rest and frame normals come from the same corner order.
"""

import warp as wp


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
