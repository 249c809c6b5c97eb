"""Frame-major correction kernels: the measuring pass, the stop test, the exact step and the moves (method §3–4).

Every formula comes from :mod:`wvp.kernels.terms`. ``measure`` is the frame-major measuring pass over
``[frames, slots]``: each slot's gradient ``g = 1/6 Σ n_t`` from its one-ring and per ``[frame, shell]`` the
sums ``Σ (p - o)·g`` (= 3 Vol of the real triangles, Euler's identity for the degree-3 homogeneous volume:
``(a-o)·n_t = (b-o)·n_t = (c-o)·n_t``) and ``Σ w |g|²``, plus the virtual caps' loop sums. ``step_control``
turns the sums into the volume and the stop decision; ``cubic`` accumulates the exact cubic of the volume along
``d = w g`` with the no-flip bounds, ``cap_cubic`` the caps' share, and ``solve_step`` sets the step size ``t``
(:func:`wvp.kernels.terms.exact_step`); ``apply_step`` moves the points by ``t d`` (wvp mode) and
``paper_update`` by the thesis's Eq. 2.3 / 3.4 step.

A ``[frame, shell]`` cell ``f * shell_count + s`` indexes every per-cell array. ``pass_index[0]`` is the
number of the current measuring pass (0 first), kept on the device so that a CUDA graph can loop over passes.
"""

from typing import Any

import warp as wp

from ..tolerances import BLOCK_DIM, tol
from . import KERNEL_OPTIONS
from .access import frame_index
from .normals import BLOCK
from .terms import (
    FLOAT32_EPSILON,
    NO_REACH,
    add_cap_terms,
    cap_volume,
    cubic_cap,
    cubic_from_motion,
    denominator_term,
    exact_step,
    gradient,
    normal_motion,
    normal_resolved,
    paper_step,
    reach_bounds,
    reach_factor,
    side_reach,
    triangle_volume6,
)

wp.set_module_options(KERNEL_OPTIONS)

assert BLOCK_DIM == 256

#: The safeguard's margin (``tol.flip_margin``): a factor of the way to the step that would fold a triangle
#: (float32, as the per-triangle factors of ``terms.reach_factor``).
FLIP_MARGIN = wp.constant(float(tol.flip_margin))
#: The safeguard's horizon (``tol.flip_horizon``), in linear steps: no root is solved for a triangle that
#: provably cannot fold within it (``terms.side_reach``).
FLIP_HORIZON = wp.constant(wp.float64(tol.flip_horizon))

#: The exact step's sums per cell, ``cubic_sum[4 cell + q]``: ``(c₁, c₂, c₃, Σ|c₀|)`` (6 × the volume's
#: coefficients along ``d``, float64).
CUBIC_TERMS = wp.constant(4)


@wp.func
def stepped_point(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    f: int,
    wf: int,
    j: int,
    t: float,
) -> wp.vec3:
    """``p_j + t w_j g_j`` (``p_j`` when ``t = 0``)."""
    p = points[f, j]
    if t == 0.0:
        return p
    return p + (t * weight[wf, j]) * gradients[f, j]


