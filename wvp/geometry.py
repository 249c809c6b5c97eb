"""Device placement and the geometric queries: signed volume per shell and deformation gradients.

This module owns the mapping between user data (NumPy or Warp, ``[V, 3]`` or ``[F, V, 3]`` in input point
order) and the kernels' padded slot layout on a Warp device, cached per topology and device.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import warp as wp

from .kernels import deformation as dk
from .kernels import volume as vk
from .mesh import Topology, bounding_diagonal
from .runtime import init_warp
from .slots import BlockLayout, block_layout
from .tolerances import BLOCK_DIM, tol

__all__ = [
    "DeviceTopology",
    "as_frames",
    "deformation_gradients",
    "deformation_weights",
    "resolve_device",
    "signed_volume",
    "vertex_normals",
]


def resolve_device(device=None, data=None) -> str:
    """The Warp device to run on: ``device`` if given, else that of ``data`` when it is a Warp array,
    else ``"cpu"``. ``"cuda"`` means ``"cuda:0"``; an absent CUDA device is an error.

    Raises:
        ValueError: unknown device string. RuntimeError: CUDA asked for but not available.
    Starts Warp on first use, quietly (:func:`wvp.runtime.init_warp`).
    """
    init_warp()
    if device is None:
        if isinstance(data, wp.array):
            return str(data.device)
        return "cpu"
    name = str(device)
    if name == "cpu":
        return "cpu"
    if name == "cuda" or name.startswith("cuda:"):
        if not wp.is_cuda_available():
            raise RuntimeError(f"device {name!r} requested but CUDA is not available (use device='cpu')")
        name = "cuda:0" if name == "cuda" else name
        if name not in {str(d) for d in wp.get_cuda_devices()}:
            raise RuntimeError(f"device {name!r} not found; CUDA devices: {[str(d) for d in wp.get_cuda_devices()]}")
        return name
    raise ValueError(f"unknown device {device!r}: expected 'cpu', 'cuda', 'cuda:N', 'opencl' or 'opencl:P:D'")


def as_frames(points, point_count: int, *, name: str = "points") -> np.ndarray:
    """Points as float32 ``[F, point_count, 3]`` NumPy; a single frame ``[V, 3]`` becomes ``[1, V, 3]``.

    Raises:
        ValueError: wrong shape, or NaN/Inf (naming the first bad frame).
    """
    if isinstance(points, wp.array):
        points = points.numpy()
    arr = np.asarray(points, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[1] != point_count:
        raise ValueError(
            f"{name} must have shape [{point_count}, 3] or [frames, {point_count}, 3], got {np.shape(points)}"
        )
    if arr.shape[0] == 0:
        raise ValueError(f"{name} holds no frames")
    finite = np.isfinite(arr).reshape(arr.shape[0], -1).all(axis=1)
    if not finite.all():
        frame = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"{name} has NaN or Inf values in frame {frame}")
    return arr


@dataclass(eq=False)
class DeviceTopology:
    """A topology's slot layout uploaded to one Warp device (built once, shared by every call)."""

    topo: Topology
    layout: BlockLayout
    device: str
    point_of_slot: np.ndarray  # int64 [slots], input point gathered into each slot (-1 padding)
    slot_of_point: np.ndarray  # int64 [point_count], slot of each input point (-1: not in any triangle)

    def __post_init__(self):
        lay, dev = self.layout, self.device
        self.incidence_offsets = wp.array(lay.incidence_offsets, dtype=wp.int32, device=dev)
        self.incidence_pairs = wp.array(lay.incidence_pairs, dtype=wp.vec2i, device=dev)
        self.incidence_triangle = wp.array(lay.incidence_triangle, dtype=wp.int32, device=dev)
        self.ring_offsets = wp.array(lay.ring_offsets, dtype=wp.int32, device=dev)
        self.ring = wp.array(lay.ring, dtype=wp.int32, device=dev)
        self.block_shell = wp.array(lay.block_shell, dtype=wp.int32, device=dev)
        self.slot_shell = wp.array(lay.slot_shell, dtype=wp.int32, device=dev)
        self.triangle_slots = wp.array(lay.triangle_slots, dtype=wp.vec3i, device=dev)
        self.triangle_of_slot = wp.array(lay.triangle_of_slot, dtype=wp.int32, device=dev)
        self.triangle_block_shell = wp.array(lay.triangle_block_shell, dtype=wp.int32, device=dev)
        self.loop_next = wp.array(lay.loop_next, dtype=wp.int32, device=dev)
        self.slot_loop = wp.array(lay.slot_loop, dtype=wp.int32, device=dev)
        self.loop_offsets = wp.array(lay.loop_offsets, dtype=wp.int32, device=dev)
        self.loop_members = wp.array(lay.loop_members, dtype=wp.int32, device=dev)
        self.shell_loop_offsets = wp.array(lay.shell_loop_offsets, dtype=wp.int32, device=dev)
        self.loop_order = wp.array(lay.loop_order, dtype=wp.int32, device=dev)
        self.point_of_slot_device = wp.array(self.point_of_slot.astype(np.int32), dtype=wp.int32, device=dev)
        self.slot_of_point_device = wp.array(self.slot_of_point.astype(np.int32), dtype=wp.int32, device=dev)

    @property
    def slot_count(self) -> int:
        return self.layout.slot_count

    @property
    def loop_count(self) -> int:
        return self.topo.loop_count

    def to_slots(self, frames: np.ndarray) -> np.ndarray:
        """[F, point_count, 3] -> [F, slots, 3] float32 (padding slots zero)."""
        out = np.take(frames, np.maximum(self.point_of_slot, 0), axis=1)
        out[:, self.point_of_slot < 0] = 0.0
        return np.ascontiguousarray(out, dtype=np.float32)

    def upload(self, frames: np.ndarray) -> wp.array:
        """[F, point_count, 3] NumPy -> Warp vec3 array [F, slots] on this device."""
        return wp.array(self.to_slots(frames), dtype=wp.vec3, device=self.device)

    def shell_centroids(self, frame: np.ndarray) -> np.ndarray:
        """float64 [shells, 3]: :func:`shell_centroids` of one frame [point_count, 3]."""
        return shell_centroids(self.topo, frame)

    def shell_volumes(self, slots: wp.array, origin: wp.array, *, form: int) -> np.ndarray:
        """float64 [F, shells] volumes of slot points (caps included) — one launch, host result."""
        frames = slots.shape[0]
        shells = self.topo.shell_count
        centroids = wp.zeros((frames, max(self.loop_count, 1)), dtype=wp.vec3, device=self.device)
        if self.loop_count:
            wp.launch(vk.loop_centroids, dim=(frames, self.loop_count),
                      inputs=[slots, self.loop_offsets, self.loop_members], outputs=[centroids],
                      device=self.device)
        volume = wp.zeros(frames * shells, dtype=wp.float64, device=self.device)
        wp.launch(vk.shell_volume_sums, dim=(frames, self.layout.triangle_slot_count),
                  inputs=[slots, centroids, self.triangle_slots, self.triangle_block_shell, origin, form, shells],
                  outputs=[volume], block_dim=BLOCK_DIM, device=self.device)
        return volume.numpy().reshape(frames, shells)


