"""Stage correction: correct_stage opens the input and the output, runs every mesh, writes the report."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..core.settings import CorrectionSettings
from .animation import _usd
from .prepare import _mesh_topology
from .report import MeshReport, Report, _mesh_notes
from .streaming import (
    SWITCH_INTERVAL_S,
    _CallerExecutor,
    _correct_mesh_streamed,
    _shot_clusters,
    _timed_read,
    auto_chunk_frames,
    default_workers,
)


# ---- the streamed stage correction ----------------------------------------------------------------
def effective_options(*, settings: CorrectionSettings, device, mask, frames, **pipeline_options) -> dict:
    """Every option a stage correction runs with, defaults resolved to their values (the report's
    ``options``): the fields of ``settings`` (also recorded whole under ``correction``), ``device`` (None
    is the CPU: host data). The DG measure and weighting are None with the global method, which does not
    use them."""
    measure, weighting = settings.deformation_measure, settings.deformation_weighting
    if not settings.deformation_weights:
        measure = weighting = None
    if isinstance(mask, str):
        mask = [m.strip() for m in mask.split(",") if m.strip()]
    if frames is not None and not isinstance(frames, str):
        frames = [float(t) for t in np.asarray(frames, dtype=np.float64).ravel()]
    reference = settings.reference
    return {
        "method": settings.method,
        "mode": settings.mode,
        "reference": reference if reference in ("rest", "previous") else float(reference),
        "iterations": settings.iterations,
        "tolerance": settings.tolerance,
        "deformation_measure": measure,
        "deformation_weighting": weighting,
        "correction": settings.to_dict(),
        "device": "cpu" if device is None else str(device),
        "mask": None if mask is None else [str(m) for m in mask],
        "frames": frames,
        **pipeline_options,
    }


ProgressCallback = Callable[[str, int, int], None]


def correct_stage(
    stage_or_path,
    out=None,
    *,
    layer=None,
    mask=None,
    exclude=None,
    weights=None,
    prefix=None,
    qc: bool | str = False,
    frames=None,
    settings: CorrectionSettings | None = None,
    device=None,
    weld: bool = True,
    normals: str = "recompute",
    flatten: bool = False,
    source_path: str = "as-given",
    strict: bool = False,
    report_path=None,
    chunk_frames: int | None = None,
    workers: int | None = None,
    progress: ProgressCallback | None = None,
    log: Callable[[str], None] | None = None,
    rest=None,
    layer_only: bool = False,
    clusters_from=None,
    **options,
) -> Report:
    """Correct every animated mesh of ``stage_or_path`` and write ``out`` (what ``wvp correct`` runs) or
    author the result into ``layer``.

    ``stage_or_path``: a file path, an Ar identifier, an ``Sdf.Layer`` or a ``Usd.Stage`` (in memory or
    opened; skinning is baked on a stage of wvp's own that shares its layers, see
    :func:`wvp.usd.open_source`). ``out``: write ``OUT.usda`` + ``OUT.wvp.usdc`` (a stage's root layer
    must then be a file). Without ``out``, the corrected samples (and the inert skeleton binding of
    skinned meshes) are authored into ``layer``, by default the stage's edit target: an ``Sdf.Layer`` that
    is not the stage's root layer (the stage is read with ``layer`` muted, so a loop that corrects one
    frame a call into the same layer reads the input each time and gives the batch's samples bit for bit).
    ``mask``: prim paths; a Mesh is itself, any other prim the animated meshes beneath it; ``exclude``
    the opposite. ``weights``: a per-point primvar name (``wvp:weight`` or ``primvars:wvp:weight``, or
    any painted map) in [0, 1], read on each mesh as its correction mask (0: the point does not move).
    ``prefix``: ``["SRC=DST", ...]`` moves the override's prim paths (``Sdf.Path.ReplacePrefix``).
    ``qc``: also author ``primvars:wvp:displacement`` and a ``primvars:displayColor`` heat map
    (:class:`wvp.usd.QcWriter`; files: in ``OUT.wvp.qc.usdc``); ``qc="cluster"`` (``method="local"``): the
    cluster of every face, ``primvars:wvp:cluster``, and its ``displayColor`` instead (``"displacement"`` is
    ``True``).

    Frames stream through in chunks of ``chunk_frames`` (None: :func:`auto_chunk_frames` per mesh): one
    thread reads ahead, ``workers`` threads correct chunks concurrently (None: :func:`default_workers`),
    one thread writes finished chunks in order. ``settings``: the :class:`wvp.CorrectionSettings`
    (``options`` replace single fields of it, e.g. ``method="deformation"``); a numeric ``reference`` is a
    time code whose input frame is the deformation reference. ``device`` is that of
    :func:`wvp.correct_points`, or a callable returning
    the device string, called once the stage is open and the first mesh's topology built (``wvp correct``
    starts CUDA meanwhile). ``source_path``: how OUT names the input in its sublayers
    (:data:`SOURCE_PATH_MODES`; default ``as-given``). A mesh that cannot be corrected is skipped and reported (``strict``: raised,
    nothing written). ``progress(path, done, total)`` is called after each chunk. Returns a
    :class:`Report`; ``report_path`` also writes it as JSON.

    ``frames`` selects authored time samples (a FrameSpec, see :class:`wvp.usd.StageReader`); the rest
    pose, and so the target volume, is the shot's whatever ``frames`` says: the bind pose of a skinned
    mesh, else ``rest`` (a time code), else the authored default, else the first authored sample. At the
    authored times not corrected the composed output shows the input unchanged.

    Outputs: one run per output at a time (an OS lock, :class:`wvp.outputs.OutputLock`), temporary files
    removed on any error or interrupt and left-overs of killed runs removed by the next, OUT and its layer
    replaced together or not at all; ``report_path`` must differ from every input and output.
    After correcting, each mesh's worst relative volume error is compared with the tolerance and with
    the float32 floor (:func:`convergence`): a mesh that did not converge is a warning and
    ``converged = False`` in its report (``strict``: an error, nothing written).

    ``clusters_from``: ``method="local"``, a clusters file (``wvp cluster``, :mod:`wvp.cluster.files`) or its
    read entries: the meshes it names use those clusters (farm chunks then agree with the whole); any other
    mesh gets the clusters of its whole shot.

    ``layer_only``: write only the override layer, at ``out`` (a farm chunk job: ``wvp correct IN -f
    1001:1250 --layer-only -o shot.1001-1250.wvp.usdc``), with a description of its source, options and
    frames that ``wvp merge`` (:func:`wvp.farm.merge`) checks and stitches.

    Raises:
        wvp.usd.UsdPipelineError: input/output problems (missing prim, empty range, refusing to write
            over the input, changing point count ...), and with ``strict`` any mesh that cannot be corrected.
    """
    from contextlib import nullcontext

    from .. import outputs

    settings = CorrectionSettings.build(settings, **options)
    t_start = time.perf_counter()
    if out is None:
        lock = nullcontext()
    else:
        given = [stage_or_path] if isinstance(stage_or_path, (str, os.PathLike)) else []
        _check_report_path(report_path, [*given, out, _usd().override_path_for(out)])
        lock = outputs.OutputLock(out)
    with lock:
        if out is not None:
            outputs.remove_stale(out)
        return _correct_stage_locked(
            stage_or_path, out, t_start=t_start, layer=layer, mask=mask, exclude=exclude, weights=weights,
            prefix=prefix, qc=qc, frames=frames, settings=settings, device=device, weld=weld,
            normals=normals, flatten=flatten, source_path=source_path, strict=strict, report_path=report_path,
            chunk_frames=chunk_frames, workers=workers, progress=progress, log=log, rest=rest,
            layer_only=layer_only, clusters_from=_cluster_entries(clusters_from, settings),
        )


def _display(qc) -> str | None:
    """What ``correct_stage``'s ``qc`` shows: a display name as given, ``"displacement"`` for True, else None."""
    return (qc if isinstance(qc, str) else "displacement") if qc else None


