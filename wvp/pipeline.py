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
from .tolerances import tol
from .version import __version__

__all__ = [
    "REPORT_SCHEMA",
    "AnimatedMesh",
    "MeshReport",
    "Report",
    "build_topology",
    "compute_normals",
    "correct",
    "correct_stage",
    "read_usd",
    "report_schema",
    "write_usd",
]

#: The report format written by :meth:`Report.write_json`; its JSON Schema ships as
#: ``wvp/schemas/report-1.schema.json`` (:func:`report_schema`). A breaking change bumps the number.
REPORT_SCHEMA = "wvp.report/1"
#: How OUT.usda names the input in its sublayers (``--source-path``): ``as-given`` (default: an absolute
#: path or an Ar identifier as typed; a relative path rewritten relative to OUT's folder, lexically, so a
#: linked folder stays the link), ``relative`` (always relative to OUT's folder) or ``absolute``.
SOURCE_PATH_MODES = ("as-given", "relative", "absolute")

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
    rest_time_code: float | None = None
    skinned: bool = False
    reoriented_shells: list = field(default_factory=list)
    flipped_faces: list = field(default_factory=list)
    inside_out_shells: list = field(default_factory=list)
    mesh_converged: bool | None = None
    worst_relative_error: float = float("nan")
    worst_time_code: float | None = None
    tolerance: float = float("nan")
    float32_floor: float = float("nan")
    max_abs_coordinate: float = float("nan")
    time_codes: list = field(default_factory=list)
    volume_before: list = field(default_factory=list)
    volume_after: list = field(default_factory=list)
    volume_target: float = float("nan")
    iterations: list = field(default_factory=list)
    converged: list = field(default_factory=list)
    stop_floors: list = field(default_factory=list)  # per frame: the stop test's float32 floor (worst shell)
    chunk_frames: int | None = None
    timings: dict = field(default_factory=dict)

    def max_relative_error(self, which: str = "after") -> float:
        """max |V_f - V_target| / |V_target| over the frames (``which``: ``before`` or ``after``)."""
        values = np.asarray(self.volume_after if which == "after" else self.volume_before, dtype=np.float64)
        if values.size == 0 or not np.isfinite(self.volume_target) or self.volume_target == 0:
            return float("nan")
        return float(np.max(np.abs(values - self.volume_target)) / abs(self.volume_target))

    def to_dict(self) -> dict:
        """The mesh's entry of a ``wvp.report/1`` report (strict JSON: non-finite numbers become None)."""
        target = _json_number(self.volume_target)
        converged = self.converged or [False] * len(self.time_codes)

        def relative(volume):
            if target is None or target == 0 or not np.isfinite(volume):
                return None
            return _json_number(abs(float(volume) - target) / abs(target))

        frames = [
            {
                "time_code": float(t),
                "volume_before": _json_number(b),
                "volume_after": _json_number(a),
                "volume_target": target,
                "relative_error_before": relative(b),
                "relative_error_after": relative(a),
                "iterations": int(i),
                "converged": bool(c),
                "float32_floor": None if fl is None else _json_number(fl),
            }
            for t, b, a, i, c, fl in zip(
                self.time_codes, self.volume_before, self.volume_after, self.iterations, converged,
                self.stop_floors or [None] * len(self.time_codes)
            )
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
            "rest_time_code": self.rest_time_code,
            "skinned": self.skinned,
            "winding": {
                "reoriented_shells": [int(s) for s in self.reoriented_shells],
                "flipped_faces": [int(f) for f in self.flipped_faces],
                "inside_out_shells": [int(s) for s in self.inside_out_shells],
            },
            "converged": self.mesh_converged,
            "worst_relative_error": _json_number(self.worst_relative_error),
            "worst_time_code": self.worst_time_code,
            "tolerance": _json_number(self.tolerance),
            "float32_floor": _json_number(self.float32_floor),
            "chunk_frames": self.chunk_frames,
            "volume_target": target,
            "max_relative_error_before": _json_number(self.max_relative_error("before")),
            "max_relative_error_after": _json_number(self.max_relative_error("after")),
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

    @property
    def not_converged(self) -> list:
        """Corrected meshes whose worst error is above the tolerance and the float32 floor."""
        return [m for m in self.meshes if m.status == "corrected" and m.mesh_converged is False]

    def to_dict(self) -> dict:
        return {
            "schema": REPORT_SCHEMA,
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
        """Write the report as strict JSON (no NaN/Infinity; temporary file, then rename); the folder is
        created when missing."""
        path = Path(path)
        text = json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            tmp.write_text(text)
            os.replace(tmp, path)
        except BaseException:  # the temporary file goes on any error
            tmp.unlink(missing_ok=True)
            raise
        return path


def report_schema() -> dict:
    """The JSON Schema (draft 2020-12) of :data:`REPORT_SCHEMA` reports, shipped with the package."""
    from importlib import resources

    return json.loads(resources.files("wvp").joinpath("schemas", "report-1.schema.json").read_text())


def _json_number(value) -> float | None:
    """``value`` as a float, or None when it is not finite (strict JSON has no NaN)."""
    value = float(value)
    return value if np.isfinite(value) else None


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
    rest_points=None,
    rest_normals=None,
    topology=None,
) -> np.ndarray:
    """Normals of polygon frames, in a USD normals interpolation.

    Args:
        points: float [F, V, 3] (or [V, 3]).
        interpolation: ``vertex``/``varying`` -> [F, V, 3], area-weighted smooth normals;
            ``faceVarying`` -> [F, len(indices), 3]: with ``rest_points`` [V, 3] and ``rest_normals``
            [len(indices), 3] (the authored corner normals of the rest pose) each corner's authored normal
            rotated by its face's rotation from the rest pose (:mod:`wvp.normals`), so authored hard edges
            stay hard; without them the smooth vertex normal at every corner; ``uniform`` ->
            [F, face_count, 3]; ``constant`` -> [F, 1, 3].
        weld_map: int [V] input point -> welded vertex; split copies of a vertex (UV seams) then share
            one smooth normal, so seams do not show.
        topology: the unwelded :class:`wvp.Topology` of these faces (``point_count`` = V), reused across
            calls on the same mesh; built here when None.
    Returns float32 unit normals (zero where undefined); ``leftHanded`` flips the winding.
    """
    if interpolation == "faceVarying" and rest_points is not None and rest_normals is not None:
        from .normals import carry_corner_normals

        return carry_corner_normals(rest_points, points, face_vertex_counts, face_vertex_indices,
                                    rest_normals)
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
def read_usd(path, *, mask=None, exclude=None, frames=None, rest=None) -> list[AnimatedMesh]:
    """Read every animated mesh of a USD file (or those in ``mask``) with all their frames.

    Args:
        path: ``.usd/.usda/.usdc/.usdz``, an Ar identifier, an ``Sdf.Layer`` or a ``Usd.Stage`` (read
            through a stage of wvp's own: the user's stage and layers are not edited).
        mask: prim paths (list, or a comma-separated string): a Mesh (it must be animated) or any prim
            (the animated meshes beneath it); ``exclude``: prims whose meshes are left out.
        frames: a FrameSpec string (``1:100x2``) or time codes, selecting authored time samples; default
            every authored time sample of the mesh's points within the stage's time range (skinned meshes:
            after UsdSkel.BakeSkinning). Frames beyond the authored samples are an error.
        rest: a time code whose points are the rest pose of point caches (default: the authored default
            value, else the first authored sample of the whole attribute).
    Returns a list of AnimatedMesh (points float32 [F, V, 3]).
    Raises wvp.usd_io.UsdPipelineError naming file, prim and time code.
    """
    io = _usd_io()
    reader = io.StageReader(path, mask=mask, exclude=exclude, frames=frames, rest=rest)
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


def write_usd(meshes, out_path, *, source, flatten: bool = False, normals: str = "recompute",
              source_path: str = "as-given") -> list[Path]:
    """Write corrected meshes over ``source`` as ``OUT.wvp.usdc`` (over specs) + ``OUT.usda`` (or one
    flattened file). Returns the paths written. Meshes must come from ``source`` (same prim paths);
    ``source_path`` as in :func:`correct_stage`. Holds the output's lock (see :func:`correct_stage`);
    at the authored times the meshes do not hold, the output shows the input."""
    from . import outputs

    io = _usd_io()
    meshes = list(meshes)
    with outputs.OutputLock(out_path):
        outputs.remove_stale(out_path)
        reader = io.StageReader(
            source,
            mask=[m.path for m in meshes],
            frames=np.unique(np.concatenate([m.time_codes for m in meshes])),
        )
        writer = io.OverrideWriter(reader, out_path, flatten=flatten, normals_mode=normals,
                                   source_path=source_path)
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


def _corner_normals_for(src, normals_mode):
    """A :class:`wvp.normals.CornerNormals` for ``src`` when its authored normals are faceVarying with
    rest values and are recomputed, built once per mesh (the rest-pose half); else None."""
    if (normals_mode != "recompute" or src.normals is None or src.normals.interpolation != "faceVarying"
            or src.rest_normals is None or src.rest_points is None):
        return None
    from .normals import CornerNormals

    return CornerNormals(src.rest_points, src.face_vertex_counts, src.face_vertex_indices, src.rest_normals)


def _normals_for(src, points, normals_mode, *, weld_map, topology=None, corner_normals=None):
    """The normals written for ``points`` of ``src`` (None: none are written); ``corner_normals`` from
    :func:`_corner_normals_for` carries authored faceVarying normals (else :func:`compute_normals`)."""
    if src.normals is None or normals_mode != "recompute":
        return None
    if corner_normals is not None:
        return corner_normals(points)
    return compute_normals(
        points,
        src.face_vertex_counts,
        src.face_vertex_indices,
        interpolation=src.normals.interpolation,
        orientation=src.orientation,
        weld_map=weld_map,
        rest_points=src.rest_points,
        rest_normals=src.rest_normals,
        topology=topology,
    )


# ---- the streamed stage correction ----------------------------------------------------------------
def effective_options(*, settings: CorrectionSettings, device, mask, frames, **pipeline_options) -> dict:
    """Every option a stage correction runs with, defaults resolved to their values (the report's
    ``options``): the fields of ``settings`` (also recorded whole under ``correction``), ``device`` (None
    is the CPU: host data). The DG measure and weighting are None with the global method, which does not
    use them."""
    measure, weighting = settings.deformation_measure, settings.deformation_weighting
    if settings.method != "deformation":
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
    qc: bool = False,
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
    **options,
) -> Report:
    """Correct every animated mesh of ``stage_or_path`` and write ``out`` (what ``wvp correct`` runs) or
    author the result into ``layer``.

    ``stage_or_path``: a file path, an Ar identifier, an ``Sdf.Layer`` or a ``Usd.Stage`` (in memory or
    opened; skinning is baked on a stage of wvp's own that shares its layers, see
    :func:`wvp.usd_io.open_source`). ``out``: write ``OUT.usda`` + ``OUT.wvp.usdc`` (a stage's root layer
    must then be a file). Without ``out``, the corrected samples (and the inert skeleton binding of
    skinned meshes) are authored into ``layer``, by default the stage's edit target: an ``Sdf.Layer`` that
    is not the stage's root layer (the stage is read with ``layer`` muted, so a loop that corrects one
    frame a call into the same layer reads the input each time and gives the batch's samples bit for bit).
    ``mask``: prim paths; a Mesh is itself, any other prim the animated meshes beneath it; ``exclude``
    the opposite. ``weights``: a per-point primvar name (``wvp:weight`` or ``primvars:wvp:weight``, or
    any painted map) in [0, 1], read on each mesh as its correction mask (0: the point does not move).
    ``prefix``: ``["SRC=DST", ...]`` moves the override's prim paths (``Sdf.Path.ReplacePrefix``).
    ``qc``: also author ``primvars:wvp:displacement`` and a ``primvars:displayColor`` heat map
    (:class:`wvp.usd_io.QcWriter`; files: in ``OUT.wvp.qc.usdc``).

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

    ``frames`` selects authored time samples (a FrameSpec, see :class:`wvp.usd_io.StageReader`); the rest
    pose, and so the target volume, is the shot's whatever ``frames`` says: the bind pose of a skinned
    mesh, else ``rest`` (a time code), else the authored default, else the first authored sample. At the
    authored times not corrected the composed output shows the input unchanged.

    Outputs: one run per output at a time (an OS lock, :class:`wvp.outputs.OutputLock`), temporary files
    removed on any error or interrupt and left-overs of killed runs removed by the next, OUT and its layer
    replaced together or not at all; ``report_path`` must differ from every input and output.
    After correcting, each mesh's worst relative volume error is compared with the tolerance and with
    the float32 floor (:func:`convergence`): a mesh that did not converge is a warning and
    ``converged = False`` in its report (``strict``: an error, nothing written).

    ``layer_only``: write only the override layer, at ``out`` (a farm chunk job: ``wvp correct IN -f
    1001:1250 --layer-only -o shot.1001-1250.wvp.usdc``), with a description of its source, options and
    frames that ``wvp merge`` (:func:`wvp.farm.merge`) checks and stitches.

    Raises:
        wvp.usd_io.UsdPipelineError: input/output problems (missing prim, empty range, refusing to write
            over the input, changing point count ...), and with ``strict`` any mesh that cannot be corrected.
    """
    from contextlib import nullcontext

    from . import outputs

    settings = CorrectionSettings.build(settings, **options)
    t_start = time.perf_counter()
    if out is None:
        lock = nullcontext()
    else:
        given = [stage_or_path] if isinstance(stage_or_path, (str, os.PathLike)) else []
        _check_report_path(report_path, [*given, out, _usd_io().override_path_for(out)])
        lock = outputs.OutputLock(out)
    with lock:
        if out is not None:
            outputs.remove_stale(out)
        return _correct_stage_locked(
            stage_or_path, out, t_start=t_start, layer=layer, mask=mask, exclude=exclude, weights=weights,
            prefix=prefix, qc=qc, frames=frames, settings=settings, device=device, weld=weld,
            normals=normals, flatten=flatten, source_path=source_path, strict=strict, report_path=report_path,
            chunk_frames=chunk_frames, workers=workers, progress=progress, log=log, rest=rest,
            layer_only=layer_only,
        )


