"""Correction kernels shaped for a serial CPU: one thread per block of ``BLOCK_DIM`` slots or triangles.

Warp runs CPU kernels one thread after another, so a 2-D ``[frames, slots]`` launch pays its per-thread
set-up ~80 k times per frame and a gather recomputes every face normal three times. Here each thread walks
a whole block (one shell, one frame), face normals are computed once and scattered (``wp.atomic_add``: a plain
add on the CPU, where nothing runs concurrently; a real atomic where these kernels run on CUDA, whose blocks
share the slots along their borders), and the block's sums go out in one atomic. Same maths as the frame-major kernels
(``correction.measure``; every formula from :mod:`wvp.kernels.terms`): ``g_v = 1/6 Σ n_t``; volume = Σ cone volumes to the shell origin plus
the caps ``1/3 (c_L - o)·A_L`` of open shells; the exact step's sums (``serial_cubic``); step ``u = t w g``,
with ``w g`` stored by the measuring pass (``serial_vertex_sums``) for the cubic, the move and the caps.
Launch every kernel here as ``[frames, count / BLOCK_DIM]``, except the lane kernels (``*_lanes``): on the CPU
the measuring pass, the cubic's stage 0, the move and the volume check take ``LANES`` frames a thread, each
coordinate a ``vec4`` over frames (``serial_lanes`` copies [frames, slots] vectors into that layout; the move
writes the moved points' lanes itself), so that the CPU's vector units form four frames' terms at once; they
run the frame-by-frame kernels' operations in the same order, lane by lane, and give the same floats. None uses
tile operations: Warp's CPU tiles are not safe to run from two threads at once, and these kernels are what
concurrent CPU workers launch.
"""

from typing import Any

import warp as wp

from . import KERNEL_OPTIONS
from .access import frame_index
from .correction import (
    FLIP_HORIZON,
    FLIP_MARGIN,
    add_cubic,
    input_normal,
    lower_factors,
    stage_cell,
    step_reach,
    stepped_point,
    triangle_step_terms,
)
from .deformation import slot_deformation
from .layout import displaced_point, gathered_point
from .terms import (
    NO_REACH,
    add_cap_terms,
    deformation_weight,
    denominator_term,
    gradient,
    reach_bounds,
    reach_factor,
    triangle_volume6,
)
from .volume import BLOCK

wp.set_module_options(KERNEL_OPTIONS)


@wp.kernel
def serial_step(
    reference: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    coefficient: wp.array(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float32),
    block_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    from_input: int,
    points: wp.array2d(dtype=wp.vec3),
):
    """``correction.apply_step`` for the block's slots (in place, or from the input ``reference`` with
    ``from_input``), then clear ``g`` for the next scatter."""
    f, b = wp.tid()
    t = wp.float32(coefficient[f * shell_count + block_shell[b]])
    wf = frame_index(weight.shape[0], f)
    for i in range(b * BLOCK, (b + 1) * BLOCK):
        if from_input != 0:
            points[f, i] = stepped_point(reference, gradients, weight, f, wf, i, t)
        else:
            points[f, i] = stepped_point(points, gradients, weight, f, wf, i, t)
        gradients[f, i] = wp.vec3()


@wp.kernel
def serial_scatter(
    points: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    active: wp.array(dtype=wp.int32),
    shell_count: int,
    gradients: wp.array2d(dtype=wp.vec3),
    volume: wp.array(dtype=wp.float64),
):
    """``g_v += n_t / 6`` for the corners of the block's real triangles (``gradients`` cleared before); one
    atomic adds their volume. Blocks of inactive cells are skipped."""
    f, b = wp.tid()
    shell = triangle_block_shell[b]
    if active[f * shell_count + shell] == 0:
        return
    o = origin[shell]
    acc = wp.float64(0.0)
    for t in range(b * BLOCK, (b + 1) * BLOCK):
        tri = triangle_slots[t]
        if tri[0] >= 0:
            pa = points[f, tri[0]]
            # n_t / 6 in float64 (edges are exact in float32), so the cone volume
            # (a - o)·((b - a) × (c - a)) / 6 keeps the digits the stop test needs.
            nd = gradient(wp.cross(wp.vec3d(points[f, tri[1]] - pa), wp.vec3d(points[f, tri[2]] - pa)))
            n = wp.vec3(nd)
            wp.atomic_add(gradients, f, tri[0], n)  # another block may hold the slot's other triangles
            wp.atomic_add(gradients, f, tri[1], n)
            wp.atomic_add(gradients, f, tri[2], n)
            acc += wp.dot(wp.vec3d(pa) - o, nd)
    wp.atomic_add(volume, f * shell_count + shell, acc)