def shell_centroids(topo: Topology, frame: np.ndarray) -> np.ndarray:
    """float64 [shells, 3]: the mean position of each shell's welded vertices in one frame [point_count, 3]
    (the shell origins ``o`` of the volume terms)."""
    used = topo.shell_of_vertex >= 0
    shell = topo.shell_of_vertex[used]
    points = np.asarray(frame, dtype=np.float64)[topo.weld_representative[used]]
    sums = np.stack([np.bincount(shell, weights=points[:, k], minlength=topo.shell_count) for k in range(3)], axis=1)
    counts = np.bincount(shell, minlength=topo.shell_count)
    return sums / counts[:, None]


_DEVICE_TOPOLOGIES: weakref.WeakKeyDictionary[Topology, dict] = weakref.WeakKeyDictionary()


def device_topology(topo: Topology, device: str) -> DeviceTopology:
    """The cached :class:`DeviceTopology` of ``topo`` on ``device``."""
    per_device = _DEVICE_TOPOLOGIES.setdefault(topo, {})
    if device not in per_device:
        lay = per_device.get("layout") or block_layout(topo)
        per_device["layout"] = lay
        point_of_slot = np.where(lay.vertex_of_slot >= 0, topo.weld_representative[np.maximum(lay.vertex_of_slot, 0)], -1)
        slot_of_point = lay.slot_of_vertex[topo.weld_map].astype(np.int64)
        per_device[device] = DeviceTopology(topo, lay, device, point_of_slot.astype(np.int64), slot_of_point)
    return per_device[device]


