"""Baseline kernels for the benchmark only: a straight port of the thesis design, one atomic per element.

Volume: one float64 ``atomic_add`` per triangle into one address per frame (the reduction the measuring kernels
replace with block reductions); normals: per-triangle vec3 atomics into the vertices; denominator: one
atomic per vertex into one address per frame. The terms are those of :mod:`wvp.kernels.terms`.
"""

import warp as wp

from . import KERNEL_OPTIONS
from .terms import cone_volume, gradient

wp.set_module_options(KERNEL_OPTIONS)


@wp.kernel
def atomic_volume(
    points: wp.array2d(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.vec3i),
    origin: wp.vec3d,
    volume: wp.array(dtype=wp.float64),
):
    """volume[f] += vol(t) for every triangle, one atomic each. Launch [frames, triangles]."""
    f, t = wp.tid()
    tri = triangles[t]
    v = cone_volume(wp.vec3d(points[f, tri[0]]), wp.vec3d(points[f, tri[1]]), wp.vec3d(points[f, tri[2]]), origin)
    wp.atomic_add(volume, f, v)


@wp.kernel
def atomic_normals(
    points: wp.array2d(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.vec3i),
    gradients: wp.array2d(dtype=wp.vec3),
):
    """gradients[f, v] += n_t / 6 for the three corners of every triangle. Launch [frames, triangles]."""
    f, t = wp.tid()
    tri = triangles[t]
    a = points[f, tri[0]]
    n = gradient(wp.cross(points[f, tri[1]] - a, points[f, tri[2]] - a))
    wp.atomic_add(gradients, f, tri[0], n)
    wp.atomic_add(gradients, f, tri[1], n)
    wp.atomic_add(gradients, f, tri[2], n)


@wp.kernel
def atomic_denominator(gradients: wp.array2d(dtype=wp.vec3), denominator: wp.array(dtype=wp.float64)):
    """denominator[f] += |g_v|², one atomic per vertex. Launch [frames, vertices]."""
    f, i = wp.tid()
    g = gradients[f, i]
    wp.atomic_add(denominator, f, wp.float64(wp.dot(g, g)))


@wp.kernel
def atomic_update(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    coefficient: wp.array(dtype=wp.float64),
):
    """p += c g and clear g for the next iteration. Launch [frames, vertices]."""
    f, i = wp.tid()
    points[f, i] = points[f, i] + wp.float32(coefficient[f]) * gradients[f, i]
    gradients[f, i] = wp.vec3()