@wp.kernel
def serial_vertex_sums(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    loop_next: wp.array(dtype=wp.int32),
    slot_loop: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    shell_count: int,
    denominator: wp.array(dtype=wp.float64),
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
):
    """Block sums of ``w |g|²`` and the loop sums of boundary slots, then ``g ← w g`` in place: the direction
    :func:`serial_cubic`, :func:`serial_step` and the caps read with no weights (blocks of inactive cells
    skipped)."""
    f, b = wp.tid()
    shell = block_shell[b]
    if active[f * shell_count + shell] == 0:
        return
    o = origin[shell]
    wf = frame_index(weight.shape[0], f)
    acc = wp.float64(0.0)
    for i in range(b * BLOCK, (b + 1) * BLOCK):
        g = gradients[f, i]
        w = weight[wf, i]
        acc += wp.float64(denominator_term(w, g))
        gradients[f, i] = w * g
        nxt = loop_next[i]
        if nxt >= 0:
            add_cap_terms(loop_sum, loop_cross, f, slot_loop[i], points[f, i], points[f, nxt], o)
    wp.atomic_add(denominator, f * shell_count + shell, acc)


@wp.kernel
def serial_volume(
    points: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    shell_count: int,
    volume: wp.array(dtype=wp.float64),
):
    """The volume-only pass for the block's triangles: ``volume[cell] += Vol`` of its real triangles (one
    atomic; the same scale as ``serial_scatter``, unlike the frame-major ``correction.volume``'s 3 Vol)."""
    f, b = wp.tid()
    shell = triangle_block_shell[b]
    o = wp.vec3(origin[shell])
    acc = wp.float64(0.0)
    for t in range(b * BLOCK, (b + 1) * BLOCK):
        tri = triangle_slots[t]
        if tri[0] >= 0:
            acc += triangle_volume6(points[f, tri[0]], points[f, tri[1]], points[f, tri[2]], o)
    wp.atomic_add(volume, f * shell_count + shell, acc / wp.float64(6.0))


@wp.kernel
def serial_cubic(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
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
    block_sums: wp.array2d(dtype=wp.vec4d),
    block_bounds: wp.array2d(dtype=wp.vec2d),
    changed: wp.array2d(dtype=wp.int32),
):
    """``correction.cubic`` for the block's triangles along the weighted directions ``gradients`` (``w g``,
    :func:`serial_vertex_sums`): one thread a block, one atomic per sum. Stage 0 keeps
    the block's sums and bounds (``block_sums``, ``block_bounds`` [frames, blocks]); stage 1 recomputes only the
    blocks with a corner whose direction the safeguard scaled (``changed``, set by ``serial_scale_directions``
    and cleared here) and adds the kept sums of the others, which are the same."""
    f, b = wp.tid()
    shell = triangle_block_shell[b]
    cell = f * shell_count + shell
    covered, stepping = stage_cell(stage, every_frame, active, flagged, cell)
    if not covered:
        return
    if stage == 1:
        if changed[f, b] == 0:
            kept = block_bounds[f, b]
            add_cubic(cubic_sum, bound_neg, bound_pos, cell, block_sums[f, b], kept[0], kept[1])
            return
        changed[f, b] = 0
    o = origin[shell]
    t_lin = coefficient[cell]
    acc = wp.vec4d()
    reach = float(NO_REACH)
    for t in range(b * BLOCK, (b + 1) * BLOCK):
        tri = triangle_slots[t]
        if tri[0] >= 0:
            ia = tri[0]
            ib = tri[1]
            ic = tri[2]
            terms, tri_reach, phi = triangle_step_terms(
                points[f, ia], points[f, ib], points[f, ic], gradients[f, ia], gradients[f, ib], gradients[f, ic],
                reference, 1, f, ia, ib, ic, o, stepping, t_lin, every_frame)
            acc += terms
            reach = wp.min(reach, tri_reach)
            if stage == 0 and phi < 1.0:
                lower_factors(factor, flagged, f, cell, ia, ib, ic, phi)
    bounds = reach_bounds(reach, float(wp.sign(t_lin)))
    if stage == 0:
        block_sums[f, b] = acc
        block_bounds[f, b] = bounds
    add_cubic(cubic_sum, bound_neg, bound_pos, cell, acc, bounds[0], bounds[1])


