"""Vertex-major correction kernels: the wvp iteration on ``[slots, frames]`` arrays (the CUDA schedule for
large meshes; host side: :mod:`wvp.core.vertex_major`). The maths is that of :mod:`wvp.kernels.terms`
(docs/method.md §2–4); this module only decides which thread computes what.

Thread layout of a measuring pass. Thread ``(c, h)`` walks the ``CHUNK`` slots of chunk ``c`` for two frames
``s`` apart, ``fa`` and ``fa + s`` with ``s = 2**pair_shift`` (:func:`frame_pair`); on CUDA ``s = 32``, so a
warp is 64 frames of one vertex: its one-ring index loads are broadcasts serving two frames, each point load
reads 32 consecutive ``vec3``, and its loops never diverge. Each thread sums its chunk's volume terms in
registers and adds them with one float64 atomic per chunk and frame into the ``[frame, shell]`` cell. A
chunk never straddles two shells because every shell's slot run is a multiple of 256 long
(:class:`wvp.slots.BlockLayout`); padded frame counts are multiples of ``2 s``. A block of
:data:`MEASURE_BLOCK_DIM` threads is the four chunks of one 256-slot layout block for the same 64 frames
(:func:`chunk_and_pair`), so neighbouring chunks' reads of the same point rows meet in the SM's L1.

Kernels:

- :func:`measure`: gradients (stored weighted in float16 as ``ĝ = w g / L²``, :func:`half3`), the
  ``[frame, shell]`` sums
  ``Σ (p - o)·g`` (3 Vol, Euler's identity) and ``Σ w |g|²``;
- :func:`volume`: the volume-only pass that checks a step (the gradients follow only for frames that step
  again); the virtual caps' loop sums are ``correction.cap_volume_terms``, a kernel apart so that the
  measuring pass does not carry float64 cap registers for meshes without boundaries;
- :func:`cubic`: the exact step's sums over the triangles along the stored direction ``d = L² ĝ`` (the
  direction :func:`apply_step` moves along, rounding included, so the step restores the volume it solved
  for), and the no-flip bounds; one thread a chunk of 64 triangle slots and a frame;
- :func:`apply_step`: ``p + t d``;
- :func:`triangle_deformation`, :func:`vertex_deformation`, :func:`deformation_weights`: the deformation
  method's weights against a fixed reference, vertex-major (no frame-major copy of the points, no transpose of
  the weights).

The ring comes as ordered fans (``BlockLayout.ring``): each neighbour is read once and triangle
``(a, q_k, q_{k+1})`` has normal ``(q_k - a) × (q_{k+1} - a)``; an interior vertex of a closed mesh is one
closed fan, read without flags. Accuracy: edge vectors, cross products and each triangle's term ``(a - o)·n``
in float32, summed in float64: a volume is within ``tol.float32_volume`` of the float64 oracle. Design
choices and their measurements: docs/performance.md.
"""

import warp as wp

from ..slots import RING_START
from . import KERNEL_OPTIONS, occupancy_kernel
from .access import (
    column,
    element,
    entry,
    float_at,
    float_ij,
    frame_index,
    half3_at,
    store_float,
    store_half3,
    vec3_at,
    vec3i_at,
)
from .correction import add_cubic, stage_cell, triangle_step_terms
from .deformation import incident_means
from .terms import (
    NO_REACH,
    deformation_weight,
    denominator_term,
    fan_triangle,
    gradient,
    metric_deformation,
    reach_bounds,
    triangle_volume6,
)

wp.set_module_options(KERNEL_OPTIONS)

#: Slots per thread (a divisor of 256, so chunks never straddle a shell).
CHUNK = wp.constant(64)
RING_INDEX = wp.constant(RING_START - 1)


@wp.kernel
def gather_points(
    points: wp.array2d(dtype=wp.vec3),
    point_of_slot: wp.array(dtype=wp.int32),
    slots: wp.array2d(dtype=wp.vec3),
):
    """``slots[s, f] = points[f, point_of_slot[s]]`` (zero for a padding slot or frame ≥ points' frames).
    Launch [slots, padded frames]."""
    s, f = wp.tid()
    p = point_of_slot[s]
    value = wp.vec3()
    if p >= 0 and f < points.shape[0]:
        value = points[f, p]
    slots[s, f] = value


