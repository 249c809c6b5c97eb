"""The local method's per-cluster sums, block-reduced (method §7; orchestration :mod:`wvp.core.local`).

Layout (``wvp.core.local.cluster_blocks``): the entries of a sum (triangles, vertex slots, (cluster, vertex)
members) are sorted by cluster and each cluster's run is padded to a multiple of ``BLOCK_DIM``, so every
block of ``BLOCK_DIM`` entries belongs to one cluster (``*_cluster[entry]``, padding included); a padding
entry has index -1 and adds 0. Every block-reduced sum has two kernels with the same maths:

- ``tile_*``: launch ``[frames, tile_threads(name, entries)]`` (:mod:`wvp.core.local`), block_dim
  ``BLOCK_DIM`` (CUDA): a CUDA block walks ``GROUP`` entry blocks one after another (:func:`grouped_entry`), a
  thread per entry of each, then one ``tile_sum`` + ``tile_atomic_add`` per entry block and sum, instead of
  one contended float64 atomic per entry; :func:`tile_triangle_terms` alone takes one entry block a CUDA block
  (launch ``[frames, entries]``), since walking four made its passes over live frames twice as slow
  (docs/performance.md), and reduces its four sums in one ``vec4d`` ``tile_sum`` (each reduction
  synchronises the block);
- ``serial_*``: launch ``[frames, entries / BLOCK_DIM]`` (CPU): a thread walks one block, one atomic per
  block and sum. No tile operations: CPU workers launch these concurrently.

Terms that do not belong to the block's cluster go out in per-entry atomics: the Jacobian's off-diagonal
entries of a border triangle's corners stepped by another cluster, and the shell rate of a border vertex
stepped by another cluster than its owner; they are few and spread over many addresses.

Sums (``[frame * k + c]`` float64; the Jacobian frame-minor, ``cluster_solve.jacobian_entry``):

- :func:`tile_triangle_terms`: the additive cluster and shell volumes and ``J[a, c] = Σ_{v stepped by c}
  ⟨∂Vol_a/∂p_v, w_v g_v⟩``, ``∂(6 vol_t)/∂a = (b-o)×(c-o)`` (cyclic), and each cluster's ``t_a²``, ``t_a³``
  coefficients along its own step (``curvature[2 (frame k + a) + 0, 1]``: its triangles along the directions
  of the corners ``a`` steps, :func:`wvp.kernels.terms.cubic_from_motion`);
- :func:`tile_vertex_terms`: ``g_v = 1/6 Σ n_t``, ``G_c = Σ_{v stepped by c} w_v |g_v|²`` and (paper) Eq. 4.2's
  ``Σ_{v∈c} |g_v|²``;
- :func:`tile_weight_sums` and :func:`tile_frame_max`: Eq. 4.4's per-cluster weight sums, Eq. 4.5's largest
  weight;
- :func:`tile_longest_steps`: the frame's longest vertex move (the trust region's, ``kernels.cluster.
  trust_region``; a per-frame maximum, not a per-cluster sum: entries are the frame's vertex slots);
- :func:`rescaled_terms` (one kernel for the CPU and CUDA: per-entry atomics, no blocks): the sums of
  :func:`tile_triangle_terms` and :func:`tile_vertex_terms` along the safeguard's scaled weights, from those
  along the weights and the terms of the scaled vertices alone.
"""

import warp as wp

from ..tolerances import BLOCK_DIM
from . import KERNEL_OPTIONS, occupancy_kernel
from .access import float_at, int_at, vec3_at
from .cluster import GROUP, grouped_entry, live_frame, step_length, volume_of
from .cluster_solve import jacobian_entry
from .normals import ring_normal_sum
from .terms import cubic_from_motion, gradient, normal_motion

wp.set_module_options(KERNEL_OPTIONS)

BLOCK = wp.constant(BLOCK_DIM)


