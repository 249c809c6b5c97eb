"""Normal and volume-gradient kernels (thesis §2.1.3, §2.3).

Face normal ``n_t = (b - a) × (c - a)`` (length = 2·area, outward for counter-clockwise triangles).
Vertex normal ``n_v = normalize(Σ_{t∋v} n_t)``; volume gradient ``g_v = ∂Vol/∂v = 1/6 Σ_{t∋v} n_t``
(real triangles only: virtual caps never contribute). Hence ``n_v ∥ g_v`` and ``⟨n_v, g_v⟩ = |g_v|``.
The one-ring comes from the slot incidence CSR: for slot ``a`` in triangle ``(a, b, c)`` the pair
``(b, c)``.
"""

import warp as wp

from ..tolerances import BLOCK_DIM
from . import KERNEL_OPTIONS
from .terms import gradient

wp.set_module_options(KERNEL_OPTIONS)

BLOCK = wp.constant(BLOCK_DIM)


@wp.func
def ring_normal_sum(
    points: wp.array2d(dtype=wp.vec3),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_pairs: wp.array(dtype=wp.vec2i),
    f: int,
    i: int,
) -> wp.vec3:
    """Σ_{t∋i} n_t for slot ``i`` of frame ``f`` (zero for a padding slot)."""
    p = points[f, i]
    n = wp.vec3()
    for k in range(incidence_offsets[i], incidence_offsets[i + 1]):
        pair = incidence_pairs[k]
        n += wp.cross(points[f, pair[0]] - p, points[f, pair[1]] - p)
    return n


@wp.kernel
def vertex_normals(
    points: wp.array2d(dtype=wp.vec3),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_pairs: wp.array(dtype=wp.vec2i),
    normals: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
):
    """normals[f, i] = n_v (unit, zero if the ring sum is zero), gradients[f, i] = g_v. Launch [frames, slots]."""
    f, i = wp.tid()
    n = ring_normal_sum(points, incidence_offsets, incidence_pairs, f, i)
    length = wp.length(n)
    unit = wp.vec3()
    if length > 0.0:
        unit = n / length
    normals[f, i] = unit
    gradients[f, i] = gradient(n)


@wp.kernel
def paper_normals(
    points: wp.array2d(dtype=wp.vec3),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_pairs: wp.array(dtype=wp.vec2i),
    block_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    normals: wp.array2d(dtype=wp.vec3),
    normal_dot_gradient: wp.array2d(dtype=wp.float32),
    denominator: wp.array(dtype=wp.float64),
):
    """The thesis's per-vertex quantities, literally: ``n_v``, ``g_v`` and ``⟨n_v, g_v⟩`` (Eq. 2.3).

    Writes n_v and ⟨n_v, g_v⟩, and adds ``Σ_v ⟨n_v, g_v⟩²`` per shell into ``denominator[f * shell_count + s]``
    (unweighted, as Eq. 3.4 prints it). Launch [frames, slots], block_dim BLOCK_DIM.
    """
    f, i = wp.tid()
    n = ring_normal_sum(points, incidence_offsets, incidence_pairs, f, i)
    length = wp.length(n)
    unit = wp.vec3()
    if length > 0.0:
        unit = n / length
    g = gradient(n)
    ndg = wp.dot(unit, g)
    normals[f, i] = unit
    normal_dot_gradient[f, i] = ndg
    term = wp.float64(ndg) * wp.float64(ndg)
    total = wp.tile_sum(wp.tile(term))
    wp.tile_atomic_add(denominator, total, offset=f * shell_count + block_shell[i // BLOCK])