#: The CorrectionSettings fields that decide the local method's clusters (``cluster_seed`` only with
#: ``seeding="random"``; ``mode`` decides whether enclaves are merged): a clusters file must have been computed
#: with this run's.
CLUSTER_FIELDS = ("clusters", "seeding", "cluster_seed", "deformation_measure", "mode")


def _cluster_entries(clusters_from, settings: CorrectionSettings) -> tuple:
    """``(file name or None, entries or None)`` of ``correct_stage``'s ``clusters_from``: a clusters file is
    read here, before anything is written (a dict is taken as read entries). With ``method="local"`` a file
    that records other :data:`CLUSTER_FIELDS` than ``settings`` is refused (its clusters would not be this
    run's, so chunks would not agree with the whole)."""
    if clusters_from is None or isinstance(clusters_from, dict):
        return None, clusters_from
    from ..cluster import read_clusters_file

    try:
        doc = read_clusters_file(clusters_from)
    except ValueError as exc:
        raise _usd().UsdPipelineError(str(exc)) from None
    recorded = doc["settings"]
    if settings.method == "local" and recorded is not None:
        wanted = settings.to_dict()
        for name in CLUSTER_FIELDS:
            if name == "cluster_seed" and wanted["seeding"] != "random":
                continue
            if recorded.get(name) != wanted[name]:
                raise _usd().UsdPipelineError(
                    f"--clusters-from {clusters_from}: computed with {name} {recorded.get(name)!r}, this run uses "
                    f"{wanted[name]!r}: run wvp cluster with this run's local settings")
    return str(clusters_from), doc["meshes"]


