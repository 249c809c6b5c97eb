"""Frame-major correction kernels: the measuring pass, the stop test and the steps (method §3–4).

Every formula comes from :mod:`wvp.kernels.terms`. ``measure`` is the frame-major measuring pass over
``[frames, slots]``: each slot's gradient ``g = 1/6 Σ n_t`` from its one-ring, the clamp radius on the first
pass, and per ``[frame, shell]`` the sums ``Σ (p - o)·g`` (= 3 Vol of the real triangles, Euler's identity for
the degree-3 homogeneous volume: ``(a-o)·n_t = (b-o)·n_t = (c-o)·n_t``) and ``Σ w |g|²``, plus the virtual
caps' loop sums. ``step_control`` turns the sums into the volume, the stop decision and the coefficient
``c = ΔV / Σ w |g|²``; ``apply_step`` moves the points by ``u = c w g`` clamped (wvp mode) and
``paper_update`` by the thesis's Eq. 2.3 / 3.4 step.
"""

import warp as wp

from ..tolerances import BLOCK_DIM
from .normals import BLOCK
from .terms import add_cap_terms, cap_volume, clamp_radius, denominator_term, gradient, paper_step, step

assert BLOCK_DIM == 256


@wp.func
def stepped_point(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    radius: wp.array2d(dtype=wp.float32),
    f: int,
    wf: int,
    j: int,
    c: float,
) -> wp.vec3:
    """``p_j + u_j``, ``u_j`` the clamped step :func:`wvp.kernels.terms.step` (``p_j`` when ``c = 0``)."""
    p = points[f, j]
    if c == 0.0:
        return p
    return p + step(c, weight[wf, j], gradients[f, j], radius[f, j])


@wp.kernel
def measure(
    points: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    write_radius: int,
    radius_fraction: float,
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_pairs: wp.array(dtype=wp.vec2i),
    block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    loop_next: wp.array(dtype=wp.int32),
    slot_loop: wp.array(dtype=wp.int32),
    shell_count: int,
    gradients: wp.array2d(dtype=wp.vec3),
    radius: wp.array2d(dtype=wp.float32),
    volume3: wp.array(dtype=wp.float64),
    denominator: wp.array(dtype=wp.float64),
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
):
    """One measuring pass for every frame at once. Launch ``[frames, slots]``, block_dim BLOCK_DIM.

    ``points`` vec3 [frames, slots]; ``weight`` [1 or frames, slots]. Writes the gradients ``g``; adds
    ``Σ (p - o)·g`` (3 Vol of the real triangles), ``Σ w |g|²`` into the ``[frame * shell_count + shell]``
    cells and the per-[frame, loop] cap sums. With ``write_radius`` (the first pass) it also stores the clamp
    radius ``radius_fraction ×`` the shortest incident edge. The ring sum is float64, so the Euler-identity
    volume is as exact as a triangle sum.
    """
    f, i = wp.tid()
    shell = block_shell[i // BLOCK]
    wf = 0
    if weight.shape[0] > 1:
        wf = f
    p = points[f, i]
    n = wp.vec3d()
    shortest = float(1.0e30)
    begin = incidence_offsets[i]
    end = incidence_offsets[i + 1]
    for k in range(begin, end):
        pair = incidence_pairs[k]
        eb = points[f, pair[0]] - p
        ec = points[f, pair[1]] - p
        n += wp.cross(wp.vec3d(eb), wp.vec3d(ec))
        if write_radius != 0:
            shortest = wp.min(shortest, wp.min(wp.length_sq(eb), wp.length_sq(ec)))
    g = gradient(n)
    gradients[f, i] = wp.vec3(g)
    vol_term = wp.float64(0.0)
    den_term = wp.float64(0.0)
    if end > begin:
        o = origin[shell]
        vol_term = wp.dot(wp.vec3d(p) - o, g)
        den_term = denominator_term(wp.float64(weight[wf, i]), g)
        if write_radius != 0:
            radius[f, i] = clamp_radius(shortest, radius_fraction)
        nxt = loop_next[i]
        if nxt >= 0:
            add_cap_terms(loop_sum, loop_cross, f, slot_loop[i], p, points[f, nxt], o)
    cell = f * shell_count + shell
    wp.tile_atomic_add(volume3, wp.tile_sum(wp.tile(vol_term)), offset=cell)
    wp.tile_atomic_add(denominator, wp.tile_sum(wp.tile(den_term)), offset=cell)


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
    stall_stop: int,
    k: int,
    last: int,
    shell_count: int,
    active: wp.array(dtype=wp.int32),
    previous_error: wp.array(dtype=wp.float64),
    coefficient: wp.array(dtype=wp.float64),
    volume_now: wp.array(dtype=wp.float64),
    volume_first: wp.array(dtype=wp.float64),
    iterations: wp.array(dtype=wp.int32),
    any_active: wp.array(dtype=wp.int32),
):
    """Per [frame, shell]: finish the volume, decide whether to step again, and set ``c = ΔV / denominator``.

    Launch ``[frames, shells]`` after each measuring pass ``k``. ``Vol = volume_scale · volume_sum`` plus, with
    ``use_loop_sums``, the cap volumes ``1/3 (Σ(b - o) / L) · (1/2 Σ b_{i+1} × b_i)``. A shell stops at
    ``|ΔV| / |V⁰| ≤ tolerance``, on the last pass, when the denominator vanishes, or (``stall_stop``) when
    the error did not fall. It zeroes the accumulators it read, ready for the next pass, and sets
    ``any_active[0] = 1`` while some cell will step again (the host may stop iterating when it stays 0).
    """
    f, s = wp.tid()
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
    denominator[cell] = wp.float64(0.0)
    volume_now[cell] = vol
    if k == 0:
        volume_first[cell] = vol
    dv = target[s] - vol
    err = wp.abs(dv) / wp.abs(target[s])
    act = active[cell]
    if act != 0:
        if err <= tolerance or last != 0 or den <= wp.float64(0.0):
            act = 0
        if stall_stop != 0 and k > 0 and err >= previous_error[cell]:
            act = 0
    c = wp.float64(0.0)
    if act != 0:
        c = dv / den
        wp.atomic_max(iterations, f, k + 1)
        any_active[0] = 1
    coefficient[cell] = c
    active[cell] = act
    previous_error[cell] = err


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
    wf = 0
    if weight.shape[0] > 1:
        wf = f
    c = wp.float32(coefficient[f * shell_count + slot_shell[i]])
    points[f, i] = points[f, i] + paper_step(c, weight[wf, i], normal_dot_gradient[f, i], normals[f, i])


@wp.kernel
def apply_step(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    coefficient: wp.array(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float32),
    radius: wp.array2d(dtype=wp.float32),
    block_shell: wp.array(dtype=wp.int32),
    shell_count: int,
    points_out: wp.array2d(dtype=wp.vec3),
):
    """``points_out = p + u``, ``u = c w g`` clamped (may be in place). Launch [frames, slots]."""
    f, i = wp.tid()
    wf = 0
    if weight.shape[0] > 1:
        wf = f
    c = wp.float32(coefficient[f * shell_count + block_shell[i // BLOCK]])
    points_out[f, i] = stepped_point(points, gradients, weight, radius, f, wf, i, c)