@wp.kernel
def measure(
    points: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_pairs: wp.array(dtype=wp.vec2i),
    block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    loop_next: wp.array(dtype=wp.int32),
    slot_loop: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    shell_count: int,
    gradients: wp.array2d(dtype=wp.vec3),
    volume3: wp.array(dtype=wp.float64),
    denominator: wp.array(dtype=wp.float64),
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
):
    """One measuring pass for every frame at once. Launch ``[frames, slots]``, block_dim BLOCK_DIM.

    ``points`` vec3 [frames, slots]; ``weight`` [1 or frames, slots]. Writes the gradients ``g``; adds
    ``Σ (p - o)·g`` (3 Vol of the real triangles), ``Σ w |g|²`` into the cells and the per-[frame, loop] cap
    sums; cells with ``active = 0`` are skipped. The ring sum is float64, so the Euler-identity volume is as
    exact as a triangle sum.
    """
    f, i = wp.tid()
    shell = block_shell[i // BLOCK]
    cell = f * shell_count + shell
    wf = frame_index(weight.shape[0], f)
    p = points[f, i]
    n = wp.vec3d()
    begin = incidence_offsets[i]
    end = incidence_offsets[i + 1]
    if active[cell] == 0:
        end = begin
    for k in range(begin, end):
        pair = incidence_pairs[k]
        n += wp.cross(wp.vec3d(points[f, pair[0]] - p), wp.vec3d(points[f, pair[1]] - p))
    g = gradient(n)
    gradients[f, i] = wp.vec3(g)
    vol_term = wp.float64(0.0)
    den_term = wp.float64(0.0)
    if end > begin:
        o = origin[shell]
        vol_term = wp.dot(wp.vec3d(p) - o, g)
        den_term = denominator_term(wp.float64(weight[wf, i]), g)
        nxt = loop_next[i]
        if nxt >= 0:
            add_cap_terms(loop_sum, loop_cross, f, slot_loop[i], p, points[f, nxt], o)
    wp.tile_atomic_add(volume3, wp.tile_sum(wp.tile(vol_term)), offset=cell)
    wp.tile_atomic_add(denominator, wp.tile_sum(wp.tile(den_term)), offset=cell)


@wp.func
def input_point(reference: wp.array2d(dtype=wp.vec3), frame_major: int, f: int, i: int) -> wp.vec3:
    """Input point ``i`` at frame ``f`` of ``reference`` ([frames, slots] when ``frame_major``, else [slots,
    frames])."""
    if frame_major != 0:
        return reference[f, i]
    return reference[i, f]


@wp.func
def input_normal(reference: wp.array2d(dtype=wp.vec3), frame_major: int, f: int, ia: int, ib: int, ic: int,
                 stepping: int, same_as_input: int) -> wp.vec3:
    """The input triangle's normal ``(rb - ra) × (rc - ra)`` at frame ``f`` (:func:`input_point`) for
    :func:`triangle_step_terms`: read only for a ``stepping`` cell whose points are not the input
    (``same_as_input`` 0: after the first pass), zero otherwise, so the first pass's cubic reads no reference
    points."""
    if stepping == 0 or same_as_input != 0:
        return wp.vec3()
    ra = input_point(reference, frame_major, f, ia)
    return wp.cross(input_point(reference, frame_major, f, ib) - ra, input_point(reference, frame_major, f, ic) - ra)


@wp.func
def input_resolved(reference: wp.array2d(dtype=wp.vec3), frame_major: int, f: int, ia: int, ib: int,
                   ic: int) -> bool:
    """:func:`wvp.kernels.terms.normal_resolved` of the input triangle ``(ia, ib, ic)`` at frame ``f``, read
    from ``reference`` (:func:`input_point`). :func:`triangle_step_terms` calls it only where it found a bound,
    so the input points are loaded there, and no register holds them through the rest of the triangle's
    terms."""
    ra = input_point(reference, frame_major, f, ia)
    rb = input_point(reference, frame_major, f, ib)
    rc = input_point(reference, frame_major, f, ic)
    return normal_resolved(wp.cross(rb - ra, rc - ra), ra, rb, rc)


@wp.func
def step_reach(q0: float, q1: float, q2: float, t_lin: wp.float64, reference: wp.array2d(dtype=wp.vec3),
               frame_major: int, f: int, ia: int, ib: int, ic: int):
    """:func:`triangle_step_terms`' safeguard for a stepping cell, from the quadratic ``q0 + q1 t + q2 t²`` of
    the triangle's normal against its input normal: ``(reach, phi)``, the no-flip reach on the side of
    ``t_lin`` (:func:`side_reach`, horizon ``tol.flip_horizon × |t_lin|``; a reach nearer than the horizon
    only where the input triangle is resolved, :func:`input_resolved`) and the factor it allows its corners
    (:func:`reach_factor`)."""
    horizon = float(FLIP_HORIZON * wp.abs(t_lin))  # linear steps a cheap proof of no flip may cover
    reach = side_reach(q0, q1, q2, float(wp.sign(t_lin)), horizon)
    # a reach nearer than the horizon: a real one? (nested: Warp evaluates both operands of `and`)
    if reach < horizon:  # noqa: SIM102
        if not input_resolved(reference, frame_major, f, ia, ib, ic):  # collapsed in the input
            reach = float(NO_REACH)
    return reach, reach_factor(reach, t_lin, FLIP_MARGIN)


@wp.func
def triangle_step_terms(pa: wp.vec3, pb: wp.vec3, pc: wp.vec3, da: wp.vec3, db: wp.vec3, dc: wp.vec3,
                        reference: wp.array2d(dtype=wp.vec3), frame_major: int, f: int, ia: int, ib: int, ic: int,
                        o: wp.vec3d, stepping: int, t_lin: wp.float64, same_as_input: int):
    """One triangle's share of its shell's exact step along ``d``: ``(c₁, c₂, c₃, |c₀|)``
    (:func:`cubic_triangle`, points relative to ``o``; each triangle's terms in float32, as the measuring
    passes' volume terms, for the kernels to sum in float64); for a ``stepping`` shell also its no-flip reach
    on the step's side (the side of the linear step ``t_lin``; :func:`side_reach`, its horizon
    ``tol.flip_horizon × |t_lin|``) against the input triangle's normal (:func:`input_normal`: triangle
    ``(ia, ib, ic)`` of ``reference`` at frame ``f``), a reach nearer than the horizon only where the input
    triangle is resolved (:func:`input_resolved`), and the factor it allows its corners (:func:`reach_factor`);
    ``NO_REACH`` and 1 otherwise. A thread keeps the least reach of its triangles and turns it into the cell's
    bounds once (:func:`reach_bounds`). ``same_as_input``: the points are the input (the first pass), so its
    normal is the reference's and ``reference`` is read only for the resolution test. A cell that does not step
    (the first pass covers every cell for its float32 floor) needs ``|c₀|`` alone, formed as below, and gets
    only that."""
    o32 = wp.vec3(o)
    a = pa - o32
    reach = float(NO_REACH)
    phi = float(1.0)
    if stepping == 0:
        c0 = wp.dot(a, wp.cross((pb - o32) - a, (pc - o32) - a))
        return wp.vec4d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0), wp.float64(wp.abs(c0))), reach, phi
    n0, m1, m2 = normal_motion(a, pb - o32, pc - o32, da, db, dc)
    cubic = cubic_from_motion(a, da, n0, m1, m2)
    rn = input_normal(reference, frame_major, f, ia, ib, ic, stepping, same_as_input)
    if same_as_input:
        rn = n0  # the first pass measures the input itself
    reach, phi = step_reach(wp.dot(rn, n0), wp.dot(rn, m1), wp.dot(rn, m2), t_lin, reference, frame_major, f,
                            ia, ib, ic)
    return wp.vec4d(wp.float64(cubic[1]), wp.float64(cubic[2]), wp.float64(cubic[3]),
                    wp.float64(wp.abs(cubic[0]))), reach, phi


