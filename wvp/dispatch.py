"""Backend dispatch: :func:`correct_points` runs on a Warp device (:mod:`wvp.core`) or OpenCL (:mod:`wvp.opencl`).

The one place that chooses a backend: ``device`` names ``"opencl[:P:D]"`` -> :mod:`wvp.opencl` (loaded, with
pyopencl, only then); anything else -> one :class:`wvp.core.corrector.VolumeCorrector` per CPU core (or one
on CUDA) over independent chunks.
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .core.corrector import CorrectionResult, VolumeCorrector
from .core.settings import CorrectionSettings
from .geometry import as_frames, resolve_device
from .mesh import Topology

__all__ = ["correct_points"]


def _check_count(name: str, value) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


def correct_points(points, topo: Topology, *, settings: CorrectionSettings | None = None, rest_points=None,
                   mask=None, device=None, chunk_frames: int | None = None, threads: int | None = None,
                   progress=None, **options) -> CorrectionResult:
    """Restore every shell's rest volume in every frame.

    Args:
        points: [V, 3] or [F, V, 3] float positions (NumPy or Warp), input point order.
        topo: the mesh topology (:meth:`wvp.Topology.from_faces`).
        settings: the :class:`CorrectionSettings` (method, mode, reference, iterations, tolerance,
            deformation measure and weighting); ``options`` replace single fields of it, e.g.
            ``method="deformation"``. A numeric ``reference`` is a frame index into ``points``.
        rest_points: [V, 3] rest pose (default: the first frame).
        mask: optional [V] weights in [0, 1] (0 = pinned).
        device: ``"cpu"``, ``"cuda[:N]"``, ``"opencl[:P:D]"``; default: the data's device, else cpu.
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
    settings = CorrectionSettings.build(settings, **options)
    if isinstance(device, str) and device.startswith("opencl"):
        from . import opencl

        return opencl.correct_points(points, topo, settings=settings, rest_points=rest_points, mask=mask,
                                     device=device, chunk_frames=chunk_frames, progress=progress)
    if not isinstance(topo, Topology):
        raise ValueError(f"topo must be a wvp.Topology, got {type(topo).__name__}")  # noqa: TRY004
    _check_count("chunk_frames", chunk_frames)
    _check_count("threads", threads)
    dev = resolve_device(device, points)
    t0 = time.perf_counter()
    frames = as_frames(points, topo.point_count)
    rest = frames[0] if rest_points is None else as_frames(rest_points, topo.point_count, name="rest_points")[0]
    F = frames.shape[0]
    ref_points = None
    if settings.fixed_reference:
        if not (float(settings.reference).is_integer() and 0 <= int(settings.reference) < F):
            raise ValueError(f"reference frame {settings.reference} is outside the {F} frames given")
        ref_points = frames[int(settings.reference)]
    cuda = dev.startswith("cuda")
    # Warp runs CPU kernels on one thread but releases the GIL while they run: chunks are independent
    # (the pose-to-pose reference of a chunk's first frame is the previous *input* frame), so CPU workers
    # correct different chunks at once. One worker on CUDA, where one launch already fills the device.
    # Paper mode's kernels use tile reductions, which Warp's CPU backend cannot run from two threads.
    workers = 1 if cuda or settings.mode == "paper" else int(threads or os.cpu_count() or 1)
    workers = max(1, min(workers, F))
    chunk = int(chunk_frames or min(256 if cuda else 64, -(-F // workers)))
    chunk = max(1, min(chunk, F))
    starts = list(range(0, F, chunk))
    workers = min(workers, len(starts))
    clusters = None
    if settings.method == "local":  # once per mesh, from the whole shot; every chunk shares them
        from .cluster import shot_clusters

        clusters = shot_clusters(topo, ref_points if ref_points is not None else rest, frames, settings=settings,
                                 device=dev)
    # a corrector that runs one chunk skips what pays off only over several: page-locked staging and a CUDA graph
    repeated = len(starts) > workers
    correctors = [VolumeCorrector(topo, rest, settings=settings, reference_points=ref_points, mask=mask,
                                  device=dev, max_frames=chunk, clusters=clusters, pinned=repeated,
                                  cuda_graph=repeated) for _ in range(workers)]
    timings = {"upload": 0.0, "setup": time.perf_counter() - t0, "iterate": 0.0, "download": 0.0}
    out = np.empty_like(frames) if len(starts) > 1 else None  # one chunk: its own array is the result, uncopied
    before, after = np.empty((F, topo.shell_count)), np.empty((F, topo.shell_count))
    iters = np.zeros(F, dtype=np.int32)
    k = clusters.count if clusters is not None else 0
    cluster_before, cluster_after, cluster_assigned = np.empty((F, k)), np.empty((F, k)), np.empty((F, k))
    floor = np.zeros((F, topo.shell_count))
    lock = threading.Lock()
    done = [0]

    def run(worker: VolumeCorrector, chunk_starts):
        nonlocal out
        spent = {"upload": 0.0, "iterate": 0.0, "download": 0.0}
        for start in chunk_starts:
            stop = min(start + chunk, F)
            part = worker.correct(frames[start:stop], previous_frame=frames[start - 1] if start > 0 else None)
            if out is None:
                out = part.points
            else:
                out[start:stop] = part.points
            before[start:stop], after[start:stop], iters[start:stop] = (
                part.volume_before, part.volume_after, part.iterations)
            if clusters is not None:
                cluster_before[start:stop], cluster_after[start:stop], cluster_assigned[start:stop] = (
                    part.cluster_volume_before, part.cluster_volume_after, part.cluster_assigned_volume)
            floor[start:stop] = part.float32_floor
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
        run(correctors[0], starts)
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for future in [pool.submit(run, c, starts[k::workers]) for k, c in enumerate(correctors)]:
                future.result()
    degenerate = correctors[0].degenerate_triangles + sum(int(c.degenerate_count.numpy()[0]) for c in correctors)
    return CorrectionResult(
        points=out, volume_before=before, volume_after=after, target_volume=correctors[0].target_volume.copy(),
        iterations=iters, float32_floor=floor, open_shells=topo.open_shells, degenerate_triangles=degenerate, timings=timings,
        settings=settings, device=dev,
        **({"clusters": clusters, "cluster_volume_before": cluster_before, "cluster_volume_after": cluster_after,
            "cluster_assigned_volume": cluster_assigned,
            "cluster_target_volume": correctors[0].schedule.rest_cluster_volume.copy()} if clusters is not None
           else {}),
    )
