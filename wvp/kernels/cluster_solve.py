"""The local method's per-frame solve (method §7; orchestration :mod:`wvp.core.local`, the terms it solves
with :mod:`wvp.kernels.cluster`): the stop test, the diagonal or joint ``k×k`` step (LU with partial pivoting,
float64: one thread per frame on the CPU, a block per frame on CUDA, :func:`tile_joint_solve`), the
shell-level term, halving and the shell-level fallback.

Layout of the Jacobian and of the solve's right-hand sides: frame-minor, ``J[a, c]`` of frame ``f`` at
``jacobian[(a k + c) n + f]`` and entry ``i < 2k`` of its ``rhs`` at ``rhs[i n + f]``, ``n`` the frame capacity
(``rhs.shape[0] / 2k``, ``jacobian.shape[0] / k²``): the threads of a warp, consecutive frames, read and
write consecutive addresses in every step of the elimination (:func:`jacobian_entry`)."""

import warp as wp

from . import KERNEL_OPTIONS

wp.set_module_options(KERNEL_OPTIONS)

#: Most times a frame's step that raised its error is halved before the frame falls back (``solve_frames``).
MAX_HALVINGS = wp.constant(2)
#: A full step that leaves more than this fraction of the merit has stalled (a shorter one: ``stall_limit``):
#: the frame falls back to the shell-level step (``solve_frames``).
STALL = wp.constant(wp.float64(0.25))
#: Passes a frame of the joint solve keeps for the shell-level step: with this many steps left, a frame whose
#: cluster step is not on course to converge switches to it (``past_deadline``), and before then a step held
#: back by the per-vertex clip that lowered the merit has not stalled (``has_stalled``).
SHELL_PASSES = wp.constant(3)
#: The shell-level fallback steps the clusters holding more than this share of their shell's change.
FALLBACK_SHARE = wp.constant(wp.float64(1.0e-3))
#: Threads a block of :func:`solve_frames` on CUDA. A thread is one frame's serial float64 LU, bound by the
#: latency of its loads: small blocks spread a chunk's frames over more SMs and their L1 caches
#: (docs/performance.md, "Local method on an H100").
SOLVE_BLOCK_DIM = 8


@wp.func
def stall_limit(alpha: wp.float64) -> wp.float64:
    """The most of its merit a frame may keep after a step of ``alpha`` (the fraction of the solved step the
    trust region let it take, ``kernels.cluster.trust_region``) without having stalled. The linear model
    predicts ``(1 − α)²`` of the merit left; a step must achieve ``1 − STALL`` of the predicted decrease:
    ``1 − (1 − STALL)(1 − (1 − α)²)``, which is ``STALL`` for a full step and tends to 1 (any decrease of
    order ``α``) for a short one."""
    a = wp.min(wp.max(alpha, wp.float64(0.0)), wp.float64(1.0))
    kept = (wp.float64(1.0) - a) * (wp.float64(1.0) - a)
    return wp.float64(1.0) - (wp.float64(1.0) - STALL) * (wp.float64(1.0) - kept)


@wp.func
def past_deadline(converged: bool, rose: bool, fresh: bool, left: int, damping: wp.array(dtype=wp.float64),
                  whole: wp.array(dtype=wp.int32), f: int) -> bool:
    """Whether frame ``f`` of the joint solve (wvp mode, on its cluster step, after the first pass), not
    ``converged``, must switch to the shell-level step now, ``left`` steps before the last pass (this
    one's included). Only once no more than ``SHELL_PASSES`` are left (before that :func:`has_stalled`
    decides), and then when its last step raised the merit (``rose``: it is not halved), is ``fresh``
    (back where a clipped step began, to retake it scaled), was clipped per vertex (``whole`` = -1), or
    was scaled by ``α = damping < 1`` where the passes left do not allow ``d = ⌈log₂ 1/α⌉`` passes to
    reach a full step (the trust radius at most doubles a pass) and one full step more (``d + 1 > left``):
    a shortened step restores neither the clusters nor the shell, and the shell-level step gets the
    passes left."""
    if converged or left > SHELL_PASSES:
        return False
    if rose or fresh or whole[f] < 0:
        return True
    if not (damping[f] < wp.float64(1.0)):
        return False
    d = int(wp.ceil(wp.log2(wp.float64(1.0) / wp.max(damping[f], wp.float64(1.0e-30)))))
    return d + 1 > left