def _check_report_path(report_path, others) -> None:
    """Refuse a ``report_path`` that is one of ``others`` (inputs, outputs) or a directory."""
    if report_path is None:
        return
    real = os.path.realpath(report_path)
    for other in others:
        if real == os.path.realpath(other):
            raise _usd_io().UsdPipelineError(
                f"--report {report_path}: is {other}, an input or output of this run; choose another file"
            )
    if os.path.isdir(report_path):
        raise _usd_io().UsdPipelineError(f"--report {report_path}: is a directory")


def _correct_stage_locked(
    stage_or_path, out, *, t_start, layer, mask, exclude, weights, prefix, qc, frames, settings, device, weld,
    normals, flatten, source_path, strict, report_path, chunk_frames, workers, progress, log, rest, layer_only,
) -> Report:
    """:func:`correct_stage` once the output's lock is held."""
    io = _usd_io()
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
    prepared = {}
    if callable(device):
        # While the device starts up elsewhere: the first mesh's first frame and topology (no Warp here)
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
        qc=bool(qc),
        layer=None if out_path is not None else writer.target_name,
        rest=None if rest is None else float(rest),
        layer_only=bool(layer_only),
    )
    report = Report(input=str(in_path), output=str(out_path if out_path is not None else writer.target_name),
                    options=options, warnings=list(reader.warnings))
    for path, reason in reader.skipped:
        if strict:
            writer.abort()
            raise io.UsdPipelineError(f"{in_path}: prim {path} cannot be corrected: {reason}")
        report.meshes.append(MeshReport(path=path, status="skipped", reason=reason))
        msg = f"{in_path}: prim {path} skipped: {reason}"
        report.warnings.append(msg)
        log(msg)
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
            if src.problem is not None:
                if strict:
                    raise io.UsdPipelineError(f"{in_path}: prim {src.path} cannot be corrected: {src.problem}")
                mesh_report = MeshReport(path=src.path, status="skipped", reason=src.problem)
                report.meshes.append(mesh_report)
                msg = f"{in_path}: prim {src.path} skipped: {src.problem}"
                report.warnings.append(msg)
                log(msg)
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
            )
            report.meshes.append(mesh_report)
            if mesh_report.status != "corrected":
                msg = f"{in_path}: prim {src.path} skipped: {mesh_report.reason}"
                report.warnings.append(msg)
                log(msg)
                continue
            for msg in _mesh_notes(in_path, mesh_report, strict=strict):
                report.warnings.append(msg)
                log(msg)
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


