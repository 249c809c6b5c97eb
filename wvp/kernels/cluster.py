"""Kernels of the local method (thesis Ch. 4, method §7): the virtual caps of open shells and of clusters, the
frame targets (Eq. 4.3), the step owners, the no-flip safeguard and the step, Eq. 4.4–4.5 weights, batched
over frames. The per-cluster sums (volumes, their Jacobian, the shell rates) are block-reduced in
:mod:`wvp.kernels.cluster_blocks`; the per-frame solve is :mod:`wvp.kernels.cluster_solve`; orchestration
:mod:`wvp.core.local`; the host reference of the clusters and of Eq. 4.3–4.5 is :mod:`wvp.cluster`.

Layout: points, gradients and weights are frame-major ``[frames, slots]`` (the corrector's slot layout);
per-cluster sums are flat ``[frame * k + c]`` float64, the Jacobian frame-minor ``[(a * k + c) * frames + frame]``
(:mod:`wvp.kernels.cluster_solve`).
Triangles come as one list of vertex-slot triples sorted by cluster in blocks of one cluster each
(``tri_slots``, ``tri_cluster``; a padding entry is ``(-1, -1, -1)``, see :mod:`wvp.kernels.cluster_blocks`).

Two volumes per cluster:

- the **additive** volume (``cluster_blocks.tile_triangle_terms``): the cones of the cluster's triangles to its shell's
  origin (paper: the thesis prisms, Eq. 2.1). They add up to the shell's volume (open shells: plus the
  virtual caps), so restoring them restores the shell; this is what the correction solves for.
- the **closed** volume (§4.3's per-cluster volume in wvp mode): the additive cones plus those of the
  virtual caps of the cluster's boundary loops (each fanned to its centroid, :func:`loop_sums` and
  :func:`cap_volumes`), to the same origin: the volume of a closed surface, so it does not depend on the
  origin and a cluster that only moves keeps it (the device twin of ``wvp.cluster.cluster_volumes`` in mode
  ``"wvp"``). Its change ``ΔV_c`` says how much volume cluster ``c`` lost (:func:`frame_targets`).

The step: cluster ``c`` moves the vertices it steps (:func:`step_owners`) by ``u_v = t_c w_v g_v`` (``g_v`` the
shell's volume gradient, ``w_v`` the weight); ``J[a, c] = ∂Vol_a/∂t_c = Σ_{v stepped by c} ⟨∂Vol_a/∂p_v,
w_v g_v⟩`` with ``∂(6 vol_t)/∂a = (b-o)×(c-o)`` (cyclic), exact for the additive volumes.
"""

import warp as wp

from . import KERNEL_OPTIONS, occupancy_kernel
from .access import float_at, int_at, vec3_at
from .correction import FLIP_HORIZON
from .terms import cone_volume, flip_bounds, normal_motion, normal_resolved, prism_volume, side_bound
from .volume import BLOCK

wp.set_module_options(KERNEL_OPTIONS)


@wp.func
def volume_of(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, o: wp.vec3d, prism: int) -> wp.float64:
    """A triangle's volume term: the cone to ``o`` (wvp) or the thesis prism (``prism`` ≠ 0, Eq. 2.1)."""
    if prism != 0:
        return prism_volume(a, b, c)
    return cone_volume(a, b, c, o)


#: Entry blocks (of ``BLOCK_DIM`` triangles or slots) a CUDA block of a per-pass kernel walks, one after another
#: (:func:`grouped_entry`; here and in :mod:`wvp.kernels.cluster_blocks`): a launch covers every frame of its
#: frame list (:func:`live_frame`), and the blocks of a frame that stopped return at once, but each still has to
#: be scheduled; fewer, longer blocks make the passes where few frames are live cheaper.
GROUP = wp.constant(4)


