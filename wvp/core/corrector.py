"""Global and deformation-weighted volume correction (method §3–5): the corrector and its one loop.

:class:`VolumeCorrector` allocates every shared buffer once for a chunk of frames, keeps the data on the
device across iterations and chunks, and runs one loop (:meth:`VolumeCorrector.correct_slots`) over the
passes of its schedule (:mod:`wvp.core.schedules`): pass ``k`` steps, measures and runs the stop test on
the device (``step_control``); the only read-back in the loop is one int per pass, so it ends once every
frame has converged (``early_exit``). :func:`correct_points` is the entry point for NumPy or Warp data.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from ..geometry import as_frames, device_topology, min_triangle_area, resolve_device
from ..kernels import correction as ck
from ..kernels import deformation as dk
from ..kernels import layout as lk
from ..kernels import normals as nk
from ..kernels import serial as sk
from ..kernels import vertex_major as vm
from ..kernels import volume as vk
from ..mesh import Topology, bounding_diagonal, doubled_areas
from ..tolerances import BLOCK_DIM, tol
from .schedules import SCHEDULES, FrameMajor, Paper, Serial, _check_capacity, default_schedule
from .settings import CorrectionSettings
from .vertex_major import VertexMajor

__all__ = ["CorrectionResult", "VolumeCorrector", "check_encloses_volume"]


@dataclass
class CorrectionResult:
    """What :func:`wvp.correct_points` and :meth:`VolumeCorrector.correct` return.

    Attributes:
        points: float32 [F, point_count, 3], corrected, input point order (welded copies move together).
        volume_before: float64 [F, shells], volume of the input frames.
        volume_after: float64 [F, shells], volume after correction.
        target_volume: float64 [shells], the rest-pose volume each shell is restored to.
        iterations: int32 [F], correction steps taken per frame.
        float32_floor: float64 [F, shells], the relative volume error float32 rounding leaves at best,
            ``ε₃₂ Σ_t |vol_t| / |V⁰|`` (docs/method.md §4); the stop test stops at ``max(tolerance, floor)``
            (0 in paper mode, which has no floor).
        open_shells: shells closed virtually (boundary loops fanned to their centroids) for the volume.
        degenerate_triangles: reference triangles without a deformation gradient (identity used); with
            ``reference="previous"`` counted once per frame in which the previous frame's triangle is degenerate.
        timings: seconds per stage (``upload``, ``setup``, ``iterate``, ``download``; summed over CPU workers).
        settings: the :class:`CorrectionSettings` used.
        device: the device that ran the correction.
        clusters: ``method="local"``: the :class:`wvp.cluster.Clusters` used (else None).
        cluster_volume_before, cluster_volume_after: ``method="local"``: float64 [F, k], every cluster's
            additive volume (cones to its shell's rest centroid; paper: prisms) of the input and after
            correction.
        cluster_target_volume: float64 [k], the clusters' rest volumes.
        step_weights: ``method="local"``: float32 [F, point_count], every point's step weight (the deformation
            weight after the ``influence`` mode), what ``--display weight`` shows (None from a corrector built
            with ``step_weights=False``).
        cluster_assigned_volume: float64 [F, k], the volume each cluster was restored to: its input volume
            plus its own Eq. 4.3-smoothed loss and its share (in proportion to ``|ΔV_c|``) of the shell-level
            constraint that keeps the shell exact (wvp.kernels.cluster.frame_targets).
    """

    points: np.ndarray
    volume_before: np.ndarray
    volume_after: np.ndarray
    target_volume: np.ndarray
    iterations: np.ndarray
    float32_floor: np.ndarray | None = None
    open_shells: list = field(default_factory=list)
    degenerate_triangles: int = 0
    timings: dict = field(default_factory=dict)
    settings: CorrectionSettings = field(default_factory=CorrectionSettings)
    device: str = "cpu"
    clusters: object = None
    cluster_volume_before: np.ndarray | None = None
    cluster_volume_after: np.ndarray | None = None
    cluster_target_volume: np.ndarray | None = None
    cluster_assigned_volume: np.ndarray | None = None
    step_weights: np.ndarray | None = None

    @property
    def method(self) -> str:
        return self.settings.method

    @property
    def mode(self) -> str:
        return self.settings.mode

    @property
    def relative_error_before(self) -> np.ndarray:
        """|V - V⁰| / |V⁰| of the input, float64 [F, shells]."""
        return np.abs(self.volume_before - self.target_volume) / np.abs(self.target_volume)

    @property
    def relative_error(self) -> np.ndarray:
        """|V - V⁰| / |V⁰| after correction, float64 [F, shells]."""
        return np.abs(self.volume_after - self.target_volume) / np.abs(self.target_volume)

    @property
    def cluster_error(self) -> np.ndarray | None:
        """``method="local"``: every cluster's ``|V_c − A_c| / |V⁰_s|`` after correction (``A_c`` its assigned
        volume, ``s`` its shell), float64 [F, k]; None otherwise."""
        if self.cluster_volume_after is None:
            return None
        shell = np.abs(self.target_volume)[self.clusters.shell]
        return np.abs(self.cluster_volume_after - self.cluster_assigned_volume) / shell


def check_encloses_volume(volumes, points, rows=None) -> None:
    """Raise ValueError when a shell's rest volume is at most ``tol.flat_volume × (bounding-box diagonal)³``
    of ``points`` [N, 3] (its ``rows`` when given): a ground plane or a card encloses nothing to preserve."""
    volumes = np.asarray(volumes, dtype=np.float64).reshape(-1)
    diag = bounding_diagonal(np.asarray(points), rows)
    flat = np.flatnonzero(np.abs(volumes) <= tol.flat_volume * diag**3)
    if diag == 0.0 or flat.size:
        shells = ", ".join(f"{int(s)} ({volumes[s]:.3g})" for s in flat[:5])
        raise ValueError(
            f"degenerate: shell(s) {shells} enclose no volume in the rest pose "
            f"(< {tol.flat_volume:g} x bounding-box diagonal^3); nothing to preserve"
        )


def count_degenerate(topo: Topology, reference: np.ndarray, min_area: float) -> int:
    """Real triangles of ``reference`` [point_count, 3] whose doubled area is at most ``min_area``."""
    welded = np.asarray(reference, dtype=np.float64)[topo.weld_representative]
    return int(np.count_nonzero(doubled_areas(topo.triangles, welded) <= min_area))


def mask_weights(mask, point_count: int) -> np.ndarray | None:
    """``mask`` as float32 [point_count] in [0, 1] (None stays None); ``ValueError`` otherwise."""
    if mask is None:
        return None
    m = np.asarray(mask, dtype=np.float32).reshape(-1)
    if m.shape[0] != point_count or not np.all(np.isfinite(m)) or m.min() < 0 or m.max() > 1:
        raise ValueError(f"mask must be {point_count} values in [0, 1]")
    return m


class _ChunkIO:
    """The input-order side of :class:`VolumeCorrector`: host data in and out of its slot layout, a chunk
    staged (page-locked on CUDA with ``pinned``), gathered into slots, corrected, scattered back, and the CUDA
    graph of a chunk size. Expects the corrector's ``dt``, ``topo``, ``schedule``, ``device``, ``max_frames``,
    ``settings``, ``cuda_graph``, ``pinned`` and result buffers."""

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
        if self._pinned is None and self.pinned and dev.startswith("cuda"):
            self._pinned = tuple(wp.empty((self.max_frames, topo.point_count), dtype=wp.vec3, device="cpu",
                                          pinned=True) for _ in range(2))
        if self._pinned is not None:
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
        dev, n = self.device, frames.shape[0]
        if n > self.max_frames:
            raise ValueError(f"chunk of {n} frames exceeds max_frames={self.max_frames}")
        t = time.perf_counter()
        first_ref = self._stage_in(frames, previous_frame)
        wp.synchronize_device(dev)
        timings = {"upload": time.perf_counter() - t}
        t = time.perf_counter()
        if self.cuda_graph:
            key = (n, first_ref is not None)
            if key not in self._graphs:
                with wp.ScopedCapture(device=dev) as capture:
                    self._correct_chunk(n, first_ref)
                self._graphs[key] = capture.graph
            wp.capture_launch(self._graphs[key])
        else:
            self._correct_chunk(n, first_ref)
        wp.synchronize_device(dev)
        timings["iterate"] = time.perf_counter() - t
        t = time.perf_counter()
        fixed = self._io[2][:n]
        if self._pinned is not None:
            wp.copy(self._pinned[1][:n], fixed)
            wp.synchronize_device(dev)
            fixed = self._pinned[1][:n]
        points = fixed.numpy()
        if fixed.device.is_cpu:  # a view of the buffer (CPU or page-locked), which the next chunk reuses
            points = points.copy()
        before, after, iterations = self.results(n)
        floor = self.floors(n)
        timings["download"] = time.perf_counter() - t
        degenerate = self.degenerate_triangles + int(self.degenerate_count.numpy()[0])
        local = {}
        if self.settings.method == "local":
            before_c, after_c, assigned = self.schedule.cluster_results(n)
            local = {"clusters": self.schedule.clusters, "cluster_volume_before": before_c,
                     "cluster_volume_after": after_c, "cluster_assigned_volume": assigned,
                     "cluster_target_volume": self.schedule.rest_cluster_volume.copy(),
                     "step_weights": self.schedule.step_weights(n) if self.keep_step_weights else None}
        return CorrectionResult(
            points=points, volume_before=before, volume_after=after, target_volume=self.target_volume.copy(),
            iterations=iterations, float32_floor=floor, open_shells=self.topo.open_shells,
            degenerate_triangles=degenerate,
            timings=timings, settings=self.settings, device=dev, **local,
        )


class VolumeCorrector(_ChunkIO):
    """Corrects chunks of frames of one mesh on one Warp device; buffers are allocated once.

    Args:
        topo: mesh topology.
        rest_points: float [point_count, 3], the pose whose shell volumes are the targets (and the DG
            reference for ``reference="rest"``).
        settings: the :class:`CorrectionSettings` (default: the defaults); ``options`` replace single fields
            of it (``method="deformation"``, …). A numeric ``reference`` needs ``reference_points``.
        reference_points: [point_count, 3] DG reference pose for a numeric ``settings.reference``.
        mask: optional float [point_count] in [0, 1]: each vertex's share (0 = pinned).
        device: Warp device string.
        max_frames: frames per chunk (buffer size).
        schedule: how the wvp iteration is launched (results agree to float32 rounding; see
            :mod:`wvp.core.schedules`): ``"vertex"``, ``"split"`` or ``"serial"``; None: the device's
            default (``default_schedule``). Paper mode has its own.
        early_exit: stop once no frame steps again (``wp.capture_while`` on ``any_active``: a host read-back
            per pass, or a conditional node inside a CUDA graph); off, every one of ``iterations`` passes runs
            (fixed work for timing; a converged frame steps by zero).
        cuda_graph: on CUDA, :meth:`correct` replays one captured graph per chunk size (gather, the passes,
            scatter) instead of many launches and read-backs (what keeps the host thread from stalling behind
            USD reader and writer threads). With ``early_exit`` it needs conditional graph nodes (CUDA 12.4+;
            otherwise no graph is used).
        pinned: on CUDA, stage chunks page-locked (faster copies, but the allocation outweighs one chunk's).
        clusters: the mesh's :class:`wvp.cluster.Clusters` for ``method="local"`` (computed once per mesh,
            e.g. :func:`wvp.cluster.shot_clusters`, and shared by every corrector and chunk); its own
            schedule (:class:`wvp.core.local.Local`) replaces ``schedule``.
        step_weights: ``method="local"``: return every chunk's step weights (``CorrectionResult.step_weights``,
            a host gather of float32 [frames, points]); off, that field is None (the pipeline keeps them only
            for ``--display weight``).
    """

    def __init__(self, topo: Topology, rest_points, *, settings: CorrectionSettings | None = None,
                 reference_points=None, mask=None, device: str = "cpu", max_frames: int = 64,
                 schedule: str | None = None, early_exit: bool = True, cuda_graph: bool = True, pinned: bool = True,
                 clusters=None, step_weights: bool = True, **options):
        settings = CorrectionSettings.build(settings, **options)
        if settings.fixed_reference and reference_points is None:
            raise ValueError("a frame reference needs reference_points")
        device = resolve_device(device)
        # Load every kernel module now, on the constructing thread: correctors may then run on worker
        # threads, and two threads must never load one module (nor run a tiled kernel) at once.
        for module in (vk, nk, ck, sk, dk, lk, vm):
            wp.load_module(module, device=device)
        if settings.method == "local":
            from ..kernels import cluster as clk
            from ..kernels import cluster_solve as csk

            wp.load_module(clk, device=device)
            wp.load_module(csk, device=device)
        schedule = schedule or default_schedule(device, topo.vertex_count)
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        self.topo, self.settings, self.device = topo, settings, device
        self.early_exit, self.max_frames, self.pinned = bool(early_exit), int(max_frames), bool(pinned)
        self.keep_step_weights = bool(step_weights)
        # a graph loops over passes with a conditional node (CUDA 12.4+); without one, no graph
        self.cuda_graph = bool(cuda_graph) and device.startswith("cuda") and (
            not early_exit or wp.is_conditional_graph_supported())
        self._graphs: dict = {}  # (frames, has previous frame) -> CUDA graph of one correct() chunk
        self.shell_count = topo.shell_count
        dt = self.dt = device_topology(topo, device)
        rest = as_frames(rest_points, topo.point_count, name="rest_points")[0]
        self._setup_targets(rest, reference_points)
        m = mask_weights(mask, topo.point_count)
        mask_slots = np.ones(dt.slot_count, dtype=np.float32)
        if m is not None:
            mask_slots = np.where(dt.point_of_slot >= 0, m[np.maximum(dt.point_of_slot, 0)], 0.0).astype(np.float32)
        self.mask = wp.array(mask_slots, dtype=wp.float32, device=device)
        self.mask2d = self.mask.reshape((1, dt.slot_count))
        #: [1, slots] ones: the weights of passes whose stored directions already carry them (w g)
        self.unit_weight = wp.full((1, dt.slot_count), 1.0, dtype=wp.float32, device=device)
        self.cap_slots = None  # the slots on a boundary loop: the virtual caps' sums are kernels of their own
        if topo.loop_count:
            self.cap_slots = wp.array(np.flatnonzero(dt.layout.loop_next >= 0).astype(np.int32), dtype=wp.int32,
                                      device=device)
        self.frame_capacity = self.max_frames
        if settings.method == "local":
            # its triangle sums and bounds read [frames, slots] by int32 element index: checked before allocating
            _check_capacity(self.max_frames, self.frame_capacity, dt.slot_count, "local method")
            self.schedule = None  # built after the shared buffers (below)
        elif settings.mode == "paper":
            self.schedule = Paper(self)
        elif schedule == "vertex":
            self.schedule = VertexMajor(self, rest)
            self.frame_capacity = self.schedule.capacity  # its passes write the padding frames' sums too
        else:
            self.schedule = {"split": FrameMajor, "serial": Serial}[schedule](self)
        self._allocate()
        if settings.method == "local":
            from .local import Local

            self.schedule = Local(self, clusters, rest)

    def _setup_targets(self, rest: np.ndarray, reference_points) -> None:
        """Rest slots, shell origins, target volumes (checked), the DG reference and its triangles' metrics."""
        topo, dt, device, s = self.topo, self.dt, self.device, self.settings
        lay = dt.layout
        self.rest_slots = dt.upload(rest[None])
        self.origin = wp.array(dt.shell_centroids(rest), dtype=wp.vec3d, device=device)
        form = vk.FORM_PRISM if s.mode == "paper" else vk.FORM_CONE
        self.target_volume = dt.shell_volumes(self.rest_slots, self.origin, form=form)[0]
        check_encloses_volume(self.target_volume, rest, topo.shell_of_vertex[topo.weld_map] >= 0)
        self.target = wp.array(self.target_volume, dtype=wp.float64, device=device)
        self.min_area = min_triangle_area(topo, rest)
        #: the DG kernels' measure and weighting codes (deformation method)
        self.measure_code = dk.MEASURE_STRAIN if s.deformation_measure == "strain" else dk.MEASURE_FROBENIUS
        self.complement = 1 if s.deformation_weighting == "complement" else 0
        reference = rest
        if s.fixed_reference:
            reference = as_frames(reference_points, topo.point_count, name="reference_points")[0]
        self.reference_slots = dt.upload(reference[None]) if s.fixed_reference else self.rest_slots
        self.reference_metric = None
        self.degenerate_triangles = 0
        if s.deformation_weights and s.reference != "previous":
            self.reference_metric = wp.zeros(lay.triangle_slot_count, dtype=wp.vec4, device=device)
            wp.launch(dk.reference_metrics, dim=lay.triangle_slot_count,
                      inputs=[self.reference_slots, dt.triangle_slots, dt.triangle_of_slot, self.min_area],
                      outputs=[self.reference_metric], device=device)
            self.degenerate_triangles = count_degenerate(topo, reference, self.min_area)

    def _allocate(self) -> None:
        """The buffers every schedule shares: [frame, shell] sums and control state, DG scratch."""
        F, S, shells, dev = self.frame_capacity, self.dt.slot_count, self.shell_count, self.device
        lay = self.dt.layout
        z = lambda shape, dtype: wp.zeros(shape, dtype=dtype, device=dev)
        deformation = self.settings.deformation_weights
        self.vertex_dg = z((F, S), wp.float32) if deformation else None
        # the frame-major weights of weights(); the vertex-major schedule needs them only pose to pose
        frame_major_weights = self.schedule is None or self.schedule.frame_major_weights  # None: local, built later
        self.weight = z((F, S), wp.float32) if deformation and frame_major_weights else None
        self.dg = z((F, lay.triangle_slot_count), wp.float32) if deformation else None
        self.frame_min, self.frame_max = z(F, wp.float32), z(F, wp.float32)
        self.degenerate_count = z(1, wp.int32)
        cells = F * shells
        self.volume_sum, self.denominator = z(cells, wp.float64), z(cells, wp.float64)
        self.coefficient, self.previous_error = z(cells, wp.float64), z(cells, wp.float64)
        self.active = z(cells, wp.int32)
        self.any_active, self.any_flagged = z(1, wp.int32), z(1, wp.int32)
        self.volume_now, self.volume_first = z(cells, wp.float64), z(cells, wp.float64)
        self.iteration_count = z(F, wp.int32)
        loops = max(self.topo.loop_count, 1)
        self.loop_sum, self.loop_cross = z((F, loops), wp.vec3d), z((F, loops), wp.vec3d)
        # the exact step: its cubic and no-flip bounds per cell, the caps' loop sums, the float32 floor
        self.cubic_sum = z(cells * int(ck.CUBIC_TERMS), wp.float64)
        self.bound_neg = wp.full(cells, -1.0e300, dtype=wp.float64, device=dev)
        self.bound_pos = wp.full(cells, 1.0e300, dtype=wp.float64, device=dev)
        self.cap_sums = z((F, loops, 5), wp.vec3d)
        self.floor = z(cells, wp.float64)
        self.flagged = z(cells, wp.int32)  # cells whose directions the safeguard scaled this pass
        self.pass_index = z(1, wp.int32)
        self._io = None  # input-order chunk buffers of correct(), allocated on first use
        self._first_ref = None  # [1, slots] pose-to-pose reference of a chunk's first frame
        self._pinned = None  # CUDA with ``pinned``: page-locked host buffers (in, out) [max_frames, point_count]

    # -- the loop ----------------------------------------------------------------------------------------

    def weights(self, x: wp.array, first_reference: wp.array) -> wp.array:
        """[1 or F, slots] step weights of frame-major points ``x`` [F, slots]: the mask, times the DG
        weights (method §5) for the deformation method."""
        s = self.settings
        if not s.deformation_weights:
            return self.mask2d
        F, dt, dev = x.shape[0], self.dt, self.device
        lay = dt.layout
        measure = self.measure_code
        # block-serial twins on the CPU: one thread a block of slots (Warp's CPU threads run one after another;
        # and the tiled kernel must not run from two CPU worker threads at once)
        serial = self.schedule.name == "serial" or (self.schedule.name == "local" and self.device == "cpu")
        if s.reference == "previous":
            wp.launch(dk.triangle_deformation, dim=(F, lay.triangle_slot_count),
                      inputs=[self.reference_slots, first_reference, x, 1, dt.triangle_slots,
                              dt.triangle_of_slot, self.min_area, measure],
                      outputs=[self.dg[:F], self.degenerate_count], device=dev)
        else:
            kernel, dim = dk.triangle_deformation_fixed, (F, lay.triangle_slot_count)
            if serial:
                kernel, dim = sk.serial_triangle_deformation_fixed, (F, lay.triangle_slot_count // BLOCK_DIM)
            wp.launch(kernel, dim=dim,
                      inputs=[x, dt.triangle_slots, dt.triangle_of_slot, self.reference_metric, measure],
                      outputs=[self.dg[:F]], device=dev)
        self.frame_min.fill_(1.0e30)
        self.frame_max.fill_(-1.0e30)
        if serial:
            wp.launch(dk.block_vertex_deformation, dim=(lay.slot_count // BLOCK_DIM, F),
                      inputs=[self.dg[:F], dt.incidence_offsets, dt.incidence_triangle, BLOCK_DIM],
                      outputs=[self.vertex_dg[:F], self.frame_min, self.frame_max], device=dev)
        else:
            wp.launch(dk.vertex_deformation, dim=(F, lay.slot_count),
                      inputs=[self.dg[:F], dt.incidence_offsets, dt.incidence_triangle],
                      outputs=[self.vertex_dg[:F], self.frame_min, self.frame_max], block_dim=BLOCK_DIM,
                      device=dev)
        complement = self.complement
        kernel, dim = dk.deformation_weights, (F, lay.slot_count)
        if serial:
            kernel, dim = sk.serial_deformation_weights, (F, lay.slot_count // BLOCK_DIM)
        wp.launch(kernel, dim=dim,
                  inputs=[self.vertex_dg[:F], self.frame_min, self.frame_max, complement, tol.deformation_range,
                          self.mask],
                  outputs=[self.weight[:F]], device=dev)
        return self.weight[:F]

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

    def wvp_pass(self, schedule, first: bool, *, from_input: bool = False) -> None:
        """One wvp-mode pass of ``schedule`` over the chunk's ``F`` frames. The first measures the gradients and
        the volume of the input at once; a later one moves the points by the step the previous pass solved for
        (the second from the input, ``from_input``, writing every frame's points), checks the volume alone and
        measures the gradients of the cells that step again: none where no cell does (``any_active``, a
        conditional node inside a CUDA graph; the stop test set every step to 0). Then :meth:`exact_step`."""
        F = schedule.F
        if first:
            schedule.measure(first)
            self.control(F, schedule=schedule)
            self.exact_step(F, schedule=schedule, first=first)
            return
        schedule.step(from_input)
        schedule.measure_volume()
        self.control(F, schedule=schedule)
        def step_again() -> None:
            schedule.measure(first)  # the stepping cells only; their volume sums are not needed
            for buffer in (self.volume_sum, self.loop_sum, self.loop_cross):
                buffer.zero_()
            self.exact_step(F, schedule=schedule, first=first)
        wp.capture_if(self.any_active, on_true=step_again)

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
        """The step of the stepping cells (wvp mode), after the stop test: the linear step (``ck.linear_step``),
        the schedule's cubic stage 0 (the cubic along ``d = w g``, the no-flip bounds, and per-vertex factors
        where a sliver would hold the linear step back), where it flagged cells (a conditional node inside a
        CUDA graph) their scaled directions and stage 1 along them, the caps' share, then the step sizes."""
        wp.launch(ck.linear_step, dim=(F, self.shell_count),
                  inputs=[self.volume_now, self.target, self.denominator, self.shell_count],
                  outputs=[self.active, self.coefficient], device=self.device)
        schedule.launch_cubic(0, first)
        self.any_flagged.zero_()
        wp.launch(ck.reset_flagged, dim=F * self.shell_count, inputs=[self.flagged],
                  outputs=[self.cubic_sum, self.bound_neg, self.bound_pos, self.any_flagged], device=self.device)
        def rescaled() -> None:
            schedule.launch_scale()
            schedule.launch_cubic(1, first)
        wp.capture_if(self.any_flagged, on_true=rescaled)
        schedule.cap_cubic(first)
        dt = self.dt  # the exact step sizes (``ck.solve_step``), and on the first pass the float32 floors
        wp.launch(ck.solve_step, dim=(F, self.shell_count),
                  inputs=[self.volume_now, self.target, self.cubic_sum, self.bound_neg, self.bound_pos,
                          self.cap_sums, dt.loop_offsets, dt.shell_loop_offsets, dt.loop_order, tol.flip_margin,
                          self.pass_index, self.shell_count, self.active],
                  outputs=[self.coefficient, self.floor, self.flagged], device=self.device)

    def _next_pass(self, from_input: bool = False) -> None:
        """A pass after the first (the body of the loop, also inside a CUDA graph; ``from_input``: the second
        pass of a schedule that ``moves_from_input``)."""
        wp.launch(ck.advance_pass, dim=1, outputs=[self.pass_index], device=self.device)
        self.schedule.run_pass(False, from_input=from_input)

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
            and iteration counts are in ``volume_first``, ``volume_now``, ``iteration_count`` (see
            :meth:`results`).
        """
        sched = self.schedule
        extent = x.shape[0 if sched.frame_major else 1]
        F = int(frames) if frames is not None else extent
        if not 1 <= F <= extent:
            raise ValueError(f"frames={F} must be between 1 and the {extent} frames x holds")
        if F > self.max_frames:
            raise ValueError(f"chunk of {F} frames exceeds max_frames={self.max_frames}")
        for buffer in (self.coefficient, self.volume_sum, self.denominator, self.loop_sum, self.loop_cross,
                       self.iteration_count, self.floor, self.pass_index):
            buffer.zero_()
        self.active.fill_(1)
        self.previous_error.fill_(np.inf)
        first_reference = first_reference if first_reference is not None else self.rest_slots
        weight = None
        if self.settings.deformation_weights:
            weight = sched.deformation_weights(x, F, first_reference)
        elif sched.frame_major:
            weight = self.mask2d
        sched.begin(x, F, weight)
        sched.run_pass(True)
        passes = self.settings.iterations
        if sched.moves_from_input:  # its first move writes the points from the input: it always runs
            self._next_pass(from_input=True)
            passes -= 1
        if self.early_exit:  # until no frame steps again (a conditional node inside a CUDA graph)
            sched.passes_until_stopped(self._next_pass)
        else:  # fixed work: every pass runs, a converged frame steps by zero
            for _ in range(passes):
                self._next_pass()
        return sched.points()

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

    # -- host data ---------------------------------------------------------------------------------------