def _mesh_notes(in_path, mr: MeshReport, *, strict: bool) -> list[str]:
    """Warnings about a corrected mesh: re-oriented and inside-out shells, and its convergence (see
    :func:`convergence`). ``strict``: a mesh that did not converge raises UsdPipelineError."""
    notes = []
    where = f"{in_path}: prim {mr.path}"
    if mr.reoriented_shells:
        notes.append(
            f"{where}: shell(s) {', '.join(map(str, mr.reoriented_shells))} had faces wound against their "
            f"neighbours; {len(mr.flipped_faces)} face(s) re-oriented for the volume (the output's faces are "
            "unchanged: fix the asset's winding)"
        )
    if mr.inside_out_shells:
        notes.append(
            f"{where}: shell(s) {', '.join(map(str, mr.inside_out_shells))} are inside out (negative rest "
            "volume): their faces point inwards"
        )
    if mr.mesh_converged is False:
        text = (
            f"{where}: did not converge: worst relative volume error {mr.worst_relative_error:.3g} at time code "
            f"{mr.worst_time_code!r} (tolerance {mr.tolerance:g}, float32 floor {mr.float32_floor:.2g}); "
            "try more --iterations"
        )
        if strict:
            raise _usd_io().UsdPipelineError(text)
        notes.append(text)
    elif mr.float32_floor > mr.tolerance and mr.worst_relative_error > mr.tolerance:
        notes.append(
            f"{where}: limited by float32 precision: worst relative volume error {mr.worst_relative_error:.3g} "
            f"(tolerance {mr.tolerance:g}); float32 points cannot resolve better than about "
            f"{mr.float32_floor:.2g} here (points up to {mr.max_abs_coordinate:.3g} from the origin)"
        )
    return notes