@wp.func
def grouped_entry(i: int, j: int, entries: int) -> int:
    """The entry thread ``i`` (its index along the entries of a ``grouped_threads`` launch,
    :mod:`wvp.core.local`) takes in the ``j``-th of its block's ``GROUP`` entry blocks, or -1 past the last
    block (the same for the whole CUDA block, so the tile operations after it stay uniform)."""
    b = (i // BLOCK) * GROUP + j
    if b * BLOCK >= entries:
        return -1
    return b * BLOCK + i % BLOCK


@wp.func
def live_frame(frames: wp.array(dtype=wp.int32), stepping: wp.array(dtype=wp.int32),
               pass_index: wp.array(dtype=wp.int32), fj: int) -> int:
    """The frame a per-pass launch's frame entry ``fj`` works on, or -1: ``f = frames[fj]`` (the launch's frame
    list, :func:`list_frames`: every frame in order, or the frames still stepping, -1 past them) where it is
    worked on in this pass: the first pass, or it steps again (``stepping``, set by the last stop test,
    :func:`wvp.kernels.cluster_solve.solve_frames`). A frame that stopped does not move again, so its sums,
    error and assigned volumes stay as its last stop test left them."""
    f = frames[fj]
    if f < 0:  # past the list's end (stepping[-1] is not to be read)
        return -1
    if pass_index[0] == 0 or stepping[f] != 0:
        return f
    return -1


@wp.kernel
def count_frames(stepping: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32)):
    """Launch [frames]: ``count[0] +=`` the frames stepping again (zeroed before, by :func:`fewer_frames`)."""
    f = wp.tid()
    if stepping[f] != 0:
        wp.atomic_add(count, 0, 1)


@wp.kernel
def fewer_frames(any_active: wp.array(dtype=wp.int32), capacity: int, count: wp.array(dtype=wp.int32),
                 many: wp.array(dtype=wp.int32)):
    """Launch [1], after :func:`count_frames`: ``many[0] = 1`` while some frame steps again and more than
    ``capacity`` do (the passes on every frame go on), else 0 (the rest run on a compacted list); zeroes
    ``count``."""
    many[0] = 0
    if any_active[0] != 0 and count[0] > capacity:
        many[0] = 1
    count[0] = 0


@wp.kernel
def list_frames(stepping: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
                frames: wp.array(dtype=wp.int32)):
    """Launch [frames]: append each frame stepping again to ``frames`` (filled with -1 and ``count`` zeroed
    before; in no particular order: the frames' work is independent, so the result does not depend on it).
    A frame that stopped never steps again, so the list covers every later pass."""
    f = wp.tid()
    if stepping[f] != 0:
        frames[wp.atomic_add(count, 0, 1)] = f


