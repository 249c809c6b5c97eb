"""The line step (method §4) and how a wvp pass moves each ``[frame, shell]`` cell: the per-cell state and
its control, beside the exact step's kernels (:mod:`wvp.kernels.correction`).

``line[cell]`` (``LINE_*``) says how the cell's next move goes: from where its points are, or from the input.
Every schedule's move kernel (``correction.apply_step`` and its twins) and volume pass ask
:func:`move_from_input` and :func:`measured_cell`; ``line_start`` and ``line_control`` decide each cell's
next move from the stop test's verdict.
"""

import warp as wp

from ..tolerances import tol
from .terms import exact_step

#: How much further than the margin a trial's fold test looks: a trial that does not fold proves every later
#: trial on its side up to ``LINE_SLACK ×`` its step unfolded with the full margin, so that the next trials
#: (within a few 1e-4 of the first on smooth motion) skip the test.
LINE_SLACK = 1.05

#: Reach of the line step's fold test (:func:`wvp.kernels.terms.line_folds`): ``LINE_SLACK / tol.flip_margin``.
LINE_REACH = wp.constant(LINE_SLACK / tol.flip_margin)

#: ``line[cell]``: how the cell's next move goes (method §4, "The line step").
#: ``LINE_EXACT``: by ``t d`` from where its points are (``coefficient``; the exact step along a direction
#: measured there); ``LINE_SEARCH``: to ``x + t d`` along the first direction ``d`` from the input ``x``
#: (``line_coefficient``, a line step's trial); ``LINE_INPUT``: to ``x + t d`` by the exact step solved at the
#: input (``step="exact"``'s first move), or back to the input (``t = 0``) after a trial folded.
LINE_EXACT = wp.constant(0)
LINE_SEARCH = wp.constant(1)
LINE_INPUT = wp.constant(2)


@wp.func
def move_from_input(active: wp.array(dtype=wp.int32), line: wp.array(dtype=wp.int32), pass_index: int,
                    cell: int) -> int:
    """How this pass moves ``cell`` from the input: 3 a stepping ``LINE_SEARCH`` cell (its volume pass also
    tests for folds), 2 a stepping ``LINE_INPUT`` cell, 1 a cell that does not step, on the first move
    (``pass_index == 1``: it covers every cell, as the input is not copied first, and sums every cell's float32
    floor), 0 none (a ``LINE_EXACT`` cell, or a later pass's converged cell)."""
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
def tested_trial(t: wp.float64, safe: wp.float64) -> bool:
    """Whether a trial to ``t`` needs the fold test: it goes past ``safe``, the step its side's earlier
    trials proved unfolded (0: none), or to the other side."""
    return not (t * safe > wp.float64(0.0) and wp.abs(t) <= wp.abs(safe))