#: The report options a chunk layer records and ``wvp merge`` requires to agree (they change the points).
CHUNK_OPTIONS = ("method", "mode", "reference", "iterations", "tolerance", "deformation_measure",
                 "deformation_weighting", "weld", "normals", "weights", "rest")


def chunk_info(reader, report: Report, frames) -> dict:
    """The description of a ``layer_only`` run stored in its layer (:func:`wvp.usd_io.read_chunk_info`):
    the source (an absolute path for a file), the FrameSpec, the options of :data:`CHUNK_OPTIONS` and, per
    corrected mesh, where it is authored and its time codes."""
    io = _usd_io()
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
            writer = io.QcWriter(writer, reader, out_path=out)
        except BaseException:
            writer.abort()
            raise
    return reader, writer, mesh_weights


def _timed_read(reader, src, time_codes):
    """``reader.read(src, time_codes)`` and the seconds it took."""
    t0 = time.perf_counter()
    points = reader.read(src, time_codes)
    return points, time.perf_counter() - t0


def surface_faces(face_vertex_counts, face_vertex_indices, hole_indices=None):
    """``(counts, indices)`` of the faces that are surface: those listed in ``hole_indices`` (USD
    ``holeIndices``) removed, so a mesh with holes is treated as open there."""
    counts = np.asarray(face_vertex_counts)
    indices = np.asarray(face_vertex_indices)
    holes = np.asarray(hole_indices if hole_indices is not None else [], dtype=np.int64)
    holes = holes[(holes >= 0) & (holes < len(counts))]
    if not holes.size or np.any(counts < 0):
        return counts, indices
    keep = np.ones(len(counts), dtype=bool)
    keep[holes] = False
    return counts[keep], indices[np.repeat(keep, counts)]