@wp.func
def corner_share(r_next: wp.vec3, r_last: wp.vec3, d: wp.vec3) -> wp.float64:
    """6 × a corner's share of its triangle's volume rate along the corner's direction ``d``: ``∂(6 vol)/∂corner ·
    d``, the cross product of the other two corners (``r_next``, ``r_last``, in the triangle's cyclic order,
    relative to the cone's origin) with ``d``, in float32."""
    return wp.float64(wp.dot(wp.cross(r_next, r_last), d))


@wp.func
def own_cubic(r0: wp.vec3, r1: wp.vec3, r2: wp.vec3, e0: wp.vec3, e1: wp.vec3, e2: wp.vec3) -> wp.vec2d:
    """6 × a triangle's ``t²`` and ``t³`` coefficients of its volume along ``e`` (the directions of the corners
    its cluster steps, 0 at the others): :func:`wvp.kernels.terms.cubic_from_motion`, in float32."""
    n0, m1, m2 = normal_motion(r0, r1, r2, e0, e1, e2)
    cubic = cubic_from_motion(r0, e0, n0, m1, m2)
    return wp.vec2d(wp.float64(cubic[2]), wp.float64(cubic[3]))


@wp.func
def triangle_entry(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    tri: wp.vec3i,
    a: int,
    o: wp.vec3d,
    prism: int,
    volumes: int,
    jacobian_on: int,
    f: int,
    k: int,
    jacobian: wp.array(dtype=wp.float64),
) -> wp.vec4d:
    """Triangle ``tri`` of cluster ``a`` in frame ``f``: ``(its volume term (volumes), its share of J[a, a], of
    the t_a² and of the t_a³ coefficient of cluster a's volume along a's step (jacobian_on))``, the last two
    with the directions of the corners ``a`` steps (the others' 0: a border triangle's mixed terms are left
    out); its shares of ``J[a, c]``, ``c ≠ a``, are added to ``jacobian`` here. The volume term in
    float64; the Jacobian's terms (derivatives the solve only needs to a relative 1e-6) in float32, as the
    global method's cubic pass forms its terms. Reads by element index (:mod:`wvp.kernels.access`): the
    schedule's ``[frames, slots]`` arrays are contiguous with the same slots."""
    row = f * points.shape[1]  # every [frames, slots] array here is contiguous with the same slots
    # every read first (none waits on another, nor on an atomic: the kernel is bound by their latency)
    q0 = vec3_at(points, row + tri[0])
    q1 = vec3_at(points, row + tri[1])
    q2 = vec3_at(points, row + tri[2])
    vol = wp.float64(0.0)
    diag = wp.float64(0.0)
    c2 = wp.float64(0.0)
    c3 = wp.float64(0.0)
    if volumes != 0:
        vol = volume_of(wp.vec3d(q0), wp.vec3d(q1), wp.vec3d(q2), o, prism)
    if jacobian_on != 0:
        own0 = int_at(step_owner, row + tri[0])
        own1 = int_at(step_owner, row + tri[1])
        own2 = int_at(step_owner, row + tri[2])
        d0 = vec3_at(gradients, row + tri[0]) * float_at(weight, row + tri[0])
        d1 = vec3_at(gradients, row + tri[1]) * float_at(weight, row + tri[1])
        d2 = vec3_at(gradients, row + tri[2]) * float_at(weight, row + tri[2])
        o32 = wp.vec3(o)
        r0 = q0 - o32
        r1 = q1 - o32
        r2 = q2 - o32
        t0 = corner_share(r1, r2, d0)
        t1 = corner_share(r2, r0, d1)
        t2 = corner_share(r0, r1, d2)
        e0 = wp.vec3()
        e1 = wp.vec3()
        e2 = wp.vec3()
        if own0 == a:
            diag += t0
            e0 = d0
        if own1 == a:
            diag += t1
            e1 = d1
        if own2 == a:
            diag += t2
            e2 = d2
        if own0 == a or own1 == a or own2 == a:  # the t_a^2, t_a^3 terms of the triangle along a's own step
            own = own_cubic(r0, r1, r2, e0, e1, e2)
            c2 = own[0]
            c3 = own[1]
        if own0 >= 0 and own0 != a:
            wp.atomic_add(jacobian, jacobian_entry(jacobian, k, f, a, own0), t0 / wp.float64(6.0))
        if own1 >= 0 and own1 != a:
            wp.atomic_add(jacobian, jacobian_entry(jacobian, k, f, a, own1), t1 / wp.float64(6.0))
        if own2 >= 0 and own2 != a:
            wp.atomic_add(jacobian, jacobian_entry(jacobian, k, f, a, own2), t2 / wp.float64(6.0))
    return wp.vec4d(vol, diag / wp.float64(6.0), c2 / wp.float64(6.0), c3 / wp.float64(6.0))