@wp.func
def has_stalled(exempt: bool, fresh: bool, rose: bool, joint: int, left: int, merit: wp.float64,
                previous: wp.float64, damping: wp.array(dtype=wp.float64), whole: wp.array(dtype=wp.int32),
                f: int) -> bool:
    """Frame ``f``'s step left more of its merit than :func:`stall_limit` allows (``exempt``: paper mode,
    the shell-level step, the first pass; ``fresh``: back where a step began, nothing to compare with
    yet). A joint step that the per-vertex clip held back (``whole`` = -1) and that still lowered the merit
    (not ``rose``) while more than ``SHELL_PASSES`` steps are ``left`` has not stalled: the clip, not the
    targets, fell short; the frame goes on scaling its whole step (``whole`` = 1), judged against the
    fraction it takes (and by :func:`past_deadline`)."""
    if exempt or fresh or not (merit > stall_limit(damping[f]) * previous):
        return False
    if whole[f] < 0 and joint != 0 and not rose and left > SHELL_PASSES:
        whole[f] = 1
        return False
    return True


@wp.func
def shell_merit(shell_volume: wp.array(dtype=wp.float64), shell_target: wp.array(dtype=wp.float64), f: int,
                shells: int) -> wp.vec2d:
    """Frame ``f``'s largest relative shell error ``|R_s| / |V⁰_s|`` and the sum of their squares."""
    worst = wp.float64(0.0)
    merit = wp.float64(0.0)
    for s in range(shells):
        e = wp.abs(shell_target[s] - shell_volume[f * shells + s]) / wp.abs(shell_target[s])
        worst = wp.max(worst, e)
        merit += e * e
    return wp.vec2d(worst, merit)


@wp.func
def step_back(whole: wp.array(dtype=wp.int32), halvings: wp.array(dtype=wp.int32),
              radius: wp.array(dtype=wp.float64), joint: int, f: int) -> int:
    """Frame ``f``'s step raised its merit: the ``retry`` code of ``kernels.cluster.apply_step``. A joint step
    (``joint``: the Newton step of the cluster system, which lowers the merit to first order along the
    direction it was solved along) that was clipped per vertex (``whole`` = -1,
    ``kernels.cluster.trust_region``): 2, all the way back, to retake it scaled as a whole, as every step
    from there on (``whole`` = 1); else 1, back half way (one more of ``halvings``), with half the trust
    ``radius`` (the diagonal solve's steps have no such direction: they keep the clip and the halving)."""
    if whole[f] < 0 and joint != 0:
        whole[f] = 1
        return 2
    halvings[f] = halvings[f] + 1
    radius[f] = radius[f] * wp.float64(0.5)
    return 1


@wp.func
def steps_again(go: bool, stepping: wp.array(dtype=wp.int32), iteration_count: wp.array(dtype=wp.int32),
                any_active: wp.array(dtype=wp.int32), f: int, p: int):
    """Whether frame ``f`` takes a step after pass ``p`` (``go``) into ``stepping``; if it does, it has taken
    ``p + 1`` and a frame is active."""
    stepping[f] = wp.where(go, 1, 0)
    if go:
        iteration_count[f] = p + 1
        wp.atomic_max(any_active, 0, 1)


