"""Vertex-major correction kernels: the wvp iteration on ``[slots, frames]`` arrays (the CUDA schedule for
large meshes; host side: :mod:`wvp.core.vertex_major`). The maths is that of :mod:`wvp.kernels.terms`
(docs/method.md §2–4); this module only decides which thread computes what.

Thread layout of a measuring pass. Thread ``(c, h)`` walks the ``CHUNK`` slots of chunk ``c`` for two frames
``s`` apart, ``fa`` and ``fa + s`` with ``s = 2**pair_shift`` (:func:`frame_pair`); on CUDA ``s = 32``, so a
warp is 64 frames of one vertex: its one-ring index loads are broadcasts serving two frames, each point load
reads 32 consecutive ``vec3``, and its loops never diverge. Each thread sums its chunk's volume terms in
registers and adds them with one float64 atomic per chunk and frame into the ``[frame, shell]`` cell. A
chunk never straddles two shells because every shell's slot run is a multiple of 256 long
(:class:`wvp.mesh.BlockLayout`); padded frame counts are multiples of ``2 s``. A block of
:data:`MEASURE_BLOCK_DIM` threads is the four chunks of one 256-slot layout block for the same 64 frames
(:func:`chunk_and_pair`), so neighbouring chunks' reads of the same point rows meet in the SM's L1.

Kernels:

- :func:`measure` / :func:`measure_radius`: gradients (stored in float16 as ``g / L²``, :func:`half3`), the
  ``[frame, shell]`` sums ``Σ (p - o)·g`` (3 Vol, Euler's identity) and ``Σ w |g|²``; the first pass also
  stores the clamp radii (``r / L``);
- :func:`volume`: the last pass, volume only, each triangle once;
- :func:`cap_terms`: the virtual caps' loop sums, a kernel apart so that the measuring passes do not carry
  float64 cap registers for meshes without boundaries;
- :func:`apply_step`: ``p + clamp(c w g)`` from the float16 direction and radius (the volume and step-size
  sums use the float32 gradients, so only a step's direction and clamp are rounded, relative 4.9e-4);
- :func:`measure_and_step` / :func:`volume_and_step`: one half of the frames measured and the other half
  stepped in one launch, blocks alternating, so the latency-bound pass and the bandwidth-bound step share
  the SMs.

The ring comes as ordered fans (``BlockLayout.ring``): each neighbour is read once and triangle
``(a, q_k, q_{k+1})`` has normal ``(q_k - a) × (q_{k+1} - a)``; an interior vertex of a closed mesh is one
closed fan, read without flags. Accuracy: edge vectors, cross products and each triangle's term ``(a - o)·n``
in float32, summed in float64: a volume is within ``tol.float32_volume`` of the float64 oracle. Design
choices and their measurements: docs/performance.md.
"""

import warp as wp

from ..mesh import RING_START
from .terms import (
    add_cap_terms,
    clamp_radius,
    denominator_term,
    fan_triangle,
    gradient,
    step,
    triangle_volume6,
)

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


# Point and ring reads of the measuring pass's inner loop. Warp's own ``a[i, j]`` wraps negative indices and
# widens each index to 64 bits on its own; these take indices that are non-negative by construction, so a read
# is one 32×32→64-bit multiply-add of the row plus the thread's column offset.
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


@wp.func_native(_COLUMN)
def column(points: wp.array2d(dtype=wp.vec3), j: int, f: int) -> wp.vec3:
    """``points[j, f]`` for ``j, f ≥ 0`` (no negative-index wrap)."""
    ...


@wp.func_native(_ENTRY)
def entry(values: wp.array(dtype=wp.int32), k: int) -> int:
    """``values[k]`` for ``k ≥ 0`` (no negative-index wrap)."""
    ...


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
def stepped(p: wp.vec3, g: wp.vec3h, r: wp.float16, w: float, step_size: float, length_scale: float) -> wp.vec3:
    """``p + u``, ``u = c w g`` clamped to the radius (:func:`wvp.kernels.terms.step`), from the stored
    float16 ``ĝ = g / L²`` and ``r̂ = r / L`` and ``step_size = c L``: ``u = L clamp(step_size w ĝ, r̂)``."""
    return p + length_scale * step(step_size, w, wp.vec3(g), float(r))


