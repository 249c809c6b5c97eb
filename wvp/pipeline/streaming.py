"""Streaming one mesh: read chunks ahead, correct them on workers, write them behind, in order."""

from __future__ import annotations

import os
import queue
import time
from concurrent.futures import Future
from dataclasses import replace

import numpy as np

from ..core.corrector import VolumeCorrector
from ..dispatch import correct_points
from ..geometry import signed_volume
from ..mesh import Topology
from .prepare import (
    _check_finite,
    _converged,
    _corner_normals_for,
    _max_abs,
    _mesh_topology,
    _normals_for,
    check_encloses_volume,
    convergence,
    float32_floor,
)
from .report import MeshReport

#: Frames per streamed chunk in correct_stage at most; with ``chunk_frames=None`` a chunk holds about
#: CHUNK_POINT_FRAMES point-frames, so memory stays bounded on dense meshes (the correction keeps a few
#: hundred bytes per point-frame of a chunk on the device: 76,802 points -> 19 frames, ~0.3 GB).
DEFAULT_CHUNK_FRAMES = 64


#: Extra chunks read ahead while a mesh's topology and correctors are built (then `workers + 1` ahead).
SETUP_READ_AHEAD = 2


#: GIL switch interval while correct_stage runs (see there).
SWITCH_INTERVAL_S = 5e-4


CHUNK_POINT_FRAMES = 1_500_000


def default_workers(device) -> int:
    """Chunks corrected concurrently: on the CPU one per core (up to 4; Warp's CPU kernels are serial and
    release the GIL), on a GPU or OpenCL device 1 (the device is shared; I/O overlaps anyway)."""
    name = "cpu" if device is None else str(device)
    if name.startswith("cpu"):
        return int(max(1, min(4, os.cpu_count() or 1)))
    return 1