@wp.func
def jacobian_entry(jacobian: wp.array(dtype=wp.float64), k: int, f: int, a: int, c: int) -> int:
    """The index of frame ``f``'s ``J[a, c]`` in ``jacobian`` (frame-minor, module docstring)."""
    return (a * k + c) * (jacobian.shape[0] // (k * k)) + f


@wp.func
def solve_in_place(jacobian: wp.array(dtype=wp.float64), base: int, n: int, k: int,
                   rhs: wp.array(dtype=wp.float64), rb: int, count: int) -> int:
    """LU with partial pivoting of the ``k×k`` matrix ``A[r, c] = jacobian[base + (r k + c) n]`` (overwritten),
    then ``count`` right-hand sides ``b_q[r] = rhs[rb + (q k + r) n]`` solved in place (``n``: the frame
    stride of the layout, module docstring). Returns 0 when a pivot is 0 (the rows are then left partly
    eliminated)."""
    for col in range(k):
        piv = col
        big = wp.abs(jacobian[base + (col * k + col) * n])
        for r in range(col + 1, k):
            x = wp.abs(jacobian[base + (r * k + col) * n])
            if x > big:
                big = x
                piv = r
        if big == wp.float64(0.0):
            return 0
        if piv != col:
            for j in range(k):
                tmp = jacobian[base + (col * k + j) * n]
                jacobian[base + (col * k + j) * n] = jacobian[base + (piv * k + j) * n]
                jacobian[base + (piv * k + j) * n] = tmp
            for q in range(count):
                tmp = rhs[rb + (q * k + col) * n]
                rhs[rb + (q * k + col) * n] = rhs[rb + (q * k + piv) * n]
                rhs[rb + (q * k + piv) * n] = tmp
        inv = wp.float64(1.0) / jacobian[base + (col * k + col) * n]
        for r in range(col + 1, k):
            factor = jacobian[base + (r * k + col) * n] * inv
            if factor != wp.float64(0.0):
                for j in range(col + 1, k):
                    jacobian[base + (r * k + j) * n] = (jacobian[base + (r * k + j) * n]
                                                        - factor * jacobian[base + (col * k + j) * n])
                for q in range(count):
                    rhs[rb + (q * k + r) * n] = rhs[rb + (q * k + r) * n] - factor * rhs[rb + (q * k + col) * n]
    for q in range(count):
        for ii in range(k):
            r = k - 1 - ii
            acc = rhs[rb + (q * k + r) * n]
            for j in range(r + 1, k):
                acc -= jacobian[base + (r * k + j) * n] * rhs[rb + (q * k + j) * n]
            rhs[rb + (q * k + r) * n] = acc / jacobian[base + (r * k + r) * n]
    return 1


@wp.func
def changed(share: wp.float64) -> wp.float64:
    """1 for a cluster with more than ``FALLBACK_SHARE`` of its shell's change, else 0 (the fallback steps
    those alike; a rigid cluster's float32 noise stays below it)."""
    if share > FALLBACK_SHARE:
        return wp.float64(1.0)
    return wp.float64(0.0)


@wp.func
def steps_a_vertex(d: wp.float64, top: wp.float64) -> bool:
    """Whether a cluster whose ``J_cc`` is ``d`` steps any vertex (wvp mode): ``|d| > 1e-12 · top``, ``top`` the
    frame's largest ``|J_cc|`` (none does when every ``J_cc`` is 0). Else it is dead, left to the shell-level
    term."""
    return wp.abs(d) > wp.float64(1.0e-12) * top


@wp.func
def prepare_system(
    cluster_volume: wp.array(dtype=wp.float64),
    target: wp.array(dtype=wp.float64),
    share: wp.array(dtype=wp.float64),
    paper_denominator: wp.array(dtype=wp.float64),
    jacobian: wp.array(dtype=wp.float64),
    paper: int,
    joint: int,
    f: int,
    k: int,
    rhs: wp.array(dtype=wp.float64),
    diagonal: wp.array(dtype=wp.float64),
):
    """Frame ``f``'s system before its solve: the right-hand sides ``r`` (rhs entries ``0 … k−1``) and the shares
    ``s`` (``k … 2k−1``), a dead cluster's (one that steps no vertex) zeroed and, joint, its row and column of
    ``J`` made the identity's; keeps ``J``'s diagonal as measured in ``diagonal`` [frames k] (wvp mode) for
    :func:`finish_system`'s diagonal solve. Then the joint solve
    (:func:`solve_in_place` or :func:`tile_joint_solve`) turns them into ``y = J⁻¹ r`` and ``z = J⁻¹ s``, and
    :func:`finish_system` does the rest: ``t = y + λ z``.

    ``jacobian`` [frames k k] is read (and, joint, written) in wvp mode only: in paper mode (``paper != 0``)
    it is never touched, whatever ``joint`` says, so it may be a placeholder of any length (Eq. 4.2 is each
    cluster's own step; the paper step has no joint solve)."""
    base = f * k
    n = rhs.shape[0] // (2 * k)  # frame-minor (module docstring)
    rb = f
    jb = f
    top = wp.float64(0.0)
    if paper == 0:
        for c in range(k):
            d = jacobian[jb + (c * k + c) * n]
            diagonal[base + c] = d
            top = wp.max(top, wp.abs(d))
    for c in range(k):
        r = target[base + c] - cluster_volume[base + c]
        sc = share[base + c]
        dead = False
        if paper != 0:
            dead = not (paper_denominator[base + c] > wp.float64(0.0))
        else:
            dead = not steps_a_vertex(diagonal[base + c], top)
        if dead:  # steps no vertex: left to the shell-level term
            r = wp.float64(0.0)
            sc = wp.float64(0.0)
            if paper == 0 and joint != 0:
                for j in range(k):
                    jacobian[jb + (c * k + j) * n] = wp.float64(0.0)
                    jacobian[jb + (j * k + c) * n] = wp.float64(0.0)
                jacobian[jb + (c * k + c) * n] = wp.float64(1.0)
        rhs[rb + c * n] = r
        rhs[rb + (k + c) * n] = sc


@wp.func
def finish_system(
    cluster_volume: wp.array(dtype=wp.float64),
    shell_volume: wp.array(dtype=wp.float64),
    target: wp.array(dtype=wp.float64),
    share: wp.array(dtype=wp.float64),
    shell_target: wp.array(dtype=wp.float64),
    cluster_shell: wp.array(dtype=wp.int32),
    shell_rate: wp.array(dtype=wp.float64),
    paper_denominator: wp.array(dtype=wp.float64),
    paper: int,
    joint: int,
    solved: int,
    f: int,
    k: int,
    shells: int,
    rhs: wp.array(dtype=wp.float64),
    shell_sums: wp.array(dtype=wp.float64),
    diagonal: wp.array(dtype=wp.float64),
):
    """Frame ``f``'s steps before the shell-level term, after :func:`prepare_system` and the joint solve
    (``solved``: it succeeded; 0 on a zero pivot, then the diagonal solve on ``J``'s diagonal as measured,
    ``diagonal``, whichever solve failed; a dead cluster, :func:`steps_a_vertex`, takes no step): paper mode's
    Eq. 4.2 (``r_c / Σ |g|²``), the diagonal solve, and ``λ_s`` into ``shell_sums[3 f shells + 2 shells + s]``,
    ``λ_s = (R_s − Σ G y) / Σ G z``."""
    base = f * k
    sb = f * 3 * shells
    n = rhs.shape[0] // (2 * k)
    rb = f
    if paper != 0:
        for c in range(k):
            d = paper_denominator[base + c]
            if d > wp.float64(0.0):
                rhs[rb + c * n] = rhs[rb + c * n] / d
    if paper == 0 and (joint == 0 or solved == 0):
        top = wp.float64(0.0)
        for c in range(k):
            top = wp.max(top, wp.abs(diagonal[base + c]))
        for c in range(k):
            d = diagonal[base + c]
            if steps_a_vertex(d, top):
                rhs[rb + c * n] = (target[base + c] - cluster_volume[base + c]) / d
                rhs[rb + (k + c) * n] = share[base + c] / d
            else:
                rhs[rb + c * n] = wp.float64(0.0)
                rhs[rb + (k + c) * n] = wp.float64(0.0)
    # the shell-level term: λ_s = (R_s − Σ G y) / Σ G z
    for s in range(3 * shells):
        shell_sums[sb + s] = wp.float64(0.0)
    if paper == 0:
        for c in range(k):
            s = cluster_shell[c]
            g = shell_rate[base + c]
            shell_sums[sb + s] = shell_sums[sb + s] + g * rhs[rb + c * n]
            shell_sums[sb + shells + s] = shell_sums[sb + shells + s] + g * rhs[rb + (k + c) * n]
        for s in range(shells):
            lam = wp.float64(0.0)
            den = shell_sums[sb + shells + s]
            if den != wp.float64(0.0):
                lam = (shell_target[s] - shell_volume[f * shells + s] - shell_sums[sb + s]) / den
            shell_sums[sb + 2 * shells + s] = lam
    return 0


#: The largest change of a cluster's linear step its own cubic may make (:func:`curved_correction`).
CURVED_LIMIT = wp.constant(wp.float64(0.1))


@wp.func
def curved_correction(d: wp.float64, h2: wp.float64, h3: wp.float64, t: wp.float64) -> wp.float64:
    """The change ``δ`` of a cluster's linear step ``t`` that its own cubic asks: the root nearest 0 of ``d δ +
    h2 (t + δ)² + h3 (t + δ)³ = 0`` (``d = J_cc``; ``h2``, ``h3`` the cluster volume's ``t_c²``, ``t_c³``
    coefficients along its own step), by Newton from 0 (four iterations); 0 where the slope changes sign on the
    way or ``|δ| > CURVED_LIMIT · |t|`` (the curvature is then too strong for the model to be trusted)."""
    if d == wp.float64(0.0) or t == wp.float64(0.0):
        return wp.float64(0.0)
    x = wp.float64(0.0)
    for _ in range(4):
        u = t + x
        value = d * x + h2 * u * u + h3 * u * u * u
        slope = d + wp.float64(2.0) * h2 * u + wp.float64(3.0) * h3 * u * u
        if not (slope * d > wp.float64(0.0)):
            return wp.float64(0.0)
        x = x - value / slope
    if wp.abs(x) > CURVED_LIMIT * wp.abs(t):
        return wp.float64(0.0)
    return x


@wp.func
def write_steps(
    active: bool,
    shell_only: bool,
    shell_volume: wp.array(dtype=wp.float64),
    share: wp.array(dtype=wp.float64),
    shell_target: wp.array(dtype=wp.float64),
    cluster_shell: wp.array(dtype=wp.int32),
    shell_rate: wp.array(dtype=wp.float64),
    paper: int,
    f: int,
    k: int,
    shells: int,
    rhs: wp.array(dtype=wp.float64),
    shell_sums: wp.array(dtype=wp.float64),
    curvature: wp.array(dtype=wp.float64),
    diagonal: wp.array(dtype=wp.float64),
    step: wp.array(dtype=wp.float64),
):
    """Frame ``f``'s steps ``t_c`` (0 unless ``active``): ``y + λ z`` of :func:`finish_system`, or on the
    shell-level fallback ``t_c = λ_s`` for the clusters of :func:`changed`, ``λ_s = R_s / Σ G_c`` over them."""
    base = f * k
    sb = f * 3 * shells
    n = rhs.shape[0] // (2 * k)
    rb = f
    if shell_only:
        for s in range(shells):
            shell_sums[sb + s] = wp.float64(0.0)
        for c in range(k):
            s = cluster_shell[c]
            shell_sums[sb + s] = shell_sums[sb + s] + changed(share[base + c]) * shell_rate[base + c]
    for c in range(k):
        t = wp.float64(0.0)
        s = cluster_shell[c]
        if active:
            if shell_only:
                if shell_sums[sb + s] > wp.float64(0.0):
                    t = changed(share[base + c]) * (shell_target[s] - shell_volume[f * shells + s]) / shell_sums[sb + s]
            else:
                t = rhs[rb + c * n]
                if paper == 0:
                    t = t + shell_sums[sb + 2 * shells + s] * rhs[rb + (k + c) * n]
                    t = t + curved_correction(diagonal[base + c], curvature[2 * (base + c)],
                                              curvature[2 * (base + c) + 1], t)
        step[base + c] = t
    return 0


@wp.func
def frame_system(
    stage: int,
    cluster_volume: wp.array(dtype=wp.float64),
    shell_volume: wp.array(dtype=wp.float64),
    target: wp.array(dtype=wp.float64),
    share: wp.array(dtype=wp.float64),
    shell_target: wp.array(dtype=wp.float64),
    cluster_shell: wp.array(dtype=wp.int32),
    shell_rate: wp.array(dtype=wp.float64),
    paper_denominator: wp.array(dtype=wp.float64),
    jacobian: wp.array(dtype=wp.float64),
    paper: int,
    joint: int,
    p: int,
    f: int,
    k: int,
    shells: int,
    rhs: wp.array(dtype=wp.float64),
    shell_sums: wp.array(dtype=wp.float64),
    shell_first: wp.array(dtype=wp.float64),
    shell_now: wp.array(dtype=wp.float64),
    solved: wp.array(dtype=wp.int32),
    diagonal: wp.array(dtype=wp.float64),
) -> int:
    """Frame ``f``'s system and its solve for :func:`solve_frames` (pass ``p``): its shells' volumes recorded
    (``shell_now``, and on pass 0 ``shell_first``), :func:`prepare_system`, the joint solve, :func:`finish_system`.
    ``stage`` 0 does it all, the joint system solved by one thread (:func:`solve_in_place`); stages 1 and 2
    are the halves around :func:`tile_joint_solve` (CUDA, joint, wvp mode): stage 1 builds the system (its
    diagonal as measured in ``diagonal`` [frames k]), stage 2 reads whether the cooperative solve succeeded
    (``solved`` [frames]) and goes on from there. Returns 0 after stage 1, else 1. On an exactly zero pivot
    both fall back to the diagonal solve on that measured diagonal (the one-thread LU has by then eliminated
    part of ``J`` in place), so the two give the same steps."""
    if stage != 2:
        for s in range(shells):
            v = shell_volume[f * shells + s]
            shell_now[f * shells + s] = v
            if p == 0:
                shell_first[f * shells + s] = v
        prepare_system(cluster_volume, target, share, paper_denominator, jacobian, paper, joint, f, k, rhs, diagonal)
        if stage == 1:
            return 0
    ok = 1
    if stage == 2:
        ok = solved[f]
    elif paper == 0 and joint != 0:
        ok = solve_in_place(jacobian, f, rhs.shape[0] // (2 * k), k, rhs, f, 2)
    finish_system(cluster_volume, shell_volume, target, share, shell_target, cluster_shell, shell_rate,
                  paper_denominator, paper, joint, ok, f, k, shells, rhs, shell_sums, diagonal)
    return 1


@wp.kernel
def solve_frames(
    cluster_volume: wp.array(dtype=wp.float64),
    shell_volume: wp.array(dtype=wp.float64),
    target: wp.array(dtype=wp.float64),
    share: wp.array(dtype=wp.float64),
    shell_target: wp.array(dtype=wp.float64),
    cluster_shell: wp.array(dtype=wp.int32),
    shell_rate: wp.array(dtype=wp.float64),
    paper_denominator: wp.array(dtype=wp.float64),
    jacobian: wp.array(dtype=wp.float64),
    curvature: wp.array(dtype=wp.float64),
    paper: int,
    joint: int,
    resolve: int,
    tolerance: wp.float64,
    iterations: int,
    pass_index: wp.array(dtype=wp.int32),
    damping: wp.array(dtype=wp.float64),
    k: int,
    shells: int,
    rhs: wp.array(dtype=wp.float64),
    shell_sums: wp.array(dtype=wp.float64),
    previous_error: wp.array(dtype=wp.float64),
    step: wp.array(dtype=wp.float64),
    error: wp.array(dtype=wp.float64),
    assigned: wp.array(dtype=wp.float64),
    retry: wp.array(dtype=wp.int32),
    halvings: wp.array(dtype=wp.int32),
    stepping: wp.array(dtype=wp.int32),
    fallback: wp.array(dtype=wp.int32),
    shell_first: wp.array(dtype=wp.float64),
    shell_now: wp.array(dtype=wp.float64),
    iteration_count: wp.array(dtype=wp.int32),
    any_active: wp.array(dtype=wp.int32),
    radius: wp.array(dtype=wp.float64),
    whole: wp.array(dtype=wp.int32),
    stage: int,
    solved: wp.array(dtype=wp.int32),
    diagonal: wp.array(dtype=wp.float64),
):
    """Launch [frames], after the measuring pass ``pass_index[0]``: the stop test and the frame's steps ``t``.

    The frame's error is the largest of its shells' ``|R_s| / |V⁰_s|`` and its clusters' ``|r_c + λ s_c| /
    |V⁰_s|`` (paper: ``|r_c| / |V⁰_s|``). A frame steps again while it exceeds ``tolerance`` and passes
    remain; in wvp mode a step that did not lower the merit (the sum of the squared relative errors) is
    halved instead (``retry``: back half way, at most ``MAX_HALVINGS`` times); a frame whose merit fell by
    less than :func:`stall_limit` asks (``damping``: the fraction of the solved step it took; the exception
    of :func:`has_stalled`), whose halvings ran out, or (joint solve) that :func:`past_deadline` sends
    there falls back to the shell-level step alone (the first step that raised it, clipped per vertex, is
    instead retaken from where it began scaled as a whole, ``whole``; ``radius``: that trust radius, halved
    with a step, doubled after a shortened step that did what the model said): ``t_c = λ_s`` for every
    cluster with a share ``s_c > FALLBACK_SHARE``, ``λ_s = R_s / Σ G_c`` over them (``fallback``; the clusters
    that did not change still do not move). A stopped frame steps by 0 (``stepping``). ``resolve``: the steps
    alone, for the frames stepping on, along the directions the no-flip factors scaled (``J``, ``G`` and each
    cluster's own cubic ``curvature``, :func:`curved_correction`, measured along them). ``rhs``: ``2 k`` a
    frame, ``shell_sums``: ``3 × shells``; ``error`` [frames]; ``assigned`` [frames * k]: ``T_c + λ s_c``
    (fallen back: ``T_c``). ``stage``, ``solved``, ``diagonal``: the joint solve (:func:`frame_system`)."""
    f = wp.tid()
    p = pass_index[0]
    if (p > 0 or resolve != 0) and stepping[f] == 0:  # stopped earlier (or, resolving, not to resolve): as it is
        return
    if frame_system(stage, cluster_volume, shell_volume, target, share, shell_target, cluster_shell, shell_rate,
                    paper_denominator, jacobian, paper, joint, p, f, k, shells, rhs, shell_sums, shell_first,
                    shell_now, solved, diagonal) == 0:
        return
    base = f * k
    sb = f * 3 * shells
    shell_only = fallback[f] != 0
    if resolve != 0:
        if stepping[f] == 0 or retry[f] != 0:
            return
        write_steps(True, shell_only, shell_volume, share, shell_target, cluster_shell, shell_rate, paper, f, k,
                    shells, rhs, shell_sums, curvature, diagonal, step)
        return
    sm = shell_merit(shell_volume, shell_target, f, shells)
    worst = sm[0]
    merit = sm[1]
    for c in range(k):
        s = cluster_shell[c]
        r = target[base + c] - cluster_volume[base + c]
        if paper == 0 and not shell_only:
            r = r + shell_sums[sb + 2 * shells + s] * share[base + c]
        assigned[base + c] = cluster_volume[base + c] + r
        e = wp.abs(r) / wp.abs(shell_target[s])
        if not shell_only:
            worst = wp.max(worst, e)
            merit += e * e
    error[f] = worst
    fresh = retry[f] == 2  # back where the clipped step began: nothing to compare with yet
    rose = p > 0 and not fresh and not (merit < previous_error[f])
    retry[f] = 0
    late = paper == 0 and joint != 0 and not shell_only and p > 0 and past_deadline(
        not (worst > tolerance), rose, fresh, iterations - p, damping, whole, f)
    if (paper == 0 and rose and not late and p < iterations
            and ((whole[f] < 0 and joint != 0) or halvings[f] < MAX_HALVINGS)):
        retry[f] = step_back(whole, halvings, radius, joint, f)
        steps_again(True, stepping, iteration_count, any_active, f, p)
        return
    stalled = late or has_stalled(paper != 0 or shell_only or p == 0, fresh, rose, joint, iterations - p, merit,
                                  previous_error[f], damping, whole, f)
    if paper == 0 and p > 0 and not (stalled or rose or fresh) and damping[f] < wp.float64(1.0):
        radius[f] = radius[f] * wp.float64(2.0)  # a shortened step did what the model said: trust it further
    if stalled and p < iterations:  # the clusters' targets are out of reach from here: the shell-level step
        shell_only = True
        fallback[f] = 1
        for c in range(k):  # the joint or diagonal step is no longer taken: its λ_s is not assigned
            assigned[base + c] = target[base + c]
        rose = False
        sm = shell_merit(shell_volume, shell_target, f, shells)
        worst = sm[0]
        merit = sm[1]
    halvings[f] = 0
    active = p < iterations and worst > tolerance
    if paper == 0 and rose:
        active = False
    else:
        previous_error[f] = merit
    write_steps(active, shell_only, shell_volume, share, shell_target, cluster_shell, shell_rate, paper, f, k,
                shells, rhs, shell_sums, curvature, diagonal, step)
    steps_again(active, stepping, iteration_count, any_active, f, p)


_TILE_SOLVES: dict = {}
#: ``wp.tile_lu`` came with Warp 1.20; with an older Warp the CUDA joint solve stays one thread a frame.
HAS_TILE_LU = tuple(int(x) for x in wp.__version__.split(".")[:2]) >= (1, 20)


def tile_joint_solve(k: int):
    """The joint solve of :func:`solve_frames` for ``k`` clusters as a cooperative kernel (one kernel per ``k``,
    built once): a CUDA block per frame, ``wp.tile_lu`` (partial pivoting, float64) of its ``J`` in shared
    memory, then the two right-hand sides ``r``, ``s`` of :func:`prepare_system` solved in place, each thread
    substituting in its own registers (the factors are shared; lane 0 writes). Between ``solve_frames``'
    stages 1 and 2; on CUDA a frame's serial LU (:func:`solve_in_place`) is bound by load latency, one frame a
    thread, so a launch lasted as long as one frame's LU however few frames were live.

    Launch ``[frames, SOLVE_TILE_THREADS]``, block_dim ``SOLVE_TILE_THREADS``, with ``jacobian`` and ``rhs``
    seen as ``[k k, n]`` and ``[2 k, n]`` (frame-minor, module docstring); ``stepping`` and ``resolve`` as for
    :func:`solve_frames`. ``solved[f]``: 1, or 0 where a pivot is exactly zero (the right-hand sides are then
    left as they were, for the diagonal solve)."""
    kernel = _TILE_SOLVES.get(k)
    if kernel is None:
        kernel = _TILE_SOLVES[k] = _tile_joint_solve(int(k))
    return kernel


#: Threads a frame of :func:`tile_joint_solve` (two warps).
SOLVE_TILE_THREADS = 64
#: Shared memory :func:`tile_solve_fits` leaves beside a frame's two ``k×k`` float64 tiles (the pivots, ``info``
#: and the tiles' alignment).
TILE_SOLVE_SLACK = 2048


def tile_solve_fits(k: int, device) -> bool:
    """Whether :func:`tile_joint_solve` for ``k`` clusters fits one block on ``device``: a frame's ``J`` and its
    LU factors (``k×k`` float64 each, ``16 k²`` bytes) plus :data:`TILE_SOLVE_SLACK` within the device's opt-in
    shared memory per block, which Warp configures for the kernel (227 KB on an H100 or H200: up to k = 119;
    48 KB without the opt-in). Always True on the CPU, whose tiles live in ordinary memory. Where it is False the
    joint solve stays one thread a frame."""
    dev = wp.get_device(device)
    return not dev.is_cuda or tile_solve_bytes(k) <= dev.max_shared_memory_per_block


def tile_solve_bytes(k: int) -> int:
    """Shared memory a block of :func:`tile_joint_solve` is allowed for ``k`` clusters (bytes): ``J`` and its
    factors, the pivots and :data:`TILE_SOLVE_SLACK`."""
    return 16 * k * k + 4 * k + TILE_SOLVE_SLACK


def _tile_joint_solve(K: int):
    KK = K * K
    column = wp.types.vector(length=K, dtype=wp.float64)

    @wp.kernel(module="unique", module_options=KERNEL_OPTIONS)
    def joint_solve(
        jacobian: wp.array2d(dtype=wp.float64),
        stepping: wp.array(dtype=wp.int32),
        pass_index: wp.array(dtype=wp.int32),
        resolve: int,
        rhs: wp.array2d(dtype=wp.float64),
        solved: wp.array(dtype=wp.int32),
    ):
        f, lane = wp.tid()
        if (pass_index[0] > 0 or resolve != 0) and stepping[f] == 0:  # as solve_frames (uniform per block)
            return
        a = wp.tile_load(jacobian, shape=(KK, 1), offset=(0, f), storage="shared")
        lu, pivots, info = wp.tile_lu(wp.tile_reshape(a, shape=(K, K)))
        ok = 0
        if info[0] == 0:
            ok = 1
        for q in range(2):
            y = column()
            for i in range(K):
                y[i] = rhs[q * K + i, f]
            for i in range(K):  # the row swaps, in order
                piv = pivots[i]
                if piv != i:
                    tmp = y[i]
                    y[i] = y[piv]
                    y[piv] = tmp
            for i in range(K):  # L (unit diagonal, not stored)
                acc = y[i]
                for j in range(i):
                    acc -= lu[i, j] * y[j]
                y[i] = acc
            for ii in range(K):  # U
                i = K - 1 - ii
                acc = y[i]
                for j in range(i + 1, K):
                    acc -= lu[i, j] * y[j]
                y[i] = acc / lu[i, i]
            if lane == 0 and ok != 0:
                for i in range(K):
                    rhs[q * K + i, f] = y[i]
        if lane == 0:
            solved[f] = ok

    return joint_solve
