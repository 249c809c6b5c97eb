"""Stage reading: open a source, find the animated meshes on a stage, bake skinning, read points per time code."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom  # Tf.ErrorException is a RuntimeError

from .discovery import _MeshDiscovery
from .errors import UsdPipelineError, tf_message
from .frames import FrameRange, parse_frame_ranges, select_authored
from .paths import USD_EXTENSIONS, _ar_extension, _ar_resolves


@dataclass(frozen=True)
class NormalsSource:
    """Authored normals of a mesh: attribute name (``normals`` or ``primvars:normals``), interpolation
    (``vertex``, ``varying``, ``faceVarying``, ``uniform``, ``constant``) and whether they are indexed."""

    name: str
    interpolation: str
    indexed: bool


@dataclass
class MeshSource:
    """One animated mesh found on a stage (host-side description, no pxr objects).

    Attributes:
        path: prim path, e.g. ``/Root/Mesh``.
        face_vertex_counts, face_vertex_indices: int32 topology (read at the first time code).
        orientation: ``rightHanded`` or ``leftHanded``.
        point_count: points per frame.
        time_codes: float64 [F] time codes to process, exactly as authored (no rounding).
        rest_points: float32 [point_count, 3]: the UsdSkel bind points; for a point cache the ``--rest``
            frame, else the default ``points`` value when authored, else the first authored sample of the
            whole attribute (never the first frame of a selected range).
        rest_source: ``"bind"``, ``"frame"``, ``"default"`` or ``"first-sample"``.
        skinned: points come from UsdSkel skinning (baked in the session layer).
        skel_root: path of the SkelRoot above a skinned mesh, else None.
        normals: authored normals, or None.
        rest_normals: float32 [N, 3], the authored normals of the rest pose in their interpolation, indexed
            ones flattened (the default value, else the value at the rest or first time code); None when
            there are none or their count does not match the interpolation.
        has_velocities: ``velocities`` or ``accelerations`` are authored (they get blocked).
        rest_time_code: the authored time code whose points are the rest pose (``first-sample`` and
            ``frame`` rest sources), else None.
        authored_time_codes: float64, every authored time sample of ``points`` (the whole attribute).
        hole_indices: int32 face ids listed in ``holeIndices`` (not part of the surface).
        spec_path: where the override is authored in the layer: ``path``, or the path inside the variant
            that holds the mesh's points (``/Root{look=a}Mesh``), so each variant keeps its own input.
        problem: why the mesh cannot be corrected (bad faces, time-varying topology), naming the time
            code; None for a good mesh. The pipeline skips such a mesh (``--strict``: fails).
    """

    path: str
    face_vertex_counts: np.ndarray
    face_vertex_indices: np.ndarray
    orientation: str
    point_count: int
    time_codes: np.ndarray
    rest_points: np.ndarray | None
    rest_source: str
    skinned: bool = False
    skel_root: str | None = None
    normals: NormalsSource | None = None
    rest_normals: np.ndarray | None = None
    has_velocities: bool = False
    rest_time_code: float | None = None
    authored_time_codes: np.ndarray | None = None
    hole_indices: np.ndarray | None = None
    spec_path: str | None = None
    problem: str | None = None

    @property
    def layer_path(self) -> str:
        """The path the override layer authors this mesh at (see ``spec_path``)."""
        return self.spec_path or self.path


def _vt_to_numpy(value) -> np.ndarray:
    return np.array(value, dtype=np.float32, copy=True).reshape(-1, 3)


class StageReader(_MeshDiscovery):
    """Open a stage read-only, bake skinning into its session layer, and read animated meshes.

    Args:
        path: input file, or an identifier Ar resolves (a search-path or package-relative
            ``a.usdz[b.usdc]`` identifier, a URI of a registered resolver); kept as given in ``identifier``.
        mask: prim paths to process (each must be a ``UsdGeom.Mesh`` that is animated); None: every mesh
            whose points are time-sampled or that is bound to a skeleton.
        frames: which authored time samples to read: a FrameSpec string, :class:`FrameRange` s or time
            codes (see :func:`select_authored`); None: every authored time sample of the mesh's points
            within the stage's start/end time codes (when authored, ± ``tol.time_code``). Frames beyond the
            authored samples of a mesh are an error naming its authored range.
        rest: a time code whose authored points are the rest pose of point caches (``--rest``); None:
            the default ``points`` value when authored, else the first authored sample of the whole
            attribute, whatever ``frames`` says. Skinned meshes always rest in their bind pose.
    Raises:
        UsdPipelineError: missing file, unreadable stage, missing/non-mesh/instance-proxy mask prim,
            empty frame range or one outside the authored samples, a point count that changes over time.
    """

    def __init__(self, path, *, mask=None, frames=None, exclude=None, mute=(), rest=None):
        self.warnings: list[str] = []
        # path, Ar identifier, Usd.Stage or Sdf.Layer -> a stage of wvp's own (see open_source);
        # identifier: the input as given (a stage's: its root layer's file, else its identifier)
        self.stage, self.path, self.identifier = open_source(path, mute=mute)
        # Every edit (the skinning bake) goes to the anonymous in-memory session layer, which is never
        # saved: the input files (usdz archives included) stay byte-identical.
        self.session = self.stage.GetSessionLayer()
        self.stage.SetEditTarget(Usd.EditTarget(self.session))
        if frames is None or (isinstance(frames, list) and frames and isinstance(frames[0], FrameRange)):
            self.frames = frames
        else:
            try:
                self.frames = parse_frame_ranges(frames)
            except UsdPipelineError as exc:
                raise UsdPipelineError(f"{self.path}: {exc}") from None
        self.rest_frame = None if rest is None else float(rest)
        #: meshes found but not correctable as such: (prim path, reason), e.g. meshes inside instances
        self.skipped: list[tuple[str, str]] = []
        mask_paths = self._parse_mask(mask)
        self.exclude = self._parse_mask(exclude, flag="--exclude") if exclude is not None else []
        self._bake(mask_paths)
        self.meshes: list[MeshSource] = self._find_meshes(mask_paths)

    def _stage_range(self):
        if self.stage.HasAuthoredTimeCodeRange():
            return self.stage.GetStartTimeCode(), self.stage.GetEndTimeCode()
        return None

    def _select_times(self, path: str, samples: np.ndarray, *, explicit: bool) -> np.ndarray | None:
        """The authored time samples of a mesh to correct (see the class docstring); None: skip it."""
        from ..tolerances import tol

        eps = tol.time_code
        if self.frames is None:
            rng = self._stage_range()
            times = samples
            if rng is not None and samples.size:
                times = samples[(samples >= rng[0] - eps) & (samples <= rng[1] + eps)]
        else:
            if samples.size == 0:
                raise UsdPipelineError(f"{self.path}: prim {path} has no authored time samples (not animated?)")
            lo, hi = float(samples[0]), float(samples[-1])
            outside = [r for r in self.frames if r.start < lo - eps or r.end > hi + eps]
            span = self._authored_span if not explicit and self._authored_span else (lo, hi)
            beyond = [r for r in self.frames if r.start < span[0] - eps or r.end > span[1] + eps]
            if beyond or (outside and explicit):
                raise UsdPipelineError(
                    f"{self.path}: prim {path}: frames {','.join(r.text() for r in outside)} lie outside its "
                    f"authored time samples {lo:.10g}..{hi:.10g} ({samples.size} samples)"
                )
            if outside:  # within another mesh's samples: this one is corrected where it has samples
                self.warnings.append(
                    f"{path}: frames {','.join(r.text() for r in outside)} lie partly outside its authored time "
                    f"samples {lo:.10g}..{hi:.10g}; corrected at its samples only"
                )
            times = select_authored(samples, self.frames, eps=eps)
        if times.size == 0:
            if explicit:
                raise UsdPipelineError(
                    f"{self.path}: prim {path} has no authored time samples in the frame range "
                    "(empty frame range; not animated?)"
                )
            where = "the stage's range" if self.frames is None else "the frame range"
            self.warnings.append(f"{path}: no authored time samples in {where}, skipped")
            return None
        return times

    def _rest_pose(self, path, points_attr, samples, *, skinned):
        """(rest points float32 [V, 3], rest source, rest time code): the bind pose of a skinned mesh; for a
        point cache the ``--rest`` frame, else the authored default, else the first authored sample."""
        if skinned:
            return _vt_to_numpy(points_attr.Get(Usd.TimeCode.Default())), "bind", None
        if self.rest_frame is not None:
            match = select_authored(samples, [FrameRange(self.rest_frame, self.rest_frame)])
            if match.size == 0:
                lo, hi = (f"{samples[0]:.10g}", f"{samples[-1]:.10g}") if samples.size else ("-", "-")
                raise UsdPipelineError(
                    f"{self.path}: prim {path}: --rest {self.rest_frame:g} is not an authored time sample "
                    f"(authored {lo}..{hi})"
                )
            t = float(match[0])
            return _vt_to_numpy(points_attr.Get(Usd.TimeCode(t))), "frame", t
        rest = points_attr.Get(Usd.TimeCode.Default())
        if rest is not None and len(rest) > 0:
            return _vt_to_numpy(rest), "default", None
        t = float(samples[0])
        return _vt_to_numpy(points_attr.Get(Usd.TimeCode(t))), "first-sample", t

    def _topology_problem(self, mesh, times) -> str | None:
        """Why the faces of ``mesh`` cannot be used over ``times``: none, or topology that changes."""
        for attr in (mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr(), mesh.GetHoleIndicesAttr()):
            stamps = attr.GetTimeSamples()
            if len(stamps) < 2:
                continue
            first = np.asarray(attr.Get(Usd.TimeCode(float(times[0]))))
            for t in stamps:
                value = np.asarray(attr.Get(Usd.TimeCode(t)))
                if value.shape != first.shape or not np.array_equal(value, first):
                    return (
                        f"{attr.GetName()} is time-sampled and changes at time code {float(t)!r} (topology "
                        "that changes over time); wvp needs a fixed topology"
                    )
        return None

    def _spec_path(self, prim, points_attr) -> str:
        """The mesh's path inside the variant that holds its strongest ``points`` opinion on this stage's
        layer stack (``/Root{look=a}Mesh``), else its own path."""
        stack = set(self.stage.GetLayerStack(includeSessionLayers=False))
        for spec in points_attr.GetPropertyStack(Usd.TimeCode.EarliestTime()):
            if spec.layer in stack:
                prim_path = spec.path.GetPrimPath()
                if prim_path.ContainsPrimVariantSelection():
                    return str(prim_path)
                break
        return str(prim.GetPath())

    def _describe(self, prim, *, explicit: bool) -> MeshSource | None:
        mesh = UsdGeom.Mesh(prim)
        path = str(prim.GetPath())
        points_attr = mesh.GetPointsAttr()
        skinned = prim.GetPath() in self._skinned
        samples = np.asarray(points_attr.GetTimeSamples(), dtype=np.float64)
        times = self._select_times(path, samples, explicit=explicit)
        if times is None:
            return None
        t0 = Usd.TimeCode(float(times[0]))
        first = points_attr.Get(t0)
        if first is None:
            raise UsdPipelineError(f"{self.path}: prim {path} has no points at time code {float(times[0])!r}")
        point_count = len(first)
        rest_np, rest_source, rest_time = self._rest_pose(path, points_attr, samples, skinned=skinned)
        if len(rest_np) != point_count:
            raise UsdPipelineError(
                f"{self.path}: prim {path}: rest pose ({rest_source}) has {len(rest_np)} points but time code "
                f"{float(times[0])!r} has {point_count}"
            )
        counts = mesh.GetFaceVertexCountsAttr().Get(t0)
        indices = mesh.GetFaceVertexIndicesAttr().Get(t0)
        holes = mesh.GetHoleIndicesAttr().Get(t0)
        problem = None
        if counts is None or indices is None or len(counts) == 0:
            problem = f"no faces at time code {float(times[0])!r}"
        else:
            problem = self._topology_problem(mesh, times)
        counts = np.asarray(counts if counts is not None else [], dtype=np.int32)
        indices = np.asarray(indices if indices is not None else [], dtype=np.int32)
        normals = None
        pv_api = UsdGeom.PrimvarsAPI(prim)
        pv = pv_api.GetPrimvar("normals")
        if pv and pv.HasAuthoredValue():
            normals = NormalsSource("primvars:normals", str(pv.GetInterpolation()), bool(pv.IsIndexed()))
        elif mesh.GetNormalsAttr().HasAuthoredValue():
            normals = NormalsSource("normals", str(mesh.GetNormalsInterpolation()), False)
        has_vel = any(
            prim.GetAttribute(n) and prim.GetAttribute(n).HasAuthoredValue()
            for n in ("velocities", "accelerations")
        )
        return MeshSource(
            path=path,
            face_vertex_counts=counts,
            face_vertex_indices=indices,
            orientation=str(mesh.GetOrientationAttr().Get(t0) or "rightHanded"),
            point_count=point_count,
            time_codes=np.asarray(times, dtype=np.float64),
            rest_points=rest_np,
            rest_source=rest_source,
            skinned=skinned,
            skel_root=str(self._skinned[prim.GetPath()])
            if skinned and self._skinned[prim.GetPath()]
            else None,
            normals=normals,
            rest_normals=self._rest_normals(prim, normals, rest_time, times[0], len(indices), point_count),
            has_velocities=has_vel,
            rest_time_code=rest_time,
            authored_time_codes=samples,
            hole_indices=np.asarray(holes if holes is not None else [], dtype=np.int32),
            spec_path=self._spec_path(prim, points_attr),
            problem=problem,
        )

    def _rest_normals(self, prim, normals, rest_time, first_time, corner_count, point_count):
        """The authored normals of the rest pose (see ``MeshSource.rest_normals``), or None. A skinned mesh's
        default value is its bind-pose normals (the bake only adds time samples)."""
        if normals is None:
            return None
        expected = {"faceVarying": corner_count, "vertex": point_count, "varying": point_count}
        if normals.interpolation not in expected:
            return None
        if normals.name == "primvars:normals":
            pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("normals")
            attr, read = pv.GetAttr(), pv.ComputeFlattened
        else:
            attr = UsdGeom.Mesh(prim).GetNormalsAttr()
            read = attr.Get
        candidates = [Usd.TimeCode.Default()]
        candidates += [Usd.TimeCode(float(t)) for t in (rest_time, first_time) if t is not None]
        for t in candidates:
            if attr.Get(t) is None:
                continue
            value = read(t)
            if value is not None and len(value) == expected[normals.interpolation]:
                return _vt_to_numpy(value)
            return None
        return None

    # ---- reading ---------------------------------------------------------------------------------
    def read(self, mesh: MeshSource, time_codes) -> np.ndarray:
        """Composed points of ``mesh`` at ``time_codes`` -> float32 [len(time_codes), point_count, 3].

        Raises UsdPipelineError naming the time code when a frame is missing or its point count differs.
        """
        attr = self.stage.GetPrimAtPath(mesh.path).GetAttribute("points")
        out = np.empty((len(time_codes), mesh.point_count, 3), dtype=np.float32)
        for i, t in enumerate(time_codes):
            value = attr.Get(Usd.TimeCode(float(t)))
            if value is None:
                raise UsdPipelineError(
                    f"{self.path}: prim {mesh.path} has no points at time code {float(t)!r}"
                )
            if len(value) != mesh.point_count:
                raise UsdPipelineError(
                    f"{self.path}: prim {mesh.path}: point count changes over time ({mesh.point_count} "
                    f"at time code {float(mesh.time_codes[0])!r}, {len(value)} at time code {float(t)!r}); wvp needs a "
                    "fixed topology"
                )
            out[i] = np.asarray(value, dtype=np.float32).reshape(-1, 3)
        return out

    def read_weights(self, mesh: MeshSource, name: str) -> np.ndarray:
        """Per-point weights of ``mesh`` from its primvar ``name`` (``wvp:weight`` and
        ``primvars:wvp:weight`` name the same one) at its first time code -> float64 [point_count] in
        [0, 1] (indexed primvars are flattened).

        Raises UsdPipelineError naming the file, prim and primvar when it is missing, not ``vertex`` /
        ``varying``, not a scalar array, of the wrong length, or has a value outside [0, 1] (or NaN).
        """
        base = name.removeprefix("primvars:")
        where = f"{self.path}: prim {mesh.path}: weights primvar primvars:{base}"
        pv = UsdGeom.PrimvarsAPI(self.stage.GetPrimAtPath(mesh.path)).GetPrimvar(base)
        if not pv or not pv.HasAuthoredValue():
            raise UsdPipelineError(f"{where} not found")
        interpolation = str(pv.GetInterpolation())
        if interpolation not in ("vertex", "varying"):
            raise UsdPipelineError(
                f"{where} has {interpolation} interpolation; weights need vertex (one value per point)"
            )
        type_name = pv.GetTypeName()
        if type_name.scalarType not in (Sdf.ValueTypeNames.Float, Sdf.ValueTypeNames.Double,
                                        Sdf.ValueTypeNames.Half) or not type_name.isArray:
            raise UsdPipelineError(f"{where} is {type_name}; weights need float[] (one value per point)")
        t0 = float(mesh.time_codes[0])
        value = pv.ComputeFlattened(Usd.TimeCode(t0))
        weights = np.asarray(value if value is not None else [], dtype=np.float64).reshape(-1)
        if len(weights) != mesh.point_count:
            raise UsdPipelineError(
                f"{where} has {len(weights)} values at time code {t0!r} but the mesh has "
                f"{mesh.point_count} points"
            )
        bad = np.flatnonzero(~((weights >= 0.0) & (weights <= 1.0)))
        if bad.size:
            raise UsdPipelineError(
                f"{where}: value {float(weights[bad[0]])!r} at point {int(bad[0])} is outside [0, 1] "
                f"({bad.size} such point(s))"
            )
        return weights

    def used_layer_paths(self) -> set[str]:
        """Real paths of every file layer the stage uses (the output must not replace any of them)."""
        paths = {os.path.realpath(self.path)}
        for layer in self.stage.GetUsedLayers():
            real = layer.realPath
            if real:
                # a usdz member resolves to "archive.usdz[member]"
                paths.add(os.path.realpath(real.split("[", 1)[0]))
        return paths


# ---- stages a DCC session holds: sources, target layers, prefixes, QC ------------------------------
def open_source(source, *, mute=()) -> tuple[Usd.Stage, Path, str]:
    """A stage of wvp's own on ``source``, the name errors give it and the identifier that names it.

    Args:
        source: a file path; an identifier Ar resolves (a search-path or package-relative
            ``a.usdz[b.usdc]`` identifier, a URI of a registered resolver) or an anonymous layer's
            ``anon:…``; an ``Sdf.Layer`` (a stage on it); or a ``Usd.Stage``, in memory or opened: then a
            second stage on the same root layer and resolver context, whose session layer is an anonymous
            layer of wvp's that sublayers the user's session layer. Layers are shared, not copied, and wvp
            never edits the user's stage or its layers (the skinning bake goes to wvp's session layer).
        mute: identifiers of layers this stage ignores (the layer wvp authors into, so its own earlier
            output, e.g. the previous frame of a per-frame loop, never reads back as input).
    Returns ``(stage, name, identifier)``: ``identifier`` is a path or identifier as given, for a stage or
    layer its root layer's file (else its identifier).
    Raises UsdPipelineError: missing file, unknown identifier, unreadable stage, a muted root layer.
    """
    if isinstance(source, (Usd.Stage, Sdf.Layer)):
        root = source.GetRootLayer() if isinstance(source, Usd.Stage) else source
        identifier = root.realPath or root.identifier
        if isinstance(source, Usd.Stage):
            session = Sdf.Layer.CreateAnonymous("wvp-bake.usda")
            if source.GetSessionLayer() is not None:
                session.subLayerPaths.append(source.GetSessionLayer().identifier)
            stage = Usd.Stage.Open(root, session, source.GetPathResolverContext(), Usd.Stage.LoadAll)
        else:
            stage = Usd.Stage.Open(root, Usd.Stage.LoadAll)
        name = Path(identifier)
    else:
        identifier = os.fspath(source) if isinstance(source, os.PathLike) else str(source)
        name = Path(source)
        anonymous = identifier.startswith("anon:") and Sdf.Layer.Find(identifier)
        if not anonymous:
            if not name.is_file() and not _ar_resolves(identifier):
                raise UsdPipelineError(f"{name}: no such file")
            if "." + _ar_extension(identifier).lower() not in USD_EXTENSIONS:
                raise UsdPipelineError(f"{name}: not a USD file (expected one of {', '.join(USD_EXTENSIONS)})")
        try:
            stage = Usd.Stage.Open(identifier, Usd.Stage.LoadAll)
        except RuntimeError as exc:
            raise UsdPipelineError(f"{name}: cannot open stage: {tf_message(exc)}") from None
    if stage is None:
        raise UsdPipelineError(f"{name}: cannot open stage")
    for muted in mute:
        if muted == stage.GetRootLayer().identifier:
            raise UsdPipelineError(
                f"{name}: layer {muted} is the stage's root layer; wvp reads the stage with the layer it "
                "authors into muted, and a root layer cannot be muted: pass layer= the session layer or a "
                "layer the session layer sublayers"
            )
        stage.MuteLayer(muted)
    return stage, name, identifier
