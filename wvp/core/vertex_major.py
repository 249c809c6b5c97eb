"""The vertex-major schedule (``"vertex"``): the wvp iteration on ``[slots, frames]`` arrays, the CUDA default
for large meshes. Its kernels and their thread layout are in :mod:`wvp.kernels.vertex_major`.

Arrays are ``[slots, padded frames]`` (frames padded to whole warps on CUDA, to pairs on the CPU; padding
frames hold zeros and never step). The measuring pass stores the step direction in float16, scaled to the
rest pose's mean edge length ``L`` and weighted (``w g / L²``), so the later passes read no weights; the
volume and the denominator use the float32 gradients,
and the cubic pass reads the stored direction, so the exact step solves for the direction the points move
along, rounding included.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import vertex_major as vm
from ..mesh import mean_edge_length
from ..tolerances import tol
from .schedules import Schedule, _check_capacity, _contiguous, _zeros


class VertexMajor(Schedule):
    """``"vertex"``: the passes of :mod:`wvp.kernels.vertex_major`."""

    name = "vertex"
    frame_major = False
    volume_scale = 1.0 / 3.0
    moves_from_input = True

    def __init__(self, corrector, rest: np.ndarray):
        super().__init__(corrector)
        vc = corrector
        self.cuda = vc.device.startswith("cuda")
        self.frame_pad = 32 if self.cuda else 2
        F, S, dev = self.padded_frames(vc.max_frames), vc.dt.slot_count, vc.device
        self.capacity = F
        rows = max(S, vc.dt.layout.triangle_slot_count)
        _check_capacity(vc.max_frames, F, rows, "vertex-major schedule")  # [slots or triangle slots, padded frames]
        self.p_a = _zeros(F * S, wp.vec3, dev)  # flat, viewed as [slots, padded frames] per chunk
        self.g_a = _zeros(F * S, wp.vec3h, dev)
        self.factor = wp.full(F * S, 1.0, dtype=wp.float32, device=dev)  # flip_factors' per-vertex minimum
        self.length_scale = mean_edge_length(vc.topo, rest)  # the scale of the float16 directions and radii
        deformation = vc.settings.method == "deformation"
        self.weight_vm = _zeros(F * S, wp.float32, dev) if deformation else None
        # against a fixed reference the DG kernels are vertex-major; pose to pose they are the frame-major ones
        self.frame_major_weights = vc.settings.reference == "previous"
        self.frame_major_points = _zeros((F, S), wp.vec3, dev) if deformation and self.frame_major_weights else None
        # the triangle passes' threads: a chunk of vm.CHUNK triangle slots and a frame each
        self.triangle_chunks = chunks = vc.dt.layout.triangle_slot_count // int(vm.CHUNK)
        self.chunk_sums = _zeros(F * chunks, wp.vec4d, dev)  # vm.cubic's kept sums, stage 0 to stage 1
        self.chunk_reach = _zeros(F * chunks, wp.float32, dev)
        self.changed = _zeros(F * chunks, wp.int32, dev)
        self.chunk_shell = wp.array(vc.dt.layout.slot_shell[:: int(vm.CHUNK)], dtype=wp.int32, device=dev)

    # -- launch geometry ---------------------------------------------------------------------------------

    def view(self, flat: wp.array, padded: int) -> wp.array:
        """A flat vertex-major buffer seen as [slots, padded]."""
        S = self.vc.dt.slot_count
        return flat[: S * padded].reshape((S, padded))

    def chunk_view(self, flat: wp.array) -> wp.array:
        """A flat per-triangle-chunk buffer seen as [triangle chunks, padded frames] for the chunk."""
        return flat[: self.triangle_chunks * self.padded].reshape((self.triangle_chunks, self.padded))

    def pair_shift(self, padded: int) -> int:
        """``log2`` of the distance between the two frames of a thread of the measuring pass and of the DG passes
        (``vm.frame_pair``): 32 frames apart on CUDA (16 when ``padded`` is an odd number of warps), so each
        point load of a warp is 32 consecutive ``vec3``; adjacent frames on the CPU."""
        if not self.cuda:
            return 0
        return 5 if padded % 64 == 0 else 4

    def measure_threads(self, frames: int) -> int:
        """Threads of a measuring launch over ``frames`` frames (``vm.chunk_and_pair``): two frames a thread,
        32 frame pairs a warp, one warp per chunk of 64 slots."""
        return self.vc.dt.slot_count // 2 * (-(-(frames // 2) // 32))

    # -- launches ----------------------------------------------------------------------------------------

    def launch_measure(self, points: wp.array, weight: wp.array) -> None:
        """One measuring pass over ``points`` (vec3 [slots, padded]; ``weight`` float32 [slots, 1 or padded])
        of the stepping cells: the float16 directions and the [frame, shell] volume and denominator sums."""
        vc, dt, padded = self.vc, self.vc.dt, points.shape[1]
        wp.launch(vm.measure, dim=self.measure_threads(padded),
                  inputs=[points, weight, dt.ring_offsets, dt.ring, self.chunk_shell, vc.origin, vc.shell_count,
                          1.0 / self.length_scale**2, padded, self.pair_shift(padded), vc.active],
                  outputs=[self.view(self.g_a, padded), vc.volume_sum, vc.denominator],
                  block_dim=vm.MEASURE_BLOCK_DIM, device=vc.device)
        vc.cap_volume_terms(points.transpose((1, 0)), self.F)

    def launch_apply(self, points: wp.array, from_input: bool = False) -> None:
        """One step ``points += t d`` in place, or ``points = x + t d`` from the input (``points`` as in
        :meth:`launch_measure`; the stored directions carry the weights)."""
        vc, padded = self.vc, points.shape[1]
        wp.launch(vm.apply_step, dim=points.shape,
                  inputs=[self.x, self.view(self.g_a, padded), vc.coefficient, self.chunk_shell,
                          vc.shell_count, self.length_scale, 1 if from_input else 0],
                  outputs=[points], device=vc.device)

    def step(self, from_input: bool) -> None:
        self.launch_apply(self.current, from_input)

    def source(self, first: bool) -> wp.array:
        """The points a pass reads: the input on the first pass (nothing is copied before it), else the moved
        points."""
        return self.x if first else self.current

    def measure(self, first: bool) -> None:
        self.launch_measure(self.source(first), self.weight)

    def measure_volume(self) -> None:
        vc, dt, padded = self.vc, self.vc.dt, self.padded
        wp.launch(vm.volume, dim=(self.triangle_chunks, padded),
                  inputs=[self.current, dt.triangle_slots, dt.triangle_block_shell, vc.origin, vc.shell_count],
                  outputs=[vc.volume_sum], device=vc.device)
        vc.cap_volume_terms(self.current.transpose((1, 0)), self.F)

    def launch_cubic(self, stage: int, first: bool) -> None:
        """A ``vm.cubic`` launch of ``stage`` (see :meth:`VolumeCorrector.exact_step`)."""
        vc, dt, padded = self.vc, self.vc.dt, self.padded
        wp.launch(vm.cubic, dim=(self.triangle_chunks, padded),
                  inputs=[self.source(first), self.view(self.g_a, padded), self.x, dt.triangle_slots,
                          dt.triangle_block_shell, vc.origin, vc.active, vc.coefficient, stage, 1 if first else 0,
                          vc.shell_count, self.length_scale**2],
                  outputs=[vc.cubic_sum, vc.bound_neg, vc.bound_pos, self.view(self.factor, padded), vc.flagged,
                           self.chunk_view(self.chunk_sums), self.chunk_view(self.chunk_reach),
                           self.chunk_view(self.changed)],
                  device=vc.device)

    def launch_scale(self) -> None:
        """The directions scaled by the factors stage 0 lowered."""
        factor = self.view(self.factor, self.padded)
        vc = self.vc
        wp.launch(vm.scale_directions, dim=(factor.shape[0] // int(vm.CHUNK), factor.shape[1]),
                  inputs=[factor, vc.flagged, self.chunk_shell, vc.shell_count, vc.dt.incidence_offsets,
                          vc.dt.incidence_triangle],
                  outputs=[self.view(self.g_a, self.padded), self.chunk_view(self.changed)], device=vc.device)

    def cap_cubic(self, first: bool) -> None:
        """The caps' share of the exact step (``ck.cap_cubic`` on transposed views)."""
        grads = self.view(self.g_a, self.padded)  # the weights are in them: unit weights here
        self.vc.cap_cubic(self.source(first).transpose((1, 0)), grads.transpose((1, 0)), self.vc.unit_weight,
                          self.length_scale**2, self.padded)

    # -- the chunk ---------------------------------------------------------------------------------------

    def deformation_weights(self, x: wp.array, frames: int, first_reference: wp.array) -> wp.array:
        """The deformation method's weights [slots, padded] of ``x`` [slots, padded] (0 for padding frames):
        against a fixed reference by the vertex-major DG kernels; pose to pose (``reference="previous"``) by the
        corrector's frame-major ones on a frame-major copy, transposed."""
        vc, dt, padded = self.vc, self.vc.dt, _contiguous(x, "[slots, padded frames]").shape[1]
        S, T, dev = dt.slot_count, dt.layout.triangle_slot_count, vc.device
        weight = self.view(self.weight_vm, padded)
        if self.frame_major_weights:
            frame_major = vc.weights(self.frame_major_copy(x, frames), first_reference)
            wp.launch(vm.transpose_weights, dim=(S, padded), inputs=[frame_major], outputs=[weight], device=dev)
            return weight
        # the corrector's DG buffers ([capacity, …]) seen vertex-major; the kernels take their [frames, …] views
        dg = vc.dg.flatten()[: T * padded].reshape((T, padded))
        vertex_dg = vc.vertex_dg.flatten()[: S * padded].reshape((S, padded))
        shift = self.pair_shift(padded)
        wp.launch(vm.triangle_deformation, dim=(self.triangle_chunks, padded // 2),
                  inputs=[x, dt.triangle_slots, dt.triangle_of_slot, vc.reference_metric, vc.measure_code, shift],
                  outputs=[dg], device=dev)
        vc.frame_min.fill_(1.0e30)
        vc.frame_max.fill_(-1.0e30)
        wp.launch(vm.vertex_deformation, dim=(S // int(vm.CHUNK), padded // 2),
                  inputs=[dg.transpose((1, 0)), dt.incidence_offsets, dt.incidence_triangle, shift],
                  outputs=[vertex_dg, vc.frame_min, vc.frame_max], device=dev)
        wp.launch(vm.deformation_weights, dim=(S // int(vm.CHUNK), padded),
                  inputs=[vertex_dg, vc.frame_min, vc.frame_max, vc.complement, tol.deformation_range, vc.mask,
                          frames],
                  outputs=[weight], device=dev)
        return weight

    def begin(self, x, frames, weight):
        """``x`` vec3 [slots, padded]; ``weight`` the weights [slots, padded] (:meth:`deformation_weights`),
        or None (the mask)."""
        vc, S, padded = self.vc, self.vc.dt.slot_count, _contiguous(x, "[slots, padded frames]").shape[1]
        self.x, self.F, self.padded = x, frames, padded
        self.current = self.view(self.p_a, padded)
        self.weight = vc.mask.reshape((S, 1)) if weight is None else weight

    def frame_major_copy(self, x: wp.array, frames: int) -> wp.array:
        """``x`` [slots, padded] as the frame-major [frames, slots] copy the deformation-gradient kernels read."""
        out = self.frame_major_points[:frames]
        wp.launch(vm.frame_major_points, dim=(frames, self.vc.dt.slot_count), inputs=[x], outputs=[out],
                  device=self.vc.device)
        return out

    def points(self):
        return self.current
