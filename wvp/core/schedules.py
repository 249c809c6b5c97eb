"""Launch schedules of the correction: how one iteration's passes map onto a device.

A schedule owns its array layout, its buffers and its launch geometry; :class:`wvp.core.corrector.
VolumeCorrector` owns the shared sums, the stop test and the one loop that calls :meth:`Schedule.run_pass`
until no frame steps again (or ``iterations`` passes ran). A pass moves the points by the step the previous
pass solved for (none on the first), measures the volume and gradient, runs the stop test
(``corrector.control``) and, in wvp mode, solves the next exact step (the schedule's cubic pass, then
``corrector.solve``). Every schedule computes the same correction (to float32 rounding; the vertex-major
step's float16 directions to 1e-3 of the largest move):

- :class:`FrameMajor` (``"split"``): ``[frames, slots]`` arrays, a step pass then a measuring pass with block
  reductions (:mod:`wvp.kernels.correction`); the CUDA default for small meshes.
- :class:`Serial` (``"serial"``): the same on the CPU, one thread per block of 256 slots or triangles
  (:mod:`wvp.kernels.serial`); the CPU default.
- :class:`VertexMajor` (``"vertex"``): ``[slots, frames]`` arrays, a warp is 64 frames of one vertex
  (:mod:`wvp.kernels.vertex_major`); the CUDA default from ``VERTEX_MAJOR_MIN_VERTICES`` vertices.
- :class:`Paper` (``mode="paper"``): the thesis equations literally (prism volume, Eq. 2.3 / 3.4).
"""

from __future__ import annotations

import warp as wp

from ..kernels import correction as ck
from ..kernels import normals as nk
from ..kernels import serial as sk
from ..kernels import volume as vk
from ..tolerances import BLOCK_DIM

SCHEDULES = ("vertex", "split", "serial")
#: CUDA default: the vertex-major schedule from this many vertices on, the split one below (a small mesh
#: gives too few [chunk, frame] threads; docs/performance.md).
VERTEX_MAJOR_MIN_VERTICES = 16384


def default_schedule(device: str, vertex_count: int) -> str:
    """The schedule a corrector of ``vertex_count`` vertices uses on ``device`` when none is named."""
    if device.startswith("cuda"):
        return "vertex" if vertex_count >= VERTEX_MAJOR_MIN_VERTICES else "split"
    return "serial"


def _zeros(shape, dtype, device):
    return wp.zeros(shape, dtype=dtype, device=device)


