"""Raw element reads for the hot loops of the triangle passes (device functions only).

Warp's ``a[i, j]`` wraps negative indices and widens each index to 64 bits on its own, with each array's
strides, so a loop that reads three arrays of one shape at the same ``(row, column)`` pays for three address
computations. These read element ``e = row · a.shape[1] + column`` of a **contiguous** 2-D array: the caller
forms ``e`` once (an int32 below 2**31, which the schedules check when they allocate) and each read is one
multiply-add of ``e`` by the element size onto the array's base. The indices must be non-negative and in
bounds; nothing here checks them.
"""

import warp as wp

_READ = """
    return reinterpret_cast<const {t}*>(values.data)[size_t(unsigned(e))];
"""


@wp.func_native(_READ.format(t="wp::vec3"))
def vec3_at(values: wp.array2d(dtype=wp.vec3), e: int) -> wp.vec3:
    """Element ``e`` (row-major) of the contiguous ``values``."""


@wp.func_native(_READ.format(t="wp::vec3h"))
def half3_at(values: wp.array2d(dtype=wp.vec3h), e: int) -> wp.vec3h:
    """Element ``e`` (row-major) of the contiguous ``values``."""


@wp.func_native(_READ.format(t="float"))
def float_at(values: wp.array2d(dtype=wp.float32), e: int) -> float:
    """Element ``e`` (row-major) of the contiguous ``values``."""


@wp.func_native(_READ.format(t="wp::vec3i"))
def vec3i_at(values: wp.array(dtype=wp.vec3i), e: int) -> wp.vec3i:
    """Element ``e`` of the contiguous 1-D ``values`` (a triangle's three slots)."""


@wp.func
def element(row: int, column: int, columns: int) -> int:
    """``row · columns + column``: the element index of ``(row, column)`` in a contiguous ``[·, columns]``
    array (int32: the schedules keep their buffers below 2**31 elements)."""
    return row * columns + column