@wp.func
def add_cubic(cubic_sum: wp.array(dtype=wp.float64), bound_neg: wp.array(dtype=wp.float64),
              bound_pos: wp.array(dtype=wp.float64), cell: int, acc: wp.vec4d, low: wp.float64, high: wp.float64):
    """Add one thread's cubic sums ``acc`` and bounds ``(low, high)`` to its cell (one atomic each; none for a
    bound the thread did not find, ``∓1e300``, the value the cell starts from: most threads bound nothing,
    and a float64 atomic max / min is a compare-and-swap loop that thousands of threads would contend for)."""
    base = cell * CUBIC_TERMS
    for q in range(4):
        wp.atomic_add(cubic_sum, base + q, acc[q])
    if low > wp.float64(-1.0e300):
        wp.atomic_max(bound_neg, cell, low)
    if high < wp.float64(1.0e300):
        wp.atomic_min(bound_pos, cell, high)


@wp.func
def stage_cell(stage: int, every_frame: int, active: wp.array(dtype=wp.int32), flagged: wp.array(dtype=wp.int32),
               cell: int):
    """Whether a cubic launch of ``stage`` covers ``cell`` and whether that cell steps: stage 0 every
    stepping cell (and with ``every_frame`` every cell: the first pass's floors), stage 1 the cells whose
    directions stage 0 scaled."""
    if stage == 0:
        return every_frame != 0 or active[cell] != 0, active[cell]
    return flagged[cell] != 0, 1