def _mesh_topology(src, *, weld, strict):
    """``(topology, winding)`` of ``src``: hole faces left out, welded on its rest pose, every shell wound
    consistently (:func:`wvp.mesh.consistent_winding`; the winding says what was re-oriented). NumPy only
    (SciPy's k-d tree when there are seams to weld), no Warp. Raises ValueError for a mesh that cannot be
    corrected, naming the face and the time code of the faces (``strict``: also an open one, or one
    whose faces had to be re-oriented)."""
    from .mesh import consistent_winding

    at = f"faces at time code {float(src.time_codes[0])!r}"
    counts, indices = surface_faces(src.face_vertex_counts, src.face_vertex_indices, src.hole_indices)
    holes = len(src.face_vertex_counts) - len(counts)
    try:
        topo = build_topology(
            counts,
            indices,
            orientation=src.orientation,
            rest_points=src.rest_points,
            weld=weld,
            point_count=src.point_count,
        )
    except ValueError as exc:
        raise ValueError(f"{at}: {exc}" + (f" (numbering without the {holes} hole faces)" if holes else "")) from None
    winding = consistent_winding(topo)
    if winding.nonorientable_shells:
        raise ValueError(
            f"{at}: shell(s) {', '.join(map(str, winding.nonorientable_shells))} cannot be wound consistently "
            "(non-orientable surface); no volume to preserve"
        )
    if winding.reoriented_shells:
        if strict:
            raise ValueError(
                f"{at}: faces {', '.join(map(str, winding.flipped_faces[:8]))}"
                + (" ..." if len(winding.flipped_faces) > 8 else "")
                + f" of shell(s) {', '.join(map(str, winding.reoriented_shells))} are wound against their "
                "neighbours; --strict refuses to re-orient them"
            )
        topo = build_topology(
            counts,
            winding.face_vertex_indices,
            orientation=src.orientation,
            rest_points=src.rest_points,
            weld=weld,
            point_count=src.point_count,
        )
    if strict and not topo.is_closed:
        raise ValueError(
            f"open mesh ({len(topo.open_shells)} open shell(s)); --strict refuses to close "
            "open meshes virtually"
        )
    return topo, winding


