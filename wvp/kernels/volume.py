"""Signed volume kernels: per-triangle volume (thesis prism form and divergence form) and per-shell sums.

Winding: a triangle ``(a, b, c)`` is counter-clockwise seen from outside, so a closed shell has positive
volume. Open shells are closed virtually by cap triangles ``(centroid, loop[i+1], loop[i])`` whose first
slot is encoded as ``-(loop + 2)`` (see :class:`wvp.slots.BlockLayout`).
"""

import warp as wp

from ..tolerances import BLOCK_DIM
from . import KERNEL_OPTIONS
from .terms import cone_volume, prism_volume

wp.set_module_options(KERNEL_OPTIONS)

BLOCK = wp.constant(BLOCK_DIM)
FORM_PRISM = wp.constant(0)
FORM_CONE = wp.constant(1)


@wp.func
def slot_point(points: wp.array2d(dtype=wp.vec3), centroids: wp.array2d(dtype=wp.vec3), f: int, s: int) -> wp.vec3d:
    """Point of slot ``s`` in frame ``f``; a negative slot ``-(loop + 2)`` is that loop's centroid."""
    if s >= 0:
        return wp.vec3d(points[f, s])
    return wp.vec3d(centroids[f, -s - 2])


@wp.kernel
def loop_centroids(
    points: wp.array2d(dtype=wp.vec3),
    loop_offsets: wp.array(dtype=wp.int32),
    loop_members: wp.array(dtype=wp.int32),
    centroids: wp.array2d(dtype=wp.vec3),
):
    """centroids[f, loop] = mean of the points of that boundary loop (launch ``[frames, loops]``)."""
    f, loop = wp.tid()
    begin = loop_offsets[loop]
    end = loop_offsets[loop + 1]
    acc = wp.vec3d()
    for k in range(begin, end):
        acc += wp.vec3d(points[f, loop_members[k]])
    centroids[f, loop] = wp.vec3(acc / wp.float64(end - begin))


@wp.kernel
def shell_volume_sums(
    points: wp.array2d(dtype=wp.vec3),
    centroids: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    form: int,
    shell_count: int,
    volume: wp.array(dtype=wp.float64),
):
    """volume[f * shell_count + s] += Σ_t vol(t) over the (real and cap) triangles of shell s.

    Launch ``[frames, triangle_slots]`` with ``block_dim = BLOCK_DIM``; padding rows add zero. ``form`` is
    ``FORM_PRISM`` (Eq. 2.1) or ``FORM_CONE`` (apex ``origin[s]``). Terms are evaluated in float64 and
    reduced per block (``tile_sum``), one atomic per block.
    """
    f, t = wp.tid()
    tri = triangle_slots[t]
    shell = triangle_block_shell[t // BLOCK]
    v = wp.float64(0.0)
    if tri[1] >= 0:
        a = slot_point(points, centroids, f, tri[0])
        b = wp.vec3d(points[f, tri[1]])
        c = wp.vec3d(points[f, tri[2]])
        if form == FORM_PRISM:
            v = prism_volume(a, b, c)
        else:
            v = cone_volume(a, b, c, origin[shell])
    total = wp.tile_sum(wp.tile(v))
    wp.tile_atomic_add(volume, total, offset=f * shell_count + shell)
