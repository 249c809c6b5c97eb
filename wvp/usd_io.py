"""USD in and out: find animated meshes on a stage, read their frames, write a sparse corrected layer.

This is the only wvp module that imports ``pxr``. It speaks NumPy to the rest of wvp:

- :class:`StageReader` opens a stage (``.usd/.usda/.usdc/.usdz``) read-only, bakes UsdSkel skinning into
  the stage's in-memory session layer (``UsdSkel.BakeSkinning``; nothing is ever saved, so the input files
  are never touched), finds the meshes to correct and reads their points per time code with composed
  ``UsdAttribute.Get`` (references, value clips and layer offsets apply).
- :class:`OverrideWriter` authors, with the Sdf API inside ``Sdf.ChangeBlock``, a layer of ``over`` specs
  only: corrected ``points`` and ``extent`` per time sample, recomputed (or blocked) normals, blocked
  ``velocities``/``accelerations``, recomputed ``extentsHint`` where the input has one, and for skinned
  meshes an inert binding that stops every reader from skinning the corrected points a second time while
  the SkelRoot stays (validator-clean UsdSkel). A small root layer sublayers ``[override, original]``.
  Files are written to a temporary name in the output directory and renamed, so a failure never leaves a
  half-written output.
"""

from __future__ import annotations

import json
import os
import re
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Pcp, Sdf, Usd, UsdGeom, UsdSkel, UsdUtils, Vt  # Tf.ErrorException is a RuntimeError

from .outputs import check_not_directory, replace_together, temporary_token
from .pipeline import SOURCE_PATH_MODES

__all__ = [
    "LayerWriter",
    "MeshSource",
    "NormalsSource",
    "OverrideWriter",
    "QcWriter",
    "StageReader",
    "UsdPipelineError",
    "merge_chunk_layers",
    "open_source",
    "override_path_for",
    "parse_frame_spec",
    "read_chunk_info",
    "source_asset_path",
    "tf_message",
    "validate_stage",
    "write_point_cache",
    "write_skinned_bend",
]

#: customLayerData key of a chunk layer's description (JSON text, :func:`read_chunk_info`).
CHUNK_INFO_KEY = "wvp:chunk"
#: Format tag of that description; a change that old merges cannot read bumps the number.
CHUNK_FORMAT = "wvp.chunk/1"

#: Extensions Usd.Stage.Open accepts that wvp reads.
USD_EXTENSIONS = (".usd", ".usda", ".usdc", ".usdz")


#: The override layer is saved (appended to its temporary usdc file) whenever this many points have been
#: authored since the last save: Sdf then drops the in-memory copies, so writing a long cache keeps
#: about 100 MB of samples in memory instead of the whole animation.
SAVE_EVERY_POINT_FRAMES = 8_000_000


class UsdPipelineError(ValueError):
    """A USD input/output problem the user must fix; the message names the file, prim and time code."""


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


def override_path_for(out_path: str | os.PathLike) -> Path:
    """``shot.usda`` -> ``shot.wvp.usdc`` beside it: the sparse layer the root file sublayers."""
    out = Path(out_path)
    return out.with_name(out.stem + ".wvp.usdc")


@dataclass(frozen=True)
class FrameRange:
    """One part of a FrameSpec: ``start:end x stride`` in time codes (a single frame has start == end)."""

    start: float
    end: float
    stride: float = 1.0

    def text(self) -> str:
        if self.start == self.end:
            return f"{self.start:g}"
        return f"{self.start:g}:{self.end:g}" + (f"x{self.stride:g}" if self.stride != 1.0 else "")


def parse_frame_ranges(spec) -> list[FrameRange]:
    """A FrameSpec (``1:100x2``, ``101``, ``1:10,20:30``) -> its ranges, via
    ``UsdUtils.TimeCodeRange.CreateFromFrameSpec``, without enumerating the frames (``1:100000000`` is
    three numbers). Time codes (a sequence of numbers) become single-frame ranges. Raises
    UsdPipelineError on a bad or empty spec."""
    if not isinstance(spec, str):
        times = np.asarray(spec, dtype=np.float64).ravel()
        if times.size == 0:
            raise UsdPipelineError("empty frame range")
        if not np.all(np.isfinite(times)):
            raise UsdPipelineError(f"frame time codes must be finite, got {times[~np.isfinite(times)][0]!r}")
        return [FrameRange(float(t), float(t)) for t in np.unique(times)]
    ranges = []
    for part in str(spec).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            rng = UsdUtils.TimeCodeRange.CreateFromFrameSpec(part)
        except RuntimeError as exc:  # Tf.ErrorException: message names the spec
            raise UsdPipelineError(f"invalid frame spec {part!r}: {tf_message(exc)}") from None
        if not rng.IsValid():
            raise UsdPipelineError(f"invalid frame spec {part!r}")
        start, end = rng.startTimeCode.GetValue(), rng.endTimeCode.GetValue()
        stride = abs(float(rng.stride)) or 1.0
        ranges.append(FrameRange(min(start, end), max(start, end), stride))
    if not ranges:
        raise UsdPipelineError(f"frame spec {spec!r} selects no frames (empty frame range)")
    return ranges


def select_authored(samples, ranges, *, eps: float | None = None) -> np.ndarray:
    """The authored time codes among ``samples`` (float64, sorted) that ``ranges`` select, exactly as
    authored: a stride-1 range takes every sample in ``[start - eps, end + eps]`` (sub-frames and drifting
    codes such as ``5.0000004`` included); a longer stride or a single frame takes the samples within
    ``eps`` of one of its frames. ``eps`` defaults to ``tol.time_code``."""
    from .tolerances import tol

    eps = tol.time_code if eps is None else float(eps)
    samples = np.asarray(samples, dtype=np.float64)
    keep = np.zeros(samples.shape, dtype=bool)
    for r in ranges:
        inside = (samples >= r.start - eps) & (samples <= r.end + eps)
        if r.stride != 1.0 or r.start == r.end:
            steps = (samples - r.start) / r.stride
            inside &= np.abs(steps - np.round(steps)) * r.stride <= eps
        keep |= inside
    return samples[keep]


def parse_frame_spec(spec: str) -> np.ndarray:
    """A FrameSpec (``1:100x2``, ``101``, ``1:10,20:30``) -> float64 time codes, via
    ``UsdUtils.TimeCodeRange.CreateFromFrameSpec``. Raises UsdPipelineError on a bad or empty spec."""
    times: list[float] = []
    for part in str(spec).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            rng = UsdUtils.TimeCodeRange.CreateFromFrameSpec(part)
        except RuntimeError as exc:  # Tf.ErrorException: message names the spec
            raise UsdPipelineError(f"invalid frame spec {part!r}: {tf_message(exc)}") from None
        if not rng.IsValid():
            raise UsdPipelineError(f"invalid frame spec {part!r}")
        times.extend(t.GetValue() for t in rng)
    if not times:
        raise UsdPipelineError(f"frame spec {spec!r} selects no frames (empty frame range)")
    return np.unique(np.asarray(times, dtype=np.float64))


_TF_ERROR = re.compile(r"Error in '[^']*' at line \d+ in file [^:]*: '(.*?)'(?=\s*(?:Error in |$))", re.DOTALL)


def tf_message(exc: BaseException) -> str:
    """The user-facing text of a pxr error (``Tf.ErrorException``) on one line: the quoted messages only,
    without pxr's internal function names, source files and line numbers; other errors as they are."""
    text = str(exc).strip()
    parts = [" ".join(m.split()) for m in _TF_ERROR.findall(text)]
    return "; ".join(p for p in parts if p) or " ".join(text.split())


def _ar_resolves(identifier: str) -> bool:
    """True when the asset resolver finds ``identifier`` (search paths, package-relative paths, URIs)."""
    from pxr import Ar

    try:
        return bool(str(Ar.GetResolver().Resolve(identifier)))
    except RuntimeError:  # Tf.ErrorException from a resolver plugin
        return False


def _ar_extension(identifier: str) -> str:
    """The file format extension of an asset path (of the packaged member for ``a.usdz[b.usdc]``)."""
    from pxr import Ar

    return str(Ar.GetResolver().GetExtension(identifier))


def _vt_to_numpy(value) -> np.ndarray:
    return np.array(value, dtype=np.float32, copy=True).reshape(-1, 3)