@wp.kernel
def transpose_weights(
    weight: wp.array2d(dtype=wp.float32),
    out: wp.array2d(dtype=wp.float32),
):
    """``out[s, f] = weight[f, s]`` (zero for a padding frame). Launch [slots, padded frames]."""
    s, f = wp.tid()
    value = wp.float32(0.0)
    if f < weight.shape[0]:
        value = weight[f, s]
    out[s, f] = value


@wp.func
def frame_pair(h: int, pair_shift: int):
    """The first frame of pair ``h``: pairs ``(fa, fa + s)``, ``s = 2**pair_shift``, tile the frames in runs
    of ``2 s`` (padded frame counts are multiples of ``2 s``)."""
    return ((h >> pair_shift) << (pair_shift + 1)) + (h & ((1 << pair_shift) - 1))


@wp.func
def chunk_and_pair(t: int, pairs: int):
    """Chunk ``c`` and frame pair ``h`` of measuring thread ``t`` of a 1-D launch of
    ``rows / 2 × ceil(pairs / 32)`` threads (``VolumeCorrector.measure_threads``, ``volume_threads``): each
    group of four warps is the four chunks of one 256-slot block for the same 32 pairs; consecutive groups
    step through the pairs, then the blocks. ``h ≥ pairs`` past the last pair."""
    warp = t >> 5
    groups = (pairs + 31) >> 5
    group = warp >> 2
    block = group / groups
    return (block << 2) + (warp & 3), ((group - block * groups) << 5) + (t & 31)


@wp.func
def pass_thread(t: int, frame_offset: int, frame_count: int, pair_shift: int):
    """``(c, fa, fb, active)`` of measuring thread ``t`` over frames ``frame_offset … + frame_count``: its
    chunk, its two frames (:func:`chunk_and_pair`, :func:`frame_pair`), and whether it has a pair at all."""
    pairs = frame_count >> 1
    c, h = chunk_and_pair(t, pairs)
    fa = frame_offset + frame_pair(h, pair_shift)
    return c, fa, fa + (1 << pair_shift), h < pairs


#: Largest finite float16: stored gradients and radii saturate there rather than overflow to inf.
HALF_MAX = wp.constant(65504.0)


@wp.func
def half3(v: wp.vec3) -> wp.vec3h:
    """``v`` in float16, each component saturated to ±``HALF_MAX``."""
    return wp.vec3h(wp.float16(wp.clamp(v[0], -HALF_MAX, HALF_MAX)),
                    wp.float16(wp.clamp(v[1], -HALF_MAX, HALF_MAX)),
                    wp.float16(wp.clamp(v[2], -HALF_MAX, HALF_MAX)))