#: Frames a thread of the lane kernels carries, one in each lane of a ``vec4`` (:func:`serial_lanes`).
LANES = 4


@wp.kernel
def serial_lanes(
    values: wp.array2d(dtype=wp.vec3),
    frames: int,
    x: wp.array2d(dtype=wp.vec4),
    y: wp.array2d(dtype=wp.vec4),
    z: wp.array2d(dtype=wp.vec4),
):
    """[frames, slots] vectors (points or directions) as lanes for the lane kernels: one [groups, slots] array
    of ``vec4`` per coordinate, lane ``k`` of group ``g`` frame ``LANES g + k`` (0 past the last frame).
    Launch ``[groups, slots / BLOCK]``."""
    g, b = wp.tid()
    for s in range(b * BLOCK, (b + 1) * BLOCK):
        u, v, w = wp.vec4(), wp.vec4(), wp.vec4()
        for k in range(LANES):
            f = g * LANES + k
            if f < frames:
                p = values[f, s]
                u[k] = p[0]
                v[k] = p[1]
                w[k] = p[2]
        x[g, s] = u
        y[g, s] = v
        z[g, s] = w


@wp.func
def live_lanes(active: wp.array(dtype=wp.int32), frames: int, g: int, shell_count: int, shell: int) -> wp.vec4:
    """1 in each lane of group ``g`` whose frame exists and whose cell of ``shell`` is ``active``, else 0: the
    lanes the measuring pass works on (the frame-by-frame kernels skip the blocks of inactive cells)."""
    live = wp.vec4()
    for k in range(LANES):
        f = g * LANES + k
        if f < frames:  # noqa: SIM102 (Warp evaluates both operands of `and`: no read past the last frame)
            if active[f * shell_count + shell] != 0:
                live[k] = 1.0
    return live


@wp.func
def lane_cross(ax: Any, ay: Any, az: Any, bx: Any, by: Any, bz: Any):
    """``wp.cross`` of two vectors a lane each (coordinates as ``vec4`` or ``vec4d`` lanes), the same
    operations in the same order lane by lane."""
    return (wp.cw_mul(ay, bz) - wp.cw_mul(az, by), wp.cw_mul(az, bx) - wp.cw_mul(ax, bz),
            wp.cw_mul(ax, by) - wp.cw_mul(ay, bx))


@wp.func
def lane_dot(ax: Any, ay: Any, az: Any, bx: Any, by: Any, bz: Any):
    """``wp.dot`` lane by lane (:func:`lane_cross`)."""
    return wp.cw_mul(ax, bx) + wp.cw_mul(ay, by) + wp.cw_mul(az, bz)