def _check_report_path(report_path, others) -> None:
    """Refuse a ``report_path`` that is one of ``others`` (inputs, outputs) or a directory."""
    if report_path is None:
        return
    real = os.path.realpath(report_path)
    for other in others:
        if real == os.path.realpath(other):
            raise _usd().UsdPipelineError(
                f"--report {report_path}: is {other}, an input or output of this run; choose another file"
            )
    if os.path.isdir(report_path):
        raise _usd().UsdPipelineError(f"--report {report_path}: is a directory")


def _correct_stage_locked(
    stage_or_path, out, *, t_start, layer, mask, exclude, weights, prefix, qc, frames, settings, device, weld, normals,
    flatten, source_path, strict, report_path, chunk_frames, workers, progress, log, rest, layer_only, clusters_from,
) -> Report:
    """:func:`correct_stage` once the output's lock is held."""
    io = _usd()
    log = log or (lambda msg: None)
    reader, writer, mesh_weights = _open_stage_and_writer(
        io, stage_or_path, out, layer=layer, mask=mask, exclude=exclude, frames=frames, flatten=flatten,
        normals=normals, prefix=prefix, qc=qc, weights=weights, source_path=source_path, rest=rest,
        layer_only=layer_only)
    in_path, out_path = reader.identifier, out
    t_open = time.perf_counter() - t_start
    try:
        _check_report_path(report_path, sorted(reader.used_layer_paths()))
    except BaseException:
        writer.abort()
        raise
    device, prepared = _resolve_device(reader, writer, device, weld=weld, strict=strict)
    options = effective_options(
        settings=settings,
        device=device,
        mask=mask,
        frames=frames,
        weld=weld,
        normals=normals,
        flatten=flatten,
        strict=strict,
        chunk_frames=chunk_frames,
        source_path=writer.source_path_mode,
        weights=weights,
        exclude=None if exclude is None else [
            str(e).strip() for e in (exclude.split(",") if isinstance(exclude, str) else exclude) if str(e).strip()],
        prefix=[str(p) for p in prefix or []],
        qc=bool(qc), display=_display(qc),
        layer=None if out_path is not None else writer.target_name,
        rest=None if rest is None else float(rest),
        layer_only=bool(layer_only),
        clusters_from=clusters_from[0],
    )
    report = Report(input=str(in_path), output=str(out_path if out_path is not None else writer.target_name),
                    options=options)

    def note(msg):  # a warning: in the report and to the caller's log (wvp correct: stderr)
        report.warnings.append(msg)
        log(msg)

    for msg in reader.warnings:  # what the reader noticed (frames partly outside a mesh's samples, ...)
        note(msg)
    for path, reason in reader.skipped:
        if strict:
            writer.abort()
            raise io.UsdPipelineError(f"{in_path}: prim {path} cannot be corrected: {reason}")
        report.meshes.append(MeshReport(path=path, status="skipped", reason=reason))
        note(f"{in_path}: prim {path} skipped: {reason}")
    totals = {"open_and_bake": t_open, "read": 0.0, "correct": 0.0, "write": 0.0}
    pools = _thread_pools(device, workers, settings)
    options["workers"] = workers = pools["workers"]
    # The reader and writer threads run long GIL-holding USD calls; the correction thread releases the GIL
    # on every launch and copy. At Python's default 5 ms switch interval each of those hand-backs can wait
    # 5 ms (a GPU chunk of 19 frames spent 46 ms so on an H200); 0.5 ms bounds the wait.
    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(min(switch_interval, SWITCH_INTERVAL_S))
    try:
        for src in reader.meshes:
            if src.problem is not None:
                if strict:
                    raise io.UsdPipelineError(f"{in_path}: prim {src.path} cannot be corrected: {src.problem}")
                report.meshes.append(MeshReport(path=src.path, status="skipped", reason=src.problem))
                note(f"{in_path}: prim {src.path} skipped: {src.problem}")
                continue
            mesh_report = _correct_mesh_streamed(
                io,
                reader,
                writer,
                src,
                pools,
                totals,
                settings=settings,
                device=device,
                mask=mesh_weights.get(src.path),
                weld=weld,
                strict=strict,
                normals=normals,
                progress=progress,
                chunk_frames=auto_chunk_frames(src.point_count, device)
                if chunk_frames is None
                else max(1, int(chunk_frames)),
                prepared=prepared.pop(src.path, None),
                clusters_from=clusters_from[1],
            )
            report.meshes.append(mesh_report)
            if mesh_report.status != "corrected":
                note(f"{in_path}: prim {src.path} skipped: {mesh_report.reason}")
                continue
            for msg in _mesh_notes(in_path, mesh_report, strict=strict):
                note(msg)
        if not any(m.status == "corrected" for m in report.meshes):
            raise io.UsdPipelineError(
                f"{in_path}: no mesh could be corrected: "
                + "; ".join(f"{m.path}: {m.reason}" for m in report.meshes)
            )
        t0 = time.perf_counter()
        if layer_only:
            writer.chunk_info = chunk_info(reader, report, frames)
        report.written = writer.commit()
        totals["save"] = time.perf_counter() - t0
    except BaseException:
        _abort(writer, pools)
        raise
    finally:
        _shut_down(pools)
        sys.setswitchinterval(switch_interval)
    totals["total"] = time.perf_counter() - t_start
    report.timings = totals
    if report_path is not None:
        report.write_json(report_path)
    return report