@wp.func
def lower_factors(factor: wp.array2d(dtype=wp.float32), flagged: wp.array(dtype=wp.int32), f: int, cell: int,
                  ia: int, ib: int, ic: int, phi: float):
    """Stage 0: lower the three corners' factors [frames, slots] to ``phi`` and flag the cell."""
    wp.atomic_min(factor, f, ia, phi)
    wp.atomic_min(factor, f, ib, phi)
    wp.atomic_min(factor, f, ic, phi)
    flagged[cell] = 1


@wp.kernel
def cubic(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    reference: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    active: wp.array(dtype=wp.int32),
    coefficient: wp.array(dtype=wp.float64),
    stage: int,
    every_frame: int,
    shell_count: int,
    cubic_sum: wp.array(dtype=wp.float64),
    bound_neg: wp.array(dtype=wp.float64),
    bound_pos: wp.array(dtype=wp.float64),
    factor: wp.array2d(dtype=wp.float32),
    flagged: wp.array(dtype=wp.int32),
):
    """The exact step's sums over the real triangles along ``d = w g``: ``cubic_sum[cell] += (c₁, c₂, c₃,
    Σ|c₀|)`` (block-reduced) and the cell's no-flip bounds (``bound_neg`` max, ``bound_pos`` min).

    Stage 0 (:func:`stage_cell`) also lowers the per-vertex ``factor`` [frames, slots] of the corners of
    triangles that would hold the linear step ``coefficient[cell]`` back and flags their cell; the host then
    clears the flagged cells' sums (``reset_flagged``), scales those directions (``scale_directions``) and
    runs stage 1 on them. ``reference``: the input points [frames, slots]. Launch
    ``[frames, triangle slots]``, block_dim BLOCK_DIM."""
    f, t = wp.tid()
    shell = triangle_block_shell[t // BLOCK]
    cell = f * shell_count + shell
    terms = wp.vec4d()
    reach = float(NO_REACH)
    tri = triangle_slots[t]
    covered, stepping = stage_cell(stage, every_frame, active, flagged, cell)
    if tri[0] >= 0 and covered:
        wf = frame_index(weight.shape[0], f)
        ia = tri[0]
        ib = tri[1]
        ic = tri[2]
        phi = float(1.0)
        terms, reach, phi = triangle_step_terms(
            points[f, ia], points[f, ib], points[f, ic], weight[wf, ia] * gradients[f, ia],
            weight[wf, ib] * gradients[f, ib], weight[wf, ic] * gradients[f, ic],
            reference, 1, f, ia, ib, ic, origin[shell], stepping, coefficient[cell], every_frame)
        if stage == 0 and phi < 1.0:
            lower_factors(factor, flagged, f, cell, ia, ib, ic, phi)
    base = cell * CUBIC_TERMS
    wp.tile_atomic_add(cubic_sum, wp.tile_sum(wp.tile(terms[0])), offset=base)
    wp.tile_atomic_add(cubic_sum, wp.tile_sum(wp.tile(terms[1])), offset=base + 1)
    wp.tile_atomic_add(cubic_sum, wp.tile_sum(wp.tile(terms[2])), offset=base + 2)
    wp.tile_atomic_add(cubic_sum, wp.tile_sum(wp.tile(terms[3])), offset=base + 3)
    bounds = reach_bounds(reach, float(wp.sign(coefficient[cell])))
    low = wp.tile_max(wp.tile(bounds[0]))
    high = wp.tile_min(wp.tile(bounds[1]))
    if t % wp.block_dim() == 0:
        wp.atomic_max(bound_neg, cell, low[0])
        wp.atomic_min(bound_pos, cell, high[0])


@wp.kernel
def reset_flagged(
    flagged: wp.array(dtype=wp.int32),
    cubic_sum: wp.array(dtype=wp.float64),
    bound_neg: wp.array(dtype=wp.float64),
    bound_pos: wp.array(dtype=wp.float64),
    any_flagged: wp.array(dtype=wp.int32),
):
    """Clear the cubic sums and bounds of the flagged cells before stage 1 accumulates them again along the
    scaled directions, and set ``any_flagged[0] = 1`` (zeroed before) where some cell is flagged: the
    scaled directions and stage 1 run only then. Launch ``[cells]``, after stage 0."""
    cell = wp.tid()
    if flagged[cell] != 0:
        for q in range(4):
            cubic_sum[cell * CUBIC_TERMS + q] = wp.float64(0.0)
        bound_neg[cell] = wp.float64(-1.0e300)
        bound_pos[cell] = wp.float64(1.0e300)
        any_flagged[0] = 1


@wp.kernel
def cap_cubic(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=Any),
    weight: wp.array2d(dtype=wp.float32),
    gradient_scale: float,
    cap_slots: wp.array(dtype=wp.int32),
    loop_next: wp.array(dtype=wp.int32),
    slot_loop: wp.array(dtype=wp.int32),
    slot_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    cap_sums: wp.array3d(dtype=wp.vec3d),
):
    """The caps' loop sums of the exact step along ``d = gradient_scale · w g``: for boundary slot
    ``cap_slots[k]`` at frame ``f``, ``cap_sums[f, loop] += (b − o, d, b_{i+1} × b_i,
    d_{i+1} × b_i + b_{i+1} × d_i, d_{i+1} × d_i)`` (points relative to ``o``). Arrays are indexed
    ``[frame, slot]`` (the vertex-major schedule passes transposed views); ``gradients`` vec3 or vec3h,
    ``weight`` [1 or frames, slots]. Launch ``[boundary slots, frames]``."""
    k, f = wp.tid()
    s = cap_slots[k]
    nxt = loop_next[s]
    loop = slot_loop[s]
    o = origin[slot_shell[s]]
    wf = frame_index(weight.shape[0], f)
    b = wp.vec3d(points[f, s]) - o
    bn = wp.vec3d(points[f, nxt]) - o
    d = wp.vec3d(wp.vec3(gradients[f, s]) * (gradient_scale * weight[wf, s]))
    dn = wp.vec3d(wp.vec3(gradients[f, nxt]) * (gradient_scale * weight[wf, nxt]))
    wp.atomic_add(cap_sums, f, loop, 0, b)
    wp.atomic_add(cap_sums, f, loop, 1, d)
    wp.atomic_add(cap_sums, f, loop, 2, wp.cross(bn, b))
    wp.atomic_add(cap_sums, f, loop, 3, wp.cross(dn, b) + wp.cross(bn, d))
    wp.atomic_add(cap_sums, f, loop, 4, wp.cross(dn, d))