class Schedule:
    """The interface: buffers sized for the corrector's frames, ``begin`` a chunk, ``run_pass``, ``points``.

    Attributes:
        name: the schedule's name (``SCHEDULES`` or ``"paper"``).
        frame_major: True when chunk arrays are ``[frames, slots]`` (else ``[slots, padded frames]``).
        frame_pad: chunk frame counts are padded to a multiple of this.
        volume_scale: the factor that turns the measured volume sum into the volume (1/3 for Euler sums).
        use_loop_sums: whether the virtual caps come from the measuring pass's loop sums.
        moves_from_input: the schedule does not copy the input before the first pass: that pass reads the
            input itself, and the corrector always runs a second, whose move writes every frame's points from
            the input (``step(from_input=True)``).
        frame_major_weights: the deformation weights go through :meth:`VolumeCorrector.weights` (its
            ``[frames, slots]`` buffers).
    """

    name = ""
    frame_major = True
    frame_pad = 1
    volume_scale = 1.0 / 3.0
    use_loop_sums = 1
    moves_from_input = False
    frame_major_weights = True

    def __init__(self, corrector):
        self.vc = corrector

    def padded_frames(self, frames: int) -> int:
        """Frames of a chunk of ``frames`` frames once padded (``frame_pad``)."""
        return -(-int(frames) // self.frame_pad) * self.frame_pad

    def begin(self, x: wp.array, frames: int, weight: wp.array) -> None:
        """Start a chunk: ``x`` the input points (left unchanged), ``frames`` the real frames, ``weight``
        float32 [1 or frames, slots] (frame-major; see :meth:`VolumeCorrector.weights`)."""
        raise NotImplementedError

    def deformation_weights(self, x: wp.array, frames: int, first_reference: wp.array) -> wp.array:
        """The deformation method's weights of the chunk ``x`` in the layout :meth:`begin` takes (frame-major
        here: :meth:`VolumeCorrector.weights`)."""
        return self.vc.weights(x, first_reference)

    def run_pass(self, first: bool, from_input: bool = False) -> None:
        """One pass: the step the previous pass solved for (none when ``first``; from the input with
        ``from_input``, see ``moves_from_input``), the measuring pass, ``corrector.control`` and, in wvp mode,
        the next exact step. The wvp schedules share :meth:`VolumeCorrector.wvp_pass` and implement its parts
        (``step``, ``measure``, ``measure_volume``, ``launch_cubic``, ``launch_scale``, ``cap_cubic``)."""
        self.vc.wvp_pass(self, first, from_input=from_input)

    def passes_until_stopped(self, next_pass) -> None:
        """The passes after the first until no frame steps again (``corrector.any_active``; a conditional node
        inside a CUDA graph): ``next_pass()`` runs one."""
        wp.capture_while(self.vc.any_active, next_pass)

    def points(self) -> wp.array:
        """The corrected points of the chunk, shaped like ``x`` (valid until the next chunk)."""
        raise NotImplementedError


class _FrameMajorBuffers(Schedule):
    """A frame-major wvp schedule's work buffers: points, gradients and flip factors, ``[frames, slots]``."""

    moves_from_input = True

    def __init__(self, corrector):
        super().__init__(corrector)
        vc = corrector
        F, S = vc.frame_capacity, vc.dt.slot_count
        self.p_a = _zeros((F, S), wp.vec3, vc.device)
        self.g_a = _zeros((F, S), wp.vec3, vc.device)
        self.factor = wp.full((F, S), 1.0, dtype=wp.float32, device=vc.device)  # the cubic's per-vertex minimum

    def begin(self, x, frames, weight):
        self.x, self.F, self.weight = x, frames, weight

    def points(self):
        return self.p_a[: self.F]

    def source(self, first: bool) -> wp.array:
        """The points a pass reads: the input on the first pass (nothing is copied before it), else the moved
        points."""
        return self.x if first else self.p_a[: self.F]

    def cap_cubic(self, first: bool) -> None:
        """The caps' share of the exact step (open shells only)."""
        F = self.F
        self.vc.cap_cubic(self.source(first), self.g_a[:F], self.weight, 1.0, F)

    def cap_volume(self) -> None:
        """The caps' volume sums of a volume-only pass (open shells only)."""
        self.vc.cap_volume_terms(self.p_a[: self.F], self.F)

    def cubic_inputs(self, stage: int, first: bool) -> list:
        """The inputs of a ``ck.cubic`` launch of ``stage``."""
        vc, dt, F = self.vc, self.vc.dt, self.F
        return [self.source(first), self.g_a[:F], self.weight, self.x, dt.triangle_slots, dt.triangle_block_shell,
                vc.origin, vc.active, vc.coefficient, stage, 1 if first else 0, vc.shell_count]

    def cubic_outputs(self) -> list:
        vc = self.vc
        return [vc.cubic_sum, vc.bound_neg, vc.bound_pos, self.factor[: self.F], vc.flagged]


class FrameMajor(_FrameMajorBuffers):
    """``"split"``: ``ck.apply_step``, then ``ck.measure`` / ``ck.volume`` and ``ck.cubic`` with block
    reductions."""

    name = "split"

    def step(self, from_input: bool) -> None:
        vc, F = self.vc, self.F
        wp.launch(ck.apply_step, dim=(F, vc.dt.slot_count),
                  inputs=[self.x, self.g_a[:F], vc.coefficient, self.weight, vc.dt.block_shell, vc.shell_count,
                          1 if from_input else 0],
                  outputs=[self.p_a[:F]], device=vc.device)

    def measure(self, first: bool) -> None:
        vc, dt, F = self.vc, self.vc.dt, self.F
        wp.launch(ck.measure, dim=(F, dt.slot_count),
                  inputs=[self.source(first), self.weight, dt.incidence_offsets, dt.incidence_pairs, dt.block_shell,
                          vc.origin, dt.loop_next, dt.slot_loop, vc.active, vc.shell_count],
                  outputs=[self.g_a[:F], vc.volume_sum, vc.denominator, vc.loop_sum, vc.loop_cross],
                  block_dim=BLOCK_DIM, device=vc.device)

    def measure_volume(self) -> None:
        vc, dt, F = self.vc, self.vc.dt, self.F
        wp.launch(ck.volume, dim=(F, dt.layout.triangle_slot_count),
                  inputs=[self.p_a[:F], dt.triangle_slots, dt.triangle_block_shell, vc.origin, vc.shell_count],
                  outputs=[vc.volume_sum], block_dim=BLOCK_DIM, device=vc.device)
        self.cap_volume()

    def launch_cubic(self, stage: int, first: bool) -> None:
        """A ``ck.cubic`` launch of ``stage`` (see :meth:`VolumeCorrector.exact_step`)."""
        vc, dt, F = self.vc, self.vc.dt, self.F
        wp.launch(ck.cubic, dim=(F, dt.layout.triangle_slot_count), inputs=self.cubic_inputs(stage, first),
                  outputs=self.cubic_outputs(), block_dim=BLOCK_DIM, device=vc.device)

    def launch_scale(self) -> None:
        """The directions scaled by the factors stage 0 lowered."""
        vc, F = self.vc, self.F
        wp.launch(ck.scale_directions, dim=(F, vc.dt.slot_count),
                  inputs=[self.factor[:F], vc.flagged, vc.dt.block_shell, vc.shell_count], outputs=[self.g_a[:F]],
                  device=vc.device)


class Serial(_FrameMajorBuffers):
    """``"serial"``: the block-serial kernels of :mod:`wvp.kernels.serial`, one CPU thread a block."""

    name = "serial"
    volume_scale = 1.0  # the scatter and the volume pass sum the volume itself

    def __init__(self, corrector):
        super().__init__(corrector)
        vc = corrector
        shape = (vc.frame_capacity, vc.dt.layout.triangle_slot_count // BLOCK_DIM)
        # serial_cubic's stage-0 sums per triangle block, kept for the blocks its stage 1 need not recompute
        self.block_sums = _zeros(shape, wp.vec4d, vc.device)
        self.block_bounds = _zeros(shape, wp.vec2d, vc.device)
        self.changed = _zeros(shape, wp.int32, vc.device)
        # on the CPU the measuring pass, the cubic's stage 0, the move and the check take sk.LANES frames a thread
        # (its vector units): points (0-2) and directions (3-5) as lanes, [groups, slots] per coordinate
        self.lanes = None
        if vc.device == "cpu":
            self.lanes = [_zeros((_lane_groups(vc.frame_capacity), vc.dt.slot_count), wp.vec4, vc.device)
                          for _ in range(6)]

    def begin(self, x, frames, weight):
        super().begin(x, frames, weight)
        self.g_a[:frames].zero_()  # the scatter adds into it (the steps clear it afterwards)

    def blocks(self, count: int) -> tuple:
        return (self.F, count // BLOCK_DIM)

    def lane_blocks(self, count: int) -> tuple:
        """The lane kernels' launch over ``count`` slots: [frame groups, blocks] (:meth:`blocks` for lanes)."""
        return (self.groups(), count // BLOCK_DIM)

    def step(self, from_input: bool) -> None:
        # the step also clears g for the scatter; the stored directions carry the weights
        # (sk.serial_vertex_sums), so it reads unit weights
        vc, dt, F = self.vc, self.vc.dt, self.F
        if self.lanes is not None:  # and the moved points' lanes, which the volume check reads
            wp.launch(sk.serial_step_lanes, dim=self.lane_blocks(dt.slot_count),
                      inputs=[self.x, self.g_a[:F], vc.coefficient, vc.unit_weight, dt.block_shell, vc.shell_count,
                              1 if from_input else 0, F],
                      outputs=[self.p_a[:F], *self.lane_views(0, 3)], device=vc.device)
            return
        wp.launch(sk.serial_step, dim=self.blocks(dt.slot_count),
                  inputs=[self.x, self.g_a[:F], vc.coefficient, vc.unit_weight, dt.block_shell, vc.shell_count,
                          1 if from_input else 0],
                  outputs=[self.p_a[:F]], device=vc.device)

    def measure(self, first: bool) -> None:
        vc, dt, F = self.vc, self.vc.dt, self.F
        points, grads, shells = self.source(first), self.g_a[:F], vc.shell_count
        if self.lanes is not None:  # LANES frames a thread: the same sums bit for bit; the cubic reads the lanes
            # after the first pass the points are the moved ones, whose lanes the move wrote
            lanes = self.to_lanes(points, 0) if first else self.lane_views(0, 3)
            gradient_lanes = self.lane_views(3, 6)
            for a in gradient_lanes:
                a.zero_()
            wp.launch(sk.serial_scatter_lanes, dim=self.lane_blocks(dt.layout.triangle_slot_count),
                      inputs=[*lanes, dt.triangle_slots, dt.triangle_block_shell, vc.origin, vc.active, shells, F],
                      outputs=[*gradient_lanes, vc.volume_sum], device=vc.device)
            wp.launch(sk.serial_vertex_sums_lanes, dim=self.lane_blocks(dt.slot_count),
                      inputs=[points, self.weight, dt.block_shell, vc.origin, dt.loop_next, dt.slot_loop, vc.active,
                              shells, F],
                      outputs=[*gradient_lanes, grads, vc.denominator, vc.loop_sum, vc.loop_cross], device=vc.device)
            return
        wp.launch(sk.serial_scatter, dim=self.blocks(dt.layout.triangle_slot_count),
                  inputs=[points, dt.triangle_slots, dt.triangle_block_shell, vc.origin, vc.active, shells],
                  outputs=[grads, vc.volume_sum], device=vc.device)
        wp.launch(sk.serial_vertex_sums, dim=self.blocks(dt.slot_count),
                  inputs=[points, grads, self.weight, dt.block_shell, vc.origin, dt.loop_next, dt.slot_loop,
                          vc.active, shells],
                  outputs=[vc.denominator, vc.loop_sum, vc.loop_cross], device=vc.device)

    def measure_volume(self) -> None:
        vc, dt, F = self.vc, self.vc.dt, self.F
        if self.lanes is not None:  # LANES frames a thread, the lanes the move wrote: the same volumes bit for bit
            wp.launch(sk.serial_volume_lanes, dim=self.lane_blocks(dt.layout.triangle_slot_count),
                      inputs=[*self.lane_views(0, 3), dt.triangle_slots, dt.triangle_block_shell, vc.origin,
                              vc.shell_count, F],
                      outputs=[vc.volume_sum], device=vc.device)
        else:
            wp.launch(sk.serial_volume, dim=self.blocks(dt.layout.triangle_slot_count),
                      inputs=[self.p_a[:F], dt.triangle_slots, dt.triangle_block_shell, vc.origin, vc.shell_count],
                      outputs=[vc.volume_sum], device=vc.device)
        self.cap_volume()

    def groups(self) -> int:
        """The chunk's groups of ``sk.LANES`` frames (the last one part-filled)."""
        return _lane_groups(self.F)

    def lane_views(self, start: int, stop: int) -> list:
        """The lane buffers ``start .. stop - 1`` seen over the chunk's frame groups."""
        return [a[: self.groups()] for a in self.lanes[start:stop]]

    def to_lanes(self, values: wp.array, first: int) -> list:
        """``values`` [F, slots] copied into the lane buffers ``first .. first + 2`` (``sk.serial_lanes``);
        returns their :meth:`lane_views`."""
        out = self.lane_views(first, first + 3)
        wp.launch(sk.serial_lanes, dim=self.lane_blocks(self.vc.dt.slot_count), inputs=[values, self.F],
                  outputs=out, device=self.vc.device)
        return out

    def cubic_inputs(self, stage: int, first: bool) -> list:
        """``sk.serial_cubic``'s inputs: the frame-major cubic's less the weights, which the stored directions
        carry."""
        inputs = super().cubic_inputs(stage, first)
        return inputs[:2] + inputs[3:]

    def cap_cubic(self, first: bool) -> None:
        """The caps' share of the exact step (open shells only), along the stored weighted directions."""
        F = self.F
        self.vc.cap_cubic(self.source(first), self.g_a[:F], self.vc.unit_weight, 1.0, F)

    def launch_cubic(self, stage: int, first: bool) -> None:
        """A ``sk.serial_cubic`` launch of ``stage`` (see :meth:`VolumeCorrector.exact_step`); on the CPU, stage
        0 is ``sk.serial_cubic_lanes`` (the same sums bit for bit)."""
        vc = self.vc
        F = self.F
        if stage == 0 and self.lanes is not None:
            dt = vc.dt  # the measuring pass's points and directions, as lanes
            wp.launch(sk.serial_cubic_lanes, dim=self.lane_blocks(dt.layout.triangle_slot_count),
                      inputs=[*self.lane_views(0, 6), self.x, dt.triangle_slots, dt.triangle_block_shell, vc.origin,
                              vc.active, vc.coefficient, 1 if first else 0, vc.shell_count, F],
                      outputs=[*self.cubic_outputs(), self.block_sums[:F], self.block_bounds[:F]], device=vc.device)
            return
        wp.launch(sk.serial_cubic, dim=self.blocks(vc.dt.layout.triangle_slot_count),
                  inputs=self.cubic_inputs(stage, first),
                  outputs=[*self.cubic_outputs(), self.block_sums[:F], self.block_bounds[:F], self.changed[:F]],
                  device=vc.device)

    def launch_scale(self) -> None:
        """The directions scaled by the factors stage 0 lowered."""
        vc, F = self.vc, self.F
        dt = vc.dt
        wp.launch(sk.serial_scale_directions, dim=self.blocks(dt.slot_count),
                  inputs=[self.factor[:F], vc.flagged, dt.block_shell, dt.incidence_offsets, dt.incidence_triangle,
                          vc.shell_count],
                  outputs=[self.g_a[:F], self.changed[:F]], device=vc.device)


class Paper(Schedule):
    """``mode="paper"``: loop centroids, prism volumes, the thesis's normals and ⟨n, g⟩, Eq. 2.3 / 3.4."""

    name = "paper"
    volume_scale = 1.0
    use_loop_sums = 0

    def __init__(self, corrector):
        super().__init__(corrector)
        vc = corrector
        F, S = vc.frame_capacity, vc.dt.slot_count
        self.p_a = _zeros((F, S), wp.vec3, vc.device)
        self.normals = _zeros((F, S), wp.vec3, vc.device)
        self.ndg = _zeros((F, S), wp.float32, vc.device)
        self.centroids = _zeros((F, max(vc.topo.loop_count, 1)), wp.vec3, vc.device)

    def begin(self, x, frames, weight):
        self.F, self.weight = frames, weight
        wp.copy(self.p_a[:frames], x)

    def run_pass(self, first, from_input=False):  # copies the input in begin: never from_input
        vc, dt, F, dev = self.vc, self.vc.dt, self.F, self.vc.device
        lay, shells, points = dt.layout, vc.shell_count, self.p_a[:F]
        if not first:
            wp.launch(ck.paper_update, dim=(F, lay.slot_count),
                      inputs=[points, self.normals[:F], self.ndg[:F], self.weight, vc.coefficient, dt.slot_shell,
                              shells], device=dev)
        if vc.topo.loop_count:
            wp.launch(vk.loop_centroids, dim=(F, vc.topo.loop_count),
                      inputs=[points, dt.loop_offsets, dt.loop_members], outputs=[self.centroids[:F]], device=dev)
        wp.launch(vk.shell_volume_sums, dim=(F, lay.triangle_slot_count),
                  inputs=[points, self.centroids[:F], dt.triangle_slots, dt.triangle_block_shell, vc.origin,
                          vk.FORM_PRISM, shells],
                  outputs=[vc.volume_sum], block_dim=BLOCK_DIM, device=dev)
        wp.launch(nk.paper_normals, dim=(F, lay.slot_count),
                  inputs=[points, dt.incidence_offsets, dt.incidence_pairs, dt.block_shell, shells],
                  outputs=[self.normals[:F], self.ndg[:F], vc.denominator], block_dim=BLOCK_DIM, device=dev)
        vc.control(F, schedule=self)

    def points(self):
        return self.p_a[: self.F]


def _check_capacity(max_frames: int, frames: int, rows: int, schedule: str) -> None:
    """Raise before anything is allocated where a ``[frames, rows]`` buffer (``frames`` as the schedule pads
    ``max_frames``) has more elements than the int32 element index of :mod:`wvp.kernels.access` reaches."""
    if frames * rows >= 2**31:
        raise ValueError(f"max_frames={max_frames} gives {frames * rows:,} elements per buffer on {rows:,} rows, "
                         f"more than the {schedule}'s 2**31 - 1: use a smaller max_frames")


def _lane_groups(frames: int) -> int:
    """Groups of ``sk.LANES`` frames that hold ``frames`` (the last one part-filled)."""
    return -(-int(frames) // int(sk.LANES))


def _contiguous(x: wp.array, layout: str) -> wp.array:
    """``x`` itself, once checked contiguous: the kernels that read a chunk by element index
    (:mod:`wvp.kernels.access`) need it; ``layout`` names the shape for the message."""
    if not x.is_contiguous:
        raise ValueError(f"x must be a contiguous {layout} array (got strides {x.strides})")
    return x
