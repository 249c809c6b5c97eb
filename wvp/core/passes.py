"""One correction pass on the device: the stop test, the wvp-mode pass, the exact step and its caps."""

from __future__ import annotations

import warp as wp

from ..kernels import correction as ck
from ..tolerances import tol


class _Passes:
    """The pass methods of :class:`wvp.core.corrector.VolumeCorrector` (its buffers, its schedule)."""

    def control(self, F: int, *, schedule) -> None:
        """The stop test (``step_control``) after the measuring pass ``pass_index[0]`` of the ``F`` frames."""
        shells, dt, s = self.shell_count, self.dt, self.settings
        self.any_active.zero_()
        cells = slice(0, F * shells)
        wp.launch(ck.step_control, dim=(F, shells),
                  inputs=[self.volume_sum[cells], self.denominator[cells], schedule.volume_scale,
                          self.loop_sum[:F], self.loop_cross[:F], dt.loop_offsets, dt.shell_loop_offsets,
                          dt.loop_order, schedule.use_loop_sums, self.target, s.tolerance, self.floor[cells],
                          1 if s.mode == "wvp" else 0, self.pass_index, s.iterations, shells],
                  outputs=[self.active[cells], self.previous_error[cells], self.coefficient[cells],
                           self.volume_now[cells], self.volume_first[cells], self.iteration_count[:F],
                           self.any_active], device=self.device)

    def cap_cubic(self, points: wp.array, gradients: wp.array, weight: wp.array, gradient_scale: float,
                  frames: int) -> None:
        """The caps' share of the exact step (``ck.cap_cubic``) for ``frames`` frames of [frame, slot]-indexed
        ``points``, ``gradients`` (vec3 or vec3h) and ``weight``; nothing for closed meshes."""
        if self.cap_slots is None:
            return
        dt = self.dt
        wp.launch(ck.cap_cubic, dim=(self.cap_slots.shape[0], frames),
                  inputs=[points, gradients, weight, gradient_scale, self.cap_slots, dt.loop_next, dt.slot_loop,
                          dt.slot_shell, self.origin],
                  outputs=[self.cap_sums], device=self.device)

    def wvp_pass(self, schedule, first: bool) -> None:
        """One wvp-mode pass of ``schedule`` over the chunk's ``F`` frames. The first measures the gradients
        and the volume at once; a later one moves the points by the step the previous pass solved for and
        checks the volume alone, and only the cells that step again (the stop test decides) measure their
        gradients. Then the linear step, the safeguard and the exact step (:meth:`exact_step`)."""
        F = schedule.F
        if first:
            schedule.measure()
            self.control(F, schedule=schedule)
        else:
            schedule.step()
            schedule.measure_volume()
            self.control(F, schedule=schedule)
            schedule.measure()  # the stepping cells only; their volume sums are not needed
            for buffer in (self.volume_sum, self.loop_sum, self.loop_cross):
                buffer.zero_()
        wp.launch(ck.linear_step, dim=(F, self.shell_count),
                  inputs=[self.volume_now, self.target, self.denominator, self.shell_count],
                  outputs=[self.active, self.coefficient], device=self.device)
        self.exact_step(F, schedule=schedule, first=first)

    def cap_volume_terms(self, points: wp.array, frames: int) -> None:
        """The virtual caps' volume sums (``ck.cap_volume_terms``) of ``frames`` frames of [frame, slot]-indexed
        ``points``; nothing for closed meshes."""
        if self.cap_slots is None or frames == 0:
            return
        dt = self.dt
        wp.launch(ck.cap_volume_terms, dim=(self.cap_slots.shape[0], frames),
                  inputs=[points, self.cap_slots, dt.loop_next, dt.slot_loop, dt.slot_shell, self.origin],
                  outputs=[self.loop_sum, self.loop_cross], device=self.device)

    def exact_step(self, F: int, *, schedule, first: bool) -> None:
        """The exact step of the stepping cells (wvp mode), after the stop test: the schedule's cubic stage 0
        (the cubic along ``d = w g``, the no-flip bounds, and per-vertex factors where a sliver would hold the
        linear step back), the scaled directions, stage 1 again along them for the flagged cells, the caps'
        share, then the step sizes (:meth:`solve`)."""
        schedule.launch_cubic(0, first)
        schedule.launch_scale()
        wp.launch(ck.reset_flagged, dim=F * self.shell_count,
                  inputs=[self.flagged, self.cubic_sum, self.bound_neg, self.bound_pos], device=self.device)
        schedule.launch_cubic(1, first)
        schedule.cap_cubic()
        self.solve(F)

    def solve(self, F: int) -> None:
        """The exact step sizes of the stepping cells of the ``F`` frames (``ck.solve_step``; after the
        schedule's cubic pass), and on the first pass the float32 floors."""
        dt = self.dt
        wp.launch(ck.solve_step, dim=(F, self.shell_count),
                  inputs=[self.volume_now, self.target, self.cubic_sum, self.bound_neg, self.bound_pos,
                          self.cap_sums, dt.loop_offsets, dt.shell_loop_offsets, dt.loop_order, tol.flip_margin,
                          self.pass_index, self.shell_count, self.active],
                  outputs=[self.coefficient, self.floor, self.flagged], device=self.device)

    def _next_pass(self) -> None:
        """A pass after the first (the body of the loop, also inside a CUDA graph)."""
        wp.launch(ck.advance_pass, dim=1, outputs=[self.pass_index], device=self.device)
        self.schedule.run_pass(False)