@wp.func
def measure_pair(
    c: int,
    fa: int,
    fb: int,
    points: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    ring_offsets: wp.array(dtype=wp.int32),
    ring: wp.array(dtype=wp.int32),
    chunk_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    shell_count: int,
    gradient_scale: float,
    gradients: wp.array2d(dtype=wp.vec3h),
    volume3: wp.array(dtype=wp.float64),
    denominator: wp.array(dtype=wp.float64),
):
    """Chunk ``c`` at frames ``fa`` and ``fb``: the gradients and the [frame, shell] sums (see
    :func:`measure`)."""
    wa = frame_index(weight.shape[1], fa)
    wb = frame_index(weight.shape[1], fb)
    shell = chunk_shell[c]
    frames = gradients.shape[1]
    o = wp.vec3(origin[shell])  # one origin for every term of the shell, caps included
    vol_a = wp.float64(0.0)
    vol_b = wp.float64(0.0)
    den_a = float(0.0)  # 64 terms of one chunk: float32 is ample for a step size
    den_b = float(0.0)
    start = c * CHUNK
    end = ring_offsets[start]
    for i in range(start, start + CHUNK):
        begin = end
        end = entry(ring_offsets, i + 1)
        pa = column(points, i, fa)
        pb = column(points, i, fb)
        po_a = pa - o
        po_b = pb - o
        na = wp.vec3()
        nb = wp.vec3()
        if begin < end:
            if entry(ring, begin) < RING_START:  # one closed fan q_0 .. q_{m-1}, closed by q_{m-1}
                last = entry(ring, end - 1)
                prev_a = column(points, last, fa) - pa
                prev_b = column(points, last, fb) - pb
                for k in range(begin, end):
                    j = entry(ring, k)
                    qa = column(points, j, fa) - pa
                    qb = column(points, j, fb) - pb
                    na, vol_a = fan_triangle(na, vol_a, prev_a, qa, po_a)
                    nb, vol_b = fan_triangle(nb, vol_b, prev_b, qb, po_b)
                    prev_a = qa
                    prev_b = qb
            else:  # fans q_0 | RING_START, q_1 .. q_m
                prev_a = wp.vec3()
                prev_b = wp.vec3()
                for k in range(begin, end):
                    e = entry(ring, k)
                    j = e & RING_INDEX
                    qa = column(points, j, fa) - pa
                    qb = column(points, j, fb) - pb
                    if j == e:
                        na, vol_a = fan_triangle(na, vol_a, prev_a, qa, po_a)
                        nb, vol_b = fan_triangle(nb, vol_b, prev_b, qb, po_b)
                    prev_a = qa
                    prev_b = qb
        ga = gradient(na)
        gb = gradient(nb)
        w_a = float_ij(weight, i, wa)
        w_b = float_ij(weight, i, wb)
        store_half3(gradients, element(i, fa, frames), half3(ga * (gradient_scale * w_a)))
        store_half3(gradients, element(i, fb, frames), half3(gb * (gradient_scale * w_b)))
        den_a += denominator_term(w_a, ga)
        den_b += denominator_term(w_b, gb)
    cell = fa * shell_count + shell
    wp.atomic_add(volume3, cell, vol_a / wp.float64(6.0))
    wp.atomic_add(denominator, cell, wp.float64(den_a))
    cell = fb * shell_count + shell
    wp.atomic_add(volume3, cell, vol_b / wp.float64(6.0))
    wp.atomic_add(denominator, cell, wp.float64(den_b))


@wp.kernel
def measure(
    points: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    ring_offsets: wp.array(dtype=wp.int32),
    ring: wp.array(dtype=wp.int32),
    chunk_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    shell_count: int,
    gradient_scale: float,
    frame_count: int,
    pair_shift: int,
    active: wp.array(dtype=wp.int32),
    gradients: wp.array2d(dtype=wp.vec3h),
    volume3: wp.array(dtype=wp.float64),
    denominator: wp.array(dtype=wp.float64),
):
    """Gradients and the per-[frame, shell] sums of one measuring pass over frames ``0 … frame_count``, two
    frames ``2**pair_shift`` apart per thread (:func:`frame_pair`). Launch 1-D,
    ``VertexMajor.measure_threads(frame_count)`` threads, block_dim :data:`MEASURE_BLOCK_DIM`.

    ``points``, ``gradients``: [slots, padded frames]; ``weight``: [slots, 1 or padded frames].
    Writes the weighted direction ``gradient_scale × w g`` in float16 (:func:`half3`; the host passes
    ``1 / L²``; ``gradients`` contiguous), which :func:`cubic` and :func:`apply_step` read without the
    weights; adds
    ``Σ (p - o)·g`` (3 Vol of the real triangles) to ``volume3[f * shell_count + s]`` and ``Σ w |g|²``
    (float32 ``g``) to ``denominator`` (``correction.cap_volume_terms`` adds the virtual caps' sums). A thread
    whose two frames' cells are both inactive does nothing.
    """
    c, fa, fb, has_pair = pass_thread(wp.tid(), 0, frame_count, pair_shift)
    if has_pair:
        shell = chunk_shell[c]
        if active[fa * shell_count + shell] == 0 and active[fb * shell_count + shell] == 0:
            return  # both frames converged: nothing to measure
        measure_pair(c, fa, fb, points, weight, ring_offsets, ring, chunk_shell, origin, shell_count,
                     gradient_scale, gradients, volume3, denominator)