@wp.func
def lane_doubled_normal(px: wp.array2d(dtype=wp.vec4), py: wp.array2d(dtype=wp.vec4), pz: wp.array2d(dtype=wp.vec4),
                        g: int, ia: int, ib: int, ic: int):
    """``(b − a) × (c − a)`` of triangle ``(ia, ib, ic)`` for the frames of group ``g`` (lanes of
    :func:`serial_lanes`), float64 lanes from float32 edges: the doubled normal of :func:`serial_scatter` and
    :func:`wvp.kernels.terms.triangle_volume6`, the same operations lane by lane."""
    ax, ay, az = px[g, ia], py[g, ia], pz[g, ia]
    return lane_cross(wp.vec4d(px[g, ib] - ax), wp.vec4d(py[g, ib] - ay), wp.vec4d(pz[g, ib] - az),
                      wp.vec4d(px[g, ic] - ax), wp.vec4d(py[g, ic] - ay), wp.vec4d(pz[g, ic] - az))


@wp.kernel
def serial_step_lanes(
    reference: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    coefficient: wp.array(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float32),
    block_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    from_input: int,
    frames: int,
    points: wp.array2d(dtype=wp.vec3),
    px: wp.array2d(dtype=wp.vec4),
    py: wp.array2d(dtype=wp.vec4),
    pz: wp.array2d(dtype=wp.vec4),
):
    """:func:`serial_step` for ``LANES`` frames a thread, lane by lane (the same points), that also writes the
    moved points' lanes (:func:`serial_lanes`) for the volume check. Launch ``[groups, slots / BLOCK]``."""
    g, b = wp.tid()
    t = wp.vec4()
    for k in range(LANES):
        f = g * LANES + k
        if f < frames:
            t[k] = wp.float32(coefficient[f * shell_count + block_shell[b]])
    for i in range(b * BLOCK, (b + 1) * BLOCK):
        x, y, z = wp.vec4(), wp.vec4(), wp.vec4()
        for k in range(LANES):
            f = g * LANES + k
            if f < frames:
                wf = frame_index(weight.shape[0], f)
                p = wp.vec3()
                if from_input != 0:
                    p = stepped_point(reference, gradients, weight, f, wf, i, t[k])
                else:
                    p = stepped_point(points, gradients, weight, f, wf, i, t[k])
                points[f, i] = p
                gradients[f, i] = wp.vec3()
                x[k] = p[0]
                y[k] = p[1]
                z[k] = p[2]
        px[g, i] = x
        py[g, i] = y
        pz[g, i] = z


@wp.kernel
def serial_scatter_lanes(
    px: wp.array2d(dtype=wp.vec4),
    py: wp.array2d(dtype=wp.vec4),
    pz: wp.array2d(dtype=wp.vec4),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    active: wp.array(dtype=wp.int32),
    shell_count: int,
    frames: int,
    gx: wp.array2d(dtype=wp.vec4),
    gy: wp.array2d(dtype=wp.vec4),
    gz: wp.array2d(dtype=wp.vec4),
    volume: wp.array(dtype=wp.float64),
):
    """:func:`serial_scatter` for ``LANES`` frames a thread, from the lanes of :func:`serial_lanes`, into the
    gradient lanes ``gx, gy, gz`` (cleared before; a lane whose cell is inactive adds ±0, so its gradients
    stay 0 as the frame-by-frame kernel leaves them): the same operations in the same order, so the same
    gradients and volumes bit for bit (tested). Launch ``[groups, triangle slots / BLOCK]``."""
    g, b = wp.tid()
    shell = triangle_block_shell[b]
    live = live_lanes(active, frames, g, shell_count, shell)
    if wp.max(live) == 0.0:
        return
    o = origin[shell]
    ox, oy, oz = wp.vec4d(o[0]), wp.vec4d(o[1]), wp.vec4d(o[2])
    acc = wp.vec4d()
    for t in range(b * BLOCK, (b + 1) * BLOCK):
        tri = triangle_slots[t]
        if tri[0] >= 0:
            ia = tri[0]
            ib = tri[1]
            ic = tri[2]
            ax, ay, az = px[g, ia], py[g, ia], pz[g, ia]
            nx, ny, nz = lane_doubled_normal(px, py, pz, g, ia, ib, ic)
            nx, ny, nz = nx / wp.float64(6.0), ny / wp.float64(6.0), nz / wp.float64(6.0)  # terms.gradient
            ux, uy, uz = wp.cw_mul(wp.vec4(nx), live), wp.cw_mul(wp.vec4(ny), live), wp.cw_mul(wp.vec4(nz), live)
            for i in range(3):
                slot = tri[i]
                gx[g, slot] = gx[g, slot] + ux
                gy[g, slot] = gy[g, slot] + uy
                gz[g, slot] = gz[g, slot] + uz
            acc += lane_dot(wp.vec4d(ax) - ox, wp.vec4d(ay) - oy, wp.vec4d(az) - oz, nx, ny, nz)
    for k in range(LANES):
        if live[k] > 0.0:
            wp.atomic_add(volume, (g * LANES + k) * shell_count + shell, acc[k])