@wp.func
def part_0(v: wp.vec4d) -> wp.float64:
    """``v[0]`` (for ``wp.tile_map``; likewise ``part_1``..``part_3``)."""
    return v[0]


@wp.func
def part_1(v: wp.vec4d) -> wp.float64:
    return v[1]


@wp.func
def part_2(v: wp.vec4d) -> wp.float64:
    return v[2]


@wp.func
def part_3(v: wp.vec4d) -> wp.float64:
    return v[3]


@occupancy_kernel(4)  # at most 64 registers a thread
def tile_triangle_terms(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    tri_slots: wp.array(dtype=wp.vec3i),
    tri_cluster: wp.array(dtype=wp.int32),
    cluster_shell: wp.array(dtype=wp.int32),
    cluster_origin: wp.array(dtype=wp.vec3d),
    prism: int,
    volumes: int,
    jacobian_on: int,
    k: int,
    shells: int,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    cluster_volume: wp.array(dtype=wp.float64),
    shell_volume: wp.array(dtype=wp.float64),
    jacobian: wp.array(dtype=wp.float64),
    curvature: wp.array(dtype=wp.float64),
):
    """Launch [frames, padded triangles], block_dim BLOCK_DIM: adds the volume terms of the block's triangles
    (cone to its shell's origin, ``cluster_origin[a]`` for the block's cluster ``a``, or prism) to its cluster
    and shell (``volumes``) and their shares of row ``a`` of the Jacobian and of ``a``'s own cubic,
    ``curvature`` (``jacobian_on``; wvp mode only). The frames of :func:`wvp.kernels.cluster.live_frame` only
    (a block is one frame: the branch is uniform)."""
    fj, t = wp.tid()
    tri = tri_slots[t]  # read with the frame list: neither waits on the other
    a = tri_cluster[t]
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    s = cluster_shell[a]
    term = wp.vec4d()
    if tri[0] >= 0:
        term = triangle_entry(points, gradients, weight, step_owner, tri, a, cluster_origin[a], prism, volumes,
                              jacobian_on, f, k, jacobian)
    if jacobian_on == 0:
        total = wp.tile_sum(wp.tile(term[0]))
        wp.tile_atomic_add(cluster_volume, total, offset=f * k + a)
        wp.tile_atomic_add(shell_volume, total, offset=f * shells + s)
        return
    # one block reduction of the four sums; each part added by the thread holding the sum (no broadcast)
    sums = wp.tile_sum(wp.tile(term, preserve_type=True))
    if volumes != 0:
        vol = wp.tile_map(part_0, sums)
        wp.tile_atomic_add(cluster_volume, vol, offset=f * k + a)
        wp.tile_atomic_add(shell_volume, vol, offset=f * shells + s)
    wp.tile_atomic_add(jacobian, wp.tile_map(part_1, sums), offset=jacobian_entry(jacobian, k, f, a, a))
    wp.tile_atomic_add(curvature, wp.tile_map(part_2, sums), offset=2 * (f * k + a))
    wp.tile_atomic_add(curvature, wp.tile_map(part_3, sums), offset=2 * (f * k + a) + 1)