#: Slots a step thread of :func:`measure_and_step` moves (:func:`step_rows`).
STEP_ROWS = wp.constant(4)


@wp.func
def step_rows(
    i0: int,
    f: int,
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3h),
    coefficient: wp.array(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float32),
    radius: wp.array2d(dtype=wp.float16),
    chunk_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    length_scale: float,
    out: wp.array2d(dtype=wp.vec3),
):
    """:func:`apply_step` of slots ``i0 … i0 + 3`` (one chunk) at frame ``f``, every load before the first
    store so that the four rows' reads are in flight together."""
    step_size = wp.float32(coefficient[f * shell_count + chunk_shell[i0 // CHUNK]]) * length_scale
    wf = 0
    if weight.shape[1] > 1:
        wf = f
    p0 = column(points, i0 + 0, f)
    g0 = gradients[i0 + 0, f]
    r0 = radius[i0 + 0, f]
    w0 = weight[i0 + 0, wf]
    p1 = column(points, i0 + 1, f)
    g1 = gradients[i0 + 1, f]
    r1 = radius[i0 + 1, f]
    w1 = weight[i0 + 1, wf]
    p2 = column(points, i0 + 2, f)
    g2 = gradients[i0 + 2, f]
    r2 = radius[i0 + 2, f]
    w2 = weight[i0 + 2, wf]
    p3 = column(points, i0 + 3, f)
    g3 = gradients[i0 + 3, f]
    r3 = radius[i0 + 3, f]
    w3 = weight[i0 + 3, wf]
    if step_size != 0.0:
        p0 = stepped(p0, g0, r0, w0, step_size, length_scale)
        p1 = stepped(p1, g1, r1, w1, step_size, length_scale)
        p2 = stepped(p2, g2, r2, w2, step_size, length_scale)
        p3 = stepped(p3, g3, r3, w3, step_size, length_scale)
    out[i0, f] = p0
    out[i0 + 1, f] = p1
    out[i0 + 2, f] = p2
    out[i0 + 3, f] = p3


@wp.func
def block_role(t: int, measure_blocks: int, step_blocks: int):
    """Role of thread ``t`` of a fused launch (:func:`measure_and_step`): ``(measuring, index)``, ``index``
    the thread's place among the threads of its kind. Blocks of 128 alternate, measuring first, until the
    fewer kind runs out; the rest are of the other kind."""
    b = t >> 7
    both = wp.min(measure_blocks, step_blocks)
    measuring = measure_blocks > step_blocks
    index = b - both
    if b < 2 * both:
        measuring = (b & 1) == 0
        index = b >> 1
    return measuring, (index << 7) + (t & 127)


@wp.func
def step_thread(
    lane: int,
    step_offset: int,
    step_count: int,
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3h),
    coefficient: wp.array(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float32),
    radius: wp.array2d(dtype=wp.float16),
    chunk_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    length_scale: float,
    out: wp.array2d(dtype=wp.vec3),
):
    """Step thread ``lane`` of a fused launch: :func:`step_rows` of 4 slots at one frame of ``step_offset …
    + step_count`` (a warp is 32 consecutive frames)."""
    warp = lane >> 5
    columns = step_count >> 5
    row = warp / columns
    f = step_offset + ((warp - row * columns) << 5) + (lane & 31)
    step_rows(row * STEP_ROWS, f, points, gradients, coefficient, weight, radius, chunk_shell, shell_count,
              length_scale, out)


def _measure_pair(write_radius: bool):
    """The measuring pass of one chunk at two frames, with or without the clamp radius (a compile-time choice:
    the radius test inside the ring loop costs time in every pass that does not need it)."""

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
        radius_fraction: float,
        gradient_scale: float,
        gradients: wp.array2d(dtype=wp.vec3h),
        radius: wp.array2d(dtype=wp.float16),
        volume3: wp.array(dtype=wp.float64),
        denominator: wp.array(dtype=wp.float64),
    ):
        """Chunk ``c`` at frames ``fa`` and ``fb``: the gradients and the [frame, shell] sums (see
        :func:`measure`)."""
        wa = 0
        wb = 0
        if weight.shape[1] > 1:
            wa = fa
            wb = fb
        shell = chunk_shell[c]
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
            short_a = float(1.0e30)
            short_b = float(1.0e30)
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
                        if wp.static(write_radius):
                            short_a = wp.min(short_a, wp.length_sq(qa))
                            short_b = wp.min(short_b, wp.length_sq(qb))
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
                        if wp.static(write_radius):
                            short_a = wp.min(short_a, wp.length_sq(qa))
                            short_b = wp.min(short_b, wp.length_sq(qb))
                        prev_a = qa
                        prev_b = qb
            ga = gradient(na)
            gb = gradient(nb)
            gradients[i, fa] = half3(ga * gradient_scale)
            gradients[i, fb] = half3(gb * gradient_scale)
            den_a += denominator_term(weight[i, wa], ga)
            den_b += denominator_term(weight[i, wb], gb)
            if wp.static(write_radius):
                radius[i, fa] = wp.float16(wp.min(clamp_radius(short_a, radius_fraction), HALF_MAX))
                radius[i, fb] = wp.float16(wp.min(clamp_radius(short_b, radius_fraction), HALF_MAX))
        cell = fa * shell_count + shell
        wp.atomic_add(volume3, cell, vol_a / wp.float64(6.0))
        wp.atomic_add(denominator, cell, wp.float64(den_a))
        cell = fb * shell_count + shell
        wp.atomic_add(volume3, cell, vol_b / wp.float64(6.0))
        wp.atomic_add(denominator, cell, wp.float64(den_b))

    return wp.func(measure_pair, name="measure_radius_pair" if write_radius else "measure_pair")


def _measure_kernels(write_radius: bool):
    """The measuring pass (:func:`_measure_pair`) alone, and fused with a step: ``(measure, measure_and_step)``
    or, with ``write_radius``, ``(measure_radius, measure_radius_and_step)``."""
    pair_func = _measure_pair(write_radius)

    def measure(
        points: wp.array2d(dtype=wp.vec3),
        weight: wp.array2d(dtype=wp.float32),
        ring_offsets: wp.array(dtype=wp.int32),
        ring: wp.array(dtype=wp.int32),
        chunk_shell: wp.array(dtype=wp.int32),
        origin: wp.array(dtype=wp.vec3d),
        shell_count: int,
        radius_fraction: float,
        gradient_scale: float,
        frame_offset: int,
        frame_count: int,
        pair_shift: int,
        gradients: wp.array2d(dtype=wp.vec3h),
        radius: wp.array2d(dtype=wp.float16),
        volume3: wp.array(dtype=wp.float64),
        denominator: wp.array(dtype=wp.float64),
    ):
        """Gradients and the per-[frame, shell] sums of one measuring pass over frames ``frame_offset`` to
        ``frame_offset + frame_count``, two frames ``2**pair_shift`` apart per thread (:func:`frame_pair`).
        Launch 1-D, ``VolumeCorrector.measure_threads(frame_count)`` threads, block_dim
        :data:`MEASURE_BLOCK_DIM`.

        ``points``, ``gradients``, ``radius``: [slots, padded frames]; ``weight``: [slots, 1 or padded
        frames].
        Writes ``gradient_scale × g`` in float16 (:func:`half3`; ``VolumeCorrector`` passes ``1 / L²``);
        adds ``Σ (p - o)·g`` (3 Vol of the real triangles) to ``volume3[f * shell_count + s]`` and
        ``Σ w |g|²`` (float32 ``g``) to ``denominator`` (:func:`cap_terms` adds the virtual caps' sums).
        ``measure_radius`` (the first pass) also stores ``radius_fraction ×`` the shortest incident edge in
        float16, the clamp radius of the later steps (``VolumeCorrector`` passes the fraction over ``L``).
        """
        c, fa, fb, active = pass_thread(wp.tid(), frame_offset, frame_count, pair_shift)
        if active:
            pair_func(c, fa, fb, points, weight, ring_offsets, ring, chunk_shell, origin, shell_count,
                      radius_fraction, gradient_scale, gradients, radius, volume3, denominator)

    def measure_and_step(
        points: wp.array2d(dtype=wp.vec3),
        weight: wp.array2d(dtype=wp.float32),
        ring_offsets: wp.array(dtype=wp.int32),
        ring: wp.array(dtype=wp.int32),
        chunk_shell: wp.array(dtype=wp.int32),
        origin: wp.array(dtype=wp.vec3d),
        shell_count: int,
        radius_fraction: float,
        gradient_scale: float,
        frame_offset: int,
        frame_count: int,
        pair_shift: int,
        step_points: wp.array2d(dtype=wp.vec3),
        coefficient: wp.array(dtype=wp.float64),
        step_offset: int,
        step_count: int,
        length_scale: float,
        measure_blocks: int,
        step_blocks: int,
        gradients: wp.array2d(dtype=wp.vec3h),
        radius: wp.array2d(dtype=wp.float16),
        volume3: wp.array(dtype=wp.float64),
        denominator: wp.array(dtype=wp.float64),
        stepped: wp.array2d(dtype=wp.vec3),
    ):
        """:func:`measure` of frames ``frame_offset …`` and :func:`apply_step` of the other frames
        ``step_offset … + step_count`` (``step_points`` → ``stepped``, which may be the same array) in one
        launch of ``measure_blocks + step_blocks`` blocks of :data:`MEASURE_BLOCK_DIM` threads.

        The two kinds of block alternate until the fewer run out, so every SM runs both at once: the
        latency-bound measuring pass leaves DRAM bandwidth that the bandwidth-bound step uses. A step
        thread moves 4 slots of one frame (``measure_blocks = measure_threads / 128``,
        ``step_blocks = slots × step_count / 512``). The frame ranges must not overlap: the step reads the
        gradients and radii the measuring blocks write, of its own frames."""
        measuring, lane = block_role(wp.tid(), measure_blocks, step_blocks)
        if measuring:
            c, fa, fb, active = pass_thread(lane, frame_offset, frame_count, pair_shift)
            if active:
                pair_func(c, fa, fb, points, weight, ring_offsets, ring, chunk_shell, origin, shell_count,
                          radius_fraction, gradient_scale, gradients, radius, volume3, denominator)
        else:
            step_thread(lane, step_offset, step_count, step_points, gradients, coefficient, weight, radius,
                        chunk_shell, shell_count, length_scale, stepped)

    name = "measure_radius" if write_radius else "measure"
    return wp.kernel(measure, name=name), wp.kernel(measure_and_step, name=name + "_and_step")


@wp.func
def volume_pair(
    c: int,
    fa: int,
    fb: int,
    points: wp.array2d(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.vec3i),
    triangle_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    shell_count: int,
    volume3: wp.array(dtype=wp.float64),
):
    """Triangle chunk ``c`` (``CHUNK`` triangle slots) at frames ``fa`` and ``fb``: adds 3 × its real
    triangles' volume, ``1/2 Σ (a - o) · (b - a) × (c - a)``, to ``volume3`` (virtual cap and padding rows,
    column 0 negative, are skipped: :func:`cap_terms` adds the caps)."""
    shell = triangle_shell[c >> 2]  # 4 chunks to a 256-triangle block
    o = wp.vec3(origin[shell])
    vol_a = wp.float64(0.0)
    vol_b = wp.float64(0.0)
    start = c * CHUNK
    for k in range(start, start + CHUNK):
        t = triangles[k]
        if t[0] >= 0:
            vol_a += triangle_volume6(column(points, t[0], fa), column(points, t[1], fa), column(points, t[2], fa), o)
            vol_b += triangle_volume6(column(points, t[0], fb), column(points, t[1], fb), column(points, t[2], fb), o)
    wp.atomic_add(volume3, fa * shell_count + shell, vol_a * wp.float64(0.5))
    wp.atomic_add(volume3, fb * shell_count + shell, vol_b * wp.float64(0.5))


@wp.kernel
def volume(
    points: wp.array2d(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.vec3i),
    triangle_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    shell_count: int,
    frame_offset: int,
    frame_count: int,
    pair_shift: int,
    volume3: wp.array(dtype=wp.float64),
):
    """The last measuring pass, volume only: 3 Vol of the real triangles into ``volume3`` (as
    :func:`measure`), each triangle once. Launch 1-D, ``VolumeCorrector.volume_threads(frame_count)``
    threads, block_dim :data:`MEASURE_BLOCK_DIM`; ``triangles`` vec3i [triangle slots]
    (``BlockLayout.triangle_slots``), ``triangle_shell`` [triangle slots / 256]."""
    c, fa, fb, active = pass_thread(wp.tid(), frame_offset, frame_count, pair_shift)
    if active:
        volume_pair(c, fa, fb, points, triangles, triangle_shell, origin, shell_count, volume3)


@wp.kernel
def volume_and_step(
    points: wp.array2d(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.vec3i),
    triangle_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    shell_count: int,
    frame_offset: int,
    frame_count: int,
    pair_shift: int,
    weight: wp.array2d(dtype=wp.float32),
    chunk_shell: wp.array(dtype=wp.int32),
    gradients: wp.array2d(dtype=wp.vec3h),
    radius: wp.array2d(dtype=wp.float16),
    step_points: wp.array2d(dtype=wp.vec3),
    coefficient: wp.array(dtype=wp.float64),
    step_offset: int,
    step_count: int,
    length_scale: float,
    measure_blocks: int,
    step_blocks: int,
    volume3: wp.array(dtype=wp.float64),
    stepped: wp.array2d(dtype=wp.vec3),
):
    """:func:`volume` of frames ``frame_offset …`` and the step of the other frames in one launch, as
    :func:`measure_and_step`."""
    measuring, lane = block_role(wp.tid(), measure_blocks, step_blocks)
    if measuring:
        c, fa, fb, active = pass_thread(lane, frame_offset, frame_count, pair_shift)
        if active:
            volume_pair(c, fa, fb, points, triangles, triangle_shell, origin, shell_count, volume3)
    else:
        step_thread(lane, step_offset, step_count, step_points, gradients, coefficient, weight, radius,
                    chunk_shell, shell_count, length_scale, stepped)


@wp.kernel
def cap_terms(
    points: wp.array2d(dtype=wp.vec3),
    cap_slots: wp.array(dtype=wp.int32),
    loop_next: wp.array(dtype=wp.int32),
    slot_loop: wp.array(dtype=wp.int32),
    chunk_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    frame_offset: int,
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
):
    """The virtual caps' sums of a measuring pass: boundary slot ``cap_slots[b]`` adds its terms to
    ``loop_sum`` / ``loop_cross`` ([frames, loops]) at frame ``frame_offset + f``. Launch [boundary slots,
    frames measured].

    A kernel of its own, not a branch of :func:`measure`: float64 cap sums there would hold registers in
    every thread of every mesh, boundary or not."""
    b, t = wp.tid()
    f = frame_offset + t
    s = cap_slots[b]
    add_cap_terms(loop_sum, loop_cross, f, slot_loop[s], points[s, f], points[loop_next[s], f],
                  origin[chunk_shell[s // CHUNK]])


#: Threads per block of the measuring passes: four warps, the four chunks of one 256-slot block
#: (:func:`chunk_and_pair`).
MEASURE_BLOCK_DIM = 128

measure, measure_and_step = _measure_kernels(False)
measure_radius, measure_radius_and_step = _measure_kernels(True)


@wp.kernel
def apply_step(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3h),
    coefficient: wp.array(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float32),
    radius: wp.array2d(dtype=wp.float16),
    chunk_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    length_scale: float,
    points_out: wp.array2d(dtype=wp.vec3),
):
    """``points_out = p + u``, ``u = c w g`` with ``|u|`` clamped to the radius (may be in place), from the
    stored float16 ``g / L²`` and ``r / L`` (``length_scale = L``): ``u = L clamp((c L) w ĝ, r̂)``.
    Launch [slots, padded frames], one element a thread; arrays as in :func:`measure`."""
    i, f = wp.tid()
    step_size = wp.float32(coefficient[f * shell_count + chunk_shell[i // CHUNK]]) * length_scale
    wf = 0
    if weight.shape[1] > 1:
        wf = f
    p = points[i, f]
    if step_size != 0.0:
        p = stepped(p, gradients[i, f], radius[i, f], weight[i, wf], step_size, length_scale)
    points_out[i, f] = p


@wp.kernel
def frame_major_points(
    slots: wp.array2d(dtype=wp.vec3),
    out: wp.array2d(dtype=wp.vec3),
):
    """``out[f, s] = slots[s, f]``: the frame-major copy the deformation-gradient kernels read.
    Launch [frames, slots]."""
    f, s = wp.tid()
    out[f, s] = slots[s, f]
