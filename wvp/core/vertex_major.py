"""The vertex-major schedule (``"vertex"``): the wvp iteration on ``[slots, frames]`` arrays, the CUDA default
for large meshes. Its kernels and their thread layout are in :mod:`wvp.kernels.vertex_major`.

Arrays are ``[slots, padded frames]`` (frames padded to whole warps on CUDA, to pairs on the CPU; padding
frames hold zeros and never step). Steps read their direction and clamp radius in float16, scaled to the
rest pose's mean edge length ``L`` (``g / L²``, ``r / L``); the volume and step-size sums use the float32
gradients, so only the direction and the clamp of a step are rounded (relative 4.9e-4). From 128 padded
frames a chunk runs as two pipelined halves, each half's step launched with the other half's measuring
pass (:meth:`VertexMajor.run_pass`); the last measuring pass only measures the volume.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import vertex_major as vm
from ..tolerances import tol
from .schedules import Schedule, _mean_edge_length, _zeros


class VertexMajor(Schedule):
    """``"vertex"``: measuring passes of :mod:`wvp.kernels.vertex_major`, plain or as pipelined halves."""

    name = "vertex"
    frame_major = False
    volume_scale = 1.0 / 3.0

    def __init__(self, corrector, rest: np.ndarray):
        super().__init__(corrector)
        vc = corrector
        self.cuda = vc.device.startswith("cuda")
        self.frame_pad = 32 if self.cuda else 2
        F, S, dev = self.padded_frames(vc.max_frames), vc.dt.slot_count, vc.device
        self.capacity = F
        self.p_a = _zeros(F * S, wp.vec3, dev)  # flat, viewed as [slots, padded frames] per chunk
        self.g_a = _zeros(F * S, wp.vec3h, dev)
        self.radius = _zeros(F * S, wp.float16, dev)
        self.length_scale = _mean_edge_length(vc.topo, rest)
        deformation = vc.settings.method == "deformation"
        self.weight_vm = _zeros(F * S, wp.float32, dev) if deformation else None
        self.frame_major_points = _zeros((F, S), wp.vec3, dev) if deformation else None
        self.chunk_shell = wp.array(vc.dt.layout.slot_shell[:: int(vm.CHUNK)], dtype=wp.int32, device=dev)
        self.cap_slots = None  # the slots on a boundary loop (their cap sums are a kernel apart)
        if vc.topo.loop_count:
            self.cap_slots = wp.array(np.flatnonzero(vc.dt.layout.loop_next >= 0).astype(np.int32),
                                      dtype=wp.int32, device=dev)

    # -- launch geometry ---------------------------------------------------------------------------------

    def view(self, flat: wp.array, padded: int) -> wp.array:
        """A flat vertex-major buffer seen as [slots, padded]."""
        S = self.vc.dt.slot_count
        return flat[: S * padded].reshape((S, padded))

    def pipeline_split(self, padded: int, frames: int) -> int:
        """First frame of the second half when a batch of ``frames`` real frames (``padded`` in all) runs as
        two pipelined halves, else 0: from 128 padded frames, in whole warps, when both halves hold real
        frames."""
        if padded < 128 or padded % 32 or self.vc.settings.iterations == 0:
            return 0
        half = 64 * -(-padded // 128)
        return half if frames > half else 0

    def pair_shift(self, padded: int) -> int:
        """``log2`` of the distance between the two frames of a measuring thread (``vm.frame_pair``): 32 frames
        apart on CUDA (16 when ``padded`` is an odd number of warps), so each point load of a warp is 32
        consecutive ``vec3``; adjacent frames on the CPU."""
        if not self.cuda:
            return 0
        return 5 if padded % 64 == 0 else 4

    def measure_threads(self, frames: int) -> int:
        """Threads of a measuring launch over ``frames`` frames (``vm.chunk_and_pair``): two frames a thread,
        32 frame pairs a warp, one warp per chunk of 64 slots."""
        return self.vc.dt.slot_count // 2 * (-(-(frames // 2) // 32))

    def volume_threads(self, frames: int) -> int:
        """Threads of a ``vm.volume`` launch over ``frames`` frames: one warp per chunk of 64 triangle slots."""
        return self.vc.dt.triangle_slots.shape[0] // 2 * (-(-(frames // 2) // 32))

    def pass_kind(self, k: int) -> str:
        """:meth:`launch_measure`'s kind for pass ``k``: the last only measures the volume (its gradients would
        never be used), the first also the clamp radii."""
        return "volume" if k == self.vc.settings.iterations else "radius" if k == 0 else "gradients"

    # -- launches ----------------------------------------------------------------------------------------

    def launch_measure(self, points: wp.array, weight: wp.array, *, kind: str = "gradients",
                       frames: tuple[int, int] | None = None, step: tuple | None = None) -> None:
        """One measuring pass over ``points`` (vec3 [slots, padded]; ``weight`` float32 [slots, 1 or padded])
        of the frames ``frames = (first frame, count)`` (default: all). ``kind``: ``"gradients"`` writes the
        gradients and adds the [frame, shell] volume and denominator sums; ``"radius"`` (the first pass) also
        the clamp radii; ``"volume"`` (the last pass) adds only the volumes, each triangle once.

        ``step = (source, out, (first frame, count))`` also steps those other frames, ``out = source +
        clamp(c w g)``, in the same launch (``vm.measure_and_step``; counts in whole warps)."""
        vc, dt, padded = self.vc, self.vc.dt, points.shape[1]
        f0, n = frames if frames is not None else (0, padded)
        head = [f0, n, self.pair_shift(n)]
        grads, radius = self.view(self.g_a, padded), self.view(self.radius, padded)
        if kind == "volume":
            threads = self.volume_threads(n)
            inputs = [points, dt.triangle_slots, dt.triangle_block_shell, vc.origin, vc.shell_count, *head]
            kernels = (vm.volume, vm.volume_and_step)
        else:
            threads = self.measure_threads(n)
            inputs = [points, weight, dt.ring_offsets, dt.ring, self.chunk_shell, vc.origin, vc.shell_count,
                      tol.max_step_fraction / self.length_scale, 1.0 / self.length_scale**2, *head]
            kernels = ((vm.measure_radius, vm.measure_radius_and_step) if kind == "radius"
                       else (vm.measure, vm.measure_and_step))
        if step is None:
            outputs = [vc.volume_sum] if kind == "volume" else [grads, radius, vc.volume_sum, vc.denominator]
            wp.launch(kernels[0], dim=threads, inputs=inputs, outputs=outputs, block_dim=vm.MEASURE_BLOCK_DIM,
                      device=vc.device)
            return
        source, out, (s0, sn) = step
        step_threads = dt.slot_count // int(vm.STEP_ROWS) * sn
        blocks = (threads // vm.MEASURE_BLOCK_DIM, step_threads // vm.MEASURE_BLOCK_DIM)
        if kind == "volume":
            inputs += [weight, self.chunk_shell, grads, radius, source, vc.coefficient, s0, sn,
                       self.length_scale, *blocks]
            outputs = [vc.volume_sum, out]
        else:
            inputs += [source, vc.coefficient, s0, sn, self.length_scale, *blocks]
            outputs = [grads, radius, vc.volume_sum, vc.denominator, out]
        wp.launch(kernels[1], dim=sum(blocks) * vm.MEASURE_BLOCK_DIM, inputs=inputs, outputs=outputs,
                  block_dim=vm.MEASURE_BLOCK_DIM, device=vc.device)

    def launch_apply(self, points: wp.array, weight: wp.array, out: wp.array,
                     frames: tuple[int, int] | None = None) -> None:
        """One step ``out = points + clamp(c w g)`` (arrays as in :meth:`launch_measure`; ``out`` may be
        ``points``) of all frames, or of ``frames = (first frame, count)`` (a count in whole warps)."""
        vc, padded = self.vc, points.shape[1]
        if frames is not None:  # a fused launch with no measuring blocks
            self.launch_measure(points, weight, frames=(0, 0), step=(points, out, frames))
            return
        wp.launch(vm.apply_step, dim=points.shape,
                  inputs=[points, self.view(self.g_a, padded), vc.coefficient, weight,
                          self.view(self.radius, padded), self.chunk_shell, vc.shell_count, self.length_scale],
                  outputs=[out], device=vc.device)

    def cap_terms(self, points: wp.array, frames: tuple[int, int]) -> None:
        """The virtual caps' sums of frames ``frames = (first, count)`` (open shells only)."""
        vc = self.vc
        if self.cap_slots is not None and frames[1] > 0:
            wp.launch(vm.cap_terms, dim=(self.cap_slots.shape[0], frames[1]),
                      inputs=[points, self.cap_slots, vc.dt.loop_next, vc.dt.slot_loop, self.chunk_shell,
                              vc.origin, frames[0]],
                      outputs=[vc.loop_sum, vc.loop_cross], device=vc.device)

    # -- the chunk ---------------------------------------------------------------------------------------

    def begin(self, x, frames, weight):
        """``x`` vec3 [slots, padded]; ``weight`` the frame-major weights (transposed here), or the mask."""
        vc, S, padded = self.vc, self.vc.dt.slot_count, x.shape[1]
        self.x, self.F, self.padded = x, frames, padded
        self.stepped = self.view(self.p_a, padded)
        self.current = x
        self.weight = vc.mask.reshape((S, 1))
        if weight is not None:
            self.weight = self.view(self.weight_vm, padded)
            wp.launch(vm.transpose_weights, dim=(S, padded), inputs=[weight], outputs=[self.weight],
                      device=vc.device)
        self.half = self.pipeline_split(padded, frames)

    def frame_major_copy(self, x: wp.array, frames: int) -> wp.array:
        """``x`` [slots, padded] as the frame-major [frames, slots] copy the deformation-gradient kernels read."""
        out = self.frame_major_points[:frames]
        wp.launch(vm.frame_major_points, dim=(frames, self.vc.dt.slot_count), inputs=[x], outputs=[out],
                  device=self.vc.device)
        return out

    def run_pass(self, k):
        if self.half:
            self._pipelined_pass(k)
            return
        vc, F = self.vc, self.F
        if k > 0:  # the first step reads x and writes the work buffer; later steps are in place
            self.launch_apply(self.current, self.weight, self.stepped)
            self.current = self.stepped
        self.launch_measure(self.current, self.weight, kind=self.pass_kind(k))
        self.cap_terms(self.current, (0, F))
        vc.control(F, k, schedule=self)

    def _pipelined_pass(self, k):
        """Pass ``k`` on two halves of the frames, A = ``[0, half)`` and B = the rest, each half's step launched
        with the other half's measuring pass (``vm.measure_and_step``): A's pass k, then B's pass k with A's
        step k + 1, … Each frame gets the same passes and results as in the plain order; the measuring pass
        (latency-bound) and the step (bandwidth-bound) share the SMs."""
        vc, x, stepped, half, F = self.vc, self.x, self.stepped, self.half, self.F
        a, b = (0, half), (half, self.padded - half)
        real_a, real_b = (0, half), (half, F - half)  # step_control skips the padding frames
        last = vc.settings.iterations

        def measure(points, frames, real, step=None):
            self.launch_measure(points, self.weight, kind=self.pass_kind(k), frames=frames, step=step)
            self.cap_terms(points, real)
            vc.control(F, k, schedule=self, frames=real, clear_flag=frames is a)

        if k == 0:
            measure(x, a, real_a)
            measure(x, b, real_b, step=(x, stepped, a))
            self.current = stepped
            self._b_pending = True  # B's frames are still only in x
            return
        measure(stepped, a, real_a, step=(x if k == 1 else stepped, stepped, b))
        self._b_pending = False
        measure(stepped, b, real_b, step=(stepped, stepped, a) if k < last else None)

    def points(self):
        if self.half and self._b_pending:  # stopped after pass 0: copy B's frames (a zero step)
            self.launch_apply(self.x, self.weight, self.stepped, frames=(self.half, self.padded - self.half))
            self._b_pending = False
        return self.current