def _resolve_device(reader, writer, device, *, weld, strict):
    """``(device, prepared)``: ``device`` itself, or when it is a callable (the device starts up elsewhere)
    its result, with the first mesh's first frame and topology read meanwhile (no Warp here): ``prepared``
    maps that mesh's path to ``(first points, read seconds, topology or its ValueError)``. Aborts
    ``writer`` when the callable raises."""
    prepared = {}
    if callable(device):
        src = reader.meshes[0] if reader.meshes else None
        if src is not None and src.problem is None:
            first, read_s = _timed_read(reader, src, np.asarray(src.time_codes[:1], dtype=np.float64))
            try:
                result = _mesh_topology(src, weld=weld, strict=strict)
            except ValueError as exc:
                result = exc
            prepared[src.path] = (first, read_s, result)
        try:
            device = device()
        except BaseException:
            writer.abort()
            raise
    return device, prepared


def _abort(writer, pools) -> None:
    """Remove ``writer``'s temporaries once every submitted read and write has ended: a write still running
    (one a signal kept out of the streaming loop's bookkeeping) saves the layer and would re-create them."""
    try:
        _shut_down(pools, cancel=True)
    finally:
        writer.abort()


def _shut_down(pools, *, cancel: bool = False) -> None:
    """Shut the read, write and correction executors of :func:`_thread_pools` down, waiting for the calls
    running on them (``cancel``: the queued ones are dropped). Calling it again does nothing."""
    for key in ("read", "write", "correct"):
        pools[key].shutdown(wait=True, cancel_futures=cancel)


