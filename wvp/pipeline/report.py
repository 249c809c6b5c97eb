"""Run reports: what happened to each mesh and to the run, and their JSON form (``wvp.report/1``)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..version import __version__
from .animation import _usd

#: The report format written by :meth:`Report.write_json`; its JSON Schema ships as
#: ``wvp/schemas/report-1.schema.json`` (:func:`report_schema`). A breaking change bumps the number.
REPORT_SCHEMA = "wvp.report/1"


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
    clusters: object = None  # method local: the mesh's wvp.cluster.Clusters
    face_labels: object = None  # method local: int [faces], the cluster of each authored face
    cluster_target: object = None  # method local: float64 [k], the clusters' rest volumes
    cluster_frames: list = field(default_factory=list)  # method local: per frame (before, after, assigned) [k]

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
            **self._clusters_dict(frames),
        }

    def _clusters_dict(self, frames: list) -> dict:
        """The ``clusters`` entry of a local-method mesh (and each frame's cluster volumes, added to
        ``frames``); nothing for the other methods."""
        if self.clusters is None:
            return {}
        def numbers(values):
            return [_json_number(v) for v in values]

        for frame, (before, after, assigned) in zip(frames, self.cluster_frames):
            frame["cluster_volume_before"] = numbers(before)
            frame["cluster_volume_after"] = numbers(after)
            frame["cluster_volume_assigned"] = numbers(assigned)
        c = self.clusters
        return {"clusters": {
            "count": int(c.count), "labels": c.labels.astype(int).tolist(),
            "face_labels": np.asarray(self.face_labels).astype(int).tolist(), "shell": c.shell.astype(int).tolist(),
            "rounds": int(c.rounds), "stop": str(c.stop), "volume_target": numbers(self.cluster_target),
        }}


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
            raise _usd().UsdPipelineError(text)
        notes.append(text)
    elif mr.float32_floor > mr.tolerance and mr.worst_relative_error > mr.tolerance:
        notes.append(
            f"{where}: limited by float32 precision: worst relative volume error {mr.worst_relative_error:.3g} "
            f"(tolerance {mr.tolerance:g}); float32 points cannot resolve better than about "
            f"{mr.float32_floor:.2g} here (points up to {mr.max_abs_coordinate:.3g} from the origin)"
        )
    return notes


def volume_summary(volumes, target) -> tuple[float, float]:
    """(min, max) of ``volumes / target - 1``: the relative volume change across an animation."""
    v = np.asarray(volumes, dtype=np.float64)
    if v.size == 0 or target == 0:
        return float("nan"), float("nan")
    rel = v / target - 1.0
    return float(rel.min()), float(rel.max())
