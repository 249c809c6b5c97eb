"""Kernels moving points between the input point order and the padded slot layout, on the device.

``gather_slots``: ``slots[f, s] = points[f, point_of_slot[s]]`` (padding slots 0).
``scatter_displacement``: ``out[f, p] = points[f, p] + corrected[f, slot(p)] - slots[f, slot(p)]``, so every
copy of a welded vertex gets the same displacement; a point in no triangle (slot -1) is copied unchanged.
"""

import warp as wp

from . import KERNEL_OPTIONS

wp.set_module_options(KERNEL_OPTIONS)


@wp.func
def gathered_point(points: wp.array2d(dtype=wp.vec3), point_of_slot: wp.array(dtype=wp.int32), f: int, s: int):
    """The input point of slot ``s`` in frame ``f`` (zero for a padding slot)."""
    p = point_of_slot[s]
    if p >= 0:
        return points[f, p]
    return wp.vec3()


@wp.func
def displaced_point(
    points: wp.array2d(dtype=wp.vec3),
    slots: wp.array2d(dtype=wp.vec3),
    corrected: wp.array2d(dtype=wp.vec3),
    slot_of_point: wp.array(dtype=wp.int32),
    f: int,
    p: int,
):
    """Input point ``p`` moved by its slot's displacement (unchanged when it is in no triangle)."""
    s = slot_of_point[p]
    if s >= 0:
        return points[f, p] + (corrected[f, s] - slots[f, s])
    return points[f, p]


@wp.kernel
def gather_slots(
    points: wp.array2d(dtype=wp.vec3),
    point_of_slot: wp.array(dtype=wp.int32),
    slots: wp.array2d(dtype=wp.vec3),
):
    """Launch [frames, slots]."""
    f, s = wp.tid()
    slots[f, s] = gathered_point(points, point_of_slot, f, s)


@wp.kernel
def scatter_displacement(
    points: wp.array2d(dtype=wp.vec3),
    slots: wp.array2d(dtype=wp.vec3),
    corrected: wp.array2d(dtype=wp.vec3),
    slot_of_point: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=wp.vec3),
):
    """Launch [frames, points]."""
    f, p = wp.tid()
    out[f, p] = displaced_point(points, slots, corrected, slot_of_point, f, p)