@occupancy_kernel(4)  # at most 64 registers a thread
def cubic(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3h),
    reference: wp.array2d(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.vec3i),
    triangle_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    active: wp.array(dtype=wp.int32),
    coefficient: wp.array(dtype=wp.float64),
    stage: int,
    every_frame: int,
    shell_count: int,
    gradient_scale: float,
    cubic_sum: wp.array(dtype=wp.float64),
    bound_neg: wp.array(dtype=wp.float64),
    bound_pos: wp.array(dtype=wp.float64),
    factor: wp.array2d(dtype=wp.float32),
    flagged: wp.array(dtype=wp.int32),
    chunk_sums: wp.array2d(dtype=wp.vec4d),
    chunk_reach: wp.array2d(dtype=wp.float32),
    changed: wp.array2d(dtype=wp.int32),
):
    """``correction.cubic`` on [slots, padded frames] arrays (``factor`` too): triangle chunk ``c``
    (``CHUNK`` triangle slots, ``BlockLayout.triangle_slots``) at frame ``f``, directions
    ``d = gradient_scale · ĝ`` from the stored weighted ``ĝ = w g / L²`` (the host passes ``L²``),
    ``reference`` the input points. One atomic per sum, chunk and frame. ``points`` and ``gradients`` must be
    contiguous: a corner's two reads share one element index (:mod:`wvp.kernels.access`).

    Stage 0 keeps each chunk's sums and reach (``chunk_sums``, ``chunk_reach`` [triangle chunks, padded
    frames]); stage 1 recomputes only the chunks with a corner whose direction the safeguard scaled
    (``changed``, set by :func:`scale_directions` and cleared here) and adds the kept sums of the others,
    which are the same. Launch ``[triangle slots / CHUNK, padded frames]`` (consecutive threads are consecutive
    frames)."""
    c, f = wp.tid()
    shell = triangle_shell[c >> 2]  # 4 chunks to a 256-triangle block
    cell = f * shell_count + shell
    covered, stepping = stage_cell(stage, every_frame, active, flagged, cell)
    if not covered:
        return
    if stage == 1:
        if changed[c, f] == 0:
            kept = reach_bounds(chunk_reach[c, f], float(wp.sign(coefficient[cell])))
            add_cubic(cubic_sum, bound_neg, bound_pos, cell, chunk_sums[c, f], kept[0], kept[1])
            return
        changed[c, f] = 0
    o = origin[shell]
    t_lin = coefficient[cell]
    acc = wp.vec4d()
    reach = float(NO_REACH)
    frames = points.shape[1]
    start = c * CHUNK
    for k in range(start, start + CHUNK):
        tri = vec3i_at(triangles, k)
        if tri[0] >= 0:
            ia = tri[0]
            ib = tri[1]
            ic = tri[2]
            ea = element(ia, f, frames)
            eb = element(ib, f, frames)
            ec = element(ic, f, frames)
            terms, tri_reach, phi = triangle_step_terms(
                vec3_at(points, ea), vec3_at(points, eb), vec3_at(points, ec),
                wp.vec3(half3_at(gradients, ea)) * gradient_scale,
                wp.vec3(half3_at(gradients, eb)) * gradient_scale,
                wp.vec3(half3_at(gradients, ec)) * gradient_scale,
                reference, 0, f, ia, ib, ic, o, stepping, t_lin, every_frame)
            acc += terms
            reach = wp.min(reach, tri_reach)
            if stage == 0 and phi < 1.0:
                wp.atomic_min(factor, ia, f, phi)
                wp.atomic_min(factor, ib, f, phi)
                wp.atomic_min(factor, ic, f, phi)
                flagged[cell] = 1
    if stage == 0:
        chunk_sums[c, f] = acc
        chunk_reach[c, f] = reach
    bounds = reach_bounds(reach, float(wp.sign(t_lin)))
    add_cubic(cubic_sum, bound_neg, bound_pos, cell, acc, bounds[0], bounds[1])


