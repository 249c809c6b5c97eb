"""Raw element reads (and one write) for the hot loops (device functions only).

Warp's ``a[i, j]`` wraps negative indices and widens each index to 64 bits on its own, with each array's
strides, so a loop that reads several arrays of one shape at the same ``(row, column)`` pays for as many
address computations. Two kinds of read here, both for indices that are non-negative and in bounds by
construction (nothing checks them):

- strided (:func:`column`, :func:`entry`, :func:`float_ij`): any array, one 32×32→64-bit multiply-add per
  index onto the array's base;
- by element index (:func:`vec3_at`, :func:`half3_at`, :func:`float_at`, :func:`int_at`, :func:`vec3i_at`,
  :func:`store_float`, :func:`store_half3`): element ``e = row · a.shape[1] + column`` (:func:`element`) of
  a **contiguous** array, so reads of several arrays at one ``(row, column)`` share ``e`` and each is one
  multiply-add of ``e`` by the element size onto the base (``e`` an int32 below 2**31, which the schedules
  check when they allocate).
"""

import warp as wp

_COLUMN = """
    const char* row = reinterpret_cast<const char*>(points.data)
                      + size_t(unsigned(j)) * size_t(unsigned(points.strides[0]));
    const size_t col = size_t(unsigned(f)) * size_t(unsigned(points.strides[1]));
    return *reinterpret_cast<const wp::vec3*>(row + col);
"""
_ENTRY = """
    const char* base = reinterpret_cast<const char*>(values.data);
    return *reinterpret_cast<const int*>(base + size_t(unsigned(k)) * size_t(unsigned(values.strides[0])));
"""
_FLOAT_IJ = """
    const char* base = reinterpret_cast<const char*>(values.data);
    return *reinterpret_cast<const float*>(base + size_t(unsigned(i)) * size_t(unsigned(values.strides[0]))
                                           + size_t(unsigned(j)) * size_t(unsigned(values.strides[1])));
"""
_READ = """
    return reinterpret_cast<const {t}*>(values.data)[size_t(unsigned(e))];
"""


@wp.func_native(_COLUMN)
def column(points: wp.array2d(dtype=wp.vec3), j: int, f: int) -> wp.vec3:
    """``points[j, f]`` for ``j, f ≥ 0`` (no negative-index wrap)."""


@wp.func_native(_ENTRY)
def entry(values: wp.array(dtype=wp.int32), k: int) -> int:
    """``values[k]`` for ``k ≥ 0`` (no negative-index wrap)."""


@wp.func_native(_FLOAT_IJ)
def float_ij(values: wp.array2d(dtype=wp.float32), i: int, j: int) -> float:
    """``values[i, j]`` for ``i, j ≥ 0`` (no negative-index wrap; any strides, a transposed view too)."""


@wp.func_native(_READ.format(t="wp::vec3"))
def vec3_at(values: wp.array2d(dtype=wp.vec3), e: int) -> wp.vec3:
    """Element ``e`` (row-major) of the contiguous ``values``."""


@wp.func_native(_READ.format(t="wp::vec3h"))
def half3_at(values: wp.array2d(dtype=wp.vec3h), e: int) -> wp.vec3h:
    """Element ``e`` (row-major) of the contiguous ``values``."""


@wp.func_native(_READ.format(t="float"))
def float_at(values: wp.array2d(dtype=wp.float32), e: int) -> float:
    """Element ``e`` (row-major) of the contiguous ``values``."""


@wp.func_native(_READ.format(t="int"))
def int_at(values: wp.array2d(dtype=wp.int32), e: int) -> int:
    """Element ``e`` (row-major) of the contiguous ``values``."""


@wp.func_native(_READ.format(t="wp::vec3i"))
def vec3i_at(values: wp.array(dtype=wp.vec3i), e: int) -> wp.vec3i:
    """Element ``e`` of the contiguous 1-D ``values`` (a triangle's three slots)."""


@wp.func_native("""
    reinterpret_cast<float*>(values.data)[size_t(unsigned(e))] = value;
""")
def store_float(values: wp.array2d(dtype=wp.float32), e: int, value: float):
    """Write ``value`` to element ``e`` (row-major) of the contiguous ``values``."""


@wp.func_native("""
    reinterpret_cast<wp::vec3h*>(values.data)[size_t(unsigned(e))] = value;
""")
def store_half3(values: wp.array2d(dtype=wp.vec3h), e: int, value: wp.vec3h):
    """Write ``value`` to element ``e`` (row-major) of the contiguous ``values``."""


@wp.func
def element(row: int, column: int, columns: int) -> int:
    """``row · columns + column``: the element index of ``(row, column)`` in a contiguous ``[·, columns]``
    array (int32: the schedules keep their buffers below 2**31 elements)."""
    return row * columns + column


@wp.func
def frame_index(frame_count: int, f: int) -> int:
    """Frame ``f``'s index along an axis of ``frame_count`` entries that holds either one entry a frame or a
    single entry shared by every frame (``frame_count`` 1: weights or a reference pose that the shot does not
    change): ``f``, or 0 for the shared entry."""
    if frame_count > 1:
        return f
    return 0