@wp.kernel
def serial_triangle_terms(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    tri_slots: wp.array(dtype=wp.vec3i),
    tri_cluster: wp.array(dtype=wp.int32),
    cluster_shell: wp.array(dtype=wp.int32),
    cluster_origin: wp.array(dtype=wp.vec3d),
    prism: int,
    volumes: int,
    jacobian_on: int,
    k: int,
    shells: int,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    cluster_volume: wp.array(dtype=wp.float64),
    shell_volume: wp.array(dtype=wp.float64),
    jacobian: wp.array(dtype=wp.float64),
    curvature: wp.array(dtype=wp.float64),
):
    """:func:`tile_triangle_terms` for the CPU: launch [frames, padded triangles / BLOCK_DIM]."""
    fj, b = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    a = tri_cluster[b * BLOCK]
    s = cluster_shell[a]
    o = cluster_origin[a]
    acc = wp.vec4d()
    for t in range(b * BLOCK, (b + 1) * BLOCK):
        tri = tri_slots[t]
        if tri[0] >= 0:
            acc += triangle_entry(points, gradients, weight, step_owner, tri, a, o, prism, volumes, jacobian_on,
                                  f, k, jacobian)
    if volumes != 0:
        wp.atomic_add(cluster_volume, f * k + a, acc[0])
        wp.atomic_add(shell_volume, f * shells + s, acc[0])
    if jacobian_on != 0:
        wp.atomic_add(jacobian, jacobian_entry(jacobian, k, f, a, a), acc[1])
        wp.atomic_add(curvature, 2 * (f * k + a), acc[2])
        wp.atomic_add(curvature, 2 * (f * k + a) + 1, acc[3])


@wp.func
def scaled_direction(gradients: wp.array2d(dtype=wp.vec3), weight: wp.array2d(dtype=wp.float32),
                     step_owner: wp.array2d(dtype=wp.int32), f: int, s: int, a: int) -> wp.vec3:
    """``w_v g_v`` of slot ``s`` in frame ``f`` if cluster ``a`` steps it, else 0: the direction
    :func:`triangle_entry` gives a corner in ``a``'s own cubic."""
    if step_owner[f, s] == a:
        return gradients[f, s] * weight[f, s]
    return wp.vec3()