def _thread_pools(device, workers, settings) -> dict:
    """The reader, writer and correction executors of a run, and ``"workers"``: chunks corrected at once."""
    workers = default_workers(device) if workers is None else max(1, int(workers))
    if settings.mode == "paper":
        workers = 1  # paper mode's kernels use tile reductions, which Warp's CPU backend runs on one thread only
    return {
        "read": ThreadPoolExecutor(max_workers=1, thread_name_prefix="wvp-read"),
        "write": ThreadPoolExecutor(max_workers=1, thread_name_prefix="wvp-write"),
        # one worker: correct on the calling thread (the thread that owns the CUDA context / ScopedDevice)
        "correct": _CallerExecutor()
        if workers == 1
        else ThreadPoolExecutor(max_workers=workers, thread_name_prefix="wvp-correct"),
        "workers": workers,
    }


#: The report options a chunk layer records and ``wvp merge`` requires to agree (they change the points).
CHUNK_OPTIONS = ("method", "mode", "reference", "iterations", "tolerance", "deformation_measure",
                 "deformation_weighting", "correction", "weld", "normals", "weights", "rest")


def chunk_info(reader, report: Report, frames) -> dict:
    """The description of a ``layer_only`` run stored in its layer (:func:`wvp.usd.read_chunk_info`):
    the source (an absolute path for a file), the FrameSpec, the options of :data:`CHUNK_OPTIONS` and, per
    corrected mesh, where it is authored and its time codes."""
    io = _usd()
    source = str(reader.identifier)
    if os.path.isfile(source):
        source = os.path.abspath(source)
    by_path = {src.path: src for src in reader.meshes}
    return {
        "format": io.CHUNK_FORMAT,
        "source": source,
        "frames": frames if frames is None or isinstance(frames, str) else [float(t) for t in np.ravel(frames)],
        "options": {k: report.options.get(k) for k in CHUNK_OPTIONS},
        "meshes": {
            m.path: {"spec_path": by_path[m.path].layer_path, "time_codes": [float(t) for t in m.time_codes]}
            for m in report.meshes if m.status == "corrected"
        },
    }