@wp.kernel
def scale_directions(
    factor: wp.array2d(dtype=wp.float32),
    flagged: wp.array(dtype=wp.int32),
    block_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    gradients: wp.array2d(dtype=wp.vec3),
):
    """``g *= factor`` and ``factor = 1`` again [frames, slots] (the factors stage 0 of ``cubic`` lowered, only
    in the cells it flagged; the others read no factor): the step direction becomes ``factor · w g``. Launch
    [frames, slots]."""
    f, i = wp.tid()
    if flagged[f * shell_count + block_shell[i // BLOCK]] == 0:
        return
    s = factor[f, i]
    if s < 1.0:
        gradients[f, i] = gradients[f, i] * s
        factor[f, i] = 1.0


@wp.kernel
def volume(
    points: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    shell_count: int,
    volume3: wp.array(dtype=wp.float64),
):
    """A volume-only measuring pass (the passes after a step): ``volume3[cell] += 3 Vol`` of the real
    triangles, ``1/2 Σ (a - o)·(b - a) × (c - a)`` (block-reduced; ``cap_volume_terms`` adds the caps). Launch
    ``[frames, triangle slots]``, block_dim BLOCK_DIM."""
    f, t = wp.tid()
    shell = triangle_block_shell[t // BLOCK]
    tri = triangle_slots[t]
    v = wp.float64(0.0)
    if tri[0] >= 0:
        o = wp.vec3(origin[shell])
        v = triangle_volume6(points[f, tri[0]], points[f, tri[1]], points[f, tri[2]], o) * wp.float64(0.5)
    wp.tile_atomic_add(volume3, wp.tile_sum(wp.tile(v)), offset=f * shell_count + shell)


@wp.kernel
def cap_volume_terms(
    points: wp.array2d(dtype=wp.vec3),
    cap_slots: wp.array(dtype=wp.int32),
    loop_next: wp.array(dtype=wp.int32),
    slot_loop: wp.array(dtype=wp.int32),
    slot_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
):
    """The virtual caps' volume sums of a measuring pass (:func:`add_cap_terms`) for boundary slot
    ``cap_slots[k]`` at frame ``f``; ``points`` indexed [frame, slot] (the vertex-major schedule passes a
    transposed view). Launch ``[boundary slots, frames]``."""
    k, f = wp.tid()
    s = cap_slots[k]
    add_cap_terms(loop_sum, loop_cross, f, slot_loop[s], points[f, s], points[f, loop_next[s]],
                  origin[slot_shell[s]])


@wp.kernel
def linear_step(
    volume_now: wp.array(dtype=wp.float64),
    target: wp.array(dtype=wp.float64),
    denominator: wp.array(dtype=wp.float64),
    shell_count: int,
    active: wp.array(dtype=wp.int32),
    coefficient: wp.array(dtype=wp.float64),
):
    """wvp mode, after the stepping cells' gradients: ``coefficient = ΔV / Σ w |g|²`` (the linear step, which
    the safeguard's factors are measured against); a cell with nothing to move (``Σ w |g|² ≤ 0``) stops.
    Clears the denominator. Launch ``[frames, shells]``."""
    f, s = wp.tid()
    cell = f * shell_count + s
    den = denominator[cell]
    denominator[cell] = wp.float64(0.0)
    c = wp.float64(0.0)
    if active[cell] != 0:
        if den > wp.float64(0.0):
            c = (target[s] - volume_now[cell]) / den
        else:
            active[cell] = 0
    coefficient[cell] = c


@wp.kernel
def step_control(
    volume_sum: wp.array(dtype=wp.float64),
    denominator: wp.array(dtype=wp.float64),
    volume_scale: wp.float64,
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
    loop_offsets: wp.array(dtype=wp.int32),
    shell_loop_offsets: wp.array(dtype=wp.int32),
    loop_order: wp.array(dtype=wp.int32),
    use_loop_sums: int,
    target: wp.array(dtype=wp.float64),
    tolerance: wp.float64,
    floor: wp.array(dtype=wp.float64),
    stall_stop: int,
    pass_index: wp.array(dtype=wp.int32),
    iterations: int,
    shell_count: int,
    active: wp.array(dtype=wp.int32),
    previous_error: wp.array(dtype=wp.float64),
    coefficient: wp.array(dtype=wp.float64),
    volume_now: wp.array(dtype=wp.float64),
    volume_first: wp.array(dtype=wp.float64),
    iteration_count: wp.array(dtype=wp.int32),
    any_active: wp.array(dtype=wp.int32),
):
    """Per [frame, shell]: finish the volume of measuring pass ``k = pass_index[0]`` and decide whether to
    step again; for paper mode (``stall_stop = 0``) also set its ``c = ΔV / denominator`` and stop a cell
    whose denominator vanished (wvp mode: ``linear_step``).

    Launch ``[frames, shells]``. ``Vol = volume_scale · volume_sum`` plus, with ``use_loop_sums``, the cap
    volumes ``1/3 (Σ(b - o) / L) · (1/2 Σ b_{i+1} × b_i)``. A shell stops at
    ``|ΔV| / |V⁰| ≤ max(tolerance, floor)``, on pass ``iterations``, when the denominator vanishes, or
    (``stall_stop``, wvp mode) when the error did not fall. It zeroes the accumulators it read and sets
    ``any_active[0] = 1`` while some cell will step again (the host or a graph loop stops when it stays 0).
    """
    f, s = wp.tid()
    k = pass_index[0]
    cell = f * shell_count + s
    vol = volume_sum[cell] * volume_scale
    if use_loop_sums != 0:
        for q in range(shell_loop_offsets[s], shell_loop_offsets[s + 1]):
            loop = loop_order[q]
            count = wp.float64(loop_offsets[loop + 1] - loop_offsets[loop])
            vol += cap_volume(loop_sum[f, loop], loop_cross[f, loop], count)
            loop_sum[f, loop] = wp.vec3d()
            loop_cross[f, loop] = wp.vec3d()
    volume_sum[cell] = wp.float64(0.0)
    den = denominator[cell]
    if stall_stop == 0:  # wvp mode: linear_step reads and clears it
        denominator[cell] = wp.float64(0.0)
    volume_now[cell] = vol
    if k == 0:
        volume_first[cell] = vol
    dv = target[s] - vol
    err = wp.abs(dv) / wp.abs(target[s])
    act = active[cell]
    if act != 0:
        if err <= wp.max(tolerance, floor[cell]) or k >= iterations:
            act = 0
        if stall_stop == 0 and den <= wp.float64(0.0):  # paper mode; wvp checks it in linear_step
            act = 0
        if stall_stop != 0 and k > 0 and err >= previous_error[cell]:
            act = 0
    c = wp.float64(0.0)
    if act != 0:
        if stall_stop == 0:
            c = dv / den
        wp.atomic_max(iteration_count, f, k + 1)
        any_active[0] = 1
    coefficient[cell] = c
    active[cell] = act
    previous_error[cell] = err


@wp.kernel
def solve_step(
    volume_now: wp.array(dtype=wp.float64),
    target: wp.array(dtype=wp.float64),
    cubic_sum: wp.array(dtype=wp.float64),
    bound_neg: wp.array(dtype=wp.float64),
    bound_pos: wp.array(dtype=wp.float64),
    cap_sums: wp.array3d(dtype=wp.vec3d),
    loop_offsets: wp.array(dtype=wp.int32),
    shell_loop_offsets: wp.array(dtype=wp.int32),
    loop_order: wp.array(dtype=wp.int32),
    margin: wp.float64,
    pass_index: wp.array(dtype=wp.int32),
    shell_count: int,
    active: wp.array(dtype=wp.int32),
    coefficient: wp.array(dtype=wp.float64),
    floor: wp.array(dtype=wp.float64),
    flagged: wp.array(dtype=wp.int32),
):
    """Per [frame, shell] after ``cubic`` (and ``cap_cubic``; clears the cell's flag): the step size ``t`` of a stepping cell
    (:func:`wvp.kernels.terms.exact_step` on ``V(t) = V + a₁t + a₂t² + a₃t³``, ``aᵢ = cᵢ / 6``, caps
    included), 0 otherwise, into ``coefficient``; on the first pass (``pass_index[0] = 0``) the cell's float32
    floor ``ε₃₂ Σ|terms| / |V⁰|``. Clears the sums it read. Launch ``[frames, shells]``."""
    f, s = wp.tid()
    cell = f * shell_count + s
    base = cell * CUBIC_TERMS
    c1 = cubic_sum[base]
    c2 = cubic_sum[base + 1]
    c3 = cubic_sum[base + 2]
    magnitude = cubic_sum[base + 3]
    for q in range(shell_loop_offsets[s], shell_loop_offsets[s + 1]):
        loop = loop_order[q]
        count = wp.float64(loop_offsets[loop + 1] - loop_offsets[loop])
        cap = cubic_cap(cap_sums[f, loop, 0] / count, cap_sums[f, loop, 1] / count, cap_sums[f, loop, 2],
                        cap_sums[f, loop, 3], cap_sums[f, loop, 4])
        c1 += cap[0]
        c2 += cap[1]
        c3 += cap[2]
        for j in range(5):
            cap_sums[f, loop, j] = wp.vec3d()
    for q in range(4):
        cubic_sum[base + q] = wp.float64(0.0)
    if pass_index[0] == 0:
        floor[cell] = wp.float64(FLOAT32_EPSILON) * magnitude / (wp.float64(6.0) * wp.abs(target[s]))
    t = wp.float64(0.0)
    if active[cell] != 0:
        sixth = wp.float64(1.0) / wp.float64(6.0)
        t = exact_step(target[s] - volume_now[cell], c1 * sixth, c2 * sixth, c3 * sixth, bound_neg[cell],
                       bound_pos[cell], margin)
    coefficient[cell] = t
    bound_neg[cell] = wp.float64(-1.0e300)
    bound_pos[cell] = wp.float64(1.0e300)
    flagged[cell] = 0


@wp.kernel
def advance_pass(pass_index: wp.array(dtype=wp.int32)):
    """``pass_index[0] += 1``: the next measuring pass. Launch ``1``."""
    pass_index[0] = pass_index[0] + 1


@wp.kernel
def paper_update(
    points: wp.array2d(dtype=wp.vec3),
    normals: wp.array2d(dtype=wp.vec3),
    normal_dot_gradient: wp.array2d(dtype=wp.float32),
    weight: wp.array2d(dtype=wp.float32),
    coefficient: wp.array(dtype=wp.float64),
    slot_shell: wp.array(dtype=wp.int32),
    shell_count: int,
):
    """Thesis Eq. 2.3 / 3.4: ``p_v = w_v ΔV ⟨n_v, g_v⟩ / Σ ⟨n_w, g_w⟩²``, ``v += p_v n_v``. Launch [frames, slots]."""
    f, i = wp.tid()
    wf = frame_index(weight.shape[0], f)
    c = wp.float32(coefficient[f * shell_count + slot_shell[i]])
    points[f, i] = points[f, i] + paper_step(c, weight[wf, i], normal_dot_gradient[f, i], normals[f, i])


@wp.kernel
def apply_step(
    reference: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    coefficient: wp.array(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float32),
    block_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    from_input: int,
    points: wp.array2d(dtype=wp.vec3),
):
    """``points += t w g`` in place (``t`` the cell's step size), or with ``from_input`` (the first move)
    ``points = x + t w g`` from the input ``reference`` ``x``, every slot written: the input is not copied
    before the first pass. Launch [frames, slots]."""
    f, i = wp.tid()
    wf = frame_index(weight.shape[0], f)
    t = wp.float32(coefficient[f * shell_count + block_shell[i // BLOCK]])
    if from_input != 0:
        points[f, i] = stepped_point(reference, gradients, weight, f, wf, i, t)
    else:
        points[f, i] = stepped_point(points, gradients, weight, f, wf, i, t)


wp.overload(cap_cubic, {"gradients": wp.array2d(dtype=wp.vec3)})
wp.overload(cap_cubic, {"gradients": wp.array2d(dtype=wp.vec3h)})
