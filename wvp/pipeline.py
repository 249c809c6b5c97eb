"""The USD pipeline: read animated meshes from a stage, correct their volume, write a corrected layer.

``correct_stage`` (what ``wvp correct`` runs) streams every mesh in chunks of frames — read, correct,
write — so memory stays bounded on long caches, and overlaps reading the next chunk and writing the
previous one with the correction of the current one. ``read_usd`` / ``correct`` / ``write_usd`` are the
same steps on whole in-memory animations for Python users.

This module does not import ``pxr`` at import time: USD access goes through :mod:`wvp.usd_io`, loaded on
first use, so ``import wvp`` stays light.
"""

from __future__ import annotations

import json
import os
import queue
import sys
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .core.corrector import VolumeCorrector
from .core.corrector import check_encloses_volume as _check_shell_volumes
from .core.settings import CorrectionSettings
from .dispatch import correct_points
from .geometry import signed_volume
from .mesh import Topology
from .version import __version__

__all__ = [
    "AnimatedMesh",
    "MeshReport",
    "Report",
    "build_topology",
    "compute_normals",
    "correct",
    "correct_stage",
    "read_usd",
    "write_usd",
]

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


def _usd_io():
    from . import usd_io  # pxr is imported here, on first use only

    return usd_io


@dataclass
class AnimatedMesh:
    """One animated mesh with fixed topology, as read from (and written back to) USD.

    Attributes:
        path: prim path on the stage, e.g. ``/Root/Mesh``.
        face_vertex_counts, face_vertex_indices: int32 USD topology.
        orientation: ``rightHanded`` or ``leftHanded``.
        time_codes: float64 [F], exactly as authored.
        points: float32 [F, point_count, 3], in the mesh's local space (skinned meshes: after skinning).
        rest_points: float32 [point_count, 3] or None (UsdSkel bind pose / default ``points`` value);
            None means the first frame is the rest pose.
        rest_source: ``bind``, ``default`` or ``first-frame``.
        skinned: points come from UsdSkel skinning.
        source_file: the file the mesh was read from ("" when built in memory).
        normals_interpolation: interpolation of authored normals, or None when none are authored.
        correction: filled by :func:`correct`: volumes before/after/target, iterations, timings.
    """

    path: str
    face_vertex_counts: np.ndarray
    face_vertex_indices: np.ndarray
    orientation: str
    time_codes: np.ndarray
    points: np.ndarray
    rest_points: np.ndarray | None = None
    rest_source: str = "first-frame"
    skinned: bool = False
    source_file: str = ""
    normals_interpolation: str | None = None
    correction: dict | None = None

    @property
    def point_count(self) -> int:
        return int(self.points.shape[1])

    @property
    def frame_count(self) -> int:
        return int(self.points.shape[0])

    @property
    def reference_points(self) -> np.ndarray:
        """The rest pose: rest_points, else the first frame."""
        return self.rest_points if self.rest_points is not None else self.points[0]


@dataclass
class MeshReport:
    """What happened to one mesh: per-frame volumes (summed over shells), iterations and timings."""

    path: str
    status: str = "corrected"  # corrected | skipped
    reason: str = ""
    point_count: int = 0
    face_count: int = 0
    shell_count: int = 0
    open_shells: list = field(default_factory=list)
    welded_point_count: int = 0
    degenerate_triangles: int = 0
    rest_source: str = ""
    skinned: bool = False
    time_codes: list = field(default_factory=list)
    volume_before: list = field(default_factory=list)
    volume_after: list = field(default_factory=list)
    volume_target: float = float("nan")
    iterations: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)

    def max_relative_error(self, which: str = "after") -> float:
        """max |V_f - V_target| / |V_target| over the frames (``which``: ``before`` or ``after``)."""
        values = np.asarray(self.volume_after if which == "after" else self.volume_before, dtype=np.float64)
        if values.size == 0 or not np.isfinite(self.volume_target) or self.volume_target == 0:
            return float("nan")
        return float(np.max(np.abs(values - self.volume_target)) / abs(self.volume_target))

    def to_dict(self) -> dict:
        frames = [
            {
                "time_code": float(t),
                "volume_before": float(b),
                "volume_after": float(a),
                "volume_target": float(self.volume_target),
                "iterations": int(i),
            }
            for t, b, a, i in zip(self.time_codes, self.volume_before, self.volume_after, self.iterations)
        ]
        return {
            "path": self.path,
            "status": self.status,
            "reason": self.reason,
            "point_count": self.point_count,
            "face_count": self.face_count,
            "shell_count": self.shell_count,
            "open_shells": [int(s) for s in self.open_shells],
            "welded_point_count": self.welded_point_count,
            "degenerate_triangles": self.degenerate_triangles,
            "rest_source": self.rest_source,
            "skinned": self.skinned,
            "volume_target": float(self.volume_target),
            "max_relative_error_before": self.max_relative_error("before"),
            "max_relative_error_after": self.max_relative_error("after"),
            "timings_s": {k: round(float(v), 6) for k, v in self.timings.items()},
            "frames": frames,
        }


