"""Global and deformation-weighted volume correction (thesis Ch. 2–3): orchestration of the Warp kernels.

:class:`VolumeCorrector` allocates every buffer once for a chunk of frames, keeps the data on the device
across iterations and chunks, and launches one batched kernel per step for all frames of a chunk; the stop
test runs on the device too (``step_control``): the only read-back in the loop is one int per pass, so the
loop ends once every frame has converged (``early_exit``).
:func:`correct_points` is the convenience entry point for NumPy or Warp data.
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .geometry import as_frames, device_topology, min_triangle_area, resolve_device
from .kernels import correction as ck
from .kernels import deformation as dk
from .kernels import layout as lk
from .kernels import normals as nk
from .kernels import serial as sk
from .kernels import vertex_major as vm
from .kernels import volume as vk
from .mesh import Topology
from .tolerances import BLOCK_DIM, tol

__all__ = ["CorrectionResult", "VolumeCorrector", "correct_points", "METHODS", "MODES"]

METHODS = ("global", "deformation")
MODES = ("wvp", "paper")
MEASURES = ("frobenius", "strain")
SCHEDULES = ("vertex", "split", "fused", "serial")
#: CUDA default: the vertex-major schedule from this many vertices on, the split one below (a small mesh
#: gives too few [chunk, frame] threads: 32×100 cylinder, H200: split 0.9 M frames/s, vertex-major 0.69 M).
VERTEX_MAJOR_MIN_VERTICES = 16384

#: DG measure and weighting per mode when not given: the thesis's ‖Q‖_F with complement weights in both
#: modes. `wvp bench methods` shows the rotation-free strain weighted directly localises the correction
#: (motion away from the joint 1e-8 instead of 1e-3 .. 3e-2) but, concentrated on few vertices, is held back
#: by the step clamp on fine meshes (128×600 elbow: 2.4e-2 after 4 iterations), so it stays an option.
DEFORMATION_DEFAULTS = {"wvp": ("frobenius", "complement"), "paper": ("frobenius", "complement")}


def resolve_deformation_options(mode: str, measure: str | None, weighting: str | None) -> tuple[str, str]:
    """The DG measure and weighting to use: the given ones, else the defaults of ``mode``."""
    default_measure, default_weighting = DEFORMATION_DEFAULTS.get(mode, DEFORMATION_DEFAULTS["wvp"])
    return measure or default_measure, weighting or default_weighting
WEIGHTINGS = ("complement", "direct")


@dataclass
class CorrectionResult:
    """What :func:`correct_points` returns.

    Attributes:
        points: float32 [F, point_count, 3], corrected, input point order (welded copies move together).
        volume_before: float64 [F, shells], volume of the input frames.
        volume_after: float64 [F, shells], volume after correction.
        target_volume: float64 [shells], the rest-pose volume each shell is restored to.
        iterations: int32 [F], correction steps taken per frame.
        open_shells: shells closed virtually (boundary loops fanned to their centroids) for the volume.
        degenerate_triangles: reference triangles without a deformation gradient (identity used); with
            ``reference="previous"`` counted once per frame in which the previous frame's triangle is degenerate.
        timings: seconds per stage (``upload``, ``setup``, ``iterate``, ``download``; summed over CPU workers).
    """

    points: np.ndarray
    volume_before: np.ndarray
    volume_after: np.ndarray
    target_volume: np.ndarray
    iterations: np.ndarray
    open_shells: list = field(default_factory=list)
    degenerate_triangles: int = 0
    timings: dict = field(default_factory=dict)
    method: str = "global"
    mode: str = "wvp"
    device: str = "cpu"

    @property
    def relative_error_before(self) -> np.ndarray:
        """|V - V⁰| / |V⁰| of the input, float64 [F, shells]."""
        return np.abs(self.volume_before - self.target_volume) / np.abs(self.target_volume)

    @property
    def relative_error(self) -> np.ndarray:
        """|V - V⁰| / |V⁰| after correction, float64 [F, shells]."""
        return np.abs(self.volume_after - self.target_volume) / np.abs(self.target_volume)


def _check_options(method, mode, reference, iterations, tolerance, measure, weighting):
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if not (reference in ("rest", "previous") or (isinstance(reference, (int, np.integer)) and not isinstance(reference, bool))):
        raise ValueError(f"reference must be 'rest', 'previous' or a frame index, got {reference!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise ValueError(f"iterations must be an integer >= 0, got {iterations!r}")
    if not isinstance(tolerance, (int, float, np.floating)) or not tolerance >= 0.0:
        raise ValueError(f"tolerance must be a number >= 0, got {tolerance!r}")
    if measure not in MEASURES:
        raise ValueError(f"deformation_measure must be one of {MEASURES}, got {measure!r}")
    if weighting not in WEIGHTINGS:
        raise ValueError(f"deformation_weighting must be one of {WEIGHTINGS}, got {weighting!r}")


class VolumeCorrector:
    """Corrects chunks of frames of one mesh on one Warp device; buffers are allocated once.

    Args:
        topo: mesh topology.
        rest_points: float [point_count, 3], the pose whose shell volumes are the targets (and the DG
            reference for ``reference="rest"``).
        method: ``"global"`` (along normals, Ch. 2) or ``"deformation"`` (DG-weighted, Ch. 3).
        reference: ``"rest"``, ``"previous"`` (pose-to-pose) or ``"frame"`` with ``reference_points``.
        reference_points: [point_count, 3] DG reference for a fixed frame index.
        mode: ``"wvp"`` (exact weighted Lagrange step, clamped, stops when the error stops falling) or
            ``"paper"`` (the thesis equations literally: prism volume, Eq. 2.3 / 3.4).
        iterations: maximum correction steps per frame.
        tolerance: relative volume error at which a shell stops.
        mask: optional float [point_count] in [0, 1]: each vertex's share (0 = pinned).
        device: Warp device string.
        max_frames: frames per chunk (buffer size).
        deformation_measure: ``"frobenius"`` (‖Q‖_F, Eq. 3.2) or ``"strain"`` (‖QᵀQ − I‖_F); None: the
            default of ``mode`` (``DEFORMATION_DEFAULTS``).
        deformation_weighting: ``"complement"`` (1 − DGV, the thesis) or ``"direct"`` (DGV); None likewise.
        schedule: how the wvp iteration is launched (results agree to float32 rounding): ``"vertex"``
            (vertex-major ``[slots, frames]`` arrays, a warp is 64 frames of one vertex, each thread sums its
            chunk in registers: ``wvp.kernels.vertex_major``; default on CUDA from
            ``VERTEX_MAJOR_MIN_VERTICES`` vertices), ``"split"`` (frame-major: a step pass, then a gather pass
            with block reductions that measures volume and gradient; default on CUDA below),
            ``"fused"`` (one frame-major pass that also applies the step to the one-ring on the fly),
            ``"serial"`` (block-serial step / scatter / sum passes of ``wvp.kernels.serial``; default on the
            CPU, where Warp runs one thread at a time). ``wvp bench kernels --schedule`` compares them.
        early_exit: after each pass read back one flag and stop once no frame steps again (frames that
            converge in 2 steps do not pay for ``iterations``); off for fixed-work timing and CUDA graphs.
        cuda_graph: on CUDA, :meth:`correct` replays one captured graph per chunk size (gather, every pass
            without early exit, scatter) instead of ~20 launches and read-backs: passes after convergence
            step by zero, so the result is the same, and the host thread hands the GIL back and forth a few
            times per chunk instead of dozens (what keeps it from stalling behind USD reader and writer
            threads).
    """

    def __init__(
        self,
        topo: Topology,
        rest_points,
        *,
        method: str = "global",
        reference="rest",
        reference_points=None,
        mode: str = "wvp",
        iterations: int = 8,
        tolerance: float = 1e-7,
        mask=None,
        device: str = "cpu",
        max_frames: int = 64,
        deformation_measure: str | None = None,
        deformation_weighting: str | None = None,
        schedule: str | None = None,
        early_exit: bool = True,
        cuda_graph: bool = True,
    ):
        self.topo = topo
        self.early_exit = bool(early_exit)
        self._capturing = False
        self._graphs: dict = {}  # (frames, has previous frame) -> CUDA graph of one correct() chunk
        deformation_measure, deformation_weighting = resolve_deformation_options(
            mode, deformation_measure, deformation_weighting)
        if reference not in ("rest", "previous", "frame"):
            raise ValueError(f"reference must be 'rest', 'previous' or 'frame', got {reference!r}")
        if reference == "frame" and reference_points is None:
            raise ValueError("reference='frame' needs reference_points")
        _check_options(method, mode, "rest", iterations, tolerance, deformation_measure, deformation_weighting)
        device = resolve_device(device)
        # Load every kernel module now, on the constructing thread: correctors may then run on worker
        # threads, and two threads must never load one module (nor run a tiled kernel) at once.
        for module in (vk, nk, ck, sk, dk, lk, vm):
            wp.load_module(module, device=device)
        if schedule is None:
            if device.startswith("cuda"):
                schedule = "vertex" if topo.vertex_count >= VERTEX_MAJOR_MIN_VERTICES else "split"
            else:
                schedule = "serial"
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        self.schedule = schedule
        self.cuda_graph = bool(cuda_graph) and device.startswith("cuda")
        self.method, self.mode, self.reference = method, mode, reference
        self.iterations, self.tolerance = int(iterations), float(tolerance)
        self.device = device
        self.max_frames = int(max_frames)
        self.measure = dk.MEASURE_STRAIN if deformation_measure == "strain" else dk.MEASURE_FROBENIUS
        self.complement = 1 if deformation_weighting == "complement" else 0
        dt = self.dt = device_topology(topo, device)
        lay = dt.layout
        rest = as_frames(rest_points, topo.point_count, name="rest_points")[0]
        self.rest_slots = dt.upload(rest[None])
        self.origin = wp.array(dt.shell_centroids(rest), dtype=wp.vec3d, device=device)
        form = vk.FORM_PRISM if mode == "paper" else vk.FORM_CONE
        self.target_volume = dt.shell_volumes(self.rest_slots, self.origin, form=form)[0]
        check_encloses_volume(self.target_volume, rest[topo.shell_of_vertex[topo.weld_map] >= 0])
        self.target = wp.array(self.target_volume, dtype=wp.float64, device=device)
        self.min_area = min_triangle_area(topo, rest)
        if reference == "frame":
            ref = as_frames(reference_points, topo.point_count, name="reference_points")
            self.reference_slots = dt.upload(ref)
        else:
            self.reference_slots = self.rest_slots
        self.reference_inverse = None
        if method == "deformation" and reference != "previous":
            self.reference_inverse = wp.zeros(lay.triangle_slot_count, dtype=wp.mat33, device=device)
            wp.launch(dk.reference_inverses, dim=lay.triangle_slot_count,
                      inputs=[self.reference_slots, dt.triangle_slots, dt.triangle_of_slot, self.min_area],
                      outputs=[self.reference_inverse], device=device)
        self.degenerate_triangles = 0
        if method == "deformation" and reference != "previous":
            self.degenerate_triangles = _count_degenerate(topo, as_frames(
                reference_points if reference == "frame" else rest, topo.point_count)[0], self.min_area)

        mask_slots = np.ones(lay.slot_count, dtype=np.float32)
        if mask is not None:
            m = np.asarray(mask, dtype=np.float32).reshape(-1)
            if m.shape[0] != topo.point_count or not np.all(np.isfinite(m)) or m.min() < 0 or m.max() > 1:
                raise ValueError(f"mask must be {topo.point_count} values in [0, 1]")
            mask_slots = np.where(dt.point_of_slot >= 0, m[np.maximum(dt.point_of_slot, 0)], 0.0).astype(np.float32)
        self.mask = wp.array(mask_slots, dtype=wp.float32, device=device)
        self.mask2d = self.mask.reshape((1, lay.slot_count))

        S, shells = lay.slot_count, topo.shell_count
        # Vertex-major arrays pad the frames to whole warps on CUDA, to pairs on the CPU (padding frames hold
        # zeros and never step).
        self.vertex_major = self.schedule == "vertex" and mode == "wvp"
        self.frame_pad = (32 if device.startswith("cuda") else 2) if self.vertex_major else 1
        F = self.frame_capacity = -(-self.max_frames // self.frame_pad) * self.frame_pad
        loops = max(topo.loop_count, 1)
        z = lambda shape, dtype: wp.zeros(shape, dtype=dtype, device=device)  # noqa: E731
        # Only what the chosen path uses: the fused schedule ping-pongs two point/gradient buffers; the
        # paper path and the DG weights need one float per slot (⟨n, g⟩ or DGV).
        ping_pong = mode == "wvp" and self.schedule == "fused"
        # vertex-major buffers are flat and viewed as [slots, padded frames of the chunk] per call
        shape = (F * S,) if self.vertex_major else (F, S)
        self.p_a = z(shape, wp.vec3)
        self.p_b = z((F, S), wp.vec3) if ping_pong else None
        self.g_b = z((F, S), wp.vec3) if ping_pong else None
        # Vertex-major steps read their direction and clamp radius in float16, scaled to the rest pose's mean
        # edge length L (g / L², r / L): a fifth of the bytes of the bandwidth-bound step. The volume sums and
        # step sizes use the float32 gradients; only the direction and the clamp are rounded (≈ 5e-4).
        self.g_a = z(shape, wp.vec3h if self.vertex_major else wp.vec3)
        self.radius = z(shape, wp.float16 if self.vertex_major else wp.float32)
        self.length_scale = _mean_edge_length(topo, rest) if self.vertex_major else 1.0
        self.weight_vm = z(F * S, wp.float32) if self.vertex_major and method == "deformation" else None
        self.frame_major = z((F, S), wp.vec3) if self.vertex_major and method == "deformation" else None
        self.chunk_shell = wp.array(lay.slot_shell[:: int(vm.CHUNK)], dtype=wp.int32, device=device)
        self.cap_slots = None  # vertex-major: the slots on a boundary loop (their cap sums are a kernel apart)
        if self.vertex_major and topo.loop_count:
            self.cap_slots = wp.array(np.flatnonzero(lay.loop_next >= 0).astype(np.int32), dtype=wp.int32,
                                      device=device)
        self.ndg = z((F, S), wp.float32) if (mode == "paper" or method == "deformation") else None
        self.weight = z((F, S), wp.float32) if method == "deformation" else None
        self.dg = z((F, lay.triangle_slot_count), wp.float32) if method == "deformation" else None
        self.frame_min, self.frame_max = z(F, wp.float32), z(F, wp.float32)
        self.degenerate_count = z(1, wp.int32)
        cells = F * shells
        self.volume_sum, self.denominator = z(cells, wp.float64), z(cells, wp.float64)
        self.coefficient, self.previous_error = z(cells, wp.float64), z(cells, wp.float64)
        self.active = z(cells, wp.int32)
        self.no_step = z(cells, wp.float64)  # zero coefficient: a gather pass that only measures
        self.any_active = z(1, wp.int32)
        self._io = None  # input-order chunk buffers of correct(), allocated on first use
        self._first_ref = None  # [1, slots] pose-to-pose reference of a chunk's first frame
        self._pinned = None  # CUDA: page-locked host buffers (in, out) [max_frames, point_count]
        self.volume_now, self.volume_first = z(cells, wp.float64), z(cells, wp.float64)
        self.iteration_count = z(F, wp.int32)
        self.loop_sum, self.loop_cross = z((F, loops), wp.vec3d), z((F, loops), wp.vec3d)
        self.centroids = z((F, loops), wp.vec3)

    # -- per chunk ---------------------------------------------------------------------------------------

    def _weights(self, x: wp.array, first_reference: wp.array) -> wp.array:
        """[1 or F, slots] step weights: the mask, times the DG weights for the deformation method."""
        if self.method != "deformation":
            return self.mask2d
        F, dt, dev = x.shape[0], self.dt, self.device
        lay = dt.layout
        if self.reference == "previous":
            wp.launch(dk.triangle_deformation, dim=(F, lay.triangle_slot_count),
                      inputs=[self.reference_slots, first_reference, x, 1, dt.triangle_slots,
                              dt.triangle_of_slot, self.min_area, self.measure],
                      outputs=[self.dg[:F], self.degenerate_count], device=dev)
        else:
            wp.launch(dk.triangle_deformation_fixed, dim=(F, lay.triangle_slot_count),
                      inputs=[x, dt.triangle_slots, dt.triangle_of_slot, self.reference_inverse, self.measure],
                      outputs=[self.dg[:F]], device=dev)
        self.frame_min.fill_(1.0e30)
        self.frame_max.fill_(-1.0e30)
        if self.schedule == "serial":
            wp.launch(sk.serial_vertex_deformation, dim=(F, lay.slot_count // BLOCK_DIM),
                      inputs=[self.dg[:F], dt.incidence_offsets, dt.incidence_triangle],
                      outputs=[self.ndg[:F], self.frame_min, self.frame_max], device=dev)
        else:
            wp.launch(dk.vertex_deformation, dim=(F, lay.slot_count),
                      inputs=[self.dg[:F], dt.incidence_offsets, dt.incidence_triangle],
                      outputs=[self.ndg[:F], self.frame_min, self.frame_max], block_dim=BLOCK_DIM, device=dev)
        wp.launch(dk.deformation_weights, dim=(F, lay.slot_count),
                  inputs=[self.ndg[:F], self.frame_min, self.frame_max, self.complement, tol.deformation_range, self.mask],
                  outputs=[self.weight[:F]], device=dev)
        return self.weight[:F]

    def _iterate_vertex_major(self, x: wp.array, F: int, first_reference: wp.array) -> wp.array:
        """The wvp iteration on [slots, padded frames] arrays (``wvp.kernels.vertex_major``): a measuring
        pass, then per step one apply and one measuring pass."""
        dt, dev = self.dt, self.device
        S, padded = dt.slot_count, x.shape[1]
        points, stepped = x, self._view(self.p_a, padded)
        weight = self.mask.reshape((S, 1))
        if self.method == "deformation":
            frame_major = self.frame_major[:F]
            wp.launch(vm.frame_major_points, dim=(F, S), inputs=[x], outputs=[frame_major], device=dev)
            weight = self._view(self.weight_vm, padded)
            wp.launch(vm.transpose_weights, dim=(S, padded), inputs=[self._weights(frame_major, first_reference)],
                      outputs=[weight], device=dev)
        half = self.pipeline_split(padded, F)
        if half:
            return self._iterate_pipelined(x, stepped, weight, F, half)
        for k in range(self.iterations + 1):
            if k > 0:  # the first step reads x and writes the work buffer; later steps are in place
                self.launch_apply(points, weight, stepped)
                points = stepped
            self.launch_measure(points, weight, kind=self._pass_kind(k))
            self._cap_terms(points, (0, F))
            self._control(F, k, volume_scale=1.0 / 3.0, use_loop_sums=1)
            if self._done():
                break
        return points

    def _iterate_pipelined(self, x: wp.array, stepped: wp.array, weight: wp.array, F: int, half: int) -> wp.array:
        """The vertex-major iteration on two halves of the frames, A = ``[0, half)`` and B = the rest, each
        half's step launched with the other half's measuring pass (``vm.measure_and_step``): A's pass k, then
        B's pass k with A's step k + 1, then A's pass k + 1 with B's step k + 1, … Each frame gets the same
        passes and results as in the plain order; the measuring pass (latency-bound) and the step
        (bandwidth-bound) share the SMs."""
        padded = x.shape[1]
        a, b = (0, half), (half, padded - half)
        real_a, real_b = (0, half), (half, F - half)  # step_control skips the padding frames
        last = self.iterations

        def measure(points, frames, real, k, *, step=None):
            self.launch_measure(points, weight, kind=self._pass_kind(k), frames=frames, step=step)
            self._cap_terms(points, real)
            self._control(F, k, volume_scale=1.0 / 3.0, use_loop_sums=1, frames=real, clear_flag=frames is a)

        measure(x, a, real_a, 0)
        measure(x, b, real_b, 0, step=(x, stepped, a))
        if self._done():  # B's frames are still only in x
            self.launch_apply(x, weight, stepped, frames=b)
            return stepped
        for k in range(1, last + 1):
            measure(stepped, a, real_a, k, step=(x if k == 1 else stepped, stepped, b))
            measure(stepped, b, real_b, k, step=(stepped, stepped, a) if k < last else None)
            if self._done():  # A's last step, launched with B's pass, moved nothing
                break
        return stepped

    def _pass_kind(self, k: int) -> str:
        """``launch_measure``'s kind for measuring pass ``k``: the last only measures the volume (its gradients
        would never be used), the first also the clamp radii."""
        return "volume" if k == self.iterations else "radius" if k == 0 else "gradients"

    def _cap_terms(self, points: wp.array, frames: tuple[int, int]) -> None:
        """The virtual caps' sums of frames ``frames = (first, count)`` (open shells only)."""
        if self.cap_slots is not None and frames[1] > 0:
            wp.launch(vm.cap_terms, dim=(self.cap_slots.shape[0], frames[1]),
                      inputs=[points, self.cap_slots, self.dt.loop_next, self.dt.slot_loop, self.chunk_shell,
                              self.origin, frames[0]],
                      outputs=[self.loop_sum, self.loop_cross], device=self.device)

    def _iterate_serial(self, x: wp.array, weight: wp.array) -> wp.array:
        """The wvp iteration as block-serial step / scatter / vertex-sum passes (the CPU schedule)."""
        dt, dev, shells, F = self.dt, self.device, self.topo.shell_count, x.shape[0]
        lay = dt.layout
        points, grads, radius = self.p_a[:F], self.g_a[:F], self.radius[:F]
        blocks = (F, lay.slot_count // BLOCK_DIM)
        for k in range(self.iterations + 1):
            # k = 0 copies the input (zero coefficient) and clears g and the radii; later passes step in place
            wp.launch(sk.serial_step, dim=blocks,
                      inputs=[x if k == 0 else points, grads, self.no_step if k == 0 else self.coefficient, weight,
                              radius, dt.block_shell, shells, 1 if k == 0 else 0],
                      outputs=[points], device=dev)
            wp.launch(sk.serial_scatter, dim=(F, lay.triangle_slot_count // BLOCK_DIM),
                      inputs=[points, dt.triangle_slots, dt.triangle_block_shell, self.origin, shells,
                              1 if k == 0 else 0],
                      outputs=[grads, self.volume_sum, radius], device=dev)
            wp.launch(sk.serial_vertex_sums, dim=blocks,
                      inputs=[points, grads, weight, 1 if k == 0 else 0, tol.max_step_fraction,
                              dt.block_shell, self.origin, dt.loop_next, dt.slot_loop, shells],
                      outputs=[self.radius[:F], self.denominator, self.loop_sum, self.loop_cross], device=dev)
            self._control(F, k, volume_scale=1.0, use_loop_sums=1)
            if self._done():
                break
        return points

    def _measure(self, p_in, g_in, coefficient, weight, p_out, g_out, k: int, *, write_points: int = 1):
        """One ``fused_volume_step`` launch (stepping by ``coefficient`` on the fly) and its ``step_control``."""
        dt, F = self.dt, p_in.shape[0]
        wp.launch(ck.fused_volume_step, dim=(F, dt.slot_count),
                  inputs=[p_in, g_in, coefficient, weight, self.radius[:F], 1, 1 if k == 0 else 0, write_points,
                          tol.max_step_fraction, dt.incidence_offsets, dt.incidence_pairs, dt.block_shell,
                          self.origin, dt.loop_next, dt.slot_loop, self.topo.shell_count],
                  outputs=[p_out, g_out, self.volume_sum, self.denominator, self.loop_sum, self.loop_cross],
                  block_dim=BLOCK_DIM, device=self.device)
        self._control(F, k, volume_scale=1.0 / 3.0, use_loop_sums=1)

    def _done(self) -> bool:
        """True when the last ``step_control`` left no cell stepping (a 4-byte read-back; never when
        ``early_exit`` is off, e.g. while a CUDA graph is captured)."""
        return self.early_exit and not self._capturing and int(self.any_active.numpy()[0]) == 0

    def _control(self, F: int, k: int, *, volume_scale: float, use_loop_sums: int,
                 frames: tuple[int, int] | None = None, clear_flag: bool = True):
        """``step_control`` after measuring pass ``k`` of the frames ``frames = (first, count)`` (default all
        ``F``); ``clear_flag=False`` keeps ``any_active`` set by an earlier call (the other half's)."""
        shells = self.topo.shell_count
        dt = self.dt
        f0, n = frames if frames is not None else (0, F)
        if clear_flag:
            self.any_active.zero_()
        cells = slice(f0 * shells, (f0 + n) * shells)
        rows = slice(f0, f0 + n)
        wp.launch(ck.step_control, dim=(n, shells),
                  inputs=[self.volume_sum[cells], self.denominator[cells], volume_scale, self.loop_sum[rows],
                          self.loop_cross[rows], dt.loop_offsets, dt.shell_loop_offsets, dt.loop_order,
                          use_loop_sums, self.target, self.tolerance, 1 if self.mode == "wvp" else 0, k,
                          1 if k == self.iterations else 0, shells],
                  outputs=[self.active[cells], self.previous_error[cells], self.coefficient[cells],
                           self.volume_now[cells], self.volume_first[cells], self.iteration_count[rows],
                           self.any_active], device=self.device)

    def pipeline_split(self, padded: int, frames: int) -> int:
        """First frame of the second half when a vertex-major batch of ``frames`` real frames (``padded`` in
        all) runs as two pipelined halves (``_iterate_pipelined``), else 0: from 128 padded frames, in whole
        warps, when both halves hold real frames."""
        if padded < 128 or padded % 32 or self.iterations == 0:
            return 0
        half = 64 * -(-padded // 128)
        return half if frames > half else 0

    def pair_shift(self, padded: int) -> int:
        """``log2`` of the distance between the two frames of a measuring thread (``vm.frame_pair``) for
        ``padded`` frames: 32 frames apart on CUDA (16 when ``padded`` is an odd number of warps), so each
        point load of a warp is 32 consecutive ``vec3``; adjacent frames on the CPU."""
        if not self.device.startswith("cuda"):
            return 0
        return 5 if padded % 64 == 0 else 4

    def launch_measure(self, points: wp.array, weight: wp.array, *, kind: str = "gradients",
                       frames: tuple[int, int] | None = None, step: tuple | None = None) -> None:
        """One vertex-major measuring pass over ``points`` (vec3 [slots, padded]; ``weight`` float32
        [slots, 1 or padded]) of the frames ``frames = (first frame, count)`` (default: all). ``kind``:
        ``"gradients"`` writes the gradients into the work buffer and adds the [frame, shell] volume and
        denominator sums; ``"radius"`` (the first pass) also the clamp radii; ``"volume"`` (the last pass)
        adds only the volumes, each triangle once.

        ``step = (source, out, (first frame, count))`` also steps those other frames, ``out = source +
        clamp(c w g)``, in the same launch (``vm.measure_and_step``; counts in whole warps)."""
        dt, padded = self.dt, points.shape[1]
        f0, n = frames if frames is not None else (0, padded)
        head = [f0, n, self.pair_shift(n)]
        grads, radius = self._view(self.g_a, padded), self._view(self.radius, padded)
        if kind == "volume":
            threads = self.volume_threads(n)
            inputs = [points, dt.triangle_slots, dt.triangle_block_shell, self.origin, self.topo.shell_count,
                      *head]
            kernels = (vm.volume, vm.volume_and_step)
        else:
            threads = self.measure_threads(n)
            inputs = [points, weight, dt.ring_offsets, dt.ring, self.chunk_shell, self.origin,
                      self.topo.shell_count, tol.max_step_fraction / self.length_scale,
                      1.0 / self.length_scale**2, *head]
            kernels = ((vm.measure_radius, vm.measure_radius_and_step) if kind == "radius"
                       else (vm.measure, vm.measure_and_step))
        if step is None:
            outputs = ([self.volume_sum] if kind == "volume"
                       else [grads, radius, self.volume_sum, self.denominator])
            wp.launch(kernels[0], dim=threads, inputs=inputs, outputs=outputs, block_dim=vm.MEASURE_BLOCK_DIM,
                      device=self.device)
            return
        source, out, (s0, sn) = step
        step_threads = dt.slot_count // int(vm.STEP_ROWS) * sn
        blocks = (threads // vm.MEASURE_BLOCK_DIM, step_threads // vm.MEASURE_BLOCK_DIM)
        if kind == "volume":
            inputs += [weight, self.chunk_shell, grads, radius, source, self.coefficient, s0, sn,
                       self.length_scale, *blocks]
            outputs = [self.volume_sum, out]
        else:
            inputs += [source, self.coefficient, s0, sn, self.length_scale, *blocks]
            outputs = [grads, radius, self.volume_sum, self.denominator, out]
        wp.launch(kernels[1], dim=sum(blocks) * vm.MEASURE_BLOCK_DIM, inputs=inputs, outputs=outputs,
                  block_dim=vm.MEASURE_BLOCK_DIM, device=self.device)

    def launch_apply(self, points: wp.array, weight: wp.array, out: wp.array,
                     frames: tuple[int, int] | None = None) -> None:
        """One vertex-major step ``out = points + clamp(c w g)`` (arrays as in :meth:`launch_measure`; ``out``
        may be ``points``) of all frames, or of ``frames = (first frame, count)`` (a count in whole warps)."""
        padded = points.shape[1]
        if frames is not None:  # a fused launch with no measuring blocks
            self.launch_measure(points, weight, frames=(0, 0), step=(points, out, frames))
            return
        wp.launch(vm.apply_step, dim=points.shape,
                  inputs=[points, self._view(self.g_a, padded), self.coefficient, weight,
                          self._view(self.radius, padded), self.chunk_shell, self.topo.shell_count,
                          self.length_scale],
                  outputs=[out], device=self.device)

    def measure_threads(self, frames: int) -> int:
        """Threads of a vertex-major measuring launch over ``frames`` frames (``vm.chunk_and_pair``): two
        frames a thread, 32 frame pairs a warp, one warp per chunk of 64 slots."""
        return self.dt.slot_count // 2 * (-(-(frames // 2) // 32))

    def volume_threads(self, frames: int) -> int:
        """Threads of a ``vm.volume`` launch over ``frames`` frames: as :meth:`measure_threads`, one warp per
        chunk of 64 triangle slots."""
        return self.dt.triangle_slots.shape[0] // 2 * (-(-(frames // 2) // 32))

    def padded_frames(self, frames: int) -> int:
        """Frames of a vertex-major chunk of ``frames`` frames once padded to whole warps."""
        return -(-int(frames) // self.frame_pad) * self.frame_pad

    def _view(self, flat: wp.array, padded: int) -> wp.array:
        """A flat vertex-major buffer seen as [slots, padded]."""
        S = self.dt.slot_count
        return flat[: S * padded].reshape((S, padded))

    def upload(self, frames) -> wp.array:
        """[F, point_count, 3] frames -> the device array :meth:`correct_slots` takes: vec3 [F, slots], or
        [slots, padded F] for the vertex-major schedule."""
        slots = self.dt.to_slots(as_frames(frames, self.topo.point_count))
        if not self.vertex_major:
            return wp.array(slots, dtype=wp.vec3, device=self.device)
        padded = np.zeros((slots.shape[1], self.padded_frames(len(slots)), 3), dtype=np.float32)
        padded[:, : len(slots)] = slots.transpose(1, 0, 2)
        return wp.array(padded, dtype=wp.vec3, device=self.device)

    def download(self, points: wp.array, frames: int) -> np.ndarray:
        """Host copy [frames, slots, …] of a per-slot array in this corrector's layout (e.g. the points
        :meth:`correct_slots` returns)."""
        out = points.numpy()
        return (np.swapaxes(out, 0, 1)[:frames] if self.vertex_major else out[:frames]).copy()

    def correct_slots(self, x: wp.array, *, first_reference: wp.array | None = None,
                      frames: int | None = None) -> wp.array:
        """Correct a chunk already on the device in slot layout (see :meth:`upload`).

        Args:
            x: vec3 [F, slots] (vertex-major schedule: [slots, padded F]), F ≤ max_frames; left unchanged.
            first_reference: vec3 [1, slots], the DG reference of the chunk's first frame for
                ``reference="previous"`` (default: the rest pose).
            frames: the chunk's frame count F when ``x`` holds padding frames (vertex-major).

        Returns:
            vec3 array shaped like ``x`` holding the corrected points (valid until the next call). Volumes
            and iteration counts are in ``volume_first``, ``volume_now``, ``iteration_count`` (first F rows).
        """
        extent = x.shape[1 if self.vertex_major else 0]
        F = int(frames) if frames is not None else extent
        if not 1 <= F <= extent:
            raise ValueError(f"frames={F} must be between 1 and the {extent} frames x holds")
        if F > self.max_frames:
            raise ValueError(f"chunk of {F} frames exceeds max_frames={self.max_frames}")
        dt, dev, shells = self.dt, self.device, self.topo.shell_count
        self.coefficient.zero_()
        self.volume_sum.zero_()
        self.denominator.zero_()
        self.loop_sum.zero_()
        self.loop_cross.zero_()
        self.active.fill_(1)
        self.iteration_count.zero_()
        self.previous_error.fill_(np.inf)
        first_reference = first_reference if first_reference is not None else self.rest_slots
        if self.vertex_major:
            return self._iterate_vertex_major(x, F, first_reference)
        weight = self._weights(x, first_reference)
        lay = dt.layout
        if self.mode == "wvp" and self.schedule == "fused":
            buffers = ((self.p_a[:F], self.g_a[:F]), (self.p_b[:F], self.g_b[:F]))
            p_in, g_in = x, self.g_b[:F]
            for k in range(self.iterations + 1):
                p_out, g_out = buffers[k % 2]
                self._measure(p_in, g_in, self.coefficient, weight, p_out, g_out, k)
                p_in, g_in = p_out, g_out
                if self._done():
                    break
            return p_in
        if self.mode == "wvp" and self.schedule == "split":
            points, grads = x, self.g_a[:F]  # the first step writes p_a; x is never written
            for k in range(self.iterations + 1):
                if k > 0:
                    wp.launch(ck.apply_step, dim=(F, lay.slot_count),
                              inputs=[points, grads, self.coefficient, weight, self.radius[:F], dt.block_shell,
                                      shells], outputs=[self.p_a[:F]], device=dev)
                    points = self.p_a[:F]
                self._measure(points, grads, self.no_step, weight, points, grads, k, write_points=0)
                if self._done():
                    break
            return points
        if self.mode == "wvp":
            return self._iterate_serial(x, weight)
        points = self.p_a[:F]
        wp.copy(points, x)
        for k in range(self.iterations + 1):
            if self.topo.loop_count:
                wp.launch(vk.loop_centroids, dim=(F, self.topo.loop_count),
                          inputs=[points, dt.loop_offsets, dt.loop_members], outputs=[self.centroids[:F]],
                          device=dev)
            wp.launch(vk.shell_volume_sums, dim=(F, lay.triangle_slot_count),
                      inputs=[points, self.centroids[:F], dt.triangle_slots, dt.triangle_block_shell,
                              self.origin, vk.FORM_PRISM, shells],
                      outputs=[self.volume_sum], block_dim=BLOCK_DIM, device=dev)
            wp.launch(nk.paper_normals, dim=(F, lay.slot_count),
                      inputs=[points, dt.incidence_offsets, dt.incidence_pairs, dt.block_shell, shells],
                      outputs=[self.g_a[:F], self.ndg[:F], self.denominator], block_dim=BLOCK_DIM, device=dev)
            self._control(F, k, volume_scale=1.0, use_loop_sums=0)
            if self._done():
                break
            if k < self.iterations:
                wp.launch(ck.paper_update, dim=(F, lay.slot_count),
                          inputs=[points, self.g_a[:F], self.ndg[:F], weight, self.coefficient, dt.slot_shell,
                                  shells], device=dev)
        return points

    def results(self, F: int):
        """Host copies of the last chunk's (volume_before [F, shells], volume_after, iterations [F]).

        Copies, not views: on the CPU ``wp.array.numpy()`` aliases the buffer the next chunk overwrites."""
        shells = self.topo.shell_count
        return (
            self.volume_first.numpy()[: F * shells].reshape(F, shells).copy(),
            self.volume_now.numpy()[: F * shells].reshape(F, shells).copy(),
            self.iteration_count.numpy()[:F].copy(),
        )

    def _correct_chunk(self, n: int, first_ref) -> None:
        """Gather the ``n`` frames of the input-order buffer into slots, correct them, scatter the
        displacements back into input order (device work only: no read-back when capturing)."""
        dt, dev, topo = self.dt, self.device, self.topo
        raw, slots, fixed = self._io[0][:n], self._io[1], self._io[2][:n]
        # On the CPU, block-serial twins (one thread per 256 elements) spare Warp's per-thread launch cost.
        serial = self.schedule == "serial"
        if self.vertex_major:
            slots = self._view(slots, self.padded_frames(n))
            wp.launch(vm.gather_points, dim=slots.shape, inputs=[raw, dt.point_of_slot_device], outputs=[slots],
                      device=dev)
        else:
            slots = slots[:n]
            wp.launch(sk.serial_gather_slots if serial else lk.gather_slots,
                      dim=(n, dt.slot_count // BLOCK_DIM) if serial else (n, dt.slot_count),
                      inputs=[raw, dt.point_of_slot_device], outputs=[slots], device=dev)
        result = self.correct_slots(slots, first_reference=first_ref, frames=n)
        if self.vertex_major:  # [slots, frames] seen as [frames, slots]
            slots, result = slots.transpose((1, 0)), result.transpose((1, 0))
        if serial:
            scatter, dim = sk.serial_scatter_displacement, (n, -(-topo.point_count // BLOCK_DIM))
        else:
            scatter, dim = lk.scatter_displacement, (n, topo.point_count)
        wp.launch(scatter, dim=dim, inputs=[raw, slots, result, dt.slot_of_point_device], outputs=[fixed], device=dev)

    def correct(self, frames: np.ndarray, *, previous_frame: np.ndarray | None = None) -> CorrectionResult:
        """Correct one chunk given in input point order, reusing this corrector's device buffers.

        Args:
            frames: [n, point_count, 3] (or one frame [point_count, 3]), n ≤ max_frames.
            previous_frame: [point_count, 3], the input frame before ``frames[0]``: the pose-to-pose DG
                reference of the chunk's first frame (default: the rest pose).

        Returns:
            :class:`CorrectionResult` of the chunk; ``timings`` holds this call's upload / iterate / download.

        Raises:
            ValueError: wrong shape, NaN/Inf (naming the frame of the chunk), more than ``max_frames``.
        """
        frames = as_frames(frames, self.topo.point_count)  # shape and NaN/Inf check, naming the frame
        dt, dev, topo, n = self.dt, self.device, self.topo, frames.shape[0]
        if n > self.max_frames:
            raise ValueError(f"chunk of {n} frames exceeds max_frames={self.max_frames}")
        if self._io is None:  # input-order buffers, allocated on first use
            raw = wp.empty((self.max_frames, topo.point_count), dtype=wp.vec3, device=dev)
            shape = (self.frame_capacity * dt.slot_count,) if self.vertex_major else (self.max_frames, dt.slot_count)
            self._io = (raw, wp.empty(shape, dtype=wp.vec3, device=dev), wp.empty_like(raw))
        raw, fixed = self._io[0][:n], self._io[2][:n]
        cuda = dev.startswith("cuda")
        if cuda and self._pinned is None:  # page-locked staging: pageable copies ran at ~1 GB/s on an H200 host
            self._pinned = tuple(wp.empty((self.max_frames, topo.point_count), dtype=wp.vec3, device="cpu",
                                          pinned=True) for _ in range(2))
        t = time.perf_counter()
        if cuda:
            np.copyto(self._pinned[0].numpy()[:n], frames)
            wp.copy(raw, self._pinned[0][:n])
        else:
            raw.assign(frames)
        first_ref = None
        if self.reference == "previous" and previous_frame is not None:
            if self._first_ref is None:
                self._first_ref = wp.empty((1, dt.slot_count), dtype=wp.vec3, device=dev)
            self._first_ref.assign(dt.to_slots(np.asarray(previous_frame, dtype=np.float32)[None]))
            first_ref = self._first_ref
        wp.synchronize_device(dev)
        timings = {"upload": time.perf_counter() - t}
        t = time.perf_counter()
        if self.cuda_graph:
            key = (n, first_ref is not None)
            if key not in self._graphs:
                self._capturing = True
                try:
                    with wp.ScopedCapture(device=dev) as capture:
                        self._correct_chunk(n, first_ref)
                finally:
                    self._capturing = False
                self._graphs[key] = capture.graph
            wp.capture_launch(self._graphs[key])
        else:
            self._correct_chunk(n, first_ref)
        wp.synchronize_device(dev)
        timings["iterate"] = time.perf_counter() - t
        t = time.perf_counter()
        if cuda:
            wp.copy(self._pinned[1][:n], fixed)
            wp.synchronize_device(dev)
            fixed = self._pinned[1][:n]
        points = fixed.numpy().copy()  # a copy: the buffer is reused by the next chunk (a view on the CPU)
        before, after, iterations = self.results(n)
        timings["download"] = time.perf_counter() - t
        degenerate = self.degenerate_triangles + int(self.degenerate_count.numpy()[0])
        return CorrectionResult(
            points=points, volume_before=before, volume_after=after, target_volume=self.target_volume.copy(),
            iterations=iterations, open_shells=topo.open_shells, degenerate_triangles=degenerate,
            timings=timings, method=self.method, mode=self.mode, device=dev,
        )


def check_encloses_volume(volumes, points) -> None:
    """Raise ValueError when a shell's rest volume is at most ``tol.flat_volume × (bounding-box diagonal)³``
    of ``points`` [N, 3]: a ground plane or a card encloses nothing to preserve."""
    volumes = np.asarray(volumes, dtype=np.float64).reshape(-1)
    points = np.asarray(points, dtype=np.float64)
    diag = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) if len(points) else 0.0
    flat = np.flatnonzero(np.abs(volumes) <= tol.flat_volume * diag**3)
    if diag == 0.0 or flat.size:
        shells = ", ".join(f"{int(s)} ({volumes[s]:.3g})" for s in flat[:5])
        raise ValueError(
            f"degenerate: shell(s) {shells} enclose no volume in the rest pose "
            f"(< {tol.flat_volume:g} x bounding-box diagonal^3); nothing to preserve"
        )


def _mean_edge_length(topo: Topology, rest: np.ndarray) -> float:
    """Mean edge length of the welded rest pose (1.0 for a mesh without edges or of zero size): the scale of
    the vertex-major schedule's float16 step directions and radii."""
    ends = rest[topo.weld_representative[topo.edges]].astype(np.float64)  # [E, 2, 3]
    length = float(np.mean(np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1))) if len(ends) else 0.0
    return length if np.isfinite(length) and length > 0.0 else 1.0


def _count_degenerate(topo: Topology, reference: np.ndarray, min_area: float) -> int:
    ref = np.asarray(reference, dtype=np.float64)[topo.weld_representative]
    a, b, c = (ref[topo.triangles[:, k]] for k in range(3))
    return int(np.count_nonzero(np.linalg.norm(np.cross(b - a, c - a), axis=1) <= min_area))


def correct_points(
    points,
    topo: Topology,
    *,
    method: str = "global",
    reference="rest",
    rest_points=None,
    mode: str = "wvp",
    iterations: int = 8,
    tolerance: float = 1e-7,
    mask=None,
    device=None,
    deformation_measure: str | None = None,
    deformation_weighting: str | None = None,
    chunk_frames: int | None = None,
    threads: int | None = None,
    progress=None,
) -> CorrectionResult:
    """Restore every shell's rest volume in every frame.

    Args:
        points: [V, 3] or [F, V, 3] float positions (NumPy or Warp), input point order.
        topo: the mesh topology (:meth:`wvp.Topology.from_faces`).
        method: ``"global"`` (normals, thesis Ch. 2) or ``"deformation"`` (DG-weighted, Ch. 3).
        reference: DG reference pose: ``"rest"``, ``"previous"`` (pose-to-pose) or a frame index. The volume
            target is always the rest volume.
        rest_points: [V, 3] rest pose (default: the first frame).
        mode: ``"wvp"`` (defaults of SPEC.md) or ``"paper"`` (the thesis equations literally).
        iterations: maximum correction steps per frame.
        tolerance: stop a shell once ``|V - V⁰| / |V⁰| ≤ tolerance``.
        mask: optional [V] weights in [0, 1] (0 = pinned).
        device: ``"cpu"``, ``"cuda[:N]"``, ``"opencl[:P:D]"``; default: the data's device, else cpu.
        deformation_measure: ``"frobenius"`` (‖Q‖_F, Eq. 3.2, default) or ``"strain"`` (‖QᵀQ − I‖_F).
        deformation_weighting: ``"complement"`` (1 − DGV, the thesis, default) or ``"direct"`` (DGV).
            Defaults: ``DEFORMATION_DEFAULTS``.
        chunk_frames: frames per batched launch (default 256 on CUDA; on the CPU 64, or fewer so that every
            worker gets a chunk).
        threads: CPU workers correcting different chunks at once (default: one per core; CUDA and paper
            mode use one). Results do not depend on it. Pass 1 when the caller runs its own workers.
        progress: optional callable ``progress(frames_done, frames_total)``.

    Returns:
        :class:`CorrectionResult`.

    Raises:
        ValueError: bad shapes, NaN/Inf (naming the frame), bad options, a reference frame out of range.
    """
    deformation_measure, deformation_weighting = resolve_deformation_options(
        mode, deformation_measure, deformation_weighting)
    _check_options(method, mode, reference, iterations, tolerance, deformation_measure, deformation_weighting)
    if isinstance(device, str) and device.startswith("opencl"):
        from . import cl

        return cl.correct_points(
            points, topo, method=method, reference=reference, rest_points=rest_points, mode=mode,
            iterations=iterations, tolerance=tolerance, mask=mask, device=device,
            deformation_measure=deformation_measure, deformation_weighting=deformation_weighting,
            chunk_frames=chunk_frames, progress=progress,
        )
    if not isinstance(topo, Topology):
        raise ValueError(f"topo must be a wvp.Topology, got {type(topo).__name__}")
    for name, value in (("chunk_frames", chunk_frames), ("threads", threads)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    dev = resolve_device(device, points)
    t0 = time.perf_counter()
    frames = as_frames(points, topo.point_count)
    rest = frames[0] if rest_points is None else as_frames(rest_points, topo.point_count, name="rest_points")[0]
    F = frames.shape[0]
    ref_kind, ref_points = reference, None
    if not isinstance(reference, str):
        if not 0 <= int(reference) < F:
            raise ValueError(f"reference frame {reference} is outside the {F} frames given")
        ref_kind, ref_points = "frame", frames[int(reference)]
    cuda = dev.startswith("cuda")
    # Warp runs CPU kernels on one thread but releases the GIL while they run: chunks are independent
    # (the pose-to-pose reference of a chunk's first frame is the previous *input* frame), so CPU workers
    # correct different chunks at once. One worker on CUDA, where one launch already fills the device.
    # Paper mode's kernels use tile reductions, which Warp's CPU backend cannot run from two threads.
    workers = 1 if cuda or mode == "paper" else int(threads or os.cpu_count() or 1)
    workers = max(1, min(workers, F))
    chunk = int(chunk_frames or min(256 if cuda else 64, -(-F // workers)))
    chunk = max(1, min(chunk, F))
    starts = list(range(0, F, chunk))
    workers = min(workers, len(starts))
    options = dict(method=method, reference=ref_kind, reference_points=ref_points, mode=mode,
                   iterations=iterations, tolerance=tolerance, mask=mask, device=dev, max_frames=chunk,
                   deformation_measure=deformation_measure, deformation_weighting=deformation_weighting)
    correctors = [VolumeCorrector(topo, rest, **options) for _ in range(workers)]
    corrector = correctors[0]
    timings = {"upload": 0.0, "setup": time.perf_counter() - t0, "iterate": 0.0, "download": 0.0}
    out = np.empty_like(frames)
    before = np.empty((F, topo.shell_count))
    after = np.empty((F, topo.shell_count))
    iters = np.zeros(F, dtype=np.int32)
    lock = threading.Lock()
    done = [0]

    def run(worker: VolumeCorrector, chunk_starts):
        spent = {"upload": 0.0, "iterate": 0.0, "download": 0.0}
        for start in chunk_starts:
            stop = min(start + chunk, F)
            part = worker.correct(frames[start:stop], previous_frame=frames[start - 1] if start > 0 else None)
            out[start:stop] = part.points
            before[start:stop], after[start:stop], iters[start:stop] = (
                part.volume_before, part.volume_after, part.iterations)
            with lock:
                for key in spent:
                    spent[key] += part.timings[key]
                done[0] += stop - start
                if progress is not None:
                    progress(done[0], F)
        with lock:
            for key, value in spent.items():
                timings[key] += value

    if workers == 1:
        run(corrector, starts)
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for future in [pool.submit(run, c, starts[k::workers]) for k, c in enumerate(correctors)]:
                future.result()
    degenerate = corrector.degenerate_triangles + sum(int(c.degenerate_count.numpy()[0]) for c in correctors)
    return CorrectionResult(
        points=out, volume_before=before, volume_after=after, target_volume=corrector.target_volume.copy(),
        iterations=iters, open_shells=topo.open_shells, degenerate_triangles=degenerate, timings=timings,
        method=method, mode=mode, device=dev,
    )