@wp.kernel
def serial_vertex_sums_lanes(
    points: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    loop_next: wp.array(dtype=wp.int32),
    slot_loop: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    shell_count: int,
    frames: int,
    gx: wp.array2d(dtype=wp.vec4),
    gy: wp.array2d(dtype=wp.vec4),
    gz: wp.array2d(dtype=wp.vec4),
    gradients: wp.array2d(dtype=wp.vec3),
    denominator: wp.array(dtype=wp.float64),
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
):
    """:func:`serial_vertex_sums` from the gradient lanes of :func:`serial_scatter_lanes`, lane by lane: the
    same sums, and ``w g`` both into ``gradients`` [frames, slots] (the move, the caps and stage 1 read it)
    and back into the lanes (:func:`serial_cubic_lanes` reads them). Launch ``[groups, slots / BLOCK]``."""
    g, b = wp.tid()
    shell = block_shell[b]
    live = live_lanes(active, frames, g, shell_count, shell)
    if wp.max(live) == 0.0:
        return
    o = origin[shell]
    acc = wp.vec4d()
    for i in range(b * BLOCK, (b + 1) * BLOCK):
        u, v, w = gx[g, i], gy[g, i], gz[g, i]
        nxt = loop_next[i]
        for k in range(LANES):
            if live[k] > 0.0:
                f = g * LANES + k
                wf = frame_index(weight.shape[0], f)
                grad = wp.vec3(u[k], v[k], w[k])
                wt = weight[wf, i]
                acc[k] = acc[k] + wp.float64(denominator_term(wt, grad))
                grad = wt * grad
                gradients[f, i] = grad
                u[k] = grad[0]
                v[k] = grad[1]
                w[k] = grad[2]
                if nxt >= 0:
                    add_cap_terms(loop_sum, loop_cross, f, slot_loop[i], points[f, i], points[f, nxt], o)
        gx[g, i] = u
        gy[g, i] = v
        gz[g, i] = w
    for k in range(LANES):
        if live[k] > 0.0:
            wp.atomic_add(denominator, (g * LANES + k) * shell_count + shell, acc[k])


@wp.kernel
def serial_volume_lanes(
    px: wp.array2d(dtype=wp.vec4),
    py: wp.array2d(dtype=wp.vec4),
    pz: wp.array2d(dtype=wp.vec4),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    shell_count: int,
    frames: int,
    volume: wp.array(dtype=wp.float64),
):
    """:func:`serial_volume` for ``LANES`` frames a thread, from the lanes of :func:`serial_lanes`:
    :func:`wvp.kernels.terms.triangle_volume6` formed once for the four frames, the same operations in the
    same order, so the same volumes bit for bit (tested). Launch ``[groups, triangle slots / BLOCK]``."""
    g, b = wp.tid()
    shell = triangle_block_shell[b]
    o = wp.vec3(origin[shell])
    ox, oy, oz = wp.vec4(o[0]), wp.vec4(o[1]), wp.vec4(o[2])
    acc = wp.vec4d()
    for t in range(b * BLOCK, (b + 1) * BLOCK):
        tri = triangle_slots[t]
        if tri[0] >= 0:
            ia = tri[0]
            ib = tri[1]
            ic = tri[2]
            ax, ay, az = px[g, ia], py[g, ia], pz[g, ia]
            nx, ny, nz = lane_doubled_normal(px, py, pz, g, ia, ib, ic)
            acc += lane_dot(wp.vec4d(ax - ox), wp.vec4d(ay - oy), wp.vec4d(az - oz), nx, ny, nz)
    for k in range(LANES):
        f = g * LANES + k
        if f < frames:
            wp.atomic_add(volume, f * shell_count + shell, acc[k] / wp.float64(6.0))


