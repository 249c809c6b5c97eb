"""Frames in and out of a corrector: upload, download, input-order chunks staged and corrected, results."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..geometry import as_frames
from ..kernels import layout as lk
from ..kernels import serial as sk
from ..kernels import vertex_major as vm
from ..tolerances import BLOCK_DIM


class _Transfer:
    """The host-data methods of :class:`wvp.core.corrector.VolumeCorrector` (its buffers, its layout)."""

    def results(self, F: int):
        """Host copies of the last chunk's (volume_before [F, shells], volume_after, iterations [F]).

        Copies, not views: on the CPU ``wp.array.numpy()`` aliases the buffer the next chunk overwrites."""
        shells = self.shell_count
        return (
            self.volume_first.numpy()[: F * shells].reshape(F, shells).copy(),
            self.volume_now.numpy()[: F * shells].reshape(F, shells).copy(),
            self.iteration_count.numpy()[:F].copy(),
        )

    def floors(self, F: int) -> np.ndarray:
        """Host copy of the last chunk's float32 floors, float64 [F, shells] (relative; 0 in paper mode)."""
        return self.floor.numpy()[: F * self.shell_count].reshape(F, self.shell_count).copy()

    def upload(self, frames) -> wp.array:
        """[F, point_count, 3] frames -> the device array :meth:`correct_slots` takes: vec3 [F, slots], or
        [slots, padded F] for the vertex-major schedule."""
        slots = self.dt.to_slots(as_frames(frames, self.topo.point_count))
        if self.schedule.frame_major:
            return wp.array(slots, dtype=wp.vec3, device=self.device)
        padded = np.zeros((slots.shape[1], self.schedule.padded_frames(len(slots)), 3), dtype=np.float32)
        padded[:, : len(slots)] = slots.transpose(1, 0, 2)
        return wp.array(padded, dtype=wp.vec3, device=self.device)

    def download(self, points: wp.array, frames: int) -> np.ndarray:
        """Host copy [frames, slots, …] of a per-slot array in this corrector's layout (e.g. the points
        :meth:`correct_slots` returns)."""
        out = points.numpy()
        return (out[:frames] if self.schedule.frame_major else np.swapaxes(out, 0, 1)[:frames]).copy()

    def _correct_chunk(self, n: int, first_ref) -> None:
        """Gather the ``n`` frames of the input-order buffer into slots, correct them, scatter the
        displacements back into input order (device work only: no read-back when capturing)."""
        dt, dev, topo, sched = self.dt, self.device, self.topo, self.schedule
        raw, slots, fixed = self._io[0][:n], self._io[1], self._io[2][:n]
        # On the CPU, block-serial twins (one thread per 256 elements) spare Warp's per-thread launch cost.
        serial = sched.name == "serial"
        if not sched.frame_major:
            slots = sched.view(slots, sched.padded_frames(n))
            wp.launch(vm.gather_points, dim=slots.shape, inputs=[raw, dt.point_of_slot_device], outputs=[slots],
                      device=dev)
        else:
            slots = slots[:n]
            wp.launch(sk.serial_gather_slots if serial else lk.gather_slots,
                      dim=(n, dt.slot_count // BLOCK_DIM) if serial else (n, dt.slot_count),
                      inputs=[raw, dt.point_of_slot_device], outputs=[slots], device=dev)
        result = self.correct_slots(slots, first_reference=first_ref, frames=n)
        if not sched.frame_major:  # [slots, frames] seen as [frames, slots]
            slots, result = slots.transpose((1, 0)), result.transpose((1, 0))
        if serial:
            scatter, dim = sk.serial_scatter_displacement, (n, -(-topo.point_count // BLOCK_DIM))
        else:
            scatter, dim = lk.scatter_displacement, (n, topo.point_count)
        wp.launch(scatter, dim=dim, inputs=[raw, slots, result, dt.slot_of_point_device], outputs=[fixed], device=dev)

    def _stage_in(self, frames: np.ndarray, previous_frame) -> wp.array | None:
        """Copy a chunk into the input-order device buffer (allocated on first use) and the pose-to-pose
        reference of its first frame; returns that reference's slots (or None)."""
        dt, dev, topo, n = self.dt, self.device, self.topo, frames.shape[0]
        if self._io is None:
            raw = wp.empty((self.max_frames, topo.point_count), dtype=wp.vec3, device=dev)
            if self.schedule.frame_major:
                shape = (self.max_frames, dt.slot_count)
            else:
                shape = (self.schedule.capacity * dt.slot_count,)
            self._io = (raw, wp.empty(shape, dtype=wp.vec3, device=dev), wp.empty_like(raw))
        raw = self._io[0][:n]
        if dev.startswith("cuda"):
            if self._pinned is None:  # page-locked staging (pageable copies are several times slower)
                self._pinned = tuple(wp.empty((self.max_frames, topo.point_count), dtype=wp.vec3, device="cpu",
                                              pinned=True) for _ in range(2))
            np.copyto(self._pinned[0].numpy()[:n], frames)
            wp.copy(raw, self._pinned[0][:n])
        else:
            raw.assign(frames)
        if self.settings.reference != "previous" or previous_frame is None:
            return None
        if self._first_ref is None:
            self._first_ref = wp.empty((1, dt.slot_count), dtype=wp.vec3, device=dev)
        self._first_ref.assign(dt.to_slots(np.asarray(previous_frame, dtype=np.float32)[None]))
        return self._first_ref