@wp.func
def measured_cell(active: wp.array(dtype=wp.int32), line: wp.array(dtype=wp.int32),
                  line_coefficient: wp.array(dtype=wp.float64), line_safe: wp.array(dtype=wp.float64),
                  pass_index: int, cell: int) -> int:
    """What the volume pass after a move does for ``cell``: :func:`move_from_input`'s 1–3 (3 only for a trial
    that needs the fold test, :func:`tested_trial`), else 2 for a ``LINE_EXACT`` cell that stepped, 0 nothing
    (its volume stands: ``step_control`` keeps it)."""
    how = move_from_input(active, line, pass_index, cell)
    if how == 0 and active[cell] != 0:
        return 2
    if how == 3 and not tested_trial(line_coefficient[cell], line_safe[cell]):
        return 2
    return how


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
    line_safe: wp.array(dtype=wp.float64),
    any_active: wp.array(dtype=wp.int32),
):
    """wvp mode, after the first pass's stop test: how every cell leaves its input along its first direction
    ``d = w g``. With ``search`` (``step="line"``) it starts the line step (``LINE_SEARCH``), the first trial
    the linear step ``t₁ = ΔV / a₁``, ``a₁ = Σ w |g|² = dV/dt`` at ``t = 0`` (kept in ``line_a1``; the
    denominator is cleared), and no cell solves an exact step this pass (``gate`` 0). Otherwise
    (``step="exact"``) every stepping cell solves the exact step at its input now (``LINE_INPUT``,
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
    line_safe[cell] = wp.float64(0.0)
    if search != 0:
        denominator[cell] = wp.float64(0.0)
        line[cell] = LINE_SEARCH
        line_coefficient[cell] = t
        gate[cell] = 0
    else:
        line[cell] = LINE_INPUT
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
    line_safe: wp.array(dtype=wp.float64),
    gate: wp.array(dtype=wp.int32),
    previous_error: wp.array(dtype=wp.float64),
    iteration_count: wp.array(dtype=wp.int32),
    any_active: wp.array(dtype=wp.int32),
):
    """wvp mode, after the stop test of pass ``k ≥ 1``: each cell's next move, and which cells measure their
    gradients where they are and solve an exact step this pass (``gate``). ``stepped``: the cells that moved
    this pass (``active`` before the stop test).

    A ``LINE_SEARCH`` cell whose trial folded a triangle (``folds``) moves back to the input (``LINE_INPUT``,
    ``t = 0``; it moves even if the stop test stopped it, so that it never ends folded, and the stop test's
    stall reference is reset), then goes on by exact steps from there, the safeguard's bounds included. One
    that steps again fits the volume along the line to its trials (:func:`line_fit`) and moves to the fit's
    root (``exact_step`` without bounds, into ``line_coefficient``). After ``LINE_STEPS`` trials, when the
    fit fails, or when the stop test stopped it short of the tolerance (its trial raised the error), it goes
    on by exact steps (``LINE_EXACT``), as a ``LINE_INPUT`` cell does after its move. ``line_trials[cell, i]``:
    trial ``i``'s ``(t, V)``; ``line_safe[cell]``: the step its unfolded trials reach (:func:`tested_trial`).
    Launch ``[frames, shells]``."""
    f, s = wp.tid()
    k = pass_index[0]
    cell = f * shell_count + s
    state = line[cell]
    go = active[cell]  # solve an exact step here
    move = go  # move next pass
    folded = folds[cell]
    folds[cell] = 0
    if state == LINE_INPUT:
        if stepped[cell] != 0:
            line[cell] = LINE_EXACT
        else:
            go = 0
    elif state == LINE_SEARCH:
        go = 0
        if stepped[cell] != 0:
            n = line_steps[cell]
            line_steps[cell] = n + 1
            v = volume_now[cell]
            t = line_coefficient[cell]
            if n < 2:
                line_trials[cell, n] = wp.vec2d(t, v)
            if folded == 0 and tested_trial(t, line_safe[cell]):
                line_safe[cell] = wp.float64(LINE_SLACK) * t
            err = wp.abs(target[s] - v) / wp.abs(target[s])
            if folded != 0:
                line[cell] = LINE_INPUT
                line_coefficient[cell] = wp.float64(0.0)
                previous_error[cell] = wp.float64(1.0e300)
                move = 1
            elif move == 0:
                if k < iterations and err > wp.max(tolerance, floor[cell]):
                    line[cell] = LINE_EXACT
                    go = 1
                    move = 1
            else:
                fit = line_fit(volume_first[cell], line_a1[cell], line_trials[cell, 0][0],
                               line_trials[cell, 0][1], line_trials[cell, 1][0], line_trials[cell, 1][1], n + 1)
                if n + 1 >= LINE_STEPS or not (wp.isfinite(fit[0]) and wp.isfinite(fit[1])):
                    line[cell] = LINE_EXACT
                    go = 1
                else:
                    line_coefficient[cell] = exact_step(target[s] - volume_first[cell], line_a1[cell], fit[0],
                                                        fit[1], wp.float64(-1.0e300), wp.float64(1.0e300),
                                                        margin)
    if move != 0 and active[cell] == 0:  # moving again though the stop test stopped it (see above)
        active[cell] = 1
        wp.atomic_max(iteration_count, f, k + 1)
        any_active[0] = 1
    gate[cell] = go
