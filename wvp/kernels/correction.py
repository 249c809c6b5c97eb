"""Volume-correction kernels: the Lagrange step along the volume gradient (thesis Eq. 2.2–2.3, 3.4).

The first-order constraint ``Σ_v ⟨g_v, u_v⟩ = ΔV`` with the weighted least-norm displacement gives
``u_v = c · w_v · g_v`` with ``c = ΔV / Σ_w w_w |g_w|²`` (SPEC §4, wvp). With ``w ≡ 1`` it is Eq. 2.3,
``u_v = ΔV ⟨n_v, g_v⟩ / Σ ⟨n_w, g_w⟩² · n_v``, because ``n_v ⟨n_v, g_v⟩ = g_v``. The paper's Eq. 3.4 keeps the
unweighted denominator (``paper_update``).

``fused_volume_step`` is one whole iteration in one pass over ``[frames, slots]``: it applies the previous
step ``u = c w g`` to its vertex and, on the fly, to its one-ring, then measures the new gradient and the new
volume through Euler's identity for the degree-3 homogeneous volume,
``3 Vol = Σ_v (p_v - o) · g_v`` (exact per triangle: ``(a-o)·n_t = (b-o)·n_t = (c-o)·n_t``), plus the
virtual caps of open shells from loop sums: ``Vol_cap = 1/3 (c_L - o) · A_L``, ``A_L = 1/2 Σ b_{i+1} × b_i``.
"""

import warp as wp

from ..tolerances import BLOCK_DIM
from .normals import BLOCK

assert BLOCK_DIM == 256


@wp.func
def clamped(u: wp.vec3, r: float) -> wp.vec3:
    """``u`` shortened to length ``r`` when longer (the per-step clamp)."""
    length = wp.length(u)
    if length > r:
        return u * (r / length)
    return u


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
    clamp: int,
) -> wp.vec3:
    """``p_j + u_j`` with ``u_j = c w_j g_j``, its length clamped to ``radius[f, j]`` when ``clamp``."""
    p = points[f, j]
    if c == 0.0:
        return p
    u = (c * weight[wf, j]) * gradients[f, j]
    if clamp != 0:
        u = clamped(u, radius[f, j])
    return p + u


@wp.func
def add_cap_terms(
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
    f: int,
    loop: int,
    p: wp.vec3,
    p_next: wp.vec3,
    o: wp.vec3d,
):
    """Add boundary vertex ``p`` (``p_next`` after it along its loop) to the cap sums of ``loop``:
    ``Σ (b - o)`` and ``Σ (b_{i+1} - o) × (b_i - o)``, from which ``step_control`` forms the cap volume."""
    rel = wp.vec3d(p) - o
    wp.atomic_add(loop_sum, f, loop, rel)
    wp.atomic_add(loop_cross, f, loop, wp.cross(wp.vec3d(p_next) - o, rel))


@wp.kernel
def fused_volume_step(
    points_in: wp.array2d(dtype=wp.vec3),
    gradients_in: wp.array2d(dtype=wp.vec3),
    coefficient: wp.array(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float32),
    radius: wp.array2d(dtype=wp.float32),
    clamp: int,
    write_radius: int,
    write_points: int,
    radius_fraction: float,
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_pairs: wp.array(dtype=wp.vec2i),
    block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    loop_next: wp.array(dtype=wp.int32),
    slot_loop: wp.array(dtype=wp.int32),
    shell_count: int,
    points_out: wp.array2d(dtype=wp.vec3),
    gradients_out: wp.array2d(dtype=wp.vec3),
    volume3: wp.array(dtype=wp.float64),
    denominator: wp.array(dtype=wp.float64),
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
):
    """One wvp iteration for every frame at once. Launch ``[frames, slots]``, block_dim BLOCK_DIM.

    Inputs: points/gradients of the previous pass and its per-[frame, shell] step coefficient (0 on the
    first pass, which only measures). ``weight`` is ``[1 or frames, slots]``. Outputs: stepped points, their
    gradients ``g = 1/6 Σ n_t``, and per-[frame, shell] sums ``Σ (p - o)·g`` (= 3 Vol of the real triangles),
    ``Σ w |g|²``, and the per-[frame, loop] cap sums. With ``write_radius`` (first pass) it also stores
    ``radius_fraction ×`` the shortest incident edge, the clamp radius of the later steps. With
    ``write_points = 0`` the stepped points are not stored (measure only).
    """
    f, i = wp.tid()
    shell = block_shell[i // BLOCK]
    c = wp.float32(coefficient[f * shell_count + shell])
    wf = 0
    if weight.shape[0] > 1:
        wf = f
    p = stepped_point(points_in, gradients_in, weight, radius, f, wf, i, c, clamp)
    n = wp.vec3d()
    shortest = float(1.0e30)
    begin = incidence_offsets[i]
    end = incidence_offsets[i + 1]
    for k in range(begin, end):
        pair = incidence_pairs[k]
        eb = stepped_point(points_in, gradients_in, weight, radius, f, wf, pair[0], c, clamp) - p
        ec = stepped_point(points_in, gradients_in, weight, radius, f, wf, pair[1], c, clamp) - p
        n += wp.cross(wp.vec3d(eb), wp.vec3d(ec))
        if write_radius != 0:
            shortest = wp.min(shortest, wp.min(wp.length_sq(eb), wp.length_sq(ec)))
    # The ring sum is accumulated in float64 so the Euler-identity volume is as exact as a triangle sum.
    g = n / wp.float64(6.0)
    if write_points != 0:
        points_out[f, i] = p
    gradients_out[f, i] = wp.vec3(g)
    vol_term = wp.float64(0.0)
    den_term = wp.float64(0.0)
    if end > begin:
        o = origin[shell]
        vol_term = wp.dot(wp.vec3d(p) - o, g)
        den_term = wp.float64(weight[wf, i]) * wp.dot(g, g)
        if write_radius != 0:
            radius[f, i] = radius_fraction * wp.sqrt(shortest)
        nxt = loop_next[i]
        if nxt >= 0:
            pn = stepped_point(points_in, gradients_in, weight, radius, f, wf, nxt, c, clamp)
            add_cap_terms(loop_sum, loop_cross, f, slot_loop[i], p, pn, o)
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
            vol += wp.dot(loop_sum[f, loop] / count, loop_cross[f, loop]) / wp.float64(6.0)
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
    points[f, i] = points[f, i] + (c * weight[wf, i] * normal_dot_gradient[f, i]) * normals[f, i]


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
    """``points_out = p + u``, ``u = c w g`` clamped (may be in place): the step of ``fused_volume_step`` on
    its own (the split schedule: step, then measure with a zero coefficient). Launch [frames, slots]."""
    f, i = wp.tid()
    wf = 0
    if weight.shape[0] > 1:
        wf = f
    c = wp.float32(coefficient[f * shell_count + block_shell[i // BLOCK]])
    points_out[f, i] = stepped_point(points, gradients, weight, radius, f, wf, i, c, 1)
