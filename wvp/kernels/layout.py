"""Kernels moving points between the input point order and the padded slot layout, on the device, and the
one accessor of a per-slot vector in either of the slot layouts.

``gather_slots``: ``slots[f, s] = points[f, point_of_slot[s]]`` (padding slots 0).
``scatter_displacement``: ``out[f, p] = points[f, p] + corrected[f, slot(p)] - slots[f, slot(p)]``, so every
copy of a welded vertex gets the same displacement; a point in no triangle (slot -1) is copied unchanged.

Slot layouts of per-slot vectors (points, gradients): frame-major ``vec3`` / ``vec3h`` ``[frames, slots]``, or
the vertex-major schedule's component planes, float32 / float16 ``[3, slots, frames]``
(:mod:`wvp.kernels.vertex_major`). :func:`point_at` reads either as ``[frame, slot]``: a plane array is passed
as its transposed view ``[3, frames, slots]``, so the kernels that serve both layouts (the caps, the scatter)
take ``Any`` and are specialised per layout at launch.
"""

from typing import Any

import warp as wp


@wp.func
def point_at(a: wp.array2d(dtype=wp.vec3), f: int, s: int) -> wp.vec3:
    """Slot ``s`` at frame ``f`` of a frame-major ``vec3`` array."""
    return a[f, s]


@wp.func
def point_at(a: wp.array2d(dtype=wp.vec3h), f: int, s: int) -> wp.vec3:  # noqa: F811 (an overload)
    """Slot ``s`` at frame ``f`` of a frame-major ``vec3h`` array, in float32."""
    return wp.vec3(a[f, s])


@wp.func
def point_at(a: wp.array3d(dtype=wp.float32), f: int, s: int) -> wp.vec3:  # noqa: F811 (an overload)
    """Slot ``s`` at frame ``f`` of component planes seen as ``[3, frames, slots]``."""
    return wp.vec3(a[0, f, s], a[1, f, s], a[2, f, s])


@wp.func
def point_at(a: wp.array3d(dtype=wp.float16), f: int, s: int) -> wp.vec3:  # noqa: F811 (an overload)
    """Slot ``s`` at frame ``f`` of float16 component planes seen as ``[3, frames, slots]``, in float32."""
    return wp.vec3(float(a[0, f, s]), float(a[1, f, s]), float(a[2, f, s]))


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
    slots: Any,
    corrected: Any,
    slot_of_point: wp.array(dtype=wp.int32),
    f: int,
    p: int,
):
    """Input point ``p`` moved by its slot's displacement (unchanged when it is in no triangle); ``slots``,
    ``corrected`` in either slot layout (:func:`point_at`)."""
    s = slot_of_point[p]
    if s >= 0:
        return points[f, p] + (point_at(corrected, f, s) - point_at(slots, f, s))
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
    slots: Any,
    corrected: Any,
    slot_of_point: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=wp.vec3),
):
    """Launch [frames, points]; ``slots``, ``corrected`` in either slot layout (:func:`point_at`)."""
    f, p = wp.tid()
    out[f, p] = displaced_point(points, slots, corrected, slot_of_point, f, p)


for _slots in (wp.array2d(dtype=wp.vec3), wp.array3d(dtype=wp.float32)):  # the two slot layouts (point_at)
    wp.overload(scatter_displacement, {"slots": _slots, "corrected": _slots})