def auto_chunk_frames(point_count: int, device=None) -> int:
    """Frames per chunk for a mesh of ``point_count`` points (1 .. DEFAULT_CHUNK_FRAMES); on CUDA 4× as many
    point-frames (device memory is not the limit there, and each chunk costs a graph launch, copies and
    read-backs: 19 -> 128 frames took the 1,000-frame 128×600 cache from 3.4 to 2.8 s on an H200)."""
    budget = CHUNK_POINT_FRAMES * (4 if str(device or "").startswith("cuda") else 1)
    return int(max(1, min(DEFAULT_CHUNK_FRAMES, budget // max(int(point_count), 1))))


def _timed_read(reader, src, time_codes):
    """``reader.read(src, time_codes)`` and the seconds it took."""
    t0 = time.perf_counter()
    points = reader.read(src, time_codes)
    return points, time.perf_counter() - t0


def _settle(futures) -> None:
    """Cancel and wait for every future, dropping its outcome (the error being raised is the one to
    report; a cancelled future's CancelledError is a BaseException and must not replace it)."""
    from concurrent.futures import CancelledError

    for fut in futures:
        if fut is None:
            continue
        fut.cancel()
        try:
            fut.result()
        except (Exception, CancelledError):  # noqa: BLE001, S112 - the error in flight is the one to report
            continue


def _correct_mesh_streamed(
    io,
    reader,
    writer,
    src,
    pools,
    totals,
    *,
    settings,
    device,
    mask,
    weld,
    strict,
    normals,
    chunk_frames,
    progress,
    prepared=None,
    clusters_from=None,
) -> MeshReport:
    """Correct one mesh chunk by chunk with ``settings`` on ``device`` (``mask``: per-point weights or
    None). ``prepared``: ``(first frame, its read time, topology or the ValueError of``
    :func:`_mesh_topology` ``)`` when the caller has already read and built them. A frame counts as
    converged at ``settings.tolerance`` (the report). ``clusters_from``: ``method="local"``, the entries of a
    clusters file (:func:`wvp.cluster.read_clusters`); a mesh not in it gets the clusters of its whole shot
    (:func:`_shot_clusters`)."""
    times = np.asarray(src.time_codes, dtype=np.float64)
    reference, tolerance = settings.reference, settings.tolerance
    mr = MeshReport(
        path=src.path,
        point_count=src.point_count,
        face_count=len(src.face_vertex_counts),
        rest_source=src.rest_source,
        rest_time_code=src.rest_time_code,
        skinned=src.skinned,
        chunk_frames=int(chunk_frames),
    )
    timings = {"read": 0.0, "correct": 0.0, "write": 0.0, "normals": 0.0}
    mr.timings = timings

    def timed_read(tc):
        return _timed_read(reader, src, tc)

    if prepared is None:
        first, dt = timed_read(times[:1])
    else:
        first, dt, prepared_topology = prepared
    timings["read"] += dt
    # Start reading ahead now: the reader works while the topology and the correctors are built. A skipped
    # mesh just drops what was read.
    read_pool, workers = pools["read"], pools["workers"]
    chunks = [times[i : i + chunk_frames] for i in range(0, len(times), chunk_frames)]
    # Deeper while setting up (SETUP_READ_AHEAD more chunks), then `workers + 1` chunks ahead.
    reads = [read_pool.submit(timed_read, chunks[k])
             for k in range(min(len(chunks), workers + 1 + SETUP_READ_AHEAD))]
    rest = src.rest_points if src.rest_points is not None else first[0]
    try:
        setup = _mesh_topology(src, weld=weld, strict=strict) if prepared is None else prepared_topology
        if isinstance(setup, ValueError):
            raise setup
        topo, winding = setup
        check_encloses_volume(rest, topo)
    except ValueError as exc:
        for fut in reads:
            fut.cancel()
        if strict:
            raise io.UsdPipelineError(f"{reader.path}: prim {src.path} cannot be corrected: {exc}") from None
        mr.status, mr.reason = "skipped", str(exc)
        return mr
    mr.shell_count = int(topo.shell_count)
    mr.open_shells = list(topo.open_shells)
    mr.welded_point_count = int(topo.welded_point_count)
    mr.reoriented_shells = list(winding.reoriented_shells)
    mr.flipped_faces = [int(f) for f in winding.flipped_faces]
    rest_volume = np.asarray(signed_volume(np.asarray(rest, dtype=np.float64), topo)).reshape(-1)
    mr.inside_out_shells = [int(k) for k in np.flatnonzero(rest_volume < 0)]

    authored = src.authored_time_codes if src.authored_time_codes is not None else times
    # the deformation reference frame, when a time code was given: any authored sample of the shot
    ref_frame = None
    if reference not in (None, "rest", "previous"):
        match = io.select_authored(authored, [io.FrameRange(float(reference), float(reference))])
        if not match.size:
            raise io.UsdPipelineError(
                f"{reader.path}: prim {src.path}: --reference time code {float(reference)!r} is not an "
                f"authored time sample ({float(authored[0])!r} .. {float(authored[-1])!r})")
        ref_frame, dt = timed_read(match[:1])
        timings["read"] += dt
    weld_map = topo.weld_map if weld else None
    # the unwelded triangulation the normals are computed on, built once for every chunk
    normals_topology = None
    corner_normals = _corner_normals_for(src, normals)
    if src.normals is not None and normals == "recompute" and corner_normals is None:
        normals_topology = Topology.from_faces(src.face_vertex_counts, src.face_vertex_indices,
                                               orientation=src.orientation, point_count=src.point_count)

    clusters = None
    if settings.method == "local":
        clusters = _local_clusters(io, reader, writer, src, mr, topo, rest, settings, authored, timed_read, timings,
                                   chunk_frames, device, clusters_from)
    correct_chunk = _chunk_corrector(topo, rest, settings, ref_frame=ref_frame, mask=mask, device=device,
                                     workers=pools["workers"], chunk_frames=chunk_frames, src=src, normals=normals,
                                     weld_map=weld_map, normals_topology=normals_topology,
                                     corner_normals=corner_normals, clusters=clusters,
                                     step_weights=getattr(writer, "display", None) == "weight")

    stream = _run_chunks(io, reader, writer, src, pools, mr, chunks=chunks, reads=reads, times=times,
                         authored=authored, reference=reference, ref_frame=ref_frame, tolerance=tolerance,
                         rest=rest, topo=topo, strict=strict, progress=progress, timed_read=timed_read,
                         correct_chunk=correct_chunk)
    if mr.status != "corrected":
        writer.discard_mesh(src)
        return mr
    _summarise(mr, stream, times=times, rest=rest, topo=topo, tolerance=tolerance)
    for key in ("read", "correct", "write"):
        totals[key] += timings[key]
    return mr


def _chunk_corrector(topo, rest, settings, *, ref_frame, mask, device, workers, chunk_frames, src, normals,
                     weld_map, normals_topology, corner_normals, clusters=None, step_weights=False):
    """``correct_chunk(chunk, pts, lead)`` for one mesh: corrects a chunk's points [n, V, 3] (``lead``: the
    frame before it, or None) on a correction worker and computes its normals; returns ``(result, skip,
    points, normals, max |coordinate|, correct seconds, normals seconds)``. ``clusters``: the mesh's, for
    ``method="local"``; ``step_weights``: the results carry the local method's step weights (a QC layer
    showing them)."""
    reference = settings.reference
    # Warp devices: each correction worker keeps one VolumeCorrector for this mesh (buffers allocated
    # once, reused chunk after chunk; the device layout is shared). OpenCL goes through correct_points
    # with a lead frame. They are built here, on the calling thread: their set-up launches tiled kernels,
    # which Warp's CPU backend cannot run from two threads at once.
    warp_device = not str(device or "").startswith("opencl")
    free_correctors: queue.SimpleQueue = queue.SimpleQueue()
    if warp_device:
        reference_points = ref_frame[0] if ref_frame is not None else None
        for _ in range(workers):
            free_correctors.put(VolumeCorrector(topo, rest, settings=settings, reference_points=reference_points,
                                                mask=mask, device=device, max_frames=chunk_frames, clusters=clusters,
                                                step_weights=step_weights))

    def correct_chunk(chunk, pts, lead):
        """Runs on a correction worker: correct one chunk (with the frame before it) and its normals.
        Errors name the chunk's authored time codes; NaN/Inf points also the time code and point."""
        try:
            return correct_chunk_at(pts, lead, chunk)
        except ValueError as exc:
            if str(exc).startswith("time code"):
                raise
            error = exc
        # The correction refuses NaN/Inf input before any work (as_frames), naming only the frame of the
        # batch; find the time code and point only then, so a chunk is scanned for them once, not twice.
        _check_finite(chunk, pts)
        raise ValueError(f"time codes {float(chunk[0])!r}..{float(chunk[-1])!r}: {error}") from None

    def correct_chunk_at(pts, lead, chunk):
        t0 = time.perf_counter()
        if warp_device:
            corrector = free_correctors.get()  # exclusive while this chunk runs
            try:
                res = corrector.correct(pts, previous_frame=lead if reference == "previous" else None)
            finally:
                free_correctors.put(corrector)
            skip = 0
        else:
            batch = pts if lead is None else np.concatenate([lead[None], pts])
            # threads=1: the stage already runs one correction worker per core over chunks; a frame
            # reference is the lead frame, index 0 of the batch
            chunk_settings = replace(settings, reference=0) if settings.fixed_reference else settings
            res = correct_points(batch, topo, settings=chunk_settings, rest_points=rest, mask=mask, device=device,
                                 threads=1)
            skip = 0 if lead is None else 1
        out_pts = np.asarray(res.points, dtype=np.float32)[skip:]
        # the chunk's max |coordinate| (the float32 floor's scale), here on the worker rather than on the
        # thread that hands chunks on
        chunk_max_abs = _max_abs(out_pts)
        t1 = time.perf_counter()
        nrm = _normals_for(src, out_pts, normals, weld_map=weld_map, topology=normals_topology,
                           corner_normals=corner_normals)
        return res, skip, out_pts, nrm, chunk_max_abs, t1 - t0, time.perf_counter() - t1

    return correct_chunk


def _run_chunks(io, reader, writer, src, pools, mr, *, chunks, reads, times, authored, reference, ref_frame,
                tolerance, rest, topo, strict, progress, timed_read, correct_chunk) -> dict:
    """Read, correct and write ``chunks`` (time codes) of ``src`` through ``pools``, in order; ``reads``:
    the futures of the chunks already being read. A chunk's ValueError skips the mesh (``mr.status``;
    raised with ``strict``). Returns the per-frame results :func:`_summarise` reports."""
    timings = mr.timings
    read_pool, workers = pools["read"], pools["workers"]
    # Pipeline: one reader thread keeps `workers` chunks read ahead, `workers` threads correct chunks
    # concurrently (Warp CPU kernels release the GIL, so two chunks use two cores), one writer thread
    # authors finished chunks in order. At most ~2 * workers + SETUP_READ_AHEAD chunks are in memory at once.
    write_pool, correct_pool = pools["write"], pools["correct"]
    inflight: list = []  # (chunk, future) in chunk order
    pending_write = None
    written_frames = 0
    previous_last = None
    if reference == "previous":
        # the pose-to-pose reference of the first frame is the authored INPUT frame before it, as in a
        # run over the whole shot (so -f pieces give the frames of the whole run)
        earlier = authored[authored < times[0]]
        if earlier.size:
            previous_last, dt = timed_read(earlier[-1:])
            previous_last = previous_last[0]
            timings["read"] += dt
    before, after, iters, converged, stop_floors = [], [], [], [], []
    frame_error = []  # [n] worst relative error over shells, per frame
    shell_error = np.zeros(topo.shell_count)  # worst relative error per shell over the frames
    max_abs = [_max_abs(rest)]
    degenerate = 0
    begun = False

    def finish_oldest():
        nonlocal pending_write, written_frames, degenerate, begun
        chunk, fut = inflight.pop(0)
        res, skip, out_pts, nrm, chunk_max_abs, dt_correct, dt_normals = fut.result()
        timings["correct"] += dt_correct
        timings["normals"] += dt_normals
        for name, value in getattr(res, "timings", {}).items():
            timings["core_" + name] = timings.get("core_" + name, 0.0) + float(value)
        before.append(np.asarray(res.volume_before)[skip:].sum(axis=1))
        after.append(np.asarray(res.volume_after)[skip:].sum(axis=1))
        iters.append(np.asarray(res.iterations)[skip:])
        stop_floors.append(np.asarray(res.float32_floor).max(axis=1)[skip:])
        converged.append(_converged(res, skip, tolerance))
        if res.cluster_volume_after is not None:
            mr.cluster_target = res.cluster_target_volume
            mr.cluster_frames.extend(zip(res.cluster_volume_before[skip:], res.cluster_volume_after[skip:],
                                         res.cluster_assigned_volume[skip:]))
        target = np.asarray(res.target_volume, dtype=np.float64).reshape(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.abs(np.asarray(res.volume_after, dtype=np.float64)[skip:] / target - 1.0)
        rel = np.where(np.isfinite(rel), rel, np.inf)
        frame_error.append(rel.max(axis=1))
        np.maximum(shell_error, rel.max(axis=0), out=shell_error)
        max_abs[0] = max(max_abs[0], chunk_max_abs)
        degenerate = max(degenerate, int(getattr(res, "degenerate_triangles", 0)))
        mr.volume_target = float(np.sum(res.target_volume))
        if pending_write is not None:
            timings["write"] += pending_write.result()
        if not begun:
            writer.begin_mesh(src)
            begun = True
        pending_write = write_pool.submit(_timed_write, writer, src, chunk, out_pts, nrm,
                                          None if res.step_weights is None else res.step_weights[skip:])
        written_frames += len(chunk)
        if progress is not None:
            progress(src.path, written_frames, len(times))

    try:
        try:
            for k, chunk in enumerate(chunks):
                pts, dt = reads[k].result()
                reads[k] = None  # release the buffer once handed on
                timings["read"] += dt
                if len(reads) < len(chunks) and len(reads) <= k + workers + 1:
                    reads.append(read_pool.submit(timed_read, chunks[len(reads)]))
                lead = None
                if reference == "previous" and previous_last is not None:
                    lead = previous_last  # the previous INPUT frame: chunks stay independent
                elif ref_frame is not None:
                    lead = ref_frame[0]
                previous_last = pts[-1]
                inflight.append((chunk, correct_pool.submit(correct_chunk, chunk, pts, lead)))
                while len(inflight) >= workers:
                    finish_oldest()
            while inflight:
                finish_oldest()
        except ValueError as exc:  # the message names the authored time code(s)
            if strict:
                raise io.UsdPipelineError(f"{reader.path}: prim {src.path} cannot be corrected: {exc}") from None
            mr.status, mr.reason = "skipped", str(exc)
        if pending_write is not None:
            timings["write"] += pending_write.result()
            pending_write = None
    finally:
        # on an error: let running chunks and the last write end before the layer is touched again
        _settle([fut for _, fut in inflight] + reads + [pending_write])
    return {"before": before, "after": after, "iterations": iters, "converged": converged,
            "stop_floors": stop_floors, "frame_error": frame_error, "shell_error": shell_error,
            "max_abs": max_abs[0], "degenerate": degenerate}


def _summarise(mr, stream, *, times, rest, topo, tolerance) -> None:
    """Fill ``mr`` from the per-frame results of :func:`_run_chunks`: worst error, float32 floor, convergence,
    volumes, iterations."""
    mr.tolerance = float(tolerance)
    floors = float32_floor(rest, topo, max_abs_coordinate=stream["max_abs"])
    errors = np.concatenate(stream["frame_error"])
    worst = int(np.argmax(errors))
    mr.worst_relative_error = float(errors[worst])
    mr.worst_time_code = float(times[worst])
    mr.float32_floor = float(np.max(floors))
    mr.max_abs_coordinate = stream["max_abs"]
    mr.mesh_converged = bool(np.all(convergence(stream["shell_error"], floors, mr.tolerance)))
    mr.time_codes = [float(t) for t in times]
    mr.volume_before = [float(v) for v in np.concatenate(stream["before"])]
    mr.volume_after = [float(v) for v in np.concatenate(stream["after"])]
    mr.iterations = [int(i) for i in np.concatenate(stream["iterations"])]
    mr.stop_floors = [float(v) for v in np.concatenate(stream["stop_floors"])]
    mr.converged = [bool(c) for c in np.concatenate(stream["converged"])]
    mr.degenerate_triangles = stream["degenerate"]


class _CallerExecutor:
    """Executor interface that runs the call at once on the calling thread (futures come back done)."""

    def submit(self, fn, *args, **kwargs) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except (ValueError, RuntimeError) as exc:  # handed to whoever reads the future; others propagate
            fut.set_exception(exc)
        return fut

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        return None


def _shot_clusters(io, reader, src, topo, rest, settings, authored, timed_read, timings, chunk_frames, device,
                   clusters_from):
    """The mesh's clusters for ``method="local"``, once per mesh: from the clusters file's entry for the prim
    (checked against the mesh), else Eq. 4.1 streamed over every authored sample of the shot (not only the
    frames being corrected, so that farm chunks agree with the whole) against the shot's rest pose."""
    from .. import cluster as cl

    entry = (clusters_from or {}).get(src.path)
    if entry is not None:
        if int(entry["triangle_count"]) != topo.triangle_count:
            raise io.UsdPipelineError(
                f"{reader.path}: prim {src.path}: the clusters file has {entry['triangle_count']} triangles, the "
                f"mesh {topo.triangle_count} (written for another mesh or --no-weld setting?)")
        return cl.clusters_from_labels(topo, rest, entry["labels"], seeds=entry["seeds"], values=entry["values"],
                                       rounds=entry["rounds"], stop=entry["stop"])
    acc = cl.FeatureAccumulator(topo, rest, measure=settings.deformation_measure, device=device)
    for start in range(0, len(authored), chunk_frames):
        pts, dt = timed_read(np.asarray(authored[start:start + chunk_frames], dtype=np.float64))
        timings["read"] += dt
        acc.add(pts)
    try:
        return cl.build_clusters(topo, rest, acc.mean(), clusters=settings.clusters, seeding=settings.seeding,
                                 cluster_seed=settings.cluster_seed, enclaves=settings.enclaves)
    except ValueError as exc:
        raise io.UsdPipelineError(f"{reader.path}: prim {src.path}: {exc}") from None


def _local_clusters(io, reader, writer, src, mr, topo, rest, settings, authored, timed_read, timings, chunk_frames,
                    device, clusters_from):
    """``method="local"``: the mesh's clusters (:func:`_shot_clusters`), recorded in its report ``mr`` and
    handed to a QC layer that shows them; OpenCL is refused."""
    if str(device or "").startswith("opencl"):
        raise io.UsdPipelineError("method local is not implemented on the OpenCL backend: use a Warp device "
                                  "(--device cpu or cuda)")
    clusters = _shot_clusters(io, reader, src, topo, rest, settings, authored, timed_read, timings, chunk_frames,
                              device, clusters_from)
    mr.clusters = clusters
    mr.face_labels = _face_labels(topo, clusters)
    if hasattr(writer, "set_face_labels"):  # a QC layer showing the clusters
        writer.set_face_labels(src, mr.face_labels)
    return clusters


def _face_labels(topo, clusters) -> np.ndarray:
    """int32 [faces]: the cluster of each authored face, that of its first triangle (-1: no triangle)."""
    labels = np.full(topo.face_count, -1, dtype=np.int32)
    first = np.unique(topo.triangle_face, return_index=True)
    labels[first[0]] = clusters.labels[first[1]]
    return labels


def _timed_write(writer, src, chunk, points, normals, weights=None) -> float:
    t0 = time.perf_counter()
    writer.write_frames(src, chunk, points, normals)
    if weights is not None and hasattr(writer, "write_weights"):  # a QC layer showing the step weights
        writer.write_weights(src, chunk, weights)
    return time.perf_counter() - t0
