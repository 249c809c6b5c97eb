"""The line step (method §4): moves from the input along a cell's first direction ``d = w g`` and their
control, the kernels a wvp pass runs beside the exact step's (:mod:`wvp.kernels.correction`).

``line[cell]`` says how a ``[frame, shell]`` cell's next step moves its points (``LINE_*``). ``line_step``
moves the cells that step from the input (frame-major; the block-serial twins are
``serial.serial_step_from_input`` and ``serial.serial_line_volume``, the vertex-major one ``vertex_major.line_step``) and measures their volume in the same pass;
``line_start`` and ``line_control`` decide each cell's next move from the stop test's verdict.
"""

import warp as wp

from ..tolerances import tol
from .normals import BLOCK
from .terms import exact_step, line_folds, triangle_volume6

#: Reach of the line step's fold test (:func:`wvp.kernels.terms.line_folds`): ``1 / tol.flip_margin``.
LINE_REACH = wp.constant(1.0 / tol.flip_margin)

#: ``line[cell]``: how the cell's next step moves its points (method §4, "The line step").
#: ``LINE_EXACT``: by ``t d`` from where they are (the exact step along a direction measured there);
#: ``LINE_SEARCH``: to ``x + t d`` along the first direction ``d`` from the input ``x`` (the line step);
#: ``LINE_FALLBACK``: to ``x + t d'`` by the exact step solved at the input (after a line step folded).
LINE_EXACT = wp.constant(0)
LINE_SEARCH = wp.constant(1)
LINE_FALLBACK = wp.constant(2)

@wp.func
def incremental_cell(active: wp.array(dtype=wp.int32), line: wp.array(dtype=wp.int32), cell: int) -> bool:
    """Whether ``cell`` stepped this pass by ``apply_step`` (from where its points were): the cells the
    volume-only pass measures; a line step measures its own cells (:func:`line_cell`)."""
    return active[cell] != 0 and line[cell] == LINE_EXACT


@wp.func
def line_cell(active: wp.array(dtype=wp.int32), line: wp.array(dtype=wp.int32), pass_index: int, cell: int) -> int:
    """What a line-step pass does for ``cell``: 3 to step it from the input, measure it and test it for folds
    (a stepping ``LINE_SEARCH`` cell), 2 the same without the test (a stepping ``LINE_FALLBACK`` cell: its
    exact step's bounds keep every triangle unfolded), 1 only to write its points at its last step and sum its
    float32 floor (the first step pass, ``pass_index == 1``, covers every cell: the points are not copied
    before), 0 nothing."""
    state = line[cell]
    if state == LINE_EXACT:
        return 0
    if active[cell] != 0:
        if state == LINE_SEARCH:
            return 3
        return 2
    if pass_index == 1:
        return 1
    return 0


@wp.func
def line_point(x: wp.vec3, d: wp.vec3, t: float) -> wp.vec3:
    """``x + t d``, the one expression every frame-major line step writes its points with."""
    return x + t * d


