"""Eq. 4.1 features: each triangle's mean deformation over the shot, accumulated chunk by chunk."""

from __future__ import annotations

import numpy as np

from ..mesh import Topology
from .vrg import _whole


class FeatureAccumulator:
    """Streamed Eq. 4.1: the per-triangle mean over frames of the DG measure against a fixed reference.

    Feed frame chunks with :meth:`add` (any chunk sizes, in any order); :meth:`mean` returns
    ``d`` float64 [T]. Only a float64 sum [T] and the reference metrics stay between chunks.

    Args:
        topo: the mesh topology.
        reference_points: [points, 3] (or [1, points, 3]) reference pose, input point order.
        measure: ``"frobenius"`` (‖Q‖_F, Eq. 3.2, the thesis) or ``"strain"`` (‖QᵀQ − I‖_F).
        device: Warp device for the measure kernels (default: the data's, else ``"cpu"``).
    """

    def __init__(self, topo: Topology, reference_points, *, measure: str = "frobenius", device=None):
        import warp as wp

        from ..geometry import as_frames, device_topology, min_triangle_area, resolve_device
        from ..kernels import deformation as dk

        if measure not in ("frobenius", "strain"):
            raise ValueError(f"measure must be 'frobenius' or 'strain', got {measure!r}")
        self.topo = topo
        self.device = resolve_device(device, reference_points)
        ref = as_frames(reference_points, topo.point_count, name="reference_points")
        if ref.shape[0] != 1:
            raise ValueError(f"reference_points must be one pose, got {ref.shape[0]} frames")
        self._dt = device_topology(topo, self.device)
        lay = self._dt.layout
        self._metric = wp.zeros(lay.triangle_slot_count, dtype=wp.vec4, device=self.device)
        wp.launch(dk.reference_metrics, dim=lay.triangle_slot_count,
                  inputs=[self._dt.upload(ref), self._dt.triangle_slots, self._dt.triangle_of_slot,
                          min_triangle_area(topo, ref[0])],
                  outputs=[self._metric], device=self.device)
        self._code = dk.MEASURE_STRAIN if measure == "strain" else dk.MEASURE_FROBENIUS
        real = lay.triangle_of_slot >= 0
        self._real_slots = np.flatnonzero(real)
        self._triangle = lay.triangle_of_slot[real]
        self._sum = np.zeros(topo.triangle_count, dtype=np.float64)
        self.frame_count = 0

    def add(self, frames) -> None:
        """Add the measures of ``frames`` ([points, 3] or [F, points, 3], input point order).

        Raises:
            ValueError: wrong shape, or NaN/Inf (naming the frame of the chunk).
        """
        import warp as wp

        from ..geometry import as_frames
        from ..kernels import deformation as dk

        arr = as_frames(frames, self.topo.point_count)
        dt = self._dt
        measure = wp.zeros((arr.shape[0], dt.layout.triangle_slot_count), dtype=wp.float32, device=self.device)
        wp.launch(dk.triangle_deformation_fixed, dim=measure.shape,
                  inputs=[dt.upload(arr), dt.triangle_slots, dt.triangle_of_slot, self._metric, self._code],
                  outputs=[measure], device=self.device)
        per_slot = measure.numpy()[:, self._real_slots].sum(axis=0, dtype=np.float64)
        np.add.at(self._sum, self._triangle, per_slot)
        self.frame_count += arr.shape[0]

    def mean(self) -> np.ndarray:
        """``d`` float64 [T], Eq. 4.1. Raises ValueError before any frame was added."""
        if self.frame_count == 0:
            raise ValueError("no frames were added: Eq. 4.1 needs at least one frame")
        return self._sum / self.frame_count


def mean_deformation(reference_points, points, topo: Topology, *, measure: str = "frobenius",
                     chunk_frames: int = 16, device=None) -> np.ndarray:
    """Eq. 4.1 over ``points`` ([F, points, 3] array, or an iterable of such chunks), ``chunk_frames``
    frames at a time. Returns float64 [T]."""
    chunk_frames = _whole(chunk_frames, "chunk_frames", 1)
    acc = FeatureAccumulator(topo, reference_points, measure=measure, device=device)
    chunks = [points] if isinstance(points, np.ndarray) or hasattr(points, "numpy") else points
    for chunk in chunks:
        arr = chunk.numpy() if hasattr(chunk, "numpy") else np.asarray(chunk)
        arr = arr[None] if arr.ndim == 2 else arr
        for start in range(0, arr.shape[0], chunk_frames):
            acc.add(arr[start:start + chunk_frames])
    return acc.mean()