class StageReader:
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

    # ---- discovery -------------------------------------------------------------------------------
    def _parse_mask(self, mask, *, flag="--mask"):
        """Prim paths of ``mask`` (list or comma-separated string): any prim; a Mesh is taken itself, any
        other prim stands for the animated meshes beneath it (as usdview's population mask)."""
        if mask is None:
            return None
        if isinstance(mask, str):
            mask = [m for m in mask.split(",")]
        paths = []
        for text in mask:
            text = str(text).strip()
            if not text:
                continue
            if not Sdf.Path.IsValidPathString(text) or not Sdf.Path(text).IsAbsolutePath():
                raise UsdPipelineError(f"{self.path}: {flag} entry {text!r} is not an absolute prim path")
            prim = self.stage.GetPrimAtPath(text)
            if not prim:
                raise UsdPipelineError(f"{self.path}: prim {text} not found")
            if prim.IsInstanceProxy():
                raise UsdPipelineError(
                    f"{self.path}: prim {text} is an instance proxy; wvp cannot author overrides inside "
                    "an instance (mask the prototype's source or de-instance it)"
                )
            paths.append(prim.GetPath())
        if not paths:
            raise UsdPipelineError(f"{self.path}: {flag} is empty")
        return paths

    def _bake(self, mask_paths):
        """Bake skinning of the SkelRoots that hold the meshes to process into the session layer."""
        roots = []
        if mask_paths is None:
            roots = [UsdSkel.Root(p) for p in self.stage.Traverse() if p.IsA(UsdSkel.Root)]
        else:
            seen = set()
            for path in mask_paths:
                prim = self.stage.GetPrimAtPath(path)
                # the SkelRoot above the masked prim, and those beneath it
                found = [UsdSkel.Root.Find(prim)] + [
                    UsdSkel.Root(p) for p in Usd.PrimRange(prim) if p.IsA(UsdSkel.Root)
                ]
                for root in found:
                    if root and root.GetPath() not in seen:
                        seen.add(root.GetPath())
                        roots.append(root)
        # A nested SkelRoot is baked with its outermost ancestor. Record the roots before baking: the bake
        # turns them into Xforms on the session layer.
        roots = [r for r in roots if not UsdSkel.Root.Find(r.GetPrim().GetParent())]
        root_paths = [r.GetPath() for r in roots]
        interval = Gf.Interval.GetFullInterval()
        self._skinned: dict[Sdf.Path, Sdf.Path | None] = {}
        for root in roots:
            try:
                ok = UsdSkel.BakeSkinning(root, interval)
            except RuntimeError as exc:
                raise UsdPipelineError(
                    f"{self.path}: skinning of {root.GetPath()} failed: {tf_message(exc)}"
                ) from None
            if not ok:
                raise UsdPipelineError(f"{self.path}: skinning of {root.GetPath()} failed")
        # Skinned meshes are those whose points the bake authored.
        for mesh_path in self._session_mesh_paths():
            owner = None
            for root_path in root_paths:
                if mesh_path.HasPrefix(root_path):
                    owner = root_path
            self._skinned[mesh_path] = owner

    def _session_mesh_paths(self):
        found = []

        def visit(path):
            if path.IsPropertyPath() and path.name == "points" and self.session.ListTimeSamplesForPath(path):
                found.append(path.GetPrimPath())

        self.session.Traverse(Sdf.Path.absoluteRootPath, visit)
        return found

    def _find_meshes(self, mask_paths) -> list[MeshSource]:
        explicit: set = set()
        if mask_paths is None:
            prims = self._animated_meshes(self.stage.Traverse())
            prims += self._note_instanced_meshes({p.GetPath() for p in prims})
        else:
            prims = []
            for path in mask_paths:
                prim = self.stage.GetPrimAtPath(path)
                if prim.IsA(UsdGeom.Mesh):
                    explicit.add(prim.GetPath())
                    beneath = [prim]
                else:
                    beneath = self._animated_meshes(Usd.PrimRange(prim))
                    if not beneath:
                        raise UsdPipelineError(
                            f"{self.path}: prim {path} ({prim.GetTypeName() or 'typeless prim'}) has no "
                            "animated mesh beneath it"
                        )
                prims.extend(p for p in beneath if p not in prims)
        prims = [p for p in prims if not any(p.GetPath().HasPrefix(e) for e in self.exclude)]
        if mask_paths is not None and not prims:
            raise UsdPipelineError(f"{self.path}: --exclude leaves no mesh of --mask to correct")
        spans = [UsdGeom.Mesh(p).GetPointsAttr().GetTimeSamples() for p in prims]
        spans = [(t[0], t[-1]) for t in spans if t]
        #: first and last authored sample over every mesh found: a FrameSpec must lie within it
        self._authored_span = (min(a for a, _ in spans), max(b for _, b in spans)) if spans else None
        meshes = [self._describe(prim, explicit=prim.GetPath() in explicit) for prim in prims]
        meshes = [m for m in meshes if m is not None]
        if self.frames is not None and prims and not meshes:
            raise UsdPipelineError(
                f"{self.path}: frames {','.join(r.text() for r in self.frames)} select no authored time "
                "samples in the frame range of any mesh"
            )
        return meshes

    def _note_instanced_meshes(self, found) -> list:
        """Animated meshes inside instances cannot be overridden through the instance: an instance's
        prototype is composed from its source alone. A source on this stage's own layer stack (an
        internal reference, inherit or specialize) is corrected there, where the override layer reaches
        it, and every instance follows; any other is listed in ``skipped`` with the reason. Returns the
        source prims to correct that ``found`` (prim paths) does not hold yet."""
        sources = []
        for prim in self.stage.Traverse(Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
            if not prim.IsInstanceProxy() or not prim.IsA(UsdGeom.Mesh):
                continue
            if UsdGeom.Mesh(prim).GetPointsAttr().GetNumTimeSamples() == 0:
                continue
            instance = prim.GetParent()
            while instance and not instance.IsInstance():
                instance = instance.GetParent()
            relative = prim.GetPath().MakeRelativePath(instance.GetPath())
            source = None
            root_stack = self.stage.GetPseudoRoot().GetPrimIndex().rootNode.layerStack
            for arc in Usd.PrimCompositionQuery(instance).GetCompositionArcs():
                node = arc.GetTargetNode()
                if arc.GetArcType() == Pcp.ArcTypeRoot or node.layerStack != root_stack:
                    continue
                candidate = self.stage.GetPrimAtPath(node.path.AppendPath(relative))
                if candidate and candidate.IsA(UsdGeom.Mesh) and not candidate.IsInstanceProxy():
                    source = candidate
                    break
            if source is not None:  # on this stage's layer stack (a class, too): the override reaches it
                if source.GetPath() not in found:
                    found.add(source.GetPath())
                    sources.append(source)
                self.warnings.append(
                    f"{prim.GetPath()}: inside instance {instance.GetPath()}; corrected through its "
                    f"source {source.GetPath()}, which every instance shares"
                )
                continue
            self.skipped.append((
                str(prim.GetPath()),
                (f"inside instance {instance.GetPath()}, whose prototype comes from another file; an "
                 "override cannot reach into an instance (set instanceable = false on it, or correct the "
                 "referenced asset)"),
            ))
        return sources

    def _animated_meshes(self, prims) -> list:
        """The meshes of ``prims`` whose points are time-sampled or skinned (a bound mesh without a
        SkelRoot is a warning)."""
        found = []
        for prim in prims:
            if not prim.IsA(UsdGeom.Mesh):
                continue
            points = UsdGeom.Mesh(prim).GetPointsAttr()
            if prim.GetPath() in self._skinned or points.GetNumTimeSamples() > 0:
                found.append(prim)
            elif (
                prim.HasAPI(UsdSkel.BindingAPI)
                and UsdSkel.BindingAPI(prim).GetSkeletonRel().HasAuthoredTargets()
            ):
                self.warnings.append(f"{prim.GetPath()}: bound to a skeleton but not skinned (no SkelRoot?)")
        return found

    def _stage_range(self):
        if self.stage.HasAuthoredTimeCodeRange():
            return self.stage.GetStartTimeCode(), self.stage.GetEndTimeCode()
        return None

    def _select_times(self, path: str, samples: np.ndarray, *, explicit: bool) -> np.ndarray | None:
        """The authored time samples of a mesh to correct (see the class docstring); None: skip it."""
        from .tolerances import tol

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


def uncorrected_times(corrected, times) -> np.ndarray:
    """The float64 ``times`` farther than tol.time_code from every one of the sorted ``corrected``."""
    from .tolerances import tol

    corrected = np.asarray(corrected, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    if not times.size or not corrected.size:
        return times
    pos = np.searchsorted(corrected, times)
    below = corrected[np.clip(pos - 1, 0, len(corrected) - 1)]
    above = corrected[np.clip(pos, 0, len(corrected) - 1)]
    return times[np.minimum(np.abs(below - times), np.abs(above - times)) > tol.time_code]


class OverrideWriter:
    """Author the corrected frames as a sparse ``over``-only layer, then the root (or flattened) file.

    Args:
        reader: the StageReader of the input (its stage gives metadata and the baked session layer).
        out_path: the file users open (``X.usda``; with ``flatten`` any USD extension).
        flatten: write one standalone file instead of ``[X.wvp.usdc, X.usda]``.
        normals_mode: ``recompute`` (write the normals passed to :meth:`write_frames`), ``block`` (block
            authored normals), ``keep`` (leave them).
        hold_input: author the input's own values at the authored times a mesh does not correct, so the
            composed output equals the input there (see :meth:`_hold_input`); False for a chunk layer that
            holds only its frames (a merge fills the rest).
        source_path: how the root file's sublayer names the input (``SOURCE_PATH_MODES``).
        layer_only: write only the override layer, at ``out_path`` itself (a farm chunk job,
            ``wvp correct --layer-only``): no root file, no input held at other times; ``chunk_info``
            (set before :meth:`commit`) is stored in its ``customLayerData`` for ``wvp merge``.
    """

    #: ``(SRC, DST)`` prim path pairs the override's specs are moved by at commit (:func:`remap_prefixes`).
    prefixes: tuple = ()
    #: Layers the root file sublayers before the override (``./OUT.wvp.qc.usdc``; set by QcWriter).
    extra_sublayers: tuple = ()
    #: ``(temporary, final)`` files replaced together with OUT and its layer (the QC layer; set by QcWriter).
    extra_moves: tuple = ()

    def __init__(
        self,
        reader: StageReader,
        out_path,
        *,
        flatten: bool = False,
        normals_mode: str = "recompute",
        hold_input: bool = True,
        source_path: str = "as-given",
        layer_only: bool = False,
    ):
        if normals_mode not in ("recompute", "block", "keep"):
            raise ValueError(f"normals_mode must be recompute, block or keep, got {normals_mode!r}")
        if source_path not in SOURCE_PATH_MODES:
            raise ValueError(f"source_path must be one of {', '.join(SOURCE_PATH_MODES)}, got {source_path!r}")
        self.source_path_mode = source_path
        self.reader = reader
        self.out_path = Path(out_path)
        self.flatten = bool(flatten)
        self.normals_mode = normals_mode
        self.layer_only = bool(layer_only)
        self.hold_input = bool(hold_input) and not self.layer_only
        self.chunk_info: dict | None = None
        if self.out_path.suffix.lower() not in (".usd", ".usda", ".usdc"):
            raise UsdPipelineError(
                f"{self.out_path}: output must end in .usda, .usdc or .usd (usdz is read-only)"
            )
        if self.layer_only and self.flatten:
            raise UsdPipelineError("--layer-only writes the override layer alone; it cannot be --flatten-ed")
        self.override_path = self.out_path if self.layer_only else override_path_for(self.out_path)
        targets = [self.out_path] if self.flatten or self.layer_only else [self.out_path, self.override_path]
        used = reader.used_layer_paths()
        for target in targets:
            if os.path.realpath(target) in used:
                raise UsdPipelineError(
                    f"{target}: refusing to write over an input file of {reader.path} (choose another -o)"
                )
        self._tmp_files: list[Path] = []
        self._created_dirs = _make_parents(self.out_path.parent)
        token = temporary_token()
        if self.flatten:
            self.layer = Sdf.Layer.CreateAnonymous("wvp-override.usdc")
        else:
            suffix = self.override_path.suffix if self.layer_only else ".usdc"
            tmp = self.override_path.with_name(self.override_path.stem + token + suffix)
            self._tmp_files.append(tmp)
            self.layer = _create_layer(tmp, self.override_path)
        self._token = token
        UsdUtils.CopyLayerMetadata(reader.stage.GetRootLayer(), self.layer, True, True)
        self.layer.comment = f"wvp volume correction of {reader.path.name} (over specs only)"
        self._written: dict[str, MeshSource] = {}
        self._written_times: dict[str, list] = {}
        self._unsaved_point_frames = 0

    # ---- per-mesh authoring ----------------------------------------------------------------------
    def _prim_spec(self, path: str) -> Sdf.PrimSpec:
        spec = Sdf.CreatePrimInLayer(self.layer, Sdf.Path(path))  # missing ancestors become `over`s
        return spec

    def _attr_spec(self, prim_spec, name, type_name, *, interpolation=None):
        attr = prim_spec.attributes.get(name)
        if attr is None:
            attr = Sdf.AttributeSpec(prim_spec, name, type_name, Sdf.VariabilityVarying)
        if interpolation is not None:
            attr.SetInfo("interpolation", interpolation)
        return attr

    def begin_mesh(self, mesh: MeshSource) -> None:
        """Create the ``over`` spec of ``mesh`` with blocked velocities/normals as configured, holding the
        input's own values at every authored time it does not correct (:meth:`_hold_input`)."""
        with Sdf.ChangeBlock():
            prim_spec = self._prim_spec(mesh.layer_path)
            self._attr_spec(prim_spec, "points", Sdf.ValueTypeNames.Point3fArray)
            self._attr_spec(prim_spec, "extent", Sdf.ValueTypeNames.Float3Array)
            if mesh.has_velocities:
                for name in ("velocities", "accelerations"):
                    src = self.reader.stage.GetPrimAtPath(mesh.path).GetAttribute(name)
                    if src and src.HasAuthoredValue():
                        attr = self._attr_spec(prim_spec, name, src.GetTypeName())
                        attr.default = Sdf.ValueBlock()
            if mesh.normals is not None and self.normals_mode != "keep":
                n = mesh.normals
                attr = self._attr_spec(
                    prim_spec, n.name, Sdf.ValueTypeNames.Normal3fArray, interpolation=n.interpolation
                )
                if self.normals_mode == "block":
                    attr.default = Sdf.ValueBlock()
                if n.indexed:
                    idx = self._attr_spec(prim_spec, n.name + ":indices", Sdf.ValueTypeNames.IntArray)
                    idx.default = Sdf.ValueBlock()
            if self.hold_input:
                self._hold_input(mesh, prim_spec)
        self._written[mesh.path] = mesh
        self._written_times[mesh.path] = []

    def _hold_input(self, mesh: MeshSource, prim_spec) -> None:
        """Keep the input unchanged wherever ``mesh`` is not corrected.

        An attribute with time samples in this layer hides every weaker sample of it, and USD holds the
        nearest sample outside them: an override holding only the corrected frames would show corrected
        frame 3 over input frames 1-2. So every attribute this layer overrides (points, extent, normals,
        blocked velocities) also gets, at each authored time of the input's ``points`` or of the attribute
        itself that is not corrected, the input's own composed value there (a value block where it has
        none), and blocked attributes get blocks at the corrected times. Nothing is added when every
        authored sample is corrected."""
        corrected = np.asarray(mesh.time_codes, dtype=np.float64)
        authored = mesh.authored_time_codes if mesh.authored_time_codes is not None else corrected

        def uncorrected(times):
            return uncorrected_times(corrected, times)

        prim = self.reader.stage.GetPrimAtPath(mesh.path)
        base = Sdf.Path(mesh.layer_path)
        frames_kept = uncorrected(authored)
        for name, attr_spec in list(prim_spec.attributes.items()):
            src = prim.GetAttribute(name)
            keep = np.union1d(frames_kept, uncorrected(src.GetTimeSamples() if src else []))
            if not keep.size:
                continue
            path = base.AppendProperty(name)
            if isinstance(attr_spec.default, Sdf.ValueBlock):  # blocked: block the corrected frames only
                attr_spec.ClearDefaultValue()
                for t in corrected:
                    self.layer.SetTimeSample(path, float(t), Sdf.ValueBlock())
            for t in keep:
                value = src.Get(Usd.TimeCode(float(t))) if src else None
                if value is None and name == "extent":
                    pts = prim.GetAttribute("points").Get(Usd.TimeCode(float(t)))
                    value = UsdGeom.PointBased.ComputeExtent(pts) if pts is not None else None
                self.layer.SetTimeSample(path, float(t), Sdf.ValueBlock() if value is None else value)

    def discard_mesh(self, mesh: MeshSource) -> None:
        """Remove what was authored for ``mesh`` (a mesh skipped half-way leaves nothing behind)."""
        self._written.pop(mesh.path, None)
        self._written_times.pop(mesh.path, None)
        spec = self.layer.GetPrimAtPath(mesh.layer_path)
        if spec is None:
            return
        with Sdf.ChangeBlock():
            for attr in list(spec.attributes):
                spec.RemoveProperty(attr)
            path = Sdf.Path(mesh.layer_path)
            while path != Sdf.Path.absoluteRootPath:
                spec = self.layer.GetPrimAtPath(path)
                if spec is None or spec.nameChildren or spec.properties or spec.typeName:
                    break
                edit = Sdf.BatchNamespaceEdit()
                edit.Add(Sdf.NamespaceEdit.Remove(path))
                self.layer.Apply(edit)
                path = path.GetParentPath()

    def write_frames(self, mesh: MeshSource, time_codes, points, normals=None) -> None:
        """Author corrected ``points`` (float32 [n, V, 3]) and their extents at ``time_codes`` (float64, as
        read). ``normals``: float32 [n, N, 3] in the mesh's normals interpolation (recompute mode)."""
        base = Sdf.Path(mesh.layer_path)
        p_path = base.AppendProperty("points")
        e_path = base.AppendProperty("extent")
        n_path = base.AppendProperty(mesh.normals.name) if mesh.normals is not None else None
        points = np.ascontiguousarray(points, dtype=np.float32)
        self._written_times[mesh.path].append(np.asarray(time_codes, dtype=np.float64))
        with Sdf.ChangeBlock():
            for i, t in enumerate(time_codes):
                value = Vt.Vec3fArray.FromNumpy(points[i])
                self.layer.SetTimeSample(p_path, float(t), value)
                self.layer.SetTimeSample(e_path, float(t), UsdGeom.PointBased.ComputeExtent(value))
                if normals is not None and n_path is not None and self.normals_mode == "recompute":
                    self.layer.SetTimeSample(
                        n_path,
                        float(t),
                        Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(normals[i], np.float32)),
                    )
        self._unsaved_point_frames += points.shape[0] * points.shape[1]
        if not self.flatten and self._unsaved_point_frames >= SAVE_EVERY_POINT_FRAMES:
            # incremental save of the temporary usdc: values move from memory to the file
            _save_layer(self.layer, self.override_path)
            self._unsaved_point_frames = 0

    def _make_bindings_inert(self) -> None:
        """Make the skeleton binding of every corrected skinned mesh inert, so that no reader skins the
        corrected (already posed) points a second time, while the stage stays valid UsdSkel:

        - ``skel:skeleton`` gets an explicitly empty target list (UsdSkel: explicitly unbound; it also stops
          a binding inherited from an ancestor);
        - ``primvars:skel:jointIndices`` and ``primvars:skel:jointWeights`` are value-blocked, so a reader
          that binds from the joint primvars alone finds no influences either;
        - the SkelRoot stays a SkelRoot (the SkelBindingAPI validators require one above bound prims), so
          prims wvp did not correct (other meshes, rigid transforms, curves) go on being skinned live.

        With ``normals_mode="keep"`` the skinned normals UsdSkel.BakeSkinning computed are carried over, as
        the mesh itself is no longer skinned."""
        session = self.reader.session
        for mesh in self._written.values():
            if not mesh.skinned:
                continue
            prim_spec = self._prim_spec(mesh.layer_path)
            rel = prim_spec.relationships.get("skel:skeleton")
            if rel is None:
                rel = Sdf.RelationshipSpec(prim_spec, "skel:skeleton", False)
            rel.targetPathList.ClearEditsAndMakeExplicit()
            for name, type_name in (
                ("primvars:skel:jointIndices", Sdf.ValueTypeNames.IntArray),
                ("primvars:skel:jointWeights", Sdf.ValueTypeNames.FloatArray),
            ):
                self._attr_spec(prim_spec, name, type_name).default = Sdf.ValueBlock()
            if self.normals_mode == "keep" and mesh.normals is not None:
                path = Sdf.Path(mesh.path).AppendProperty(mesh.normals.name)
                dst = Sdf.Path(mesh.layer_path).AppendProperty(mesh.normals.name)
                if session.GetAttributeAtPath(path) is not None and not Sdf.CopySpec(
                    session, path, self.layer, dst
                ):
                    raise UsdPipelineError(f"cannot copy baked skinning normals {path}")

    def _recompute_extents_hints(self) -> None:
        """Author ``extentsHint`` (``UsdGeom.ModelAPI.ComputeExtentsHint``) at every corrected time code on
        each prim above a corrected mesh whose input has an authored extentsHint, computed on the composed
        output, so the hint bounds the corrected geometry. Prims wvp did not correct count as UsdSkel poses
        them (the stage is composed as corrected layer, then the reader's baked session layer, then the
        input), so a hint over skinned meshes and rigidly bound transforms covers their animation too."""
        times_by_mesh = {path: np.unique(np.concatenate(t)) for path, t in self._written_times.items() if t}
        if not times_by_mesh:
            return
        stage = self.reader.stage
        hinted = {}
        for mesh_path, times in times_by_mesh.items():
            prim = stage.GetPrimAtPath(mesh_path).GetParent()
            while prim and not prim.IsPseudoRoot():
                attr = prim.GetAttribute(UsdGeom.Tokens.extentsHint)
                if attr and attr.HasAuthoredValue():
                    hinted.setdefault(prim.GetPath(), []).append(times)
                prim = prim.GetParent()
        if not hinted:
            return
        composed = Sdf.Layer.CreateAnonymous("wvp-extents.usda")
        for layer in (self.layer, self.reader.session, self.reader.stage.GetRootLayer()):
            composed.subLayerPaths.append(layer.identifier)
        out_stage = Usd.Stage.Open(composed, Usd.Stage.LoadAll)
        tokens = UsdGeom.Tokens
        purposes = [tokens.default_, tokens.render, tokens.proxy, tokens.guide]
        cache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), purposes, useExtentsHint=False)
        for prim_path, time_lists in sorted(hinted.items()):
            model = UsdGeom.ModelAPI(out_stage.GetPrimAtPath(prim_path))
            attr_path = prim_path.AppendProperty(UsdGeom.Tokens.extentsHint)
            self._attr_spec(
                self._prim_spec(str(prim_path)), UsdGeom.Tokens.extentsHint, Sdf.ValueTypeNames.Float3Array
            )
            for t in np.unique(np.concatenate(time_lists)):
                cache.SetTime(Usd.TimeCode(float(t)))
                self.layer.SetTimeSample(attr_path, float(t), model.ComputeExtentsHint(cache))

    # ---- commit ----------------------------------------------------------------------------------
    def commit(self) -> list[Path]:
        """Write the files (temporary names, then rename). Returns the paths written."""
        try:
            with Sdf.ChangeBlock():
                self._make_bindings_inert()
            self._recompute_extents_hints()
            remap_prefixes(self.layer, self.prefixes)
            if self.flatten:
                return [self._commit_flat()]
            if self.layer_only:
                return [self._commit_chunk()]
            return self._commit_layers()
        except BaseException:
            self.abort()
            raise

    def _source_asset_path(self, relative_to: Path) -> str:
        return source_asset_path(self.reader.identifier, relative_to, mode=self.source_path_mode)

    def _commit_chunk(self) -> Path:
        """The override layer alone at ``out_path``, with ``chunk_info`` in its customLayerData."""
        check_not_directory([self.out_path])
        if self.chunk_info is not None:
            data = dict(self.layer.customLayerData)
            data[CHUNK_INFO_KEY] = json.dumps(self.chunk_info)
            self.layer.customLayerData = data
        _save_layer(self.layer, self.out_path)
        replace_together([(self._tmp_files[0], self.out_path)])
        self._tmp_files.clear()
        return self.out_path

    def _commit_layers(self) -> list[Path]:
        check_not_directory([self.out_path, self.override_path])
        _save_layer(self.layer, self.override_path)
        tmp_override = self._tmp_files[0]
        root_tmp = self.out_path.with_name(self.out_path.stem + self._token + self.out_path.suffix)
        self._tmp_files.append(root_tmp)
        root = _create_layer(root_tmp, self.out_path)
        UsdUtils.CopyLayerMetadata(self.reader.stage.GetRootLayer(), root, True, True)
        self._default_prim(root)
        self._fill_metadata(root)
        root.comment = "wvp: open this file; it layers the volume correction over the original"
        for extra in self.extra_sublayers:  # the QC layer, strongest (QcWriter)
            root.subLayerPaths.append(extra)
        root.subLayerPaths.append("./" + self.override_path.name)
        root.subLayerPaths.append(self._source_asset_path(self.out_path.parent))
        _save_layer(root, self.out_path)
        replace_together([*self.extra_moves, (tmp_override, self.override_path), (root_tmp, self.out_path)])
        self._tmp_files.clear()
        return [self.out_path, self.override_path]

    def _fill_metadata(self, layer) -> None:
        """Author the fallbacks the stage resolves to anyway (metersPerUnit, upAxis) when the input leaves
        them unauthored, so validators see explicit units; values are unchanged."""
        if not layer.pseudoRoot.HasInfo("metersPerUnit"):
            layer.pseudoRoot.SetInfo("metersPerUnit", UsdGeom.GetStageMetersPerUnit(self.reader.stage))
        if not layer.pseudoRoot.HasInfo("upAxis"):
            layer.pseudoRoot.SetInfo("upAxis", UsdGeom.GetStageUpAxis(self.reader.stage))

    def _default_prim(self, layer) -> None:
        """A stage without defaultPrim but with a single root prim gets that prim as default in the file
        users open (usdchecker asks for one; it changes nothing for a stage opened directly)."""
        if layer.defaultPrim:
            return
        roots = [p for p in self.reader.stage.GetPseudoRoot().GetChildren() if p.IsDefined()]
        if len(roots) == 1:
            layer.defaultPrim = roots[0].GetName()

    def _commit_flat(self) -> Path:
        composed = Sdf.Layer.CreateAnonymous("wvp-compose.usda")
        UsdUtils.CopyLayerMetadata(self.reader.stage.GetRootLayer(), composed, True, True)
        self._default_prim(composed)
        self._fill_metadata(composed)
        composed.subLayerPaths.append(self.layer.identifier)
        composed.subLayerPaths.append(self.reader.stage.GetRootLayer().identifier)
        stage = Usd.Stage.Open(composed, Usd.Stage.LoadAll)
        flat = stage.Flatten()
        self._portable_asset_paths(flat)
        self._keep_explicit_unbinding(flat)
        tmp = self.out_path.with_name(self.out_path.stem + self._token + self.out_path.suffix)
        self._tmp_files.append(tmp)
        check_not_directory([self.out_path])
        try:
            ok = flat.Export(str(tmp))
        except RuntimeError as exc:
            raise UsdPipelineError(f"{self.out_path}: cannot write: {tf_message(exc)}") from None
        if not ok:
            raise UsdPipelineError(f"{self.out_path}: cannot export flattened stage")
        replace_together([(tmp, self.out_path)])
        self._tmp_files.clear()
        return self.out_path

    def _keep_explicit_unbinding(self, flat) -> None:
        """``Stage.Flatten`` writes the explicitly empty ``skel:skeleton`` of :meth:`_make_bindings_inert`
        as a relationship without opinion, which would let a binding inherited from an ancestor through;
        make it explicitly empty again in the flattened layer."""
        for mesh in self._written.values():
            if mesh.skinned:
                rel = flat.GetRelationshipAtPath(Sdf.Path(mesh.path).AppendProperty("skel:skeleton"))
                if rel is not None:
                    rel.targetPathList.ClearEditsAndMakeExplicit()

    def _portable_asset_paths(self, flat) -> None:
        """``Stage.Flatten`` anchors every asset path (textures, audio, ...) to an absolute path. Rewrite
        each one that names a file relative to OUT's folder (lexically, links kept; ``source_path=
        "absolute"`` leaves them absolute) with ``UsdUtils.ModifyAssetPaths``, so the flattened output and
        its assets can move together (another mount point, another machine) and still resolve."""
        if self.source_path_mode == "absolute":
            return
        folder = self.out_path.parent

        def portable(asset_path: str) -> str:
            if not os.path.isabs(asset_path.split("[", 1)[0]):
                return asset_path
            return source_asset_path(asset_path, folder, mode="relative")

        UsdUtils.ModifyAssetPaths(flat, portable)

    def abort(self) -> None:
        """Remove temporary files and the output folders this writer created; nothing at the final paths
        is touched."""
        for tmp in self._tmp_files:
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
        self._tmp_files.clear()
        for folder in reversed(self._created_dirs):
            try:
                folder.rmdir()
            except OSError:  # not empty (or gone): leave it
                pass
        self._created_dirs = []


