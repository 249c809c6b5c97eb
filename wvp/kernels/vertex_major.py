"""Vertex-major correction kernels: the wvp iteration on ``[slots, frames]`` arrays (the CUDA schedule).

Thread ``(c, f)`` walks the ``CHUNK`` slots of chunk ``c`` for frame ``f``, so the 32 threads of a warp
are 32 frames of the same vertex: their one-ring loads are one broadcast, their point loads one coalesced
run, their loops never diverge, and each thread sums its chunk's volume terms in registers — one float64
atomic per thread and chunk into its ``[frame, shell]`` cell, no block reduction. A chunk never straddles
two shells because every shell's slot run is a multiple of 256 long (:class:`wvp.mesh.BlockLayout`).

The maths is that of :mod:`wvp.kernels.correction`: gradient ``g = 1/6 Σ_t n_t`` over the one-ring, volume
by Euler's identity ``3 Vol = Σ_v (p_v - o) · g_v`` plus the virtual caps, step ``u = c w g`` clamped to
the radius. The ring comes as ordered fans (``BlockLayout.ring``): each neighbour is read once and
triangle ``(a, q_k, q_{k+1})`` has normal ``(q_k - a) × (q_{k+1} - a)``. Accuracy: edge vectors and cross
products in float32; each vertex's volume term is summed in float32 with an error-free (TwoSum)
compensation, then in float64 across vertices. Plain float32 sums of the six terms of a vertex err by
1.8e-8 of the volume on the regular 32×100 cylinder (its rings repeat the same rounding), a 128-triangle
pole by 1e-7; compensated, the error is that of the float32 cross products (≈ 5e-9).
"""

import warp as wp

from ..mesh import RING_START
from .correction import add_cap_terms, clamped

#: Slots per thread (a divisor of 256, so chunks never straddle a shell).
CHUNK = wp.constant(64)
RING_INDEX = wp.constant(RING_START - 1)


@wp.func
def two_sum_error(total: float, term: float, sum: float):
    """The rounding error of ``sum = total + term`` (Knuth's TwoSum, exact in float32 arithmetic)."""
    back = sum - total
    return (total - (sum - back)) + (term - back)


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


def _measure_kernel(write_radius: bool):
    """The measuring pass, with or without the clamp radius (a compile-time choice: the radius test inside the
    ring loop costs 14% of the pass on an H200)."""

    def measure(
        points: wp.array2d(dtype=wp.vec3),
        weight: wp.array2d(dtype=wp.float32),
        ring_offsets: wp.array(dtype=wp.int32),
        ring: wp.array(dtype=wp.int32),
        chunk_shell: wp.array(dtype=wp.int32),
        origin: wp.array(dtype=wp.vec3d),
        loop_next: wp.array(dtype=wp.int32),
        slot_loop: wp.array(dtype=wp.int32),
        shell_count: int,
        radius_fraction: float,
        gradients: wp.array2d(dtype=wp.vec3),
        radius: wp.array2d(dtype=wp.float32),
        volume3: wp.array(dtype=wp.float64),
        denominator: wp.array(dtype=wp.float64),
        loop_sum: wp.array2d(dtype=wp.vec3d),
        loop_cross: wp.array2d(dtype=wp.vec3d),
    ):
        """Gradients and the per-[frame, shell] sums of one measuring pass. Launch [slots / CHUNK, padded frames].

        ``points``, ``gradients``, ``radius``: [slots, padded frames]; ``weight``: [slots, 1 or padded frames].
        Writes ``g``; adds ``Σ (p - o)·g`` (= 3 Vol of the real triangles) to ``volume3[f * shell_count + s]``,
        ``Σ w |g|²`` to ``denominator``, and the boundary vertices' cap sums to ``loop_sum`` / ``loop_cross``
        ([padded frames, loops]). ``measure_radius`` (the first pass) also stores ``radius_fraction ×`` the
        shortest incident edge, the clamp radius of the later steps.
        """
        c, f = wp.tid()
        shell = chunk_shell[c]
        o = wp.vec3(origin[shell])  # one origin for every term of the shell, caps included
        od = wp.vec3d(o)
        wf = 0
        if weight.shape[1] > 1:
            wf = f
        vol = wp.float64(0.0)
        den = wp.float64(0.0)
        start = c * CHUNK
        for i in range(start, start + CHUNK):
            begin = ring_offsets[i]
            end = ring_offsets[i + 1]
            if end > begin:
                p = points[i, f]
                po = p - o
                n = wp.vec3()
                prev = wp.vec3()
                part = float(0.0)
                error = float(0.0)
                shortest = float(1.0e30)
                for k in range(begin, end):
                    e = ring[k]
                    j = e & RING_INDEX
                    q = points[j, f] - p
                    if j == e:
                        cr = wp.cross(prev, q)
                        n += cr
                        term = wp.dot(po, cr)
                        total = part + term
                        error += two_sum_error(part, term, total)
                        part = total
                    prev = q
                    if wp.static(write_radius):
                        shortest = wp.min(shortest, wp.length_sq(q))
                vol += wp.float64(part) + wp.float64(error)
                g = n * (1.0 / 6.0)
                gradients[i, f] = g
                den += wp.float64(weight[i, wf] * wp.dot(g, g))
                if wp.static(write_radius):
                    radius[i, f] = radius_fraction * wp.sqrt(shortest)
                nxt = loop_next[i]
                if nxt >= 0:
                    add_cap_terms(loop_sum, loop_cross, f, slot_loop[i], p, points[nxt, f], od)
        cell = f * shell_count + shell
        wp.atomic_add(volume3, cell, vol / wp.float64(6.0))
        wp.atomic_add(denominator, cell, den)

    return wp.kernel(measure, name="measure_radius" if write_radius else "measure")


measure = _measure_kernel(False)
measure_radius = _measure_kernel(True)


@wp.kernel
def apply_step(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    coefficient: wp.array(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float32),
    radius: wp.array2d(dtype=wp.float32),
    chunk_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    points_out: wp.array2d(dtype=wp.vec3),
):
    """``points_out = p + u``, ``u = c w g`` with ``|u|`` clamped to the radius (may be in place).
    Launch [slots / CHUNK, padded frames]; arrays as in :func:`measure`."""
    c, f = wp.tid()
    step = wp.float32(coefficient[f * shell_count + chunk_shell[c]])
    wf = 0
    if weight.shape[1] > 1:
        wf = f
    start = c * CHUNK
    for i in range(start, start + CHUNK):
        p = points[i, f]
        if step != 0.0:
            p = p + clamped((step * weight[i, wf]) * gradients[i, f], radius[i, f])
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