def _open_stage_and_writer(io, source, out, *, layer, mask, exclude, frames, flatten, normals, prefix, qc,
                           weights, source_path, rest=None, layer_only=False):
    """The StageReader of ``source``, the writer of :func:`correct_stage` and the per-mesh ``weights``
    ({path: float64 [V]}, empty without). The writer writes files for ``out``, else is a LayerWriter
    into ``layer`` (default: the edit target of a stage ``source``), which the reader's stage mutes;
    either is wrapped in a QcWriter for ``qc``. Every check runs before a file is created."""
    if out is not None and layer is not None:
        raise TypeError("correct_stage: pass out (files) or layer (author into a layer), not both")
    mute = ()
    if out is None:
        if layer is None:
            if not hasattr(source, "GetEditTarget"):
                raise TypeError("correct_stage: out is required unless the input is a Usd.Stage or layer= is given")
            layer = source.GetEditTarget().GetLayer()
        mute = (layer.identifier,) if hasattr(layer, "identifier") else ()
    reader = io.StageReader(source, mask=mask, exclude=exclude, frames=frames, mute=mute, rest=rest)
    if not reader.meshes and not reader.skipped:
        raise io.UsdPipelineError(f"{reader.path}: no animated mesh found (nothing to correct)"
                                  + (f" with layer {mute[0]} muted" if mute else ""))
    mesh_weights = ({src.path: reader.read_weights(src, weights) for src in reader.meshes if src.problem is None}
                    if weights else {})
    prefixes = tuple(io.parse_prefixes(prefix))
    if qc and flatten:
        raise io.UsdPipelineError("--qc writes its own layer and cannot be combined with --flatten")
    if out is None:
        writer = io.LayerWriter(reader, layer, normals_mode=normals)
    else:
        if reader.stage.GetRootLayer().anonymous:
            raise io.UsdPipelineError(
                f"{reader.path}: an in-memory stage has no file for {out} to sublayer: pass layer= "
                "(author into a layer) or save the stage first")
        if layer_only and (qc or prefix):
            raise io.UsdPipelineError("--layer-only writes one chunk layer: it cannot be combined with --qc or --prefix")
        writer = io.OverrideWriter(reader, out, flatten=flatten, normals_mode=normals, source_path=source_path,
                                   layer_only=layer_only)
    writer.prefixes = prefixes
    if qc:
        try:
            writer = io.QcWriter(writer, reader, out_path=out, display=_display(qc))
        except BaseException:
            writer.abort()
            raise
    return reader, writer, mesh_weights


def stage_clusters(stage_or_path, clusters_path, *, mask=None, exclude=None, settings: CorrectionSettings | None = None,
                   device=None, weld: bool = True, rest=None, chunk_frames: int = 16, **options) -> dict:
    """``wvp cluster``: the ``method="local"`` clusters of every animated mesh of ``stage_or_path`` (``settings``
    and ``options`` default to ``method="local"``; another method is a ValueError), each from its
    whole shot (as :func:`correct_stage` computes them: Eq. 4.1 streamed over every authored sample against
    the rest pose, then VRG with the settings' ``clusters``, ``seeding``, ``cluster_seed`` and measure),
    written to ``clusters_path`` (:func:`wvp.cluster.write_clusters`) for ``correct_stage(clusters_from=...)``:
    farm chunks then agree with the whole. Returns ``{prim path: Clusters}``; a mesh the reader cannot
    correct (its ``problem``) is left out.

    Raises:
        wvp.usd.UsdPipelineError: no animated mesh, or a mesh whose clusters cannot be built (naming it).
    """
    from ..cluster import write_clusters

    io = _usd()
    if settings is None:
        options.setdefault("method", "local")
    settings = CorrectionSettings.build(settings, **options)
    if settings.method != "local":  # the measure's default is the method's: clusters must be local's
        raise ValueError(f"stage_clusters: the clusters of method 'local', got settings of method {settings.method!r}")
    reader = io.StageReader(stage_or_path, mask=mask, exclude=exclude, rest=rest)
    if not reader.meshes:
        raise io.UsdPipelineError(f"{reader.path}: no animated mesh found (nothing to cluster)")
    found, faces, timings = {}, {}, {"read": 0.0}
    for src in reader.meshes:
        if src.problem is not None:
            continue
        try:
            topo, _ = _mesh_topology(src, weld=weld, strict=False)
        except ValueError as exc:
            raise io.UsdPipelineError(f"{reader.path}: prim {src.path}: {exc}") from None
        authored = src.authored_time_codes if src.authored_time_codes is not None else src.time_codes
        def timed_read(tc, src=src):
            return _timed_read(reader, src, tc)
        rest_points = src.rest_points if src.rest_points is not None else timed_read(authored[:1])[0][0]
        found[src.path] = _shot_clusters(io, reader, src, topo, rest_points, settings, authored, timed_read, timings,
                                         chunk_frames, device, None)
        faces[src.path] = len(src.face_vertex_counts)
    source = str(reader.identifier)
    write_clusters(clusters_path, found, settings=settings, face_counts=faces,
                   source=source if os.path.isfile(source) else None)
    return found
