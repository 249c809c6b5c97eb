"""The vertex-major schedule (``"vertex"``): the wvp iteration on ``[slots, frames]`` arrays, the CUDA default
for large meshes. Its kernels and their thread layout are in :mod:`wvp.kernels.vertex_major`.

Arrays are ``[slots, padded frames]`` (frames padded to whole warps on CUDA, to pairs on the CPU; padding
frames hold zeros and never step). The measuring pass stores the step direction in float16, scaled to the
rest pose's mean edge length ``L`` (``g / L²``); the volume and the denominator use the float32 gradients,
and the cubic pass reads the stored direction, so the exact step solves for the direction the points move
along, rounding included.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import vertex_major as vm
from ..tolerances import tol
from .schedules import Schedule, _mean_edge_length, _zeros


class VertexMajor(Schedule):
    """``"vertex"``: the passes of :mod:`wvp.kernels.vertex_major`."""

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
        self.factor = wp.full(F * S, 1.0, dtype=wp.float32, device=dev)  # flip_factors' per-vertex minimum
        self.length_scale = _mean_edge_length(vc.topo, rest)
        deformation = vc.settings.method == "deformation"
        self.weight_vm = _zeros(F * S, wp.float32, dev) if deformation else None
        self.frame_major_points = _zeros((F, S), wp.vec3, dev) if deformation else None
        self.chunk_shell = wp.array(vc.dt.layout.slot_shell[:: int(vm.CHUNK)], dtype=wp.int32, device=dev)

    # -- launch geometry ---------------------------------------------------------------------------------

    def view(self, flat: wp.array, padded: int) -> wp.array:
        """A flat vertex-major buffer seen as [slots, padded]."""
        S = self.vc.dt.slot_count
        return flat[: S * padded].reshape((S, padded))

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

    # -- launches ----------------------------------------------------------------------------------------

    def launch_measure(self, points: wp.array, weight: wp.array) -> None:
        """One measuring pass over ``points`` (vec3 [slots, padded]; ``weight`` float32 [slots, 1 or padded]):
        the float16 directions and the [frame, shell] volume and denominator sums."""
        vc, dt, padded = self.vc, self.vc.dt, points.shape[1]
        wp.launch(vm.measure, dim=self.measure_threads(padded),
                  inputs=[points, weight, dt.ring_offsets, dt.ring, self.chunk_shell, vc.origin, vc.shell_count,
                          1.0 / self.length_scale**2, padded, self.pair_shift(padded)],
                  outputs=[self.view(self.g_a, padded), vc.volume_sum, vc.denominator],
                  block_dim=vm.MEASURE_BLOCK_DIM, device=vc.device)

    def launch_apply(self, points: wp.array, weight: wp.array) -> None:
        """One step ``points += t d`` in place (arrays as in :meth:`launch_measure`)."""
        vc, padded = self.vc, points.shape[1]
        wp.launch(vm.apply_step, dim=points.shape,
                  inputs=[self.view(self.g_a, padded), vc.coefficient, weight, self.chunk_shell, vc.shell_count,
                          self.length_scale],
                  outputs=[points], device=vc.device)

    def launch_cubic(self, points: wp.array, weight: wp.array, *, first: bool) -> None:
        """The per-vertex flip factors and the scaled directions (``vm.flip_factors``, ``vm.scale_directions``),
        then the exact step's sums over the triangles (``vm.cubic``) and the caps' (``ck.cap_cubic``)."""
        vc, dt, padded = self.vc, self.vc.dt, points.shape[1]
        grads, factor = self.view(self.g_a, padded), self.view(self.factor, padded)
        chunks = dt.triangle_slots.shape[0] // int(vm.CHUNK)
        wp.launch(vm.flip_factors, dim=(chunks, padded),
                  inputs=[points, grads, weight, self.x, dt.triangle_slots, dt.triangle_block_shell, vc.active,
                          vc.coefficient, tol.flip_margin, vc.shell_count, self.length_scale**2],
                  outputs=[factor], device=vc.device)
        wp.launch(vm.scale_directions, dim=factor.shape, inputs=[factor], outputs=[grads], device=vc.device)
        wp.launch(vm.cubic, dim=(chunks, padded),
                  inputs=[points, grads, weight, self.x, dt.triangle_slots, dt.triangle_block_shell, vc.origin,
                          vc.active, 1 if first else 0, vc.shell_count, self.length_scale**2],
                  outputs=[vc.cubic_sum, vc.bound_neg, vc.bound_pos], device=vc.device)
        vc.cap_cubic(points.transpose((1, 0)), grads.transpose((1, 0)), weight.transpose((1, 0)),
                     self.length_scale**2, padded)

    def cap_terms(self, points: wp.array, frames: int) -> None:
        """The virtual caps' volume sums of the first ``frames`` frames (open shells only)."""
        vc = self.vc
        if vc.cap_slots is not None and frames > 0:
            wp.launch(vm.cap_terms, dim=(vc.cap_slots.shape[0], frames),
                      inputs=[points, vc.cap_slots, vc.dt.loop_next, vc.dt.slot_loop, self.chunk_shell,
                              vc.origin, 0],
                      outputs=[vc.loop_sum, vc.loop_cross], device=vc.device)

    # -- the chunk ---------------------------------------------------------------------------------------

    def begin(self, x, frames, weight):
        """``x`` vec3 [slots, padded]; ``weight`` the frame-major weights (transposed here), or None (the mask)."""
        vc, S, padded = self.vc, self.vc.dt.slot_count, x.shape[1]
        self.x, self.F, self.padded = x, frames, padded
        self.current = self.view(self.p_a, padded)
        wp.copy(self.current, x)
        self.weight = vc.mask.reshape((S, 1))
        if weight is not None:
            self.weight = self.view(self.weight_vm, padded)
            wp.launch(vm.transpose_weights, dim=(S, padded), inputs=[weight], outputs=[self.weight],
                      device=vc.device)

    def frame_major_copy(self, x: wp.array, frames: int) -> wp.array:
        """``x`` [slots, padded] as the frame-major [frames, slots] copy the deformation-gradient kernels read."""
        out = self.frame_major_points[:frames]
        wp.launch(vm.frame_major_points, dim=(frames, self.vc.dt.slot_count), inputs=[x], outputs=[out],
                  device=self.vc.device)
        return out

    def run_pass(self, first):
        vc, F = self.vc, self.F
        if not first:
            self.launch_apply(self.current, self.weight)
        self.launch_measure(self.current, self.weight)
        self.cap_terms(self.current, F)
        vc.control(F, schedule=self)
        self.launch_cubic(self.current, self.weight, first=first)
        vc.solve(F)

    def points(self):
        return self.current