@wp.kernel
def serial_cubic_lanes(
    px: wp.array2d(dtype=wp.vec4),
    py: wp.array2d(dtype=wp.vec4),
    pz: wp.array2d(dtype=wp.vec4),
    gx: wp.array2d(dtype=wp.vec4),
    gy: wp.array2d(dtype=wp.vec4),
    gz: wp.array2d(dtype=wp.vec4),
    reference: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    active: wp.array(dtype=wp.int32),
    coefficient: wp.array(dtype=wp.float64),
    every_frame: int,
    shell_count: int,
    frames: int,
    cubic_sum: wp.array(dtype=wp.float64),
    bound_neg: wp.array(dtype=wp.float64),
    bound_pos: wp.array(dtype=wp.float64),
    factor: wp.array2d(dtype=wp.float32),
    flagged: wp.array(dtype=wp.int32),
    block_sums: wp.array2d(dtype=wp.vec4d),
    block_bounds: wp.array2d(dtype=wp.vec2d),
):
    """Stage 0 of :func:`serial_cubic` for ``LANES`` frames a thread, from the lanes of :func:`serial_lanes`:
    a triangle's normal motion and cubic (:func:`wvp.kernels.terms.normal_motion`,
    :func:`~wvp.kernels.terms.cubic_from_motion`) formed once for the four frames (the CPU's vector units do
    the four at once), the safeguard (:func:`wvp.kernels.correction.step_reach`) lane by lane. The same
    operations in the same order as :func:`serial_cubic` frame by frame, so the same sums, bounds, factors and
    flags bit for bit (tested). Launch ``[groups, triangle slots / BLOCK]``."""
    g, b = wp.tid()
    shell = triangle_block_shell[b]
    covered, step, t_lin = wp.vec4i(), wp.vec4(), wp.vec4d()
    side, horizon, phi_horizon, phi_none = wp.vec4(), wp.vec4(), wp.vec4(1.0), wp.vec4(1.0)
    for k in range(LANES):
        f = g * LANES + k
        if f < frames:
            cover, stepping = stage_cell(0, every_frame, active, flagged, f * shell_count + shell)
            if cover:
                covered[k] = 1
                t_lin[k] = coefficient[f * shell_count + shell]
                if stepping != 0:
                    step[k] = 1.0
                # step_reach's per-cell values, and its factors where side_reach screens or finds no fall
                side[k] = float(wp.sign(t_lin[k]))
                horizon[k] = float(FLIP_HORIZON * wp.abs(t_lin[k]))
                phi_horizon[k] = reach_factor(horizon[k], t_lin[k], FLIP_MARGIN)
                phi_none[k] = reach_factor(float(NO_REACH), t_lin[k], FLIP_MARGIN)
    zero = wp.vec4()
    if covered[0] + covered[1] + covered[2] + covered[3] == 0:
        return
    any_step = step[0] + step[1] + step[2] + step[3] > 0.0
    o = wp.vec3(origin[shell])
    ox, oy, oz = wp.vec4(o[0]), wp.vec4(o[1]), wp.vec4(o[2])
    s0, s1, s2, s3 = wp.vec4d(), wp.vec4d(), wp.vec4d(), wp.vec4d()
    reach = wp.vec4(NO_REACH)
    for t in range(b * BLOCK, (b + 1) * BLOCK):
        tri = triangle_slots[t]
        if tri[0] >= 0:
            ia, ib, ic = tri[0], tri[1], tri[2]
            ax, ay, az = px[g, ia] - ox, py[g, ia] - oy, pz[g, ia] - oz
            e1x, e1y, e1z = (px[g, ib] - ox) - ax, (py[g, ib] - oy) - ay, (pz[g, ib] - oz) - az
            e2x, e2y, e2z = (px[g, ic] - ox) - ax, (py[g, ic] - oy) - ay, (pz[g, ic] - oz) - az
            n0x, n0y, n0z = lane_cross(e1x, e1y, e1z, e2x, e2y, e2z)
            c0 = lane_dot(ax, ay, az, n0x, n0y, n0z)
            s0 += wp.vec4d(wp.abs(c0))
            if any_step:
                dax, day, daz = gx[g, ia], gy[g, ia], gz[g, ia]
                f1x, f1y, f1z = gx[g, ib] - dax, gy[g, ib] - day, gz[g, ib] - daz
                f2x, f2y, f2z = gx[g, ic] - dax, gy[g, ic] - day, gz[g, ic] - daz
                ux, uy, uz = lane_cross(e1x, e1y, e1z, f2x, f2y, f2z)
                wx, wy, wz = lane_cross(f1x, f1y, f1z, e2x, e2y, e2z)
                m1x, m1y, m1z = ux + wx, uy + wy, uz + wz
                m2x, m2y, m2z = lane_cross(f1x, f1y, f1z, f2x, f2y, f2z)
                c1 = lane_dot(ax, ay, az, m1x, m1y, m1z) + lane_dot(dax, day, daz, n0x, n0y, n0z)
                c2 = lane_dot(ax, ay, az, m2x, m2y, m2z) + lane_dot(dax, day, daz, m1x, m1y, m1z)
                c3 = lane_dot(dax, day, daz, m2x, m2y, m2z)
                s1 += wp.vec4d(wp.cw_mul(c1, step))  # a lane that does not step adds ±0
                s2 += wp.vec4d(wp.cw_mul(c2, step))
                s3 += wp.vec4d(wp.cw_mul(c3, step))
                rx, ry, rz = wp.vec4(n0x), wp.vec4(n0y), wp.vec4(n0z)  # the first pass measures the input itself
                if every_frame == 0:
                    for k in range(LANES):
                        if step[k] > 0.0:
                            r = input_normal(reference, 1, g * LANES + k, ia, ib, ic, 1, 0)
                            rx[k] = r[0]
                            ry[k] = r[1]
                            rz[k] = r[2]
                q0 = lane_dot(rx, ry, rz, n0x, n0y, n0z)
                q1 = lane_dot(rx, ry, rz, m1x, m1y, m1z)
                q2 = lane_dot(rx, ry, rz, m2x, m2y, m2z)
                # side_reach's screen lane by lane (b = side q1: a triangle that provably stays positive
                # up to the horizon), so that only the rest solve the root
                fall = wp.cw_mul(side, q1)
                screen = 2.0 * (wp.cw_mul(wp.max(-fall, zero), horizon)
                                + wp.cw_mul(wp.cw_mul(wp.max(-q2, zero), horizon), horizon))
                for k in range(LANES):
                    if step[k] > 0.0:
                        tri_reach = float(NO_REACH)
                        phi = phi_none[k]
                        if q0[k] > 0.0 and side[k] != 0.0 and (fall[k] < 0.0 or q2[k] < 0.0):  # it can fall
                            if horizon[k] > 0.0 and screen[k] < q0[k]:
                                tri_reach = horizon[k]
                                phi = phi_horizon[k]
                            else:
                                tri_reach, phi = step_reach(q0[k], q1[k], q2[k], t_lin[k], reference, 1,
                                                            g * LANES + k, ia, ib, ic)
                        reach[k] = wp.min(reach[k], tri_reach)
                        if phi < 1.0:
                            f = g * LANES + k
                            lower_factors(factor, flagged, f, f * shell_count + shell, ia, ib, ic, phi)
    for k in range(LANES):
        if covered[k] != 0:
            f = g * LANES + k
            acc = wp.vec4d(s1[k], s2[k], s3[k], s0[k])
            bounds = reach_bounds(reach[k], float(wp.sign(t_lin[k])))
            block_sums[f, b] = acc
            block_bounds[f, b] = bounds
            add_cubic(cubic_sum, bound_neg, bound_pos, f * shell_count + shell, acc, bounds[0], bounds[1])