@wp.kernel
def rescaled_terms(
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    scaled: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_pairs: wp.array(dtype=wp.vec2i),
    incidence_triangle: wp.array(dtype=wp.int32),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_cluster: wp.array(dtype=wp.int32),
    cluster_origin: wp.array(dtype=wp.vec3d),
    k: int,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    jacobian: wp.array(dtype=wp.float64),
    shell_rate: wp.array(dtype=wp.float64),
    curvature: wp.array(dtype=wp.float64),
):
    """Launch [frames, grouped_threads(slots)] (CPU and CUDA: no tile operations): turns a pass's sums along
    ``weight`` into those along ``scaled`` (the safeguard's weights, ``kernels.cluster.scaled_weights``; the
    points and gradients unchanged), ``J`` as the triangle sums left it (before a solve factored it), ``G`` and
    the curvature, by the terms of the vertices whose weight was scaled only (a few per cent of a frame's):
    for such a vertex ``v`` stepped by ``c``, ``G_c += (w'_v − w_v) |g_v|²`` and, over its triangles ``t`` (of
    cluster ``a``), ``J[a, c] +=`` its corner's share along ``w'_v g_v`` less that along ``w_v g_v``; and a
    triangle of ``a`` with a scaled corner that ``a`` steps changes ``a``'s own cubic, added once, by the first
    such corner. Each term is the float32 term :func:`tile_triangle_terms` and :func:`tile_vertex_terms` form,
    so the sums are those of summing along ``scaled`` again up to the order of their float64 additions. The
    frames of :func:`wvp.kernels.cluster.live_frame` only."""
    fj, i = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    row = f * points.shape[1]
    for j in range(GROUP):
        s = grouped_entry(i, j, weight.shape[1])
        if s < 0:
            continue
        c = step_owner[f, s]
        w = weight[f, s]
        w_scaled = scaled[f, s]
        if c < 0 or w_scaled == w:
            continue
        g = gradients[f, s]
        gg = wp.float64(wp.dot(g, g))
        wp.atomic_add(shell_rate, f * k + c, wp.float64(w_scaled) * gg - wp.float64(w) * gg)
        for e in range(incidence_offsets[s], incidence_offsets[s + 1]):
            tri_slot = incidence_triangle[e]
            a = triangle_cluster[tri_slot]
            pair = incidence_pairs[e]  # the other two corners in the triangle's cyclic order
            o32 = wp.vec3(cluster_origin[a])
            r_next = vec3_at(points, row + pair[0]) - o32
            r_last = vec3_at(points, row + pair[1]) - o32
            share = corner_share(r_next, r_last, g * w_scaled) - corner_share(r_next, r_last, g * w)
            wp.atomic_add(jacobian, jacobian_entry(jacobian, k, f, a, c), share / wp.float64(6.0))
            if c == a:  # a's own cubic changes: taken once, by the triangle's first corner a steps and scaled
                tri = triangle_slots[tri_slot]
                lead = -1
                for m in range(3):
                    v = tri[m]
                    if lead < 0 and step_owner[f, v] == a and scaled[f, v] != weight[f, v]:
                        lead = v
                if lead == s:
                    r0 = vec3_at(points, row + tri[0]) - o32
                    r1 = vec3_at(points, row + tri[1]) - o32
                    r2 = vec3_at(points, row + tri[2]) - o32
                    after = own_cubic(r0, r1, r2, scaled_direction(gradients, scaled, step_owner, f, tri[0], a),
                                      scaled_direction(gradients, scaled, step_owner, f, tri[1], a),
                                      scaled_direction(gradients, scaled, step_owner, f, tri[2], a))
                    before = own_cubic(r0, r1, r2, scaled_direction(gradients, weight, step_owner, f, tri[0], a),
                                       scaled_direction(gradients, weight, step_owner, f, tri[1], a),
                                       scaled_direction(gradients, weight, step_owner, f, tri[2], a))
                    wp.atomic_add(curvature, 2 * (f * k + a), (after[0] - before[0]) / wp.float64(6.0))
                    wp.atomic_add(curvature, 2 * (f * k + a) + 1, (after[1] - before[1]) / wp.float64(6.0))


@wp.func
def vertex_entry(
    points: wp.array2d(dtype=wp.vec3),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_pairs: wp.array(dtype=wp.vec2i),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    f: int,
    s: int,
    owner: int,
    measure: int,
    k: int,
    gradients: wp.array2d(dtype=wp.vec3),
    shell_rate: wp.array(dtype=wp.float64),
) -> wp.vec2d:
    """Slot ``s`` (owned by cluster ``owner``) in frame ``f``: ``g_v`` (``measure``: from the one-ring, written;
    else read); returns ``(w_v |g_v|² if ``owner`` steps it, |g_v|²)``; the rate of a vertex another cluster
    steps is added to ``shell_rate`` here."""
    c = step_owner[f, s]  # the reads before the gradient's write (a read after a write waits for it)
    w = weight[f, s]
    g = gradients[f, s]
    if measure != 0:
        g = gradient(ring_normal_sum(points, incidence_offsets, incidence_pairs, f, s))
        gradients[f, s] = g
    gg = wp.float64(wp.dot(g, g))
    rate = wp.float64(0.0)
    if c == owner:
        rate = wp.float64(w) * gg
    elif c >= 0:
        wp.atomic_add(shell_rate, f * k + c, wp.float64(w) * gg)
    return wp.vec2d(rate, gg)