def signed_volume(points, topo: Topology, *, form: str = "divergence", device=None) -> np.ndarray:
    """Signed volume of every shell in every frame.

    Args:
        points: [V, 3] or [F, V, 3] positions in input point order (NumPy or Warp), V = topo.point_count.
        topo: the mesh topology.
        form: ``"divergence"`` (cones to each shell's centroid of the first frame) or ``"prism"`` (Eq. 2.1).
        device: Warp device (default: the data's, else ``"cpu"``).

    Returns:
        float64 [F, shells] (cubic scene units); open shells are closed virtually by fanning each
        boundary loop to its centroid.
    """
    if form not in ("divergence", "prism"):
        raise ValueError(f"form must be 'divergence' or 'prism', got {form!r}")
    dev = resolve_device(device, points)
    frames = as_frames(points, topo.point_count)
    dt = device_topology(topo, dev)
    origin = wp.array(dt.shell_centroids(frames[0]), dtype=wp.vec3d, device=dev)
    return dt.shell_volumes(dt.upload(frames), origin, form=vk.FORM_PRISM if form == "prism" else vk.FORM_CONE)


def deformation_gradients(reference_points, points, topo: Topology, *, device=None) -> np.ndarray:
    """Per-triangle deformation gradients ``Q = Ṽ V⁻¹`` (thesis Eq. 3.1, fourth-vertex construction).

    Args:
        reference_points: [V, 3] (one reference for all frames) or [F, V, 3] (one per frame).
        points: [V, 3] or [F, V, 3] deformed positions (input point order).
        topo: the mesh topology; triangle order is ``topo.triangles``.

    Returns:
        float32 [F, T, 3, 3]; the identity for a degenerate reference triangle.
    """
    dev = resolve_device(device, points)
    frames = as_frames(points, topo.point_count)
    ref = as_frames(reference_points, topo.point_count, name="reference_points")
    if ref.shape[0] not in (1, frames.shape[0]):
        raise ValueError(f"reference_points has {ref.shape[0]} frames, points has {frames.shape[0]}")
    dt = device_topology(topo, dev)
    out = wp.zeros((frames.shape[0], topo.triangle_count), dtype=wp.mat33, device=dev)
    wp.launch(dk.triangle_gradients, dim=(frames.shape[0], dt.layout.triangle_slot_count),
              inputs=[dt.upload(ref), dt.upload(frames), dt.triangle_slots, dt.triangle_of_slot,
                      min_triangle_area(topo, ref[0])],
              outputs=[out], device=dev)
    return out.numpy()


def min_triangle_area(topo: Topology, reference: np.ndarray) -> float:
    """Doubled-area threshold under which a reference triangle counts as degenerate."""
    diag = bounding_diagonal(reference, topo.weld_representative) or 1.0
    return float(tol.degenerate_area * diag * diag)


def _welded_rows(dt: DeviceTopology, slots: np.ndarray) -> np.ndarray:
    """[F, slots, ...] -> [F, vertex_count, ...] (vertices no triangle uses are zero)."""
    topo, lay = dt.topo, dt.layout
    out = np.zeros((slots.shape[0], topo.vertex_count) + slots.shape[2:], dtype=slots.dtype)
    used = lay.slot_of_vertex >= 0
    out[:, used] = slots[:, lay.slot_of_vertex[used]]
    return out