@wp.kernel
def serial_scale_directions(
    factor: wp.array2d(dtype=wp.float32),
    flagged: wp.array(dtype=wp.int32),
    block_shell: wp.array(dtype=wp.int32),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_triangle: wp.array(dtype=wp.int32),
    shell_count: int,
    gradients: wp.array2d(dtype=wp.vec3),
    changed: wp.array2d(dtype=wp.int32),
):
    """``correction.scale_directions`` for the block's slots; blocks of cells stage 0 did not flag (no factor
    lowered) are skipped. Marks the triangle blocks of each scaled slot's triangles ``changed`` (the blocks
    ``serial_cubic``'s stage 1 recomputes)."""
    f, b = wp.tid()
    if flagged[f * shell_count + block_shell[b]] == 0:
        return
    for i in range(b * BLOCK, (b + 1) * BLOCK):
        s = factor[f, i]
        if s < 1.0:
            gradients[f, i] = gradients[f, i] * s
            factor[f, i] = 1.0
            for k in range(incidence_offsets[i], incidence_offsets[i + 1]):
                changed[f, incidence_triangle[k] // BLOCK] = 1


@wp.kernel
def serial_triangle_deformation_fixed(
    points: wp.array2d(dtype=wp.vec3),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_of_slot: wp.array(dtype=wp.int32),
    metric: wp.array(dtype=wp.vec4),
    measure: int,
    deformation: wp.array2d(dtype=wp.float32),
):
    """``deformation.triangle_deformation_fixed`` for the block's triangle slots."""
    f, b = wp.tid()
    for t in range(b * BLOCK, (b + 1) * BLOCK):
        deformation[f, t] = slot_deformation(points, triangle_slots, triangle_of_slot, metric, measure, f, t)


@wp.kernel
def serial_deformation_weights(
    vertex_value: wp.array2d(dtype=wp.float32),
    frame_min: wp.array(dtype=wp.float32),
    frame_max: wp.array(dtype=wp.float32),
    complement: int,
    min_range: float,
    mask: wp.array(dtype=wp.float32),
    weight: wp.array2d(dtype=wp.float32),
):
    """``deformation.deformation_weights`` for the block's slots."""
    f, b = wp.tid()
    lo = frame_min[f]
    hi = frame_max[f]
    for i in range(b * BLOCK, (b + 1) * BLOCK):
        weight[f, i] = deformation_weight(vertex_value[f, i], lo, hi, complement, min_range) * mask[i]


@wp.kernel
def serial_gather_slots(
    points: wp.array2d(dtype=wp.vec3),
    point_of_slot: wp.array(dtype=wp.int32),
    slots: wp.array2d(dtype=wp.vec3),
):
    """``layout.gather_slots`` for the block's slots (launch [frames, slots / BLOCK_DIM])."""
    f, b = wp.tid()
    for s in range(b * BLOCK, (b + 1) * BLOCK):
        slots[f, s] = gathered_point(points, point_of_slot, f, s)


@wp.kernel
def serial_scatter_displacement(
    points: wp.array2d(dtype=wp.vec3),
    slots: wp.array2d(dtype=wp.vec3),
    corrected: wp.array2d(dtype=wp.vec3),
    slot_of_point: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=wp.vec3),
):
    """``layout.scatter_displacement`` for a block of points (launch [frames, ceil(points / BLOCK_DIM)])."""
    f, b = wp.tid()
    for p in range(b * BLOCK, wp.min((b + 1) * BLOCK, points.shape[1])):
        out[f, p] = displaced_point(points, slots, corrected, slot_of_point, f, p)