def float32_floor(rest_points, topo, *, max_abs_coordinate: float) -> np.ndarray:
    """Per shell, the relative volume error float32 positions can resolve:
    ``tol.float32_floor × max|p| × area / |volume|`` (float64 [shells]; see :class:`wvp.tolerances.Tolerances`)."""
    rest = np.asarray(rest_points, dtype=np.float64)[topo.weld_representative]
    a, b, c = (rest[topo.triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    shell_area = np.bincount(topo.shell_of_triangle, weights=area, minlength=topo.shell_count)
    volume = np.abs(np.asarray(signed_volume(np.asarray(rest_points, dtype=np.float64), topo)).reshape(-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(volume > 0, tol.float32_floor * max_abs_coordinate * shell_area / volume, np.inf)


def convergence(shell_error, shell_floor, tolerance) -> np.ndarray:
    """bool [shells]: the worst relative error of each shell (over the frames) is at most
    ``tol.convergence_slack × max(tolerance, float32 floor)``."""
    bound = tol.convergence_slack * np.maximum(float(tolerance), np.asarray(shell_floor))
    return np.asarray(shell_error) <= bound


def _check_finite(time_codes, points) -> None:
    """ValueError naming the authored time code and the point of the first NaN/Inf in ``points`` [n, V, 3]."""
    # NaN propagates through min and max, and an Inf is one of them: two passes without a temporary decide;
    # the per-point mask is built only to name the bad point
    if points.size == 0 or (np.isfinite(points.min()) and np.isfinite(points.max())):
        return
    finite = np.isfinite(points).all(axis=2)
    frame, point = (int(i[0]) for i in np.nonzero(~finite))
    raise ValueError(f"time code {float(time_codes[frame])!r}: point {point} is NaN or Inf")


def _max_abs(points) -> float:
    """max |coordinate| of ``points`` (0.0 when empty; NaN when any is NaN), as ``max(-min, max)``: no
    temporary the size of ``points``."""
    points = np.asarray(points)
    return float(np.maximum(-points.min(), points.max())) if points.size else 0.0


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
) -> MeshReport:
    """Correct one mesh chunk by chunk with ``settings`` on ``device`` (``mask``: per-point weights or
    None). ``prepared``: ``(first frame, its read time, topology or the ValueError of``
    :func:`_mesh_topology` ``)`` when the caller has already read and built them. A frame counts as
    converged at ``settings.tolerance`` (the report)."""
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

    # Warp devices: each correction worker keeps one VolumeCorrector for this mesh (buffers allocated
    # once, reused chunk after chunk; the device layout is shared). OpenCL goes through correct_points
    # with a lead frame. They are built here, on the calling thread: their set-up launches tiled kernels,
    # which Warp's CPU backend cannot run from two threads at once.
    warp_device = not str(device or "").startswith("opencl")
    free_correctors: queue.SimpleQueue = queue.SimpleQueue()
    if warp_device:
        reference_points = ref_frame[0] if ref_frame is not None else None
        for _ in range(pools["workers"]):
            free_correctors.put(VolumeCorrector(topo, rest, settings=settings, reference_points=reference_points,
                                                mask=mask, device=device, max_frames=chunk_frames))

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
    if mr.status != "corrected":
        writer.discard_mesh(src)
        return mr
    mr.tolerance = float(tolerance)
    floors = float32_floor(rest, topo, max_abs_coordinate=max_abs[0])
    errors = np.concatenate(frame_error)
    worst = int(np.argmax(errors))
    mr.worst_relative_error = float(errors[worst])
    mr.worst_time_code = float(times[worst])
    mr.float32_floor = float(np.max(floors))
    mr.max_abs_coordinate = max_abs[0]
    mr.mesh_converged = bool(np.all(convergence(shell_error, floors, mr.tolerance)))
    mr.time_codes = [float(t) for t in times]
    mr.volume_before = [float(v) for v in np.concatenate(before)]
    mr.volume_after = [float(v) for v in np.concatenate(after)]
    mr.iterations = [int(i) for i in np.concatenate(iters)]
    mr.stop_floors = [float(v) for v in np.concatenate(stop_floors)]
    mr.converged = [bool(c) for c in np.concatenate(converged)]
    mr.degenerate_triangles = degenerate
    for key in ("read", "correct", "write"):
        totals[key] += timings[key]
    return mr


def _converged(res, skip: int, tolerance: float) -> np.ndarray:
    """bool [F]: every shell of each frame of ``res`` (from frame ``skip`` on) within ``tolerance`` of its
    target, relative: ``|V - V⁰| <= tolerance · |V⁰|``."""
    after = np.asarray(res.volume_after, dtype=np.float64)[skip:]
    target = np.asarray(res.target_volume, dtype=np.float64)
    return np.all(np.abs(after - target) <= tolerance * np.abs(target), axis=1)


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