@wp.kernel
def tile_vertex_terms(
    points: wp.array2d(dtype=wp.vec3),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_pairs: wp.array(dtype=wp.vec2i),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    vertex_slot: wp.array(dtype=wp.int32),
    vertex_cluster: wp.array(dtype=wp.int32),
    denominators: int,
    measure: int,
    k: int,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    gradients: wp.array2d(dtype=wp.vec3),
    shell_rate: wp.array(dtype=wp.float64),
    paper_denominator: wp.array(dtype=wp.float64),
):
    """Launch [frames, grouped_threads(padded vertices)], block_dim BLOCK_DIM: ``g_v = 1/6 Σ n_t``
    (``measure``; else the gradients as they are); ``G_c += w_v |g_v|²`` over the vertices ``c`` steps (the
    shell volume's rate along cluster ``c``'s step); with ``denominators`` (paper mode) ``Σ_{v∈c} |g_v|²``
    over the vertices ``c`` owns (Eq. 4.2's denominator). The frames of :func:`wvp.kernels.cluster.live_frame`
    only."""
    fj, i = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    for j in range(GROUP):
        e = grouped_entry(i, j, vertex_slot.shape[0])
        if e >= 0:
            c = vertex_cluster[e]
            s = vertex_slot[e]
            term = wp.vec2d()
            if s >= 0:
                term = vertex_entry(points, incidence_offsets, incidence_pairs, weight, step_owner, f, s, c, measure,
                                    k, gradients, shell_rate)
            rate = term[0]
            gg = term[1]
            wp.tile_atomic_add(shell_rate, wp.tile_sum(wp.tile(rate)), offset=f * k + c)
            if denominators != 0:
                wp.tile_atomic_add(paper_denominator, wp.tile_sum(wp.tile(gg)), offset=f * k + c)


@wp.kernel
def serial_vertex_terms(
    points: wp.array2d(dtype=wp.vec3),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_pairs: wp.array(dtype=wp.vec2i),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    vertex_slot: wp.array(dtype=wp.int32),
    vertex_cluster: wp.array(dtype=wp.int32),
    denominators: int,
    measure: int,
    k: int,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    gradients: wp.array2d(dtype=wp.vec3),
    shell_rate: wp.array(dtype=wp.float64),
    paper_denominator: wp.array(dtype=wp.float64),
):
    """:func:`tile_vertex_terms` for the CPU: launch [frames, padded vertices / BLOCK_DIM]."""
    fj, b = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    c = vertex_cluster[b * BLOCK]
    acc = wp.vec2d()
    for i in range(b * BLOCK, (b + 1) * BLOCK):
        s = vertex_slot[i]
        if s >= 0:
            acc += vertex_entry(points, incidence_offsets, incidence_pairs, weight, step_owner, f, s, c, measure,
                                k, gradients, shell_rate)
    wp.atomic_add(shell_rate, f * k + c, acc[0])
    if denominators != 0:
        wp.atomic_add(paper_denominator, f * k + c, acc[1])


@wp.kernel
def tile_weight_sums(
    weight: wp.array2d(dtype=wp.float32),
    vertex_slot: wp.array(dtype=wp.int32),
    vertex_cluster: wp.array(dtype=wp.int32),
    k: int,
    sums: wp.array(dtype=wp.float64),
    counts: wp.array(dtype=wp.float64),
):
    """Launch [frames, grouped_threads(padded vertices)], block_dim BLOCK_DIM: per cluster the sum of its
    owned vertices' weights and their count (Eq. 4.4's mean ``DGV_c``)."""
    f, i = wp.tid()
    for j in range(GROUP):
        e = grouped_entry(i, j, vertex_slot.shape[0])
        if e >= 0:
            c = vertex_cluster[e]
            s = vertex_slot[e]
            w = wp.float64(0.0)
            n = wp.float64(0.0)
            if s >= 0:
                w = wp.float64(weight[f, s])
                n = wp.float64(1.0)
            wp.tile_atomic_add(sums, wp.tile_sum(wp.tile(w)), offset=f * k + c)
            wp.tile_atomic_add(counts, wp.tile_sum(wp.tile(n)), offset=f * k + c)


