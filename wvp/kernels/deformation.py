"""Deformation-gradient kernels and the Frobenius weights (thesis §3.2–3.4, Eq. 3.1–3.3).

Per triangle, reference ``v1, v2, v3`` and deformed ``ṽ1, ṽ2, ṽ3``; a fourth vertex off the plane,
``v4 = v1 + (v2 - v1) × (v3 - v1) / sqrt(|(v2 - v1) × (v3 - v1)|)`` (Sumner & Popović 2004), gives the
frames ``V = [v2 - v1, v3 - v1, v4 - v1]`` (columns) and ``Ṽ`` likewise, and ``Q = Ṽ V⁻¹`` (Eq. 3.1).
A reference triangle with doubled area ≤ ``min_area`` has no ``Q``: the identity is used and counted.
Measures: ``‖Q‖_F`` (Eq. 3.2, paper) or the rotation-free strain ``‖QᵀQ - I‖_F`` (0 for rigid motion).
Vertex value: the mean over incident triangles (Eq. 3.3); weights: min–max over the frame's vertices,
then the complement ``1 - DGV`` ("maximum deformation → minimum participation") or the direct value.
"""

import warp as wp

from . import KERNEL_OPTIONS
from .access import entry, float_ij, frame_index
from .terms import (  # noqa: F401  (MEASURE_* re-exported for the host)
    MEASURE_FROBENIUS,
    MEASURE_STRAIN,
    deformation_weight,
    metric_deformation,
    reference_metric,
    triangle_gradient,
)

wp.set_module_options(KERNEL_OPTIONS)


@wp.kernel
def triangle_gradients(
    reference: wp.array2d(dtype=wp.vec3),
    points: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_of_slot: wp.array(dtype=wp.int32),
    min_area: float,
    gradients: wp.array2d(dtype=wp.mat33),
):
    """gradients[f, triangle] = Q for every real triangle. ``reference`` is [1 or frames, slots].
    Launch [frames, triangle_slots]."""
    f, t = wp.tid()
    out = triangle_of_slot[t]
    if out < 0:
        return
    fr = frame_index(reference.shape[0], f)
    gradients[f, out] = triangle_gradient(reference, points, fr, f, triangle_slots[t], min_area)


@wp.kernel
def reference_metrics(
    reference: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_of_slot: wp.array(dtype=wp.int32),
    min_area: float,
    metric: wp.array(dtype=wp.vec4),
):
    """metric[t] = :func:`~wvp.kernels.terms.reference_metric` of the reference triangle (frame 0 of
    ``reference``), computed once; the zero vector marks a degenerate (or padding / cap) triangle, whose Q is
    the identity. Launch [triangle_slots]."""
    t = wp.tid()
    metric[t] = wp.vec4()
    if triangle_of_slot[t] < 0:
        return
    tri = triangle_slots[t]
    metric[t] = reference_metric(reference[0, tri[0]], reference[0, tri[1]], reference[0, tri[2]], min_area)


@wp.func
def fixed_deformation(points: wp.array2d(dtype=wp.vec3), f: int, tri: wp.vec3i, metric: wp.vec4,
                      measure: int) -> float:
    """:func:`~wvp.kernels.terms.metric_deformation` of triangle ``tri`` at frame ``f`` of ``points``
    [frames, slots]."""
    return metric_deformation(points[f, tri[0]], points[f, tri[1]], points[f, tri[2]], metric, measure)


@wp.func
def slot_deformation(
    points: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_of_slot: wp.array(dtype=wp.int32),
    metric: wp.array(dtype=wp.vec4),
    measure: int,
    f: int,
    t: int,
) -> float:
    """:func:`fixed_deformation` of triangle slot ``t`` at frame ``f``; 0 for a padding slot."""
    if triangle_of_slot[t] < 0:
        return 0.0
    return fixed_deformation(points, f, triangle_slots[t], metric[t], measure)


@wp.kernel
def triangle_deformation_fixed(
    points: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_of_slot: wp.array(dtype=wp.int32),
    metric: wp.array(dtype=wp.vec4),
    measure: int,
    deformation: wp.array2d(dtype=wp.float32),
):
    """deformation[f, t] = DG_t against a fixed reference whose metric is precomputed (:func:`reference_metrics`;
    :func:`fixed_deformation`), 0 for padding slots. Launch [frames, triangle_slots]."""
    f, t = wp.tid()
    deformation[f, t] = slot_deformation(points, triangle_slots, triangle_of_slot, metric, measure, f, t)


@wp.kernel
def triangle_deformation(
    reference: wp.array2d(dtype=wp.vec3),
    first_reference: wp.array2d(dtype=wp.vec3),
    points: wp.array2d(dtype=wp.vec3),
    previous: int,
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_of_slot: wp.array(dtype=wp.int32),
    min_area: float,
    measure: int,
    deformation: wp.array2d(dtype=wp.float32),
    degenerate_count: wp.array(dtype=wp.int32),
):
    """deformation[f, t] = DG_t (Eq. 3.2) for real triangle slots (0 elsewhere). Launch [frames, triangle_slots].

    Reference pose: ``reference[0]`` (rest or a fixed frame), or with ``previous`` the previous input frame
    ``points[f - 1]`` (pose-to-pose), ``first_reference[0]`` for the chunk's first frame.
    """
    f, t = wp.tid()
    if triangle_of_slot[t] < 0:
        deformation[f, t] = 0.0
        return
    tri = triangle_slots[t]
    ra = reference[0, tri[0]]
    rb = reference[0, tri[1]]
    rc = reference[0, tri[2]]
    if previous != 0:
        ra = first_reference[0, tri[0]]
        rb = first_reference[0, tri[1]]
        rc = first_reference[0, tri[2]]
        if f > 0:
            ra = points[f - 1, tri[0]]
            rb = points[f - 1, tri[1]]
            rc = points[f - 1, tri[2]]
    metric = reference_metric(ra, rb, rc, min_area)
    if previous != 0 and metric[3] == 0.0:
        wp.atomic_add(degenerate_count, 0, 1)
    deformation[f, t] = metric_deformation(points[f, tri[0]], points[f, tri[1]], points[f, tri[2]], metric,
                                           measure)


