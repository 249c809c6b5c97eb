"""Whole-animation API for Python users: read_usd, correct and write_usd on in-memory meshes."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..core.settings import CorrectionSettings
from ..dispatch import correct_points
from ..geometry import signed_volume
from .prepare import _mesh_topology, _normals_for, check_encloses_volume


def _usd():
    from .. import usd  # pxr is imported here, on first use only

    return usd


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
        hole_indices: int32 ids of the faces listed in ``holeIndices`` (not surface: the mesh is open
            there), or None for none.
        correction: filled by :func:`correct`: volumes before/after/target, iterations, winding, timings.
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
    hole_indices: np.ndarray | None = None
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
    Raises wvp.usd.UsdPipelineError naming file, prim and time code.
    """
    io = _usd()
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
        hole_indices=src.hole_indices,
    )


def correct(animated_mesh: AnimatedMesh, *, settings: CorrectionSettings | None = None, device=None, mask=None,
            weld: bool = True, strict: bool = False, **options) -> AnimatedMesh:
    """Volume-correct every frame of ``animated_mesh``; returns a new AnimatedMesh (input untouched).

    ``settings`` (:class:`wvp.CorrectionSettings`; ``options`` replace single fields of it, e.g.
    ``method="deformation"``; a numeric ``reference`` is a frame index), ``device``, ``mask`` (per-point
    weights), ``weld`` (coincident rest points are one vertex), ``strict`` (an open mesh, or one with
    faces wound against their neighbours, is an error). The topology is the one ``wvp correct`` builds:
    ``hole_indices`` faces left out, each shell wound consistently (faces wound against their neighbours
    are re-oriented for the volume).
    The result's ``correction`` dict holds ``volume_before``/``volume_after`` [F, shells],
    ``target_volume``, ``iterations``, the winding (``reoriented_shells``, ``flipped_faces``,
    ``inside_out_shells``), ``timings``, ``settings``.
    Raises ValueError naming the prim when the mesh cannot be corrected (degenerate or non-orientable
    topology, NaN points, open or mis-wound + strict).
    """
    settings = CorrectionSettings.build(settings, **options)
    m = animated_mesh
    try:
        topo, winding = _mesh_topology(m, weld=weld, strict=strict, rest_points=m.reference_points)
        check_encloses_volume(m.reference_points, topo)
    except ValueError as exc:
        raise ValueError(f"{m.path}: {exc}") from None
    res = correct_points(m.points, topo, settings=settings, rest_points=m.reference_points, device=device,
                         mask=mask)
    rest_volume = np.asarray(signed_volume(np.asarray(m.reference_points, dtype=np.float64), topo)).reshape(-1)
    corrected = replace(m, points=np.asarray(res.points, dtype=np.float32))
    corrected.correction = {
        "volume_before": np.asarray(res.volume_before),
        "volume_after": np.asarray(res.volume_after),
        "target_volume": np.asarray(res.target_volume),
        "iterations": np.asarray(res.iterations),
        "open_shells": list(res.open_shells),
        "degenerate_triangles": int(res.degenerate_triangles),
        "reoriented_shells": [int(k) for k in winding.reoriented_shells],
        "flipped_faces": [int(f) for f in winding.flipped_faces],
        "inside_out_shells": [int(k) for k in np.flatnonzero(rest_volume < 0)],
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
    from .. import outputs

    io = _usd()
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