@wp.kernel
def clear_sums(
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    k: int,
    shells: int,
    jacobian_on: int,
    cluster_volume: wp.array(dtype=wp.float64),
    shell_volume: wp.array(dtype=wp.float64),
    jacobian: wp.array(dtype=wp.float64),
    shell_rate: wp.array(dtype=wp.float64),
    paper_denominator: wp.array(dtype=wp.float64),
    curvature: wp.array(dtype=wp.float64),
):
    """Launch [frames, max(k k (jacobian_on), k, shells)]: zero the sums a pass accumulates for the frames of
    :func:`live_frame`: the additive cluster and the shell volumes, the shell rates and Eq. 4.2's
    denominators, and the Jacobian and the clusters' own cubic coefficients ``curvature`` (``jacobian_on``: wvp
    mode; in paper mode the Jacobian is a placeholder)."""
    fj, i = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    zero = wp.float64(0.0)
    if jacobian_on != 0 and i < k * k:
        jacobian[i * (jacobian.shape[0] // (k * k)) + f] = zero  # frame-minor (cluster_solve)
    if i < k:
        shell_rate[f * k + i] = zero
        paper_denominator[f * k + i] = zero
        if jacobian_on != 0:
            curvature[2 * (f * k + i)] = zero
            curvature[2 * (f * k + i) + 1] = zero
        cluster_volume[f * k + i] = zero
    if i < shells:
        shell_volume[f * shells + i] = zero


@wp.kernel
def loop_sums(
    points: wp.array2d(dtype=wp.vec3),
    member_slot: wp.array(dtype=wp.int32),
    member_next: wp.array(dtype=wp.int32),
    member_loop: wp.array(dtype=wp.int32),
    loop_owner: wp.array(dtype=wp.int32),
    owner_origin: wp.array(dtype=wp.vec3d),
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
):
    """Launch [frames, loop members]: ``S_L += b − o``, ``C_L += (b_next − o) × (b − o)`` (float64, ``o`` the
    loop owner's origin), the frames of :func:`live_frame`."""
    fj, m = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    loop = member_loop[m]
    o = owner_origin[loop_owner[loop]]
    b = wp.vec3d(points[f, member_slot[m]]) - o
    nb = wp.vec3d(points[f, member_next[m]]) - o
    wp.atomic_add(loop_sum, f, loop, b)
    wp.atomic_add(loop_cross, f, loop, wp.cross(nb, b))


@wp.kernel
def cap_volumes(
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
    loop_offsets: wp.array(dtype=wp.int32),
    loop_owner: wp.array(dtype=wp.int32),
    owners: int,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    volume: wp.array(dtype=wp.float64),
):
    """Launch [frames, loops]: adds each virtual cap ``1/6 m · C`` to its owner's volume ``[frame * owners + owner]``
    (the frames of :func:`live_frame`)."""
    fj, loop = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    n = wp.float64(loop_offsets[loop + 1] - loop_offsets[loop])
    wp.atomic_add(volume, f * owners + loop_owner[loop],
                  wp.dot(loop_sum[f, loop] / n, loop_cross[f, loop]) / wp.float64(6.0))


@wp.func
def corner_step(step: wp.array(dtype=wp.float64), f: int, k: int, c: int) -> wp.float64:
    """The step ``t_c`` of frame ``f`` of the cluster ``c`` stepping a corner; 0 for a corner no cluster
    steps (``c < 0``)."""
    if c < 0:
        return wp.float64(0.0)
    return step[f * k + c]


@wp.func
def triangle_bound(
    input_points: wp.array2d(dtype=wp.vec3),
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    step: wp.array(dtype=wp.float64),
    tri: wp.vec3i,
    k: int,
    f: int,
    single: int,
) -> wp.float64:
    """The no-flip safeguard's bound (method §4) of triangle ``tri`` in frame ``f``: ``t⁺`` of
    :func:`wvp.kernels.terms.flip_bounds` along the frame's step ``d_v = t_c w_v g_v`` (the input pose's normals
    as reference); ``1e300`` when it sets none (also, without solving, when no corner moves, ``d = 0``, where
    the quadratic is constant: most of a shot's clusters take no step).

    ``single``: the quadratic in float32 with the global method's horizon (:func:`wvp.kernels.terms.side_bound`,
    ``tol.flip_horizon`` steps: a triangle proven safe that far gets that bound), as the CUDA kernel
    :func:`step_bounds` uses it (float64 division and square root are slow there); else in float64, as the
    CPU's :func:`serial_step_bounds` does (float32 products of a tiny cluster step are denormals, which an
    x86 CPU runs many times slower: docs/performance.md). Reads by element index (:mod:`wvp.kernels.access`):
    the schedule's ``[frames, slots]`` arrays are contiguous with the same slots."""
    row = f * points.shape[1]  # every [frames, slots] array here is contiguous with the same slots
    # the corners' steps first; past them, every read at once (none waits on another)
    c0 = int_at(step_owner, row + tri[0])
    c1 = int_at(step_owner, row + tri[1])
    c2 = int_at(step_owner, row + tri[2])
    t0 = corner_step(step, f, k, c0)
    t1 = corner_step(step, f, k, c1)
    t2 = corner_step(step, f, k, c2)
    if t0 == wp.float64(0.0) and t1 == wp.float64(0.0) and t2 == wp.float64(0.0):
        return wp.float64(1.0e300)
    d0 = wp.vec3d(vec3_at(gradients, row + tri[0]) * float_at(weight, row + tri[0])) * t0
    d1 = wp.vec3d(vec3_at(gradients, row + tri[1]) * float_at(weight, row + tri[1])) * t1
    d2 = wp.vec3d(vec3_at(gradients, row + tri[2]) * float_at(weight, row + tri[2])) * t2
    ra = vec3_at(input_points, row + tri[0])
    rb = vec3_at(input_points, row + tri[1])
    rc = vec3_at(input_points, row + tri[2])
    pa = vec3_at(points, row + tri[0])
    pb = vec3_at(points, row + tri[1])
    pc = vec3_at(points, row + tri[2])
    if single != 0:
        r = wp.cross(rb - ra, rc - ra)
        n0, m1, m2 = normal_motion(pa, pb, pc, wp.vec3(d0), wp.vec3(d1), wp.vec3(d2))
        bound = side_bound(wp.dot(r, n0), wp.dot(r, m1), wp.dot(r, m2), 1.0, float(FLIP_HORIZON))[1]
        if bound < wp.float64(FLIP_HORIZON):  # noqa: SIM102 (Warp evaluates both operands of `and`)
            if not normal_resolved(r, ra, rb, rc):  # collapsed in the input: no bound
                return wp.float64(1.0e300)
        return bound
    b = flip_bounds(wp.vec3d(ra), wp.vec3d(rb), wp.vec3d(rc), wp.vec3d(pa), wp.vec3d(pb), wp.vec3d(pc), d0, d1, d2)
    return b[1]


@occupancy_kernel(5)  # at most 51 registers a thread
def step_bounds(
    input_points: wp.array2d(dtype=wp.vec3),
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    step: wp.array(dtype=wp.float64),
    tri_slots: wp.array(dtype=wp.vec3i),
    tri_slot_id: wp.array(dtype=wp.int32),
    k: int,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    bound: wp.array2d(dtype=wp.float64),
):
    """Launch [frames, grouped_threads(triangles)] (CUDA): :func:`triangle_bound` of every triangle into
    ``bound[f, triangle slot]``, in float32; the frames of :func:`live_frame` only."""
    fj, i = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:  # a stopped frame
        return
    for j in range(GROUP):
        t = grouped_entry(i, j, tri_slots.shape[0])
        if t >= 0:
            tri = tri_slots[t]
            if tri[0] >= 0:  # not padding of the cluster blocks
                bound[f, tri_slot_id[t]] = triangle_bound(input_points, points, gradients, weight, step_owner, step,
                                                          tri, k, f, 1)


@wp.kernel
def serial_step_bounds(
    input_points: wp.array2d(dtype=wp.vec3),
    points: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    step: wp.array(dtype=wp.float64),
    tri_slots: wp.array(dtype=wp.vec3i),
    tri_slot_id: wp.array(dtype=wp.int32),
    k: int,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    bound: wp.array2d(dtype=wp.float64),
):
    """:func:`step_bounds` for the CPU: launch [frames, triangles / BLOCK_DIM], a thread walks one block (Warp
    runs CPU threads one after another: one set-up per block, not per triangle)."""
    fj, b = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    for t in range(b * BLOCK, (b + 1) * BLOCK):
        tri = tri_slots[t]
        if tri[0] >= 0:
            bound[f, tri_slot_id[t]] = triangle_bound(input_points, points, gradients, weight, step_owner, step,
                                                      tri, k, f, 0)


@wp.func
def vertex_factor(bound: wp.array2d(dtype=wp.float64), incidence_offsets: wp.array(dtype=wp.int32),
                  incidence_triangle: wp.array(dtype=wp.int32), margin: wp.float64, f: int, s: int) -> wp.float64:
    """The no-flip factor of vertex slot ``s`` in frame ``f``, ``φ_v = min(1, margin · min_{t∋v} t⁺_t)`` of the
    bounds of :func:`step_bounds`: a sliver or a fold holds back its own corners, not the frame."""
    phi = wp.float64(1.0)
    for e in range(incidence_offsets[s], incidence_offsets[s + 1]):
        phi = wp.min(phi, margin * bound[f, incidence_triangle[e]])
    return phi


@wp.kernel
def scaled_weights(
    weight: wp.array2d(dtype=wp.float32),
    bound: wp.array2d(dtype=wp.float64),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_triangle: wp.array(dtype=wp.int32),
    margin: wp.float64,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    scaled: wp.array2d(dtype=wp.float32),
    flagged: wp.array(dtype=wp.int32),
):
    """Launch [frames, grouped_threads(slots)]: ``w'_v = φ_v w_v`` (:func:`vertex_factor` of
    :func:`step_bounds`); the step is then solved again along the scaled directions. The frames of
    :func:`live_frame` only; ``flagged[f] = 1`` (zeroed before) for a frame stepping on whose directions
    changed: only those need the step solved again (for the others ``w' = w`` bitwise, so the step solved
    along ``w`` stands)."""
    fj, i = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    for j in range(GROUP):
        s = grouped_entry(i, j, weight.shape[1])
        if s >= 0:
            phi = vertex_factor(bound, incidence_offsets, incidence_triangle, margin, f, s)
            w = weight[f, s]
            value = w * float(phi)
            scaled[f, s] = value
            if value != w and stepping[f] != 0:
                flagged[f] = 1  # every writer writes 1


@wp.func
def step_length(
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    step: wp.array(dtype=wp.float64),
    k: int,
    f: int,
    s: int,
) -> float:
    """``|t_c w_v g_v|`` of vertex slot ``s`` in frame ``f``, ``c`` the cluster stepping it (0 for a vertex no
    cluster steps): what ``wvp.kernels.cluster_blocks``' ``longest_steps`` reduce to the frame's longest move,
    for :func:`trust_region` (they skip the frames :func:`live_frame` leaves out and those going back,
    ``retry``)."""
    c = step_owner[f, s]
    if c < 0:
        return 0.0
    return wp.length(gradients[f, s] * weight[f, s]) * float(wp.abs(step[f * k + c]))


@wp.kernel
def trust_region(longest: wp.array(dtype=wp.float32), retry: wp.array(dtype=wp.int32),
                 whole: wp.array(dtype=wp.int32), radius: wp.array(dtype=wp.float64),
                 fallback: wp.array(dtype=wp.int32), k: int,
                 step: wp.array(dtype=wp.float64), damping: wp.array(dtype=wp.float64),
                 scaled: wp.array(dtype=wp.int32)):
    """Launch [frames, k] (wvp mode): for a frame that scales its step as a whole (``whole`` = 1, set by
    :func:`wvp.kernels.cluster_solve.solve_frames` once a clipped step raised its error) the trust region
    ``t_c ← α_f t_c``, ``α_f = min(1, radius[f] / longest[f])`` (``wvp.kernels.cluster_blocks``'
    ``longest_steps``): no vertex moves more than the frame's trust radius in one pass, and the step keeps
    the direction it was solved along (a per-vertex clip, :func:`apply_step`, bends it, and a step that is
    not the solved one need not lower the error however short). Before :func:`step_bounds`, so the no-flip
    bounds are those of the step taken.
    A frame on the shell-level fallback (``fallback``) is not scaled: its step is the shell's own linear step,
    bounded by the no-flip factors alone, as the global method's. ``damping[f]`` receives ``α_f`` (1 for a
    frame that clips; halved for a frame going back half way,
    ``retry`` = 1), for the stall test; a frame that clips gets ``whole[f]`` = -1 where its step is long
    enough to be clipped (``longest`` beyond the radius, which is the clip length then), else 0. A frame
    whose step it scales gets ``scaled[f]`` = 1: the no-flip bounds measured along the unscaled step no
    longer stand (``wvp.core.local.Local.run_pass`` measures them again for those frames only)."""
    f, c = wp.tid()
    if retry[f] != 0:
        if c == 0 and retry[f] == 1:
            damping[f] = damping[f] * wp.float64(0.5)
        return
    alpha = wp.float64(1.0)
    top = wp.float64(longest[f])
    if whole[f] > 0 and top > radius[f] and fallback[f] == 0:
        alpha = radius[f] / top
        step[f * k + c] = step[f * k + c] * alpha
        if c == 0:
            scaled[f] = 1  # its no-flip bounds are those of the longer step: measured again
    if c == 0:
        damping[f] = alpha
        if whole[f] <= 0:  # clipping: -1 where this step's clip can act (some vertex would move beyond)
            whole[f] = wp.where(top > radius[f], -1, 0)


@occupancy_kernel(5)  # at most 51 registers a thread
def apply_step(
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    step_owner: wp.array2d(dtype=wp.int32),
    step: wp.array(dtype=wp.float64),
    bound: wp.array2d(dtype=wp.float64),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_triangle: wp.array(dtype=wp.int32),
    retry: wp.array(dtype=wp.int32),
    margin: wp.float64,
    cap: float,
    whole: wp.array(dtype=wp.int32),
    fallback: wp.array(dtype=wp.int32),
    k: int,
    frames: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    pass_index: wp.array(dtype=wp.int32),
    points: wp.array2d(dtype=wp.vec3),
    base: wp.array2d(dtype=wp.vec3),
):
    """Launch [frames, grouped_threads(slots)]. A frame whose last step raised its error (``retry``) goes back
    half way to the pose it stepped from, ``p = (p + base) / 2`` (``retry`` = 2: all the way, ``p = base``, to
    step again scaled as a whole); any other keeps ``base = p`` and steps ``p_v += φ_v t_c w_v g_v``, ``c``
    the cluster stepping ``v`` and ``φ_v`` the vertex's no-flip factor (:func:`vertex_factor`), so that a
    sliver or a fold holds back its own corners, not the frame. The trust region: each vertex's move is
    clipped to ``cap``, unless the frame scales its step as a whole (``whole`` = 1, wvp mode only:
    :func:`trust_region` scaled it before) or is on the shell-level fallback (``fallback``: like the global
    method's step, bounded by the no-flip factors alone, so a shell whose restoration needs moves of many edge
    lengths gets there in a few passes on any mesh resolution). A frame that stopped (:func:`live_frame`)
    stays as it is (its step is 0)."""
    fj, i = wp.tid()
    f = live_frame(frames, stepping, pass_index, fj)
    if f < 0:
        return
    back = retry[f]
    for j in range(GROUP):
        s = grouped_entry(i, j, points.shape[1])
        if s >= 0:
            if back == 2:
                points[f, s] = base[f, s]
            elif back != 0:
                points[f, s] = (points[f, s] + base[f, s]) * 0.5
            else:  # the reads first, the writes last (a read after a write waits for it)
                p = points[f, s]
                c = step_owner[f, s]
                g = gradients[f, s]
                w = weight[f, s]
                q = p
                if c >= 0:
                    t = step[f * k + c]
                    phi = wp.float64(1.0)
                    if t != wp.float64(0.0):  # (a vertex that takes no step needs no factor)
                        phi = vertex_factor(bound, incidence_offsets, incidence_triangle, margin, f, s)
                    u = g * (w * float(phi * t))
                    length = wp.length(u)
                    if whole[f] <= 0 and fallback[f] == 0 and length > cap:
                        u = u * (cap / length)
                    q = p + u
                base[f, s] = p
                points[f, s] = q


@wp.kernel
def frame_targets(
    rest_volume: wp.array(dtype=wp.float64),
    measured_volume: wp.array(dtype=wp.float64),
    cluster_volume: wp.array(dtype=wp.float64),
    shell_volume: wp.array(dtype=wp.float64),
    shell_target: wp.array(dtype=wp.float64),
    neighbour_offsets: wp.array(dtype=wp.int32),
    neighbour_indices: wp.array(dtype=wp.int32),
    cluster_shell: wp.array(dtype=wp.int32),
    smooth: int,
    k: int,
    shells: int,
    scratch: wp.array(dtype=wp.float64),
    shell_sums: wp.array(dtype=wp.float64),
    change: wp.array(dtype=wp.float64),
    target: wp.array(dtype=wp.float64),
    share: wp.array(dtype=wp.float64),
):
    """Launch [frames], on the input (first pass): each cluster's volume change and target.

    1. ``ΔV_c = Vol_c(rest) − Vol_c`` of the §4.3 per-cluster volume ``measured_volume`` (wvp: closed by the
       cluster's virtual caps, module docstring; paper: the prisms);
    2. ``smooth`` Jacobi rounds of Eq. 4.3, ``ΔV_c ← (Σ_{j∈N_c} ΔV_j + ΔV_c) / (|N_c| + 1)``;
    3. the shell-level constraint: what the shell must still gain, ``R_s = (V⁰_s − V_s) − Σ_{c∈s} ΔV_c``
       (smoothing's change of the total and the clusters' volumes not adding up to the shell's), shared in
       proportion to ``|ΔV_c|`` (equal shares where the shell's ``Σ |ΔV|`` is 0), ``ΔV_c += R_s |ΔV_c| / Σ |ΔV|``:
       the changes add up to the shell's exactly and a cluster that did not change gets none.

    ``change`` receives ``ΔV_c``, ``share`` the proportions and ``target`` ``cluster_volume + ΔV_c`` (the additive
    cluster volume of ``cluster_blocks.tile_triangle_terms``, which the correction restores). ``scratch`` holds ``2 k`` per
    frame, ``shell_sums`` ``3 × shells``."""
    f = wp.tid()
    base = f * k
    sb = f * 3 * shells
    for c in range(k):
        s = cluster_shell[c]
        dv = rest_volume[c] - measured_volume[base + c]
        if dv * (shell_target[s] - shell_volume[f * shells + s]) < wp.float64(0.0):
            dv = wp.float64(0.0)  # against the shell's change: not put back (see above)
        change[base + c] = dv
    for _round in range(smooth):
        for c in range(k):
            acc = change[base + c]
            for e in range(neighbour_offsets[c], neighbour_offsets[c + 1]):
                acc += change[base + neighbour_indices[e]]
            scratch[2 * base + c] = acc / wp.float64(neighbour_offsets[c + 1] - neighbour_offsets[c] + 1)
        for c in range(k):
            change[base + c] = scratch[2 * base + c]
    for s in range(shells):
        shell_sums[sb + s] = shell_target[s] - shell_volume[f * shells + s]
        shell_sums[sb + shells + s] = wp.float64(0.0)
        shell_sums[sb + 2 * shells + s] = wp.float64(0.0)
    for c in range(k):
        s = cluster_shell[c]
        shell_sums[sb + s] = shell_sums[sb + s] - change[base + c]
        shell_sums[sb + shells + s] = shell_sums[sb + shells + s] + wp.abs(change[base + c])
        shell_sums[sb + 2 * shells + s] = shell_sums[sb + 2 * shells + s] + wp.float64(1.0)
    for c in range(k):
        s = cluster_shell[c]
        size = shell_sums[sb + shells + s]
        part = wp.float64(1.0) / shell_sums[sb + 2 * shells + s]
        if size > wp.float64(0.0):
            part = wp.abs(change[base + c]) / size
        share[base + c] = part
        change[base + c] = change[base + c] + shell_sums[sb + s] * part
        target[base + c] = cluster_volume[base + c] + change[base + c]


@wp.kernel
def step_owners(
    slot_owner: wp.array(dtype=wp.int32),
    incidence_offsets: wp.array(dtype=wp.int32),
    incidence_triangle: wp.array(dtype=wp.int32),
    triangle_cluster: wp.array(dtype=wp.int32),
    change: wp.array(dtype=wp.float64),
    cluster_shell: wp.array(dtype=wp.int32),
    shell_target: wp.array(dtype=wp.float64),
    tolerance: wp.float64,
    least_change: int,
    k: int,
    step_owner: wp.array2d(dtype=wp.int32),
):
    """Launch [frames, slots]: the cluster whose step moves vertex ``v`` in this frame. ``least_change`` = 0:
    the owner (the cluster holding most of its triangles, Eq. 4.2). Otherwise the least-changed of the clusters
    of its triangles (frame change ``|ΔV_c|``), so a vertex on the border of a cluster that did not change moves
    with that cluster — not at all. Changes within ``tolerance × |V⁰_s|`` of the least (the stop test's
    resolution; ``shell_target`` [shells] the rest volumes) count as least too: of those, the owner, else the
    lowest id, whatever order the triangles come in. The two clusters of a symmetric pose change alike, and
    float32 rounding (which differs between CPU and CUDA) must not pick between them."""
    f, s = wp.tid()
    owner = slot_owner[s]
    if owner < 0 or least_change == 0:
        step_owner[f, s] = owner
        return
    least = wp.abs(change[f * k + owner])
    for e in range(incidence_offsets[s], incidence_offsets[s + 1]):
        c = triangle_cluster[incidence_triangle[e]]
        if c >= 0:
            least = wp.min(least, wp.abs(change[f * k + c]))
    within = least + tolerance * wp.abs(shell_target[cluster_shell[owner]])
    best = owner
    if wp.abs(change[f * k + owner]) > within:
        best = k
        for e in range(incidence_offsets[s], incidence_offsets[s + 1]):
            c = triangle_cluster[incidence_triangle[e]]
            if c >= 0 and c < best:  # noqa: SIM102 (Warp evaluates both operands of `and`: change[-k..])
                if wp.abs(change[f * k + c]) <= within:
                    best = c
    step_owner[f, s] = best


# -- weights (Eq. 4.4, 4.5) -----------------------------------------------------------------------------


@wp.kernel
def blended_weights(
    sums: wp.array(dtype=wp.float64),
    counts: wp.array(dtype=wp.float64),
    slot_owner: wp.array(dtype=wp.int32),
    influence_offsets: wp.array(dtype=wp.int32),
    influence_cluster: wp.array(dtype=wp.int32),
    influence_weight: wp.array(dtype=wp.float64),
    blend: int,
    k: int,
    out: wp.array2d(dtype=wp.float32),
):
    """Launch [frames, slots]: ``blend`` = 0: Eq. 4.4, the vertex takes its cluster's mean ``DGV_c``
    (``sums`` and ``counts`` of ``cluster_blocks.tile_weight_sums``); otherwise Eq. 4.5, ``Σ_i w_vi DGV_i`` over
    its influence list (then :func:`normalise_weights` by the frame's largest value,
    ``cluster_blocks.tile_frame_max``). A vertex without owner gets 0."""
    f, s = wp.tid()
    c = slot_owner[s]
    value = 0.0
    if c >= 0:
        if blend == 0:
            value = float(sums[f * k + c] / wp.max(counts[f * k + c], wp.float64(1.0)))
        else:
            acc = wp.float64(0.0)
            for e in range(influence_offsets[s], influence_offsets[s + 1]):
                i = influence_cluster[e]
                acc += influence_weight[e] * sums[f * k + i] / wp.max(counts[f * k + i], wp.float64(1.0))
            value = float(acc)
    out[f, s] = value


@wp.kernel
def normalise_weights(frame_max: wp.array(dtype=wp.float32), mask: wp.array(dtype=wp.float32), scale: int,
                      out: wp.array2d(dtype=wp.float32)):
    """Launch [frames, slots]: times the mask and, with ``scale`` (Eq. 4.5's "normalised to unity"),
    divided by the frame's largest value (a frame whose largest value is 0 stays 0)."""
    f, s = wp.tid()
    value = out[f, s]
    if scale != 0:
        top = frame_max[f]
        value = 0.0
        if top > 0.0:
            value = out[f, s] / top
    out[f, s] = value * mask[s]