def _make_parents(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents (as ``wvp demo`` does); returns those created, outermost
    first. Raises UsdPipelineError when it cannot."""
    missing = []
    probe = folder.absolute()
    while not probe.exists():
        missing.append(probe)
        probe = probe.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsdPipelineError(f"{folder}: cannot create the output folder: {exc.strerror}") from None
    return list(reversed(missing))


def source_asset_path(given: str, relative_to, *, mode: str = "as-given") -> str:
    """The asset path that names the input ``given`` (as the user typed it) in a layer saved in the folder
    ``relative_to``, per ``mode`` (``SOURCE_PATH_MODES``). Paths are joined lexically, never through
    ``realpath``: a folder reached through a link is written as the link, so the output keeps working where
    the show is mounted elsewhere. A package-relative identifier (``a.usdz[b.usdc]``) has its package path
    rewritten so; any other identifier that is not a file path (a URI, a search-path identifier Ar
    resolves) is written unchanged."""
    from pxr import Ar

    given = str(given)
    if Ar.IsPackageRelativePath(given):
        outer, inner = Ar.SplitPackageRelativePathOuter(given)
        return Ar.JoinPackageRelativePath(source_asset_path(outer, relative_to, mode=mode), inner)
    if not os.path.isfile(given):
        return given
    if mode == "as-given" and os.path.isabs(given):
        return given.replace(os.sep, "/")
    absolute = os.path.abspath(given)
    if mode == "absolute":
        return absolute.replace(os.sep, "/")
    try:
        rel = os.path.relpath(absolute, os.path.abspath(relative_to))
    except ValueError:  # another drive on Windows
        return absolute.replace(os.sep, "/")
    rel = rel.replace(os.sep, "/")
    return rel if rel.startswith("../") else "./" + rel


def _create_layer(tmp: Path, final: Path):
    """``Sdf.Layer.CreateNew(tmp)`` for the output ``final``; UsdPipelineError (one line) when it fails."""
    try:
        layer = Sdf.Layer.CreateNew(str(tmp))
    except RuntimeError as exc:
        raise UsdPipelineError(f"{final}: cannot write: {tf_message(exc)}") from None
    if layer is None:
        raise UsdPipelineError(f"{final}: cannot write {tmp}")
    return layer


def _save_layer(layer, final: Path) -> None:
    """``layer.Save()`` for the output ``final``; a full disk or a read-only directory becomes one
    UsdPipelineError line naming the output."""
    try:
        ok = layer.Save()
    except RuntimeError as exc:
        raise UsdPipelineError(f"{final}: cannot write: {tf_message(exc)}") from None
    if not ok:
        raise UsdPipelineError(f"{final}: cannot save layer")


def validate_stage(path) -> tuple[list[str], list[str]]:
    """Run every registered UsdValidation validator on the stage at ``path``, with no filter.

    Returns ``(errors, warnings)``: messages as ``"[validator] sites: message"``. ``errors`` are those of
    type ``Error``; every other reported type (``Warn``, ``Info``, any a later usd-core adds) is a warning,
    prefixed with its type when it is not ``Warn``.
    Raises UsdPipelineError when the file is missing or the stage cannot be opened.
    """
    from pxr import UsdValidation

    if not os.path.isfile(str(path)) and not _ar_resolves(str(path)):
        raise UsdPipelineError(f"{path}: no such file")
    try:
        stage = Usd.Stage.Open(str(path))
    except RuntimeError as exc:  # Tf.ErrorException
        raise UsdPipelineError(f"{path}: cannot open stage: {tf_message(exc)}") from None
    if stage is None:
        raise UsdPipelineError(f"{path}: cannot open stage")
    kinds = UsdValidation.ValidationErrorType
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors, warnings = [], []
    for err in UsdValidation.ValidationContext(validators).Validate(stage):
        if err.HasNoError():
            continue
        validator = err.GetValidator()
        name = str(validator.GetMetadata().name) if validator else str(err.GetName())
        sites = ", ".join(_site_text(s) for s in err.GetSites()) or str(path)
        text = f"[{name}] {sites}: {' '.join(str(err.GetMessage()).split())}"
        kind = err.GetType()
        if kind == kinds.Error:
            errors.append(text)
        elif kind == kinds.Warn:
            warnings.append(text)
        else:
            warnings.append(f"({getattr(kind, 'displayName', kind)}) {text}")
    return errors, warnings


def _site_text(site) -> str:
    """Where a validation error is: the prim or property path, else the layer."""
    if site.IsPrim() or site.IsProperty():
        return str(site.GetPrim().GetPath() if site.IsPrim() else site.GetProperty().GetPath())
    layer = site.GetLayer()
    return str(layer.identifier) if layer else "stage"


# ---- scene authoring (demo scene, benchmark caches) -----------------------------------------------
def _new_stage_layer(path, *, start, end, fps, up_axis, meters_per_unit, default_prim):
    path = Path(path)
    tmp = path.with_name(path.stem + f".wvp-tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}" + path.suffix)
    layer = Sdf.Layer.CreateNew(str(tmp))
    if layer is None:
        raise UsdPipelineError(f"{tmp}: cannot create layer")
    layer.startTimeCode, layer.endTimeCode = float(start), float(end)
    layer.timeCodesPerSecond = layer.framesPerSecond = float(fps)
    layer.defaultPrim = default_prim
    layer.pseudoRoot.SetInfo("upAxis", up_axis)
    layer.pseudoRoot.SetInfo("metersPerUnit", float(meters_per_unit))
    return layer, tmp


def _mesh_spec(parent, name, counts, indices, *, doc=""):
    mesh = Sdf.PrimSpec(parent, name, Sdf.SpecifierDef, "Mesh")
    if doc:
        mesh.documentation = doc
    for attr_name, type_name, value in (
        (
            "faceVertexCounts",
            Sdf.ValueTypeNames.IntArray,
            Vt.IntArray.FromNumpy(np.asarray(counts, np.int32)),
        ),
        (
            "faceVertexIndices",
            Sdf.ValueTypeNames.IntArray,
            Vt.IntArray.FromNumpy(np.asarray(indices, np.int32)),
        ),
        ("orientation", Sdf.ValueTypeNames.Token, "rightHanded"),
        ("subdivisionScheme", Sdf.ValueTypeNames.Token, "none"),
    ):
        attr = Sdf.AttributeSpec(mesh, attr_name, type_name, Sdf.VariabilityUniform)
        attr.default = value
    return mesh


def write_point_cache(
    path,
    frames,
    face_vertex_counts,
    face_vertex_indices,
    *,
    time_codes=None,
    fps: float = 24.0,
    prim_path: str = "/Root/Mesh",
    rest_points=None,
    up_axis: str = "Z",
    meters_per_unit: float = 1.0,
) -> Path:
    """Write a ``UsdGeom.Mesh`` point cache: ``frames`` float32 [F, V, 3] as time-sampled ``points``
    (time codes ``1..F`` by default) and extents; ``rest_points`` as the default ``points`` value."""
    frames = np.asarray(frames, dtype=np.float32)
    times = (
        np.arange(1, len(frames) + 1, dtype=np.float64)
        if time_codes is None
        else np.asarray(time_codes, float)
    )
    root_name, mesh_name = Sdf.Path(prim_path).GetPrefixes()[0].name, Sdf.Path(prim_path).name
    layer, tmp = _new_stage_layer(
        path,
        start=times[0],
        end=times[-1],
        fps=fps,
        up_axis=up_axis,
        meters_per_unit=meters_per_unit,
        default_prim=root_name,
    )
    with Sdf.ChangeBlock():
        root = Sdf.PrimSpec(layer, root_name, Sdf.SpecifierDef, "Xform")
        mesh = _mesh_spec(root, mesh_name, face_vertex_counts, face_vertex_indices)
        points = Sdf.AttributeSpec(mesh, "points", Sdf.ValueTypeNames.Point3fArray)
        extent = Sdf.AttributeSpec(mesh, "extent", Sdf.ValueTypeNames.Float3Array)
        if rest_points is not None:
            points.default = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(rest_points, np.float32))
        for t, frame in zip(times, frames):
            value = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(frame))
            layer.SetTimeSample(points.path, float(t), value)
            layer.SetTimeSample(extent.path, float(t), UsdGeom.PointBased.ComputeExtent(value))
    if not layer.Save():
        raise UsdPipelineError(f"{path}: cannot save layer")
    os.replace(tmp, path)
    return Path(path)


def write_skinned_bend(
    path,
    rest_points,
    face_vertex_counts,
    face_vertex_indices,
    weights2,
    bone2_motions,
    *,
    joint_z: float,
    fps: float = 24.0,
    root_name: str = "Demo",
    cache_frames=None,
    cache_counts=None,
    cache_indices=None,
) -> Path:
    """Write a two-joint UsdSkel rig (SkelRoot, Skeleton, SkelAnimation, skinned Mesh) and, optionally,
    a point-cache mesh beside it.

    Args:
        rest_points: float [V, 3] bind pose (mesh space == skeleton space, geomBindTransform identity).
        weights2: float [V] weight of joint ``root/bend`` (joint ``root`` gets ``1 - weights2``).
        bone2_motions: list of ``(rotation 3x3, translation 3)``: the rigid motion ``p -> R p + t`` of the
            second joint's influence per frame (time codes 1..F).
        joint_z: z of the second joint in the bind pose.
        cache_frames: float32 [F2, V2, 3] of an extra point cache ``/<root>/TwistCache`` (time codes 1..F2).
    """
    frame_count = len(bone2_motions)
    end = max(frame_count, len(cache_frames) if cache_frames is not None else 0)
    layer, tmp = _new_stage_layer(
        path, start=1, end=end, fps=fps, up_axis="Z", meters_per_unit=1.0, default_prim=root_name
    )
    stage = Usd.Stage.Open(layer)
    root_prim = stage.DefinePrim(f"/{root_name}", "Xform")
    skel_root = UsdSkel.Root.Define(stage, f"/{root_name}/SkinnedBend")
    skel = UsdSkel.Skeleton.Define(stage, skel_root.GetPath().AppendChild("Skeleton"))
    anim = UsdSkel.Animation.Define(stage, skel.GetPath().AppendChild("Anim"))
    joints = Vt.TokenArray(["root", "root/bend"])
    bind = [Gf.Matrix4d(1.0), Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(0.0, 0.0, joint_z))]
    skel.CreateJointsAttr(joints)
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray(bind))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray(bind))  # root joint at identity, bend joint local
    anim.CreateJointsAttr(joints)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    for f, (rot, trans) in enumerate(bone2_motions):
        # row-vector matrices: world = bind * motion; local of joint 2 == world (joint 1 is identity)
        motion = Gf.Matrix4d(1.0)
        r = np.asarray(rot, dtype=np.float64)
        motion.SetRow3(0, Gf.Vec3d(*r[:, 0]))
        motion.SetRow3(1, Gf.Vec3d(*r[:, 1]))
        motion.SetRow3(2, Gf.Vec3d(*r[:, 2]))
        motion.SetRow3(3, Gf.Vec3d(*np.asarray(trans, dtype=np.float64)))
        world = bind[1] * motion
        anim.SetTransforms(Vt.Matrix4dArray([Gf.Matrix4d(1.0), world]), Usd.TimeCode(float(f + 1)))
    mesh = UsdGeom.Mesh.Define(stage, skel_root.GetPath().AppendChild("Mesh"))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(face_vertex_counts, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(face_vertex_indices, np.int32)))
    mesh.CreateSubdivisionSchemeAttr("none")
    rest = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(rest_points, np.float32))
    mesh.CreatePointsAttr(rest)
    mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(rest))
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    w2 = np.asarray(weights2, dtype=np.float32)
    indices = np.tile(np.array([0, 1], np.int32), len(w2))
    weights = np.stack([1.0 - w2, w2], axis=1).astype(np.float32).ravel()
    binding.CreateJointIndicesPrimvar(False, 2).Set(Vt.IntArray.FromNumpy(indices))
    binding.CreateJointWeightsPrimvar(False, 2).Set(Vt.FloatArray.FromNumpy(weights))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    UsdSkel.BindingAPI.Apply(skel_root.GetPrim())
    if cache_frames is not None:
        cache = UsdGeom.Mesh.Define(stage, f"/{root_name}/TwistCache")
        cache.AddTranslateOp().Set(Gf.Vec3d(4.0, 0.0, 0.0))
        cache.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(cache_counts, np.int32)))
        cache.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(cache_indices, np.int32)))
        cache.CreateSubdivisionSchemeAttr("none")
        pts_attr, ext_attr = cache.CreatePointsAttr(), cache.CreateExtentAttr()
        for f, frame in enumerate(np.asarray(cache_frames, dtype=np.float32)):
            value = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(frame))
            pts_attr.Set(value, Usd.TimeCode(float(f + 1)))
            ext_attr.Set(UsdGeom.PointBased.ComputeExtent(value), Usd.TimeCode(float(f + 1)))
    del root_prim
    if not layer.Save():
        raise UsdPipelineError(f"{path}: cannot save layer")
    os.replace(tmp, path)
    return Path(path)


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


def parse_prefixes(prefixes) -> list[tuple[Sdf.Path, Sdf.Path]]:
    """``["SRC=DST", …]`` or ``[(src, dst), …]`` -> absolute prim path pairs; UsdPipelineError otherwise."""
    pairs = []
    for item in prefixes or ():
        src, sep, dst = item.partition("=") if isinstance(item, str) else (item[0], "=", item[1])
        ok = sep and all(Sdf.Path.IsValidPathString(str(p)) for p in (src, dst))
        if not ok or not all(Sdf.Path(str(p)).IsAbsolutePath() and Sdf.Path(str(p)).IsPrimPath()
                             for p in (src, dst)):
            raise UsdPipelineError(f"--prefix {item!r}: expected SRC=DST, two absolute prim paths")
        src, dst = Sdf.Path(str(src)), Sdf.Path(str(dst))
        if dst.HasPrefix(src) or src.HasPrefix(dst):
            raise UsdPipelineError(f"--prefix {src}={dst}: one path lies inside the other")
        pairs.append((src, dst))
    return pairs


def remap_prefixes(layer: Sdf.Layer, prefixes) -> None:
    """Move the specs of ``layer`` under each SRC to DST (``Sdf.Path.ReplacePrefix`` of every path, by a
    namespace edit), DST's missing ancestors becoming ``over``s and SRC's emptied ones removed, so the
    override can be sublayered into a shot that holds the asset under another prim."""
    for src, dst in parse_prefixes(prefixes):
        if layer.GetPrimAtPath(src) is None:
            raise UsdPipelineError(f"--prefix {src}={dst}: the override has no prim at {src}")
        if layer.GetPrimAtPath(dst) is not None:
            raise UsdPipelineError(f"--prefix {src}={dst}: the override already has a prim at {dst}")
        if dst.GetParentPath() != Sdf.Path.absoluteRootPath:
            Sdf.CreatePrimInLayer(layer, dst.GetParentPath())
        edit = Sdf.BatchNamespaceEdit()
        edit.Add(Sdf.NamespaceEdit(src, dst))
        if not layer.Apply(edit):
            raise UsdPipelineError(f"--prefix {src}={dst}: cannot move {src} to {dst} in the override")
        parent = src.GetParentPath()
        while parent != Sdf.Path.absoluteRootPath:
            spec = layer.GetPrimAtPath(parent)
            if spec is None or spec.nameChildren or spec.properties or spec.typeName:
                break
            removal = Sdf.BatchNamespaceEdit()
            removal.Add(Sdf.NamespaceEdit.Remove(parent))
            layer.Apply(removal)
            parent = parent.GetParentPath()
        if layer.defaultPrim and Sdf.Path("/" + layer.defaultPrim) == src:
            layer.defaultPrim = dst.GetPrefixes()[0].name


def merge_layer(source: Sdf.Layer, target: Sdf.Layer) -> None:
    """Author every opinion of ``source`` into ``target`` in one change block: missing prims as ``over``
    (a typeName ``source`` sets is set), missing attributes and relationships copied whole, existing
    attributes get ``source``'s metadata, default and time samples (a sample at the same time code is
    replaced, others are kept: a per-frame loop accumulates its frames)."""
    paths: list = []
    source.Traverse(Sdf.Path.absoluteRootPath, paths.append)
    with Sdf.ChangeBlock():
        for path in sorted(paths, key=lambda p: p.pathElementCount):
            spec = source.GetObjectAtPath(path)
            if isinstance(spec, Sdf.PrimSpec):
                dst = Sdf.CreatePrimInLayer(target, path)
                if spec.typeName:
                    dst.typeName = spec.typeName
            elif isinstance(spec, (Sdf.AttributeSpec, Sdf.RelationshipSpec)):
                existing = target.GetObjectAtPath(path)
                if existing is None or isinstance(spec, Sdf.RelationshipSpec):
                    if not Sdf.CopySpec(source, path, target, path):
                        raise UsdPipelineError(f"{target.identifier}: cannot author {path}")
                    continue
                for key in spec.ListInfoKeys():
                    if key not in ("timeSamples", "default", "typeName", "variability", "custom"):
                        existing.SetInfo(key, spec.GetInfo(key))
                if spec.HasDefaultValue():
                    existing.default = spec.default
                for t in source.ListTimeSamplesForPath(path):
                    target.SetTimeSample(path, t, source.QueryTimeSample(path, t))


class LayerWriter(OverrideWriter):
    """:class:`OverrideWriter`'s authoring, into a layer the caller holds (a DCC session's edit target)
    instead of files. Chunks go to an anonymous staging layer; :meth:`commit` merges it into ``target``
    (:func:`merge_layer`), so a failure leaves ``target`` untouched. Nothing is saved."""

    def __init__(self, reader: StageReader, target: Sdf.Layer, *, normals_mode: str = "recompute"):
        if normals_mode not in ("recompute", "block", "keep"):
            raise ValueError(f"normals_mode must be recompute, block or keep, got {normals_mode!r}")
        if not isinstance(target, Sdf.Layer):
            raise TypeError(f"layer must be an Sdf.Layer, got {type(target).__name__}")
        self.reader, self.target = reader, target
        self.target_name = target.identifier
        self.out_path = self.override_path = None
        self.flatten = True  # the staging layer is never saved incrementally
        self.normals_mode = normals_mode
        self._tmp_files, self._token = [], ""
        self.layer = Sdf.Layer.CreateAnonymous("wvp-staging.usda")
        self._written, self._written_times, self._unsaved_point_frames = {}, {}, 0
        self.source_path_mode = "as-given"  # no file names the input
        # a layer a DCC cooks frame by frame: each call authors its own frames only (holding the input at
        # the others would overwrite the frames earlier calls corrected)
        self.hold_input = False

    def commit(self) -> list:
        with Sdf.ChangeBlock():
            self._make_bindings_inert()
        self._recompute_extents_hints()
        remap_prefixes(self.layer, self.prefixes)
        merge_layer(self.layer, self.target)
        return [self.target.identifier]

    def abort(self) -> None:
        self.layer.Clear()


def read_chunk_info(path) -> tuple[dict, Sdf.Layer]:
    """The description a ``--layer-only`` run stored in the chunk layer ``path`` and the layer (opened
    anonymously, so a re-written file is read afresh), checked: a wvp chunk of :data:`CHUNK_FORMAT` whose
    every listed mesh has exactly its listed ``points`` samples.

    The description: ``{"format", "source" (absolute path or identifier), "frames" (the FrameSpec),
    "options" {...}, "meshes" {prim path: {"spec_path", "time_codes" [...]}}}``.
    Raises UsdPipelineError naming the file when it is missing, unreadable, not a chunk or incomplete."""
    path = Path(path)
    if not path.is_file():
        raise UsdPipelineError(f"{path}: no such chunk layer")
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
    except RuntimeError as exc:
        raise UsdPipelineError(f"{path}: cannot open chunk layer: {tf_message(exc)}") from None
    if layer is None:
        raise UsdPipelineError(f"{path}: cannot open chunk layer")
    text = layer.customLayerData.get(CHUNK_INFO_KEY)
    if not text:
        raise UsdPipelineError(f"{path}: not a wvp chunk layer (written by `wvp correct --layer-only`?)")
    try:
        info = json.loads(text)
    except ValueError:
        raise UsdPipelineError(f"{path}: unreadable chunk description") from None
    if info.get("format") != CHUNK_FORMAT:
        raise UsdPipelineError(f"{path}: chunk format {info.get('format')!r}, expected {CHUNK_FORMAT}")
    for mesh, entry in info["meshes"].items():
        points = Sdf.Path(entry["spec_path"]).AppendProperty("points")
        authored = [float(t) for t in layer.ListTimeSamplesForPath(points)]
        if authored != [float(t) for t in entry["time_codes"]]:
            raise UsdPipelineError(
                f"{path}: incomplete chunk: prim {mesh} holds {len(authored)} of its "
                f"{len(entry['time_codes'])} frames"
            )
    return info, layer


def merge_chunk_layers(chunks, out_path, *, source_path: str = "as-given", check_tiling=None) -> list[Path]:
    """Stitch the chunk layers of one shot (``wvp correct --layer-only``) into ``OUT.wvp.usdc`` and write
    ``OUT.usda`` sublayering it over the original, as ``wvp correct`` does for the whole shot.

    Every chunk must come from one source with one set of options. ``check_tiling(coverage, authored)``
    (:func:`wvp.farm.check_tiling`) refuses gaps and overlaps: ``coverage`` {mesh: [(chunk name, time
    codes)]}, ``authored`` {mesh: float64 authored time codes of the source}. The layers are combined with
    ``UsdUtils.StitchLayers`` into a layer carrying the source's metadata (time codes per second, frame
    range); at the authored times no chunk holds, the input is held (see ``OverrideWriter._hold_input``).
    Returns the paths written (``[OUT.usda, OUT.wvp.usdc]``)."""
    loaded = [(Path(p), *read_chunk_info(p)) for p in chunks]
    if not loaded:
        raise UsdPipelineError("wvp merge: no chunk layers given")
    first_path, first, _ = loaded[0]
    for path, info, _ in loaded[1:]:
        if info["source"] != first["source"]:
            raise UsdPipelineError(
                f"{path}: chunk of {info['source']}, but {first_path} is of {first['source']} (one shot per merge)")
        for key in [*first["options"], *(k for k in info["options"] if k not in first["options"])]:
            if info["options"].get(key) != first["options"].get(key):
                raise UsdPipelineError(
                    f"{path}: option {key} = {info['options'].get(key)!r} differs from {first_path}'s "
                    f"{first['options'].get(key)!r}; chunks of one shot must share every option")
    meshes = sorted({m for _, info, _ in loaded for m in info["meshes"]})
    reader = StageReader(first["source"], mask=meshes, rest=first["options"].get("rest"))
    coverage = {m: [(p.name, info["meshes"][m]["time_codes"]) for p, info, _ in loaded if m in info["meshes"]]
                for m in meshes}
    if check_tiling is not None:
        check_tiling(coverage, {src.path: np.asarray(src.authored_time_codes) for src in reader.meshes})
    writer = OverrideWriter(reader, out_path, normals_mode=first["options"].get("normals", "recompute"),
                            source_path=source_path)
    try:
        for _, _, layer in loaded:
            UsdUtils.StitchLayers(writer.layer, layer)
        data = dict(writer.layer.customLayerData)
        data.pop(CHUNK_INFO_KEY, None)
        writer.layer.customLayerData = data
        with Sdf.ChangeBlock():
            for src in reader.meshes:
                src.time_codes = np.unique(np.concatenate([np.asarray(t, np.float64) for _, t in coverage[src.path]]))
                writer._written[src.path] = src
                if src.skinned and src.skel_root:
                    writer._skel_roots.add(src.skel_root)
                writer._hold_input(src, writer.layer.GetPrimAtPath(src.layer_path))
        return writer.commit()
    except BaseException:
        writer.abort()
        raise


def qc_path_for(out_path) -> Path:
    """``shot.usda`` -> ``shot.wvp.qc.usdc`` beside it: the QC layer the root file sublayers first."""
    out = Path(out_path)
    return out.with_name(out.stem + ".wvp.qc.usdc")


#: Name of the QC displacement primvar and the customData key path of the heat map's scale.
QC_DISPLACEMENT = "wvp:displacement"
QC_HEAT_SCALE = "wvp:heatScale"


class QcWriter:
    """Wrap a writer and record, for every corrected frame, ``primvars:wvp:displacement`` (float per
    point, vertex interpolation: ``|corrected − input|`` in stage units) and, at commit,
    ``primvars:displayColor`` (vertex, :func:`wvp.qc.heat_colors` over 0 .. the mesh's largest
    displacement, that scale stored as the primvar's customData ``wvp:heatScale``).

    With ``out_path`` (files) they go to their own layer ``OUT.wvp.qc.usdc``, which ``OUT.usda``
    sublayers first (mute it to hide them); without (a :class:`LayerWriter`), into its staging layer.
    """

    def __init__(self, inner, reader: StageReader, *, out_path=None):
        self.inner, self.reader = inner, reader
        self.path = self._tmp = None
        if out_path is None:
            self.layer = inner.layer
        else:
            self.path = qc_path_for(out_path)
            self._tmp = self.path.with_name(self.path.stem + f".wvp-tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}.usdc")
            self.layer = Sdf.Layer.CreateNew(str(self._tmp))
            if self.layer is None:
                raise UsdPipelineError(f"{self._tmp}: cannot create layer")
            UsdUtils.CopyLayerMetadata(reader.stage.GetRootLayer(), self.layer, True, True)
            self.layer.comment = f"wvp QC of {reader.path.name}: displacement and its heat map (mute to hide)"
        self._scale: dict[str, float] = {}  # mesh path -> largest displacement so far
        self._layer_paths: dict[str, str] = {}  # mesh path -> its spec path in the layer
        self.target_name = getattr(inner, "target_name", None)
        self.source_path_mode = inner.source_path_mode

    def begin_mesh(self, mesh: MeshSource) -> None:
        """The QC primvars of ``mesh``; where the inner writer holds the input (authored times not
        corrected), the displacement is 0 there."""
        self.inner.begin_mesh(mesh)
        with Sdf.ChangeBlock():
            prim = Sdf.CreatePrimInLayer(self.layer, Sdf.Path(mesh.layer_path))
            for name, type_name in ((QC_DISPLACEMENT, Sdf.ValueTypeNames.FloatArray),
                                    ("displayColor", Sdf.ValueTypeNames.Color3fArray)):
                attr = Sdf.AttributeSpec(prim, "primvars:" + name, type_name, Sdf.VariabilityVarying)
                attr.SetInfo("interpolation", "vertex")
            if getattr(self.inner, "hold_input", False) and mesh.authored_time_codes is not None:
                path = Sdf.Path(mesh.layer_path).AppendProperty("primvars:" + QC_DISPLACEMENT)
                still = Vt.FloatArray.FromNumpy(np.zeros(mesh.point_count, dtype=np.float32))
                for t in uncorrected_times(mesh.time_codes, mesh.authored_time_codes):
                    self.layer.SetTimeSample(path, float(t), still)
        self._scale[mesh.path] = 0.0
        self._layer_paths[mesh.path] = mesh.layer_path

    def write_frames(self, mesh: MeshSource, time_codes, points, normals=None) -> None:
        self.inner.write_frames(mesh, time_codes, points, normals)
        before = self.reader.read(mesh, time_codes).astype(np.float64)
        moved = np.linalg.norm(np.asarray(points, np.float64) - before, axis=2).astype(np.float32)
        path = Sdf.Path(mesh.layer_path).AppendProperty("primvars:" + QC_DISPLACEMENT)
        with Sdf.ChangeBlock():
            for t, frame in zip(time_codes, moved):
                self.layer.SetTimeSample(path, float(t), Vt.FloatArray.FromNumpy(frame))
        self._scale[mesh.path] = max(self._scale[mesh.path], float(moved.max(initial=0.0)))

    def discard_mesh(self, mesh: MeshSource) -> None:
        self.inner.discard_mesh(mesh)
        self._scale.pop(mesh.path, None)
        spec = self.layer.GetPrimAtPath(mesh.layer_path)
        if spec is not None:
            for name in (QC_DISPLACEMENT, "displayColor"):
                if "primvars:" + name in spec.properties:
                    spec.RemoveProperty(spec.properties["primvars:" + name])

    def _heat_map(self) -> None:
        from .qc import heat_colors

        with Sdf.ChangeBlock():
            for mesh_path, scale in self._scale.items():
                base = Sdf.Path(self._layer_paths[mesh_path])
                d_path = base.AppendProperty("primvars:" + QC_DISPLACEMENT)
                c_path = base.AppendProperty("primvars:displayColor")
                # nested: GetCustomDataByKey("wvp:heatScale") reads a key path
                self.layer.GetAttributeAtPath(c_path).SetInfo("customData", {"wvp": {"heatScale": float(scale)}})
                for t in self.layer.ListTimeSamplesForPath(d_path):
                    moved = np.asarray(self.layer.QueryTimeSample(d_path, t), dtype=np.float32)
                    colors = heat_colors(moved, scale)
                    self.layer.SetTimeSample(c_path, t, Vt.Vec3fArray.FromNumpy(colors))

    def commit(self) -> list:
        try:
            self._heat_map()
            if self.path is None:
                return self.inner.commit()
            remap_prefixes(self.layer, self.inner.prefixes)
            _save_layer(self.layer, self.path)
            self.inner.extra_sublayers = ("./" + self.path.name,)
            self.inner.extra_moves = ((self._tmp, self.path),)  # replaced with OUT and its layer, or none
            written = self.inner.commit()
            self._tmp = None
            return [*written, self.path]
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        self.inner.abort()
        if self._tmp is not None:
            try:
                self._tmp.unlink()
            except FileNotFoundError:
                pass
            self._tmp = None


def world_transforms(source, prim_paths, time_codes) -> tuple[str, dict]:
    """The stage's up axis (``Y`` or ``Z``) and, per prim path, its local-to-world matrices at
    ``time_codes`` -> float64 [F, 4, 4], row-vector convention (``world = [x y z 1] @ M``)."""
    stage = open_source(source)[0]
    out = {}
    for path in prim_paths:
        prim = stage.GetPrimAtPath(path)
        if not prim:
            raise UsdPipelineError(f"prim {path} not found")
        xf = UsdGeom.Imageable(prim)
        out[path] = np.stack([np.array(xf.ComputeLocalToWorldTransform(Usd.TimeCode(float(t))), dtype=np.float64)
                              for t in time_codes])
    return str(UsdGeom.GetStageUpAxis(stage)), out