@dataclass
class Report:
    """The result of :func:`correct_stage`: one MeshReport per mesh, the files written, stage timings."""

    input: str
    output: str
    written: list = field(default_factory=list)
    options: dict = field(default_factory=dict)
    meshes: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)

    @property
    def skipped(self) -> list:
        return [m for m in self.meshes if m.status != "corrected"]

    def to_dict(self) -> dict:
        return {
            "wvp_version": _version(),
            "input": self.input,
            "output": self.output,
            "written": [str(p) for p in self.written],
            "options": self.options,
            "warnings": list(self.warnings),
            "timings_s": {k: round(float(v), 6) for k, v in self.timings.items()},
            "meshes": [m.to_dict() for m in self.meshes],
        }

    def write_json(self, path) -> Path:
        """Write the report as JSON (temporary file, then rename)."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(self.to_dict(), indent=2, allow_nan=True) + "\n")
        os.replace(tmp, path)
        return path


def _version() -> str:
    return __version__


# ---- topology and normals -------------------------------------------------------------------------
def build_topology(
    face_vertex_counts,
    face_vertex_indices,
    *,
    orientation="rightHanded",
    rest_points=None,
    weld: bool = True,
    point_count: int | None = None,
):
    """wvp.Topology of a USD mesh; with ``weld`` coincident rest points (glTF seams) become one vertex."""
    return Topology.from_faces(
        face_vertex_counts,
        face_vertex_indices,
        orientation=orientation,
        weld_points=rest_points if weld else None,
        point_count=point_count,
    )


def check_encloses_volume(rest_points, topo) -> None:
    """Raise ValueError when a shell of the rest pose encloses (almost) no volume (tol.flat_volume)."""
    rest = np.asarray(rest_points, dtype=np.float64)
    _check_shell_volumes(signed_volume(rest, topo), rest)


def compute_normals(
    points,
    face_vertex_counts,
    face_vertex_indices,
    *,
    interpolation="vertex",
    orientation="rightHanded",
    weld_map=None,
    topology=None,
) -> np.ndarray:
    """Area-weighted normals of polygon frames, in a USD normals interpolation.

    Args:
        points: float [F, V, 3] (or [V, 3]).
        interpolation: ``vertex``/``varying`` -> [F, V, 3]; ``faceVarying`` -> [F, len(indices), 3] (the
            smooth vertex normal at every face corner); ``uniform`` -> [F, face_count, 3];
            ``constant`` -> [F, 1, 3].
        weld_map: int [V] input point -> welded vertex; split copies of a vertex (UV seams) then share
            one smooth normal, so seams do not show.
        topology: the unwelded :class:`wvp.Topology` of these faces (``point_count`` = V), reused across
            calls on the same mesh; built here when None.
    Returns float32 unit normals (zero where undefined); ``leftHanded`` flips the winding.
    """
    pts = np.asarray(points, dtype=np.float64)
    single = pts.ndim == 2
    if single:
        pts = pts[None]
    counts = np.asarray(face_vertex_counts, dtype=np.int64)
    idx = np.asarray(face_vertex_indices, dtype=np.int64)
    point_count = pts.shape[1]
    # the same fan triangulation (and leftHanded reversal) as the correction; no welding: point ids
    topo = topology or Topology.from_faces(counts, idx, orientation=orientation, point_count=point_count)
    a, b, c = topo.triangles.T
    tri_face = topo.triangle_face
    key = np.arange(point_count) if weld_map is None else np.asarray(weld_map, dtype=np.int64)
    key_count = int(key.max()) + 1 if key.size else 0
    out_frames = []
    for frame in pts:
        n_tri = np.cross(frame[b] - frame[a], frame[c] - frame[a])
        face_n = np.zeros((len(counts), 3))
        for k in range(3):
            face_n[:, k] = np.bincount(tri_face, weights=n_tri[:, k], minlength=len(counts))
        if interpolation == "uniform":
            out = face_n
        elif interpolation == "constant":
            out = face_n.sum(axis=0, keepdims=True)
        else:
            vert_n = np.zeros((key_count, 3))
            corner_face = np.repeat(np.arange(len(counts)), counts)
            corner_key = key[idx]
            for k in range(3):
                vert_n[:, k] = np.bincount(corner_key, weights=face_n[corner_face, k], minlength=key_count)
            out = vert_n[key] if interpolation in ("vertex", "varying") else vert_n[corner_key]
        length = np.linalg.norm(out, axis=1, keepdims=True)
        out = np.divide(out, length, out=np.zeros_like(out), where=length > 0)
        out_frames.append(out.astype(np.float32))
    result = np.stack(out_frames)
    return result[0] if single else result


# ---- Python API -----------------------------------------------------------------------------------
def _frames_arg(frames):
    if frames is None:
        return None
    if isinstance(frames, str):
        return _usd_io().parse_frame_spec(frames)
    return np.asarray(frames, dtype=np.float64).ravel()


def read_usd(path, *, mask=None, frames=None) -> list[AnimatedMesh]:
    """Read every animated mesh of a USD file (or those in ``mask``) with all their frames.

    Args:
        path: ``.usd/.usda/.usdc/.usdz``.
        mask: prim paths (list, or a comma-separated string); each must be an animated Mesh.
        frames: a FrameSpec string (``1:100x2``) or time codes; default every authored time sample of the
            mesh's points within the stage's time range (skinned meshes: after UsdSkel.BakeSkinning).
    Returns a list of AnimatedMesh (points float32 [F, V, 3]).
    Raises wvp.usd_io.UsdPipelineError naming file, prim and time code.
    """
    io = _usd_io()
    reader = io.StageReader(path, mask=mask, frames=_frames_arg(frames))
    meshes = []
    for src in reader.meshes:
        meshes.append(_animated_from_source(reader, src, reader.read(src, src.time_codes)))
    return meshes


def _animated_from_source(reader, src, points) -> AnimatedMesh:
    return AnimatedMesh(
        path=src.path,
        face_vertex_counts=src.face_vertex_counts,
        face_vertex_indices=src.face_vertex_indices,
        orientation=src.orientation,
        time_codes=np.asarray(src.time_codes, dtype=np.float64),
        points=points,
        rest_points=src.rest_points,
        rest_source=src.rest_source,
        skinned=src.skinned,
        source_file=str(reader.path),
        normals_interpolation=src.normals.interpolation if src.normals is not None else None,
    )


def correct(animated_mesh: AnimatedMesh, *, settings: CorrectionSettings | None = None, device=None, mask=None,
            weld: bool = True, strict: bool = False, **options) -> AnimatedMesh:
    """Volume-correct every frame of ``animated_mesh``; returns a new AnimatedMesh (input untouched).

    ``settings`` (:class:`wvp.CorrectionSettings`; ``options`` replace single fields of it, e.g.
    ``method="deformation"``; a numeric ``reference`` is a frame index), ``device``, ``mask`` (per-point
    weights), ``weld`` (coincident rest points are one vertex), ``strict`` (open meshes are an error).
    The result's ``correction`` dict holds ``volume_before``/``volume_after`` [F, shells],
    ``target_volume``, ``iterations``, ``timings``, ``settings``.
    Raises ValueError when the mesh cannot be corrected (degenerate topology, NaN points, open + strict).
    """
    settings = CorrectionSettings.build(settings, **options)
    m = animated_mesh
    topo = build_topology(
        m.face_vertex_counts,
        m.face_vertex_indices,
        orientation=m.orientation,
        rest_points=m.reference_points,
        weld=weld,
        point_count=m.point_count,
    )
    if strict and not topo.is_closed:
        raise ValueError(f"{m.path}: open mesh ({len(topo.open_shells)} open shell(s)) and strict is set")
    check_encloses_volume(m.reference_points, topo)
    res = correct_points(m.points, topo, settings=settings, rest_points=m.reference_points, device=device,
                         mask=mask)
    corrected = replace(m, points=np.asarray(res.points, dtype=np.float32))
    corrected.correction = {
        "volume_before": np.asarray(res.volume_before),
        "volume_after": np.asarray(res.volume_after),
        "target_volume": np.asarray(res.target_volume),
        "iterations": np.asarray(res.iterations),
        "open_shells": list(res.open_shells),
        "degenerate_triangles": int(res.degenerate_triangles),
        "timings": dict(res.timings),
        "welded_point_count": int(topo.welded_point_count),
        "settings": settings.to_dict(),
    }
    return corrected


def write_usd(meshes, out_path, *, source, flatten: bool = False, normals: str = "recompute") -> list[Path]:
    """Write corrected meshes over ``source`` as ``OUT.wvp.usdc`` (over specs) + ``OUT.usda`` (or one
    flattened file). Returns the paths written. Meshes must come from ``source`` (same prim paths)."""
    io = _usd_io()
    meshes = list(meshes)
    reader = io.StageReader(
        source,
        mask=[m.path for m in meshes],
        frames=np.unique(np.concatenate([m.time_codes for m in meshes])),
    )
    writer = io.OverrideWriter(reader, out_path, flatten=flatten, normals_mode=normals)
    try:
        by_path = {s.path: s for s in reader.meshes}
        for m in meshes:
            src = by_path[m.path]
            writer.begin_mesh(src)
            nrm = _normals_for(src, m.points, normals, weld_map=None)
            writer.write_frames(src, m.time_codes, m.points, nrm)
        return writer.commit()
    except BaseException:
        writer.abort()
        raise


def _normals_for(src, points, normals_mode, *, weld_map, topology=None):
    if src.normals is None or normals_mode != "recompute":
        return None
    return compute_normals(
        points,
        src.face_vertex_counts,
        src.face_vertex_indices,
        interpolation=src.normals.interpolation,
        orientation=src.orientation,
        weld_map=weld_map,
        topology=topology,
    )


# ---- the streamed stage correction ----------------------------------------------------------------
ProgressCallback = Callable[[str, int, int], None]


def correct_stage(
    in_path,
    out_path,
    *,
    settings: CorrectionSettings | None = None,
    mask=None,
    frames=None,
    device=None,
    weld: bool = True,
    normals: str = "recompute",
    flatten: bool = False,
    strict: bool = False,
    report_path=None,
    chunk_frames: int | None = None,
    workers: int | None = None,
    progress: ProgressCallback | None = None,
    log: Callable[[str], None] | None = None,
    **options,
) -> Report:
    """Correct every animated mesh of ``in_path`` and write ``out_path`` (what ``wvp correct`` runs).

    Frames stream through in chunks of ``chunk_frames`` (None: :func:`auto_chunk_frames` per mesh): one
    thread reads ahead, ``workers`` threads correct chunks concurrently (None: :func:`default_workers`),
    one thread writes finished chunks in order. ``settings``: the :class:`wvp.CorrectionSettings`
    (``options`` replace single fields of it, e.g. ``method="deformation"``); a numeric ``reference`` is a
    time code whose input frame is the deformation reference. ``device`` is that of
    :func:`wvp.correct_points`, or a callable returning
    the device string, called once the stage is open and the first mesh's topology built (``wvp correct``
    starts CUDA meanwhile). A mesh that cannot be corrected is skipped and reported (``strict``: raised,
    nothing written). ``progress(path, done, total)`` is called after each chunk. Returns a
    :class:`Report`; ``report_path`` also writes it as JSON.

    Raises:
        wvp.usd_io.UsdPipelineError: input/output problems (missing prim, empty range, refusing to write
            over the input, changing point count ...), and with ``strict`` any mesh that cannot be corrected.
    """
    settings = CorrectionSettings.build(settings, **options)
    io = _usd_io()
    t_start = time.perf_counter()
    log = log or (lambda msg: None)
    reader = io.StageReader(in_path, mask=mask, frames=_frames_arg(frames))
    t_open = time.perf_counter() - t_start
    if not reader.meshes:
        raise io.UsdPipelineError(f"{in_path}: no animated mesh found (nothing to correct)")
    writer = io.OverrideWriter(reader, out_path, flatten=flatten, normals_mode=normals)
    prepared = {}
    if callable(device):
        # While the device starts up elsewhere: the first mesh's first frame and topology (no Warp here)
        src = reader.meshes[0]
        first, read_s = _timed_read(reader, src, np.asarray(src.time_codes[:1], dtype=np.float64))
        try:
            result = _mesh_topology(src, first, weld=weld, strict=strict)
        except ValueError as exc:
            result = exc
        prepared[src.path] = (first, read_s, result)
        try:
            device = device()
        except BaseException:
            writer.abort()
            raise
    options = {
        "correction": settings.to_dict(),
        "device": device,
        "weld": weld,
        "normals": normals,
        "flatten": flatten,
        "strict": strict,
        "chunk_frames": chunk_frames,
    }
    report = Report(input=str(in_path), output=str(out_path), options=options, warnings=list(reader.warnings))
    totals = {"open_and_bake": t_open, "read": 0.0, "correct": 0.0, "write": 0.0}
    workers = default_workers(device) if workers is None else max(1, int(workers))
    if settings.mode == "paper":
        workers = 1  # paper mode's kernels use tile reductions, which Warp's CPU backend runs on one thread only
    pools = {
        "read": ThreadPoolExecutor(max_workers=1, thread_name_prefix="wvp-read"),
        "write": ThreadPoolExecutor(max_workers=1, thread_name_prefix="wvp-write"),
        # one worker: correct on the calling thread (the thread that owns the CUDA context / ScopedDevice)
        "correct": _CallerExecutor()
        if workers == 1
        else ThreadPoolExecutor(max_workers=workers, thread_name_prefix="wvp-correct"),
        "workers": workers,
    }
    options["workers"] = workers
    # The reader and writer threads run long GIL-holding USD calls; the correction thread releases the GIL
    # on every launch and copy. At Python's default 5 ms switch interval each of those hand-backs can wait
    # 5 ms (a GPU chunk of 19 frames spent 46 ms so on an H200); 0.5 ms bounds the wait.
    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(min(switch_interval, SWITCH_INTERVAL_S))
    try:
        for src in reader.meshes:
            mesh_report = _correct_mesh_streamed(
                io,
                reader,
                writer,
                src,
                pools,
                totals,
                weld=weld,
                strict=strict,
                normals=normals,
                progress=progress,
                chunk_frames=auto_chunk_frames(src.point_count, device)
                if chunk_frames is None
                else max(1, int(chunk_frames)),
                prepared=prepared.pop(src.path, None),
                settings=settings,
                device=device,
            )
            report.meshes.append(mesh_report)
            if mesh_report.status != "corrected":
                msg = f"{in_path}: prim {src.path} skipped: {mesh_report.reason}"
                report.warnings.append(msg)
                log(msg)
        if not any(m.status == "corrected" for m in report.meshes):
            raise io.UsdPipelineError(
                f"{in_path}: no mesh could be corrected: "
                + "; ".join(f"{m.path}: {m.reason}" for m in report.meshes)
            )
        t0 = time.perf_counter()
        report.written = writer.commit()
        totals["save"] = time.perf_counter() - t0
    except BaseException:
        writer.abort()
        raise
    finally:
        for key in ("read", "write", "correct"):
            pools[key].shutdown(wait=True)
        sys.setswitchinterval(switch_interval)
    totals["total"] = time.perf_counter() - t_start
    report.timings = totals
    if report_path is not None:
        report.write_json(report_path)
    return report


def _timed_read(reader, src, time_codes):
    """``reader.read(src, time_codes)`` and the seconds it took."""
    t0 = time.perf_counter()
    points = reader.read(src, time_codes)
    return points, time.perf_counter() - t0


def _mesh_topology(src, first, *, weld, strict):
    """The topology of ``src`` (welded on its rest pose, else on ``first`` [1, V, 3]). NumPy only (SciPy's
    k-d tree when there are seams to weld), no Warp. Raises ValueError for a mesh that cannot be corrected
    (``strict``: also an open one)."""
    rest = src.rest_points if src.rest_points is not None else first[0]
    topo = build_topology(
        src.face_vertex_counts,
        src.face_vertex_indices,
        orientation=src.orientation,
        rest_points=rest,
        weld=weld,
        point_count=src.point_count,
    )
    if strict and not topo.is_closed:
        raise ValueError(
            f"open mesh ({len(topo.open_shells)} open shell(s)); --strict refuses to close "
            "open meshes virtually"
        )
    return topo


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
    weld,
    strict,
    normals,
    chunk_frames,
    progress,
    prepared=None,
) -> MeshReport:
    """Correct one mesh chunk by chunk. ``prepared``: ``(first frame, its read time, topology or the
    ValueError of`` :func:`_mesh_topology` ``)`` when the caller has already read and built them."""
    times = np.asarray(src.time_codes, dtype=np.float64)
    reference = settings.reference
    mr = MeshReport(
        path=src.path,
        point_count=src.point_count,
        face_count=len(src.face_vertex_counts),
        rest_source=src.rest_source,
        skinned=src.skinned,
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
    warp_device = not str(device or "").startswith("opencl")

    def cannot_correct(exc: ValueError) -> MeshReport:
        if strict:
            raise io.UsdPipelineError(f"{reader.path}: prim {src.path} cannot be corrected: {exc}") from None
        mr.status, mr.reason = "skipped", str(exc)
        return mr

    try:
        topo = _mesh_topology(src, first, weld=weld, strict=strict) if prepared is None else prepared_topology
        if isinstance(topo, ValueError):
            raise topo
        if not warp_device:  # a Warp corrector checks the rest volume itself, on its device
            check_encloses_volume(rest, topo)
    except ValueError as exc:
        return cannot_correct(exc)
    mr.shell_count = int(topo.shell_count)
    mr.open_shells = list(topo.open_shells)
    mr.welded_point_count = int(topo.welded_point_count)

    # the deformation reference frame, when a time code was given
    ref_frame = None
    if reference not in (None, "rest", "previous"):
        if not times[0] <= float(reference) <= times[-1]:
            raise io.UsdPipelineError(
                f"{reader.path}: prim {src.path}: --reference time code {float(reference)!r} is outside the "
                f"frames being corrected ({float(times[0])!r} .. {float(times[-1])!r})")
        ref_frame, dt = timed_read([float(reference)])
        timings["read"] += dt
    weld_map = topo.weld_map if weld else None
    # the unwelded triangulation the normals are computed on, built once for every chunk
    normals_topology = None
    if src.normals is not None and normals == "recompute":
        normals_topology = Topology.from_faces(src.face_vertex_counts, src.face_vertex_indices,
                                               orientation=src.orientation, point_count=src.point_count)

    # Warp devices: each correction worker keeps one VolumeCorrector for this mesh (buffers allocated
    # once, reused chunk after chunk; the device layout is shared). OpenCL goes through correct_points with
    # a lead frame. They are built here, on the calling thread: their set-up launches tiled kernels, which
    # Warp's CPU backend cannot run from two threads at once.
    free_correctors: queue.SimpleQueue = queue.SimpleQueue()
    if warp_device:
        reference_points = ref_frame[0] if ref_frame is not None else None
        try:
            for _ in range(pools["workers"]):
                free_correctors.put(VolumeCorrector(topo, rest, settings=settings, device=device,
                                                    reference_points=reference_points, max_frames=chunk_frames))
        except ValueError as exc:  # e.g. a shell that encloses no volume
            return cannot_correct(exc)

    def correct_chunk(pts, lead):
        """Runs on a correction worker: correct one chunk (with the frame before it) and its normals."""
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
            res = correct_points(batch, topo, settings=chunk_settings, rest_points=rest, device=device, threads=1)
            skip = 0 if lead is None else 1
        out_pts = np.asarray(res.points, dtype=np.float32)[skip:]
        t1 = time.perf_counter()
        nrm = _normals_for(src, out_pts, normals, weld_map=weld_map, topology=normals_topology)
        return res, skip, out_pts, nrm, t1 - t0, time.perf_counter() - t1

    # Pipeline: one reader thread keeps `workers` chunks read ahead, `workers` threads correct chunks
    # concurrently (Warp CPU kernels release the GIL, so two chunks use two cores), one writer thread
    # authors finished chunks in order. At most ~2 * workers + SETUP_READ_AHEAD chunks are in memory at once.
    write_pool, correct_pool = pools["write"], pools["correct"]
    inflight: list = []  # (chunk, future) in chunk order
    pending_write = None
    written_frames = 0
    previous_last = None
    before, after, iters = [], [], []
    degenerate = 0
    begun = False

    def finish_oldest():
        nonlocal pending_write, written_frames, degenerate, begun
        chunk, fut = inflight.pop(0)
        res, skip, out_pts, nrm, dt_correct, dt_normals = fut.result()
        timings["correct"] += dt_correct
        timings["normals"] += dt_normals
        for name, value in getattr(res, "timings", {}).items():
            timings["core_" + name] = timings.get("core_" + name, 0.0) + float(value)
        before.append(np.asarray(res.volume_before)[skip:].sum(axis=1))
        after.append(np.asarray(res.volume_after)[skip:].sum(axis=1))
        iters.append(np.asarray(res.iterations)[skip:])
        degenerate = max(degenerate, int(getattr(res, "degenerate_triangles", 0)))
        mr.volume_target = float(np.sum(res.target_volume))
        if pending_write is not None:
            timings["write"] += pending_write.result()
        if not begun:
            writer.begin_mesh(src)
            begun = True
        pending_write = write_pool.submit(_timed_write, writer, src, chunk, out_pts, nrm)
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
                inflight.append((chunk, correct_pool.submit(correct_chunk, pts, lead)))
                while len(inflight) >= workers:
                    finish_oldest()
            while inflight:
                finish_oldest()
        except ValueError as exc:
            first_bad = inflight[0][0][0] if inflight else times[0]
            if strict:
                raise io.UsdPipelineError(
                    f"{reader.path}: prim {src.path} cannot be corrected near time code {float(first_bad)!r}: {exc}"
                ) from None
            mr.status, mr.reason = "skipped", f"time code {float(first_bad)!r}: {exc}"
        if pending_write is not None:
            timings["write"] += pending_write.result()
            pending_write = None
    finally:
        for _, fut in inflight:  # an error: let running chunks end before the layer is touched again
            fut.cancel()
            try:
                fut.result()
            except (ValueError, RuntimeError):
                pass
        for fut in reads:
            if fut is not None:
                fut.cancel()
        if pending_write is not None:
            pending_write.result()
    if mr.status != "corrected":
        writer.discard_mesh(src)
        return mr
    mr.time_codes = [float(t) for t in times]
    mr.volume_before = [float(v) for v in np.concatenate(before)]
    mr.volume_after = [float(v) for v in np.concatenate(after)]
    mr.iterations = [int(i) for i in np.concatenate(iters)]
    mr.degenerate_triangles = degenerate
    for key in ("read", "correct", "write"):
        totals[key] += timings[key]
    return mr


class _CallerExecutor:
    """Executor interface that runs the call at once on the calling thread (futures come back done)."""

    def submit(self, fn, *args, **kwargs) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except (ValueError, RuntimeError) as exc:  # handed to whoever reads the future; others propagate
            fut.set_exception(exc)
        return fut

    def shutdown(self, wait: bool = True) -> None:
        return None


def _timed_write(writer, src, chunk, points, normals) -> float:
    t0 = time.perf_counter()
    writer.write_frames(src, chunk, points, normals)
    return time.perf_counter() - t0


def volume_summary(volumes, target) -> tuple[float, float]:
    """(min, max) of ``volumes / target - 1``: the relative volume change across an animation."""
    v = np.asarray(volumes, dtype=np.float64)
    if v.size == 0 or target == 0:
        return float("nan"), float("nan")
    rel = v / target - 1.0
    return float(rel.min()), float(rel.max())