@wp.kernel
def scale_directions(
    factor: wp.array2d(dtype=wp.float32),
    flagged: wp.array(dtype=wp.int32),
    chunk_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_triangle: wp.array(dtype=wp.int32),
    gradients: wp.array2d(dtype=wp.vec3h),
    changed: wp.array2d(dtype=wp.int32),
):
    """``ĝ *= factor`` and ``factor = 1`` again, [slots, padded frames], for the cells stage 0 flagged (no
    other factor was lowered): chunk ``c`` of ``CHUNK`` slots at frame ``f``; a thread of an unflagged cell
    reads nothing else. Marks the triangle chunks of each scaled slot's triangles ``changed`` [triangle
    chunks, padded frames] (the chunks :func:`cubic`'s stage 1 recomputes). Launch [slots / CHUNK, padded
    frames] (consecutive threads are consecutive frames)."""
    c, f = wp.tid()
    cell = f * shell_count + chunk_shell[c]
    if cell >= flagged.shape[0] or flagged[cell] == 0:
        return
    start = c * CHUNK
    for i in range(start, start + CHUNK):
        s = factor[i, f]
        if s < 1.0:
            gradients[i, f] = half3(wp.vec3(gradients[i, f]) * s)
            factor[i, f] = 1.0
            for k in range(incidence_offsets[i], incidence_offsets[i + 1]):
                changed[incidence_triangle[k] // CHUNK, f] = 1


@wp.kernel
def volume(
    points: wp.array2d(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.vec3i),
    triangle_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    shell_count: int,
    volume3: wp.array(dtype=wp.float64),
):
    """``correction.volume`` on [slots, padded frames] points: triangle chunk ``c`` at frame ``f`` adds 3 × its
    real triangles' volume (one atomic). Launch ``[triangle slots / CHUNK, padded frames]``."""
    c, f = wp.tid()
    shell = triangle_shell[c >> 2]
    o = wp.vec3(origin[shell])
    acc = wp.float64(0.0)
    start = c * CHUNK
    for k in range(start, start + CHUNK):
        t = triangles[k]
        if t[0] >= 0:
            acc += triangle_volume6(column(points, t[0], f), column(points, t[1], f), column(points, t[2], f), o)
    wp.atomic_add(volume3, f * shell_count + shell, acc * wp.float64(0.5))


#: Threads per block of the measuring passes: four warps, the four chunks of one 256-slot block
#: (:func:`chunk_and_pair`).
MEASURE_BLOCK_DIM = 128


@wp.kernel
def apply_step(
    reference: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3h),
    coefficient: wp.array(dtype=wp.float64),
    chunk_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    length_scale: float,
    from_input: int,
    points: wp.array2d(dtype=wp.vec3),
):
    """``points += t d`` in place, ``d = L² ĝ`` from the stored weighted float16 ``ĝ = w g / L²``
    (``length_scale = L``), computed as ``L ((t L) ĝ)``; with ``from_input`` (the first move)
    ``points = x + t d`` from the input ``reference`` ``x``, every element written (the input is not copied
    before the first pass). Launch [slots, padded frames], one element a thread; arrays as in :func:`measure`."""
    i, f = wp.tid()
    step_size = wp.float32(coefficient[f * shell_count + chunk_shell[i // CHUNK]]) * length_scale
    if from_input != 0:
        points[i, f] = reference[i, f] + length_scale * (step_size * wp.vec3(gradients[i, f]))
    elif step_size != 0.0:
        points[i, f] = points[i, f] + length_scale * (step_size * wp.vec3(gradients[i, f]))


@wp.kernel
def frame_major_points(
    slots: wp.array2d(dtype=wp.vec3),
    out: wp.array2d(dtype=wp.vec3),
):
    """``out[f, s] = slots[s, f]``: the frame-major copy the deformation-gradient kernels read.
    Launch [frames, slots]."""
    f, s = wp.tid()
    out[f, s] = slots[s, f]


# -- deformation weights against a fixed reference, consecutive threads on consecutive frames ----------------
# The maths is terms.metric_deformation, deformation.incident_means and terms.deformation_weight; the triangle
# pass and the vertex means take two frames a thread, as the measuring pass does.


@wp.kernel
def triangle_deformation(
    points: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_of_slot: wp.array(dtype=wp.int32),
    metric: wp.array(dtype=wp.vec4),
    measure: int,
    pair_shift: int,
    deformation: wp.array2d(dtype=wp.float32),
):
    """``deformation.triangle_deformation_fixed`` on vertex-major arrays: ``deformation[t, f]`` = DG_t at frame
    ``f`` (0 for padding and cap slots) for the ``CHUNK`` triangle slots of chunk ``c`` at the frame pair ``h``
    (:func:`frame_pair`: two frames ``2**pair_shift`` apart, whose loads are in flight together); ``points``
    [slots, padded frames] and ``deformation`` [triangle slots, padded frames], both contiguous
    (:mod:`.access`). Launch ``[triangle slots / CHUNK, padded frames / 2]`` (consecutive threads are
    consecutive frames)."""
    c, h = wp.tid()
    frames = points.shape[1]
    fa = frame_pair(h, pair_shift)
    fb = fa + (1 << pair_shift)
    for t in range(c * CHUNK, (c + 1) * CHUNK):
        value_a = float(0.0)
        value_b = float(0.0)
        if triangle_of_slot[t] >= 0:
            tri = vec3i_at(triangle_slots, t)
            m = metric[t]
            value_a = metric_deformation(vec3_at(points, element(tri[0], fa, frames)),
                                         vec3_at(points, element(tri[1], fa, frames)),
                                         vec3_at(points, element(tri[2], fa, frames)), m, measure)
            value_b = metric_deformation(vec3_at(points, element(tri[0], fb, frames)),
                                         vec3_at(points, element(tri[1], fb, frames)),
                                         vec3_at(points, element(tri[2], fb, frames)), m, measure)
        store_float(deformation, element(t, fa, frames), value_a)
        store_float(deformation, element(t, fb, frames), value_b)


@wp.kernel
def vertex_deformation(
    deformation: wp.array2d(dtype=wp.float32),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_triangle: wp.array(dtype=wp.int32),
    pair_shift: int,
    vertex_value: wp.array2d(dtype=wp.float32),
    frame_min: wp.array(dtype=wp.float32),
    frame_max: wp.array(dtype=wp.float32),
):
    """``deformation.block_vertex_deformation`` on vertex-major arrays: DGV_v (Eq. 3.3,
    ``deformation.incident_means``) of the ``CHUNK`` slots of chunk ``c`` at the frame pair ``h``
    (:func:`frame_pair`), and one atomic min / max a thread and frame into the frame's range (slots without
    triangles are left alone). ``deformation`` the [padded frames, triangle slots] view of the triangle pass's
    [triangle slots, padded frames] array; ``vertex_value`` [slots, padded frames], contiguous; ``frame_min``,
    ``frame_max`` start at ±1e30. Launch ``[slots / CHUNK, padded frames / 2]``."""
    c, h = wp.tid()
    fa = frame_pair(h, pair_shift)
    fb = fa + (1 << pair_shift)
    frames = vertex_value.shape[1]
    lo_a = float(1.0e30)
    hi_a = float(-1.0e30)
    lo_b = float(1.0e30)
    hi_b = float(-1.0e30)
    for i in range(c * CHUNK, (c + 1) * CHUNK):
        if entry(incidence_offsets, i + 1) > entry(incidence_offsets, i):
            means = incident_means(deformation, incidence_offsets, incidence_triangle, fa, fb, i)
            store_float(vertex_value, element(i, fa, frames), means[0])
            store_float(vertex_value, element(i, fb, frames), means[1])
            lo_a = wp.min(lo_a, means[0])
            hi_a = wp.max(hi_a, means[0])
            lo_b = wp.min(lo_b, means[1])
            hi_b = wp.max(hi_b, means[1])
    wp.atomic_min(frame_min, fa, lo_a)
    wp.atomic_max(frame_max, fa, hi_a)
    wp.atomic_min(frame_min, fb, lo_b)
    wp.atomic_max(frame_max, fb, hi_b)


@wp.kernel
def deformation_weights(
    vertex_value: wp.array2d(dtype=wp.float32),
    frame_min: wp.array(dtype=wp.float32),
    frame_max: wp.array(dtype=wp.float32),
    complement: int,
    min_range: float,
    mask: wp.array(dtype=wp.float32),
    frame_count: int,
    weight: wp.array2d(dtype=wp.float32),
):
    """``deformation.deformation_weights`` on contiguous [slots, padded frames] arrays for the ``CHUNK`` slots
    of chunk ``c`` at frame ``f``, 0 for the padding frames ``f ≥ frame_count``. Launch [slots / CHUNK, padded
    frames] (consecutive threads are consecutive frames)."""
    c, f = wp.tid()
    frames = weight.shape[1]
    lo = float(0.0)
    hi = float(0.0)
    if f < frame_count:
        lo = frame_min[f]
        hi = frame_max[f]
    for i in range(c * CHUNK, (c + 1) * CHUNK):
        e = element(i, f, frames)
        value = float(0.0)
        if f < frame_count:
            value = deformation_weight(float_at(vertex_value, e), lo, hi, complement, min_range) * mask[i]
        store_float(weight, e, value)