@wp.func
def incident_means(
    deformation: wp.array2d(dtype=wp.float32),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_triangle: wp.array(dtype=wp.int32),
    fa: int,
    fb: int,
    i: int,
) -> wp.vec2:
    """Eq. 3.3: the means of DG_t over the triangles of slot ``i`` (which must have at least one) at frames
    ``fa`` and ``fb`` of ``deformation`` [frames, triangle slots] (any strides: the vertex-major schedule passes
    a transposed view)."""
    begin = entry(incidence_offsets, i)
    end = entry(incidence_offsets, i + 1)
    acc_a = float(0.0)
    acc_b = float(0.0)
    for k in range(begin, end):
        t = entry(incidence_triangle, k)
        acc_a += float_ij(deformation, fa, t)
        acc_b += float_ij(deformation, fb, t)
    count = float(end - begin)
    return wp.vec2(acc_a / count, acc_b / count)


@wp.func
def incident_mean(
    deformation: wp.array2d(dtype=wp.float32),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_triangle: wp.array(dtype=wp.int32),
    f: int,
    i: int,
) -> float:
    """:func:`incident_means` of slot ``i`` at the one frame ``f``."""
    return incident_means(deformation, incidence_offsets, incidence_triangle, f, f, i)[0]


@wp.kernel
def block_vertex_deformation(
    deformation: wp.array2d(dtype=wp.float32),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_triangle: wp.array(dtype=wp.int32),
    span: int,
    vertex_value: wp.array2d(dtype=wp.float32),
    frame_min: wp.array(dtype=wp.float32),
    frame_max: wp.array(dtype=wp.float32),
):
    """:func:`vertex_deformation` with one thread walking the ``span`` slots ``b · span …`` at frame ``f`` (a
    divisor of 256; the CPU walks a block of 256, CUDA a chunk of 64): DGV_v (Eq. 3.3) and one atomic min /
    max a thread into the frame's range. No tile operations: it is the CPU's block-serial launch (concurrent
    workers may run it) and the vertex-major schedule's (consecutive threads on consecutive frames, on
    ``[frames, …]`` views of its arrays). Launch [slots / span, frames];
    ``frame_min``, ``frame_max`` start at ±1e30."""
    b, f = wp.tid()
    lo = float(1.0e30)
    hi = float(-1.0e30)
    for i in range(b * span, (b + 1) * span):
        if incidence_offsets[i + 1] > incidence_offsets[i]:
            mean = incident_mean(deformation, incidence_offsets, incidence_triangle, f, i)
            vertex_value[f, i] = mean
            lo = wp.min(lo, mean)
            hi = wp.max(hi, mean)
    wp.atomic_min(frame_min, f, lo)
    wp.atomic_max(frame_max, f, hi)


@wp.kernel
def vertex_deformation(
    deformation: wp.array2d(dtype=wp.float32),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_triangle: wp.array(dtype=wp.int32),
    vertex_value: wp.array2d(dtype=wp.float32),
    frame_min: wp.array(dtype=wp.float32),
    frame_max: wp.array(dtype=wp.float32),
):
    """DGV_v = mean of DG_t over the triangles of v (Eq. 3.3), and its per-frame min and max (block-reduced;
    one atomic per block). Launch [frames, slots], block_dim BLOCK_DIM; frame_min/max start at ±1e30."""
    f, i = wp.tid()
    lo = float(1.0e30)
    hi = float(-1.0e30)
    if incidence_offsets[i + 1] > incidence_offsets[i]:
        mean = incident_mean(deformation, incidence_offsets, incidence_triangle, f, i)
        vertex_value[f, i] = mean
        lo = mean
        hi = mean
    tmin = wp.tile_min(wp.tile(lo))
    tmax = wp.tile_max(wp.tile(hi))
    if i % wp.block_dim() == 0:
        wp.atomic_min(frame_min, f, tmin[0])
        wp.atomic_max(frame_max, f, tmax[0])


@wp.kernel
def deformation_weights(
    vertex_value: wp.array2d(dtype=wp.float32),
    frame_min: wp.array(dtype=wp.float32),
    frame_max: wp.array(dtype=wp.float32),
    complement: int,
    min_range: float,
    mask: wp.array(dtype=wp.float32),
    weight: wp.array2d(dtype=wp.float32),
):
    """weight[f, v] = mask_v · (1 - x) (complement) or mask_v · x, x = min–max normalised DGV_v.


    A field whose range is at most ``min_range`` (DG is dimensionless) counts as constant: it carries no
    information and gives uniform weights (``mask_v``) with either weighting — the thesis's "constant field
    gives zeros", complemented — where min–max would blow the float32 noise of a rigid frame up to the full
    [0, 1]. Launch [frames, slots].
    """
    f, i = wp.tid()
    weight[f, i] = deformation_weight(vertex_value[f, i], frame_min[f], frame_max[f], complement, min_range) * mask[i]