def vertex_normals(points, topo: Topology, *, device=None):
    """Vertex normals and volume gradients (thesis §2.1.3, §2.3) at the welded vertices.

    Returns:
        ``(normals, gradients)``, float32 [F, vertex_count, 3] each: ``n_v = normalize(Σ n_t)`` and
        ``g_v = ∂Vol/∂v = 1/6 Σ n_t`` (cubic units per unit length).
    """
    from .kernels import normals as nk

    dev = resolve_device(device, points)
    frames = as_frames(points, topo.point_count)
    dt = device_topology(topo, dev)
    x = dt.upload(frames)
    n = wp.zeros(x.shape, dtype=wp.vec3, device=dev)
    g = wp.zeros(x.shape, dtype=wp.vec3, device=dev)
    wp.launch(nk.vertex_normals, dim=x.shape, inputs=[x, dt.incidence_offsets, dt.incidence_pairs],
              outputs=[n, g], device=dev)
    return _welded_rows(dt, n.numpy()), _welded_rows(dt, g.numpy())


def deformation_weights(reference_points, points, topo: Topology, *, measure: str = "frobenius",
                        weighting: str = "complement", device=None) -> np.ndarray:
    """Per-vertex deformation weights DGV (thesis Eq. 3.2–3.3, min–max normalised, then complemented).

    Args:
        reference_points: [V, 3] reference pose.
        points: [V, 3] or [F, V, 3] deformed frames.
        measure: ``"frobenius"`` (‖Q‖_F) or ``"strain"`` (‖QᵀQ − I‖_F).
        weighting: ``"complement"`` (1 − DGV) or ``"direct"`` (DGV).

    Returns:
        float32 [F, vertex_count] in [0, 1] (welded vertices; a vertex no triangle uses gets 0).
    """
    if measure not in ("frobenius", "strain") or weighting not in ("complement", "direct"):
        raise ValueError(f"bad measure {measure!r} or weighting {weighting!r}")
    dev = resolve_device(device, points)
    frames = as_frames(points, topo.point_count)
    ref = as_frames(reference_points, topo.point_count, name="reference_points")[:1]
    dt = device_topology(topo, dev)
    lay = dt.layout
    x, r = dt.upload(frames), dt.upload(ref)
    F = frames.shape[0]
    dg = wp.zeros((F, lay.triangle_slot_count), dtype=wp.float32, device=dev)
    count = wp.zeros(1, dtype=wp.int32, device=dev)
    code = dk.MEASURE_STRAIN if measure == "strain" else dk.MEASURE_FROBENIUS
    wp.launch(dk.triangle_deformation, dim=dg.shape,
              inputs=[r, r, x, 0, dt.triangle_slots, dt.triangle_of_slot, min_triangle_area(topo, ref[0]), code],
              outputs=[dg, count], device=dev)
    value = wp.zeros((F, lay.slot_count), dtype=wp.float32, device=dev)
    lo = wp.full(F, 1.0e30, dtype=wp.float32, device=dev)
    hi = wp.full(F, -1.0e30, dtype=wp.float32, device=dev)
    wp.launch(dk.vertex_deformation, dim=value.shape, inputs=[dg, dt.incidence_offsets, dt.incidence_triangle],
              outputs=[value, lo, hi], block_dim=BLOCK_DIM, device=dev)
    mask = wp.array((lay.vertex_of_slot >= 0).astype(np.float32), dtype=wp.float32, device=dev)
    weight = wp.zeros_like(value)
    wp.launch(dk.deformation_weights, dim=value.shape,
              inputs=[value, lo, hi, 1 if weighting == "complement" else 0, tol.deformation_range, mask], outputs=[weight], device=dev)
    return _welded_rows(dt, weight.numpy())