@wp.kernel
def serial_weight_sums(
    weight: wp.array2d(dtype=wp.float32),
    vertex_slot: wp.array(dtype=wp.int32),
    vertex_cluster: wp.array(dtype=wp.int32),
    k: int,
    sums: wp.array(dtype=wp.float64),
    counts: wp.array(dtype=wp.float64),
):
    """:func:`tile_weight_sums` for the CPU: launch [frames, padded vertices / BLOCK_DIM]."""
    f, b = wp.tid()
    c = vertex_cluster[b * BLOCK]
    w = wp.float64(0.0)
    n = wp.float64(0.0)
    for i in range(b * BLOCK, (b + 1) * BLOCK):
        s = vertex_slot[i]
        if s >= 0:
            w += wp.float64(weight[f, s])
            n += wp.float64(1.0)
    wp.atomic_add(sums, f * k + c, w)
    wp.atomic_add(counts, f * k + c, n)


@wp.kernel
def tile_frame_max(values: wp.array2d(dtype=wp.float32), frame_max: wp.array(dtype=wp.float32)):
    """Launch [frames, grouped_threads(slots)], block_dim BLOCK_DIM (slots a multiple of it): ``frame_max[f] =
    max(frame_max[f], max_s values[f, s])``, one atomic per block (Eq. 4.5's normalisation)."""
    f, i = wp.tid()
    for j in range(GROUP):
        s = grouped_entry(i, j, values.shape[1])
        if s >= 0:
            v = values[f, s]
            top = wp.tile_max(wp.tile(v))
            if s % wp.block_dim() == 0:
                wp.atomic_max(frame_max, f, top[0])


@wp.kernel
def serial_frame_max(values: wp.array2d(dtype=wp.float32), frame_max: wp.array(dtype=wp.float32)):
    """:func:`tile_frame_max` for the CPU: launch [frames, slots / BLOCK_DIM]."""
    f, b = wp.tid()
    top = values[f, b * BLOCK]
    for s in range(b * BLOCK + 1, (b + 1) * BLOCK):
        top = wp.max(top, values[f, s])
    wp.atomic_max(frame_max, f, top)


@wp.kernel
def tile_longest_steps(
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    step: wp.array(dtype=wp.float64),
    retry: wp.array(dtype=wp.int32),
    k: int,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    longest: wp.array(dtype=wp.float32),
):
    """Launch [frames, grouped_threads(slots)], block_dim BLOCK_DIM (slots a multiple of it): ``longest[f]``
    (zeroed before) = the largest :func:`wvp.kernels.cluster.step_length` of the frame, one atomic per block
    (a block is one frame: the early return is uniform)."""
    fj, i = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    if retry[f] != 0:
        return
    for j in range(GROUP):
        s = grouped_entry(i, j, gradients.shape[1])
        if s >= 0:
            top = wp.tile_max(wp.tile(step_length(gradients, weight, step_owner, step, k, f, s)))
            if s % wp.block_dim() == 0 and top[0] > 0.0:
                wp.atomic_max(longest, f, top[0])


@wp.kernel
def serial_longest_steps(
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    step: wp.array(dtype=wp.float64),
    retry: wp.array(dtype=wp.int32),
    k: int,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    longest: wp.array(dtype=wp.float32),
):
    """:func:`tile_longest_steps` for the CPU: launch [frames, slots / BLOCK_DIM]."""
    fj, b = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    if retry[f] != 0:
        return
    top = float(0.0)
    for s in range(b * BLOCK, (b + 1) * BLOCK):
        top = wp.max(top, step_length(gradients, weight, step_owner, step, k, f, s))
    if top > 0.0:
        wp.atomic_max(longest, f, top)