@wp.kernel
def line_step(
    reference: wp.array2d(dtype=wp.vec3),
    gradients: wp.array2d(dtype=wp.vec3),
    weight: wp.array2d(dtype=wp.float32),
    triangle_slots: wp.array(dtype=wp.vec3i),
    triangle_owner: wp.array(dtype=wp.int32),
    triangle_block_shell: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    active: wp.array(dtype=wp.int32),
    line: wp.array(dtype=wp.int32),
    line_coefficient: wp.array(dtype=wp.float64),
    pass_index: wp.array(dtype=wp.int32),
    shell_count: int,
    points: wp.array2d(dtype=wp.vec3),
    volume3: wp.array(dtype=wp.float64),
    floor_sum: wp.array(dtype=wp.float64),
    folds: wp.array(dtype=wp.int32),
):
    """The line step (method §4) for the cells :func:`line_cell` names: ``points = x + t w g`` from the input
    ``reference`` ``x`` (``t = line_coefficient[cell]``), each slot written by the one triangle corner
    ``triangle_owner`` gives it (bits 1, 2, 4), and in the same pass the stepped cell's ``3 Vol`` (block-reduced
    into ``volume3``), ``Σ |6 vol_t|`` (``floor_sum``, the float32 floor's sum) and the triangles that fold
    (``folds``, :func:`wvp.kernels.terms.line_folds`). Launch ``[frames, triangle slots]``, block_dim
    BLOCK_DIM."""
    f, k = wp.tid()
    shell = triangle_block_shell[k // BLOCK]
    cell = f * shell_count + shell
    tri = triangle_slots[k]
    todo = line_cell(active, line, pass_index[0], cell)
    v = wp.float64(0.0)
    m = wp.float64(0.0)
    if tri[0] >= 0 and todo != 0:
        wf = 0
        if weight.shape[0] > 1:
            wf = f
        t = wp.float32(line_coefficient[cell])
        xa = reference[f, tri[0]]
        xb = reference[f, tri[1]]
        xc = reference[f, tri[2]]
        pa = line_point(xa, weight[wf, tri[0]] * gradients[f, tri[0]], t)
        pb = line_point(xb, weight[wf, tri[1]] * gradients[f, tri[1]], t)
        pc = line_point(xc, weight[wf, tri[2]] * gradients[f, tri[2]], t)
        own = triangle_owner[k]
        if own & 1:
            points[f, tri[0]] = pa
        if own & 2:
            points[f, tri[1]] = pb
        if own & 4:
            points[f, tri[2]] = pc
        vol6 = triangle_volume6(pa, pb, pc, wp.vec3(origin[shell]))
        fold = 0
        if todo == 3:
            fold = line_folds(xa, xb, xc, pa, pb, pc, LINE_REACH)
        m = wp.abs(vol6)
        if todo >= 2:
            v = vol6 * wp.float64(0.5)
            if fold != 0:
                wp.atomic_add(folds, cell, 1)
    wp.tile_atomic_add(volume3, wp.tile_sum(wp.tile(v)), offset=cell)
    wp.tile_atomic_add(floor_sum, wp.tile_sum(wp.tile(m)), offset=cell)


@wp.kernel
def line_start(
    volume_now: wp.array(dtype=wp.float64),
    target: wp.array(dtype=wp.float64),
    denominator: wp.array(dtype=wp.float64),
    search: int,
    shell_count: int,
    active: wp.array(dtype=wp.int32),
    gate: wp.array(dtype=wp.int32),
    line: wp.array(dtype=wp.int32),
    line_a1: wp.array(dtype=wp.float64),
    line_steps: wp.array(dtype=wp.int32),
    line_coefficient: wp.array(dtype=wp.float64),
    step_volume: wp.array(dtype=wp.float64),
    any_active: wp.array(dtype=wp.int32),
):
    """wvp mode, after the first pass's stop test: how every cell leaves its input along its first direction
    ``d = w g``. With ``search`` (``step="line"``) it starts the line step (``LINE_SEARCH``), the first trial
    the linear step ``t₁ = ΔV / a₁``, ``a₁ = Σ w |g|² = dV/dt`` at ``t = 0`` (kept in ``line_a1``; the
    denominator is cleared), and no cell solves an exact step this pass (``gate`` 0). Otherwise
    (``step="exact"``) every stepping cell solves the exact step at its input now (``LINE_FALLBACK``,
    ``gate``; ``linear_step`` reads the denominator). Either way the next pass moves every cell from the input
    (a cell with nothing to move stops) and always runs (``any_active``): it writes every cell's points and
    float32 floor. Launch ``[frames, shells]``."""
    f, s = wp.tid()
    cell = f * shell_count + s
    den = denominator[cell]
    t = wp.float64(0.0)
    if active[cell] != 0:
        if den > wp.float64(0.0):
            t = (target[s] - volume_now[cell]) / den
        else:
            active[cell] = 0
    line_a1[cell] = den
    line_steps[cell] = 0
    step_volume[cell] = volume_now[cell]
    if search != 0:
        denominator[cell] = wp.float64(0.0)
        line[cell] = LINE_SEARCH
        line_coefficient[cell] = t
        gate[cell] = 0
    else:
        line[cell] = LINE_FALLBACK
        line_coefficient[cell] = wp.float64(0.0)
        gate[cell] = active[cell]
    any_active[0] = 1


@wp.func
def line_fit(v0: wp.float64, a1: wp.float64, t1: wp.float64, v1: wp.float64, t2: wp.float64, v2: wp.float64,
             steps: int) -> wp.vec2d:
    """``(a₂, a₃)`` of the volume along the line, ``V(t) = V₀ + a₁t + a₂t² + a₃t³`` (exactly a cubic, method
    §4), from its value and slope at 0 and its values at the trial steps: after one trial the quadratic
    through ``V(t₁)`` (``a₃ = 0``), after two the cubic itself. ``(nan, nan)`` when two trials coincide."""
    r1 = (v1 - v0 - a1 * t1) / (t1 * t1)
    if steps < 2:
        return wp.vec2d(r1, wp.float64(0.0))
    if wp.abs(t2 - t1) <= wp.float64(1.0e-12) * wp.abs(t1):
        return wp.vec2d(wp.nan, wp.nan)
    r2 = (v2 - v0 - a1 * t2) / (t2 * t2)
    a3 = (r2 - r1) / (t2 - t1)
    return wp.vec2d(r1 - a3 * t1, a3)


#: Line steps a cell takes along its first direction before it measures a new one (the third lands on the
#: cubic's exact root; a fourth would only repeat it).
LINE_STEPS = wp.constant(3)


@wp.kernel
def line_control(
    volume_now: wp.array(dtype=wp.float64),
    volume_first: wp.array(dtype=wp.float64),
    target: wp.array(dtype=wp.float64),
    tolerance: wp.float64,
    floor: wp.array(dtype=wp.float64),
    margin: wp.float64,
    pass_index: wp.array(dtype=wp.int32),
    iterations: int,
    shell_count: int,
    line_a1: wp.array(dtype=wp.float64),
    stepped: wp.array(dtype=wp.int32),
    folds: wp.array(dtype=wp.int32),
    line_trials: wp.array2d(dtype=wp.vec2d),
    active: wp.array(dtype=wp.int32),
    line: wp.array(dtype=wp.int32),
    line_steps: wp.array(dtype=wp.int32),
    line_coefficient: wp.array(dtype=wp.float64),
    denominator: wp.array(dtype=wp.float64),
    step_volume: wp.array(dtype=wp.float64),
    gate: wp.array(dtype=wp.int32),
    measure_gate: wp.array(dtype=wp.int32),
    previous_error: wp.array(dtype=wp.float64),
    iteration_count: wp.array(dtype=wp.int32),
    any_active: wp.array(dtype=wp.int32),
):
    """wvp mode, after the stop test of pass ``k ≥ 1``: the line step's next move, and which cells solve an
    exact step this pass (``gate``; ``step_volume`` the volume they solve at) and which of them measure their
    gradients first (``measure_gate``: not a ``LINE_FALLBACK`` cell, which solves along its first direction).
    ``stepped``: the cells that stepped this pass (``active`` before the stop test).

    A ``LINE_SEARCH`` cell whose trial folded a triangle (``folds``) goes back to the input and solves the
    exact step there, with the safeguard's scaled directions (``LINE_FALLBACK``; it steps again even if the
    stop test stopped it, so that it never ends folded; the stop test's stall reference is reset, the folded
    trial being no point the cell can stay at). One that steps again fits the volume along the line
    to its trials (:func:`line_fit`) and moves to the fit's root (``exact_step`` without bounds, into
    ``line_coefficient``). After ``LINE_STEPS`` trials, when the fit fails, or when the stop test stopped it
    short of the tolerance (its trial raised the error), it measures its gradients where it is and goes on by
    exact steps (``LINE_EXACT``), as a ``LINE_FALLBACK`` cell does after its step. ``line_trials[cell, i]``:
    trial ``i``'s ``(t, V)``. Launch ``[frames, shells]``."""
    f, s = wp.tid()
    k = pass_index[0]
    cell = f * shell_count + s
    state = line[cell]
    v = volume_now[cell]
    step_volume[cell] = v
    go = active[cell]
    folded = folds[cell]
    folds[cell] = 0
    if stepped[cell] != 0 and state == LINE_FALLBACK:
        line[cell] = LINE_EXACT
    elif stepped[cell] != 0 and state == LINE_SEARCH:
        n = line_steps[cell]
        line_steps[cell] = n + 1
        if n < 2:
            line_trials[cell, n] = wp.vec2d(line_coefficient[cell], v)
        err = wp.abs(target[s] - v) / wp.abs(target[s])
        if folded != 0:
            line[cell] = LINE_FALLBACK
            go = 1
            step_volume[cell] = volume_first[cell]
            denominator[cell] = line_a1[cell]
            previous_error[cell] = wp.float64(1.0e300)
        elif go == 0:
            if k < iterations and err > wp.max(tolerance, floor[cell]):
                line[cell] = LINE_EXACT
                go = 1
        else:
            fit = line_fit(volume_first[cell], line_a1[cell], line_trials[cell, 0][0], line_trials[cell, 0][1],
                           line_trials[cell, 1][0], line_trials[cell, 1][1], n + 1)
            if n + 1 >= LINE_STEPS or not (wp.isfinite(fit[0]) and wp.isfinite(fit[1])):
                line[cell] = LINE_EXACT
            else:
                line_coefficient[cell] = exact_step(target[s] - volume_first[cell], line_a1[cell], fit[0],
                                                    fit[1], wp.float64(-1.0e300), wp.float64(1.0e300), margin)
                go = 0
    elif state != LINE_EXACT:
        go = 0  # a line cell that did not step: nothing to solve
    if go != 0 and active[cell] == 0:  # stepping again though the stop test stopped it (see above)
        active[cell] = 1
        wp.atomic_max(iteration_count, f, k + 1)
        any_active[0] = 1
    gate[cell] = go
    measure_gate[cell] = 0
    if go != 0 and line[cell] == LINE_EXACT:
        measure_gate[cell] = 1
