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
  the SkelRoot stays (validator-clean UsdSkel). A small root layer sublayers ``[override, original]``. Files are written to a temporary name in
  the output directory and renamed, so a failure never leaves a half-written output.
"""

from __future__ import annotations

import os
import re
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, UsdUtils, Vt  # Tf.ErrorException is a RuntimeError

from .pipeline import SOURCE_PATH_MODES

__all__ = [
    "MeshSource",
    "NormalsSource",
    "OverrideWriter",
    "StageReader",
    "UsdPipelineError",
    "override_path_for",
    "parse_frame_spec",
    "source_asset_path",
    "tf_message",
    "validate_stage",
    "write_point_cache",
    "write_skinned_bend",
]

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
        rest_points: float32 [point_count, 3] or None; UsdSkel bind points, or the default ``points``
            value of a point cache when authored.
        rest_source: ``"bind"``, ``"default"`` or ``"first-frame"`` (rest_points is None).
        skinned: points come from UsdSkel skinning (baked in the session layer).
        skel_root: path of the SkelRoot above a skinned mesh, else None.
        normals: authored normals, or None.
        has_velocities: ``velocities`` or ``accelerations`` are authored (they get blocked).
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
    has_velocities: bool = False


def override_path_for(out_path: str | os.PathLike) -> Path:
    """``shot.usda`` -> ``shot.wvp.usdc`` beside it: the sparse layer the root file sublayers."""
    out = Path(out_path)
    return out.with_name(out.stem + ".wvp.usdc")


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
        frames: float64 time codes to read (from :func:`parse_frame_spec`); None: every authored time
            sample of the mesh's points within the stage's start/end time codes (when authored).
    Raises:
        UsdPipelineError: missing file, unreadable stage, missing/non-mesh/instance-proxy mask prim,
            empty frame range, a point count that changes over time.
    """

    def __init__(self, path, *, mask=None, frames=None):
        self.identifier = str(path)
        self.path = Path(path)
        self.warnings: list[str] = []
        if not self.path.is_file() and not _ar_resolves(self.identifier):
            raise UsdPipelineError(f"{self.path}: no such file")
        if "." + _ar_extension(self.identifier).lower() not in USD_EXTENSIONS:
            raise UsdPipelineError(
                f"{self.path}: not a USD file (expected one of {', '.join(USD_EXTENSIONS)})"
            )
        try:
            self.stage = Usd.Stage.Open(self.identifier, Usd.Stage.LoadAll)
        except RuntimeError as exc:
            raise UsdPipelineError(f"{self.path}: cannot open stage: {tf_message(exc)}") from None
        if self.stage is None:
            raise UsdPipelineError(f"{self.path}: cannot open stage")
        # Every edit (the skinning bake) goes to the anonymous in-memory session layer, which is never
        # saved: the input files (usdz archives included) stay byte-identical.
        self.session = self.stage.GetSessionLayer()
        self.stage.SetEditTarget(Usd.EditTarget(self.session))
        self.frames = None if frames is None else np.asarray(frames, dtype=np.float64)
        if self.frames is not None and self.frames.size == 0:
            raise UsdPipelineError(f"{self.path}: empty frame range")
        mask_paths = self._parse_mask(mask)
        self._bake(mask_paths)
        self.meshes: list[MeshSource] = self._find_meshes(mask_paths)

    # ---- discovery -------------------------------------------------------------------------------
    def _parse_mask(self, mask):
        if mask is None:
            return None
        if isinstance(mask, str):
            mask = [m for m in mask.split(",")]
        paths = []
        for text in mask:
            text = text.strip()
            if not text:
                continue
            if not Sdf.Path.IsValidPathString(text) or not Sdf.Path(text).IsAbsolutePath():
                raise UsdPipelineError(f"{self.path}: --mask entry {text!r} is not an absolute prim path")
            prim = self.stage.GetPrimAtPath(text)
            if not prim:
                raise UsdPipelineError(f"{self.path}: prim {text} not found")
            if prim.IsInstanceProxy():
                raise UsdPipelineError(
                    f"{self.path}: prim {text} is an instance proxy; wvp cannot author overrides inside "
                    "an instance (mask the prototype's source or de-instance it)"
                )
            if not prim.IsA(UsdGeom.Mesh):
                raise UsdPipelineError(
                    f"{self.path}: prim {text} is a {prim.GetTypeName() or 'typeless prim'}, not a Mesh"
                )
            paths.append(prim.GetPath())
        if not paths:
            raise UsdPipelineError(f"{self.path}: --mask is empty")
        return paths

    def _bake(self, mask_paths):
        """Bake skinning of the SkelRoots that hold the meshes to process into the session layer."""
        roots = []
        if mask_paths is None:
            roots = [UsdSkel.Root(p) for p in self.stage.Traverse() if p.IsA(UsdSkel.Root)]
        else:
            seen = set()
            for path in mask_paths:
                root = UsdSkel.Root.Find(self.stage.GetPrimAtPath(path))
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
        if mask_paths is None:
            prims = []
            for prim in self.stage.Traverse():
                if not prim.IsA(UsdGeom.Mesh):
                    continue
                points = UsdGeom.Mesh(prim).GetPointsAttr()
                if prim.GetPath() in self._skinned or points.GetNumTimeSamples() > 0:
                    prims.append(prim)
                elif (
                    prim.HasAPI(UsdSkel.BindingAPI)
                    and UsdSkel.BindingAPI(prim).GetSkeletonRel().HasAuthoredTargets()
                ):
                    self.warnings.append(
                        f"{prim.GetPath()}: bound to a skeleton but not skinned (no SkelRoot?)"
                    )
        else:
            prims = [self.stage.GetPrimAtPath(p) for p in mask_paths]
        meshes = []
        for prim in prims:
            meshes.append(self._describe(prim, explicit=mask_paths is not None))
        return [m for m in meshes if m is not None]

    def _stage_range(self):
        if self.stage.HasAuthoredTimeCodeRange():
            return self.stage.GetStartTimeCode(), self.stage.GetEndTimeCode()
        return None

    def _describe(self, prim, *, explicit: bool) -> MeshSource | None:
        mesh = UsdGeom.Mesh(prim)
        path = str(prim.GetPath())
        points_attr = mesh.GetPointsAttr()
        skinned = prim.GetPath() in self._skinned
        if self.frames is not None:
            times = self.frames
        else:
            samples = np.asarray(points_attr.GetTimeSamples(), dtype=np.float64)
            rng = self._stage_range()
            if rng is not None and samples.size:
                inside = samples[(samples >= rng[0]) & (samples <= rng[1])]
                samples = inside
            times = samples
        if times.size == 0:
            if explicit:
                raise UsdPipelineError(
                    f"{self.path}: prim {path} has no time samples in the frame range "
                    "(empty frame range; not animated?)"
                )
            self.warnings.append(f"{path}: no time samples in the stage's range, skipped")
            return None
        t0 = Usd.TimeCode(float(times[0]))
        counts = mesh.GetFaceVertexCountsAttr().Get(t0)
        indices = mesh.GetFaceVertexIndicesAttr().Get(t0)
        if counts is None or indices is None or len(counts) == 0:
            raise UsdPipelineError(f"{self.path}: prim {path} has no faces at time code {float(times[0])!r}")
        counts = np.asarray(counts, dtype=np.int32)
        indices = np.asarray(indices, dtype=np.int32)
        rest = points_attr.Get(Usd.TimeCode.Default())
        if skinned:
            rest_source = "bind"
        elif rest is not None and len(rest) > 0:
            rest_source = "default"
        else:
            rest, rest_source = None, "first-frame"
        rest_np = _vt_to_numpy(rest) if rest is not None else None
        first = points_attr.Get(t0)
        if first is None:
            raise UsdPipelineError(f"{self.path}: prim {path} has no points at time code {float(times[0])!r}")
        point_count = len(first)
        if rest_np is not None and len(rest_np) != point_count:
            raise UsdPipelineError(
                f"{self.path}: prim {path}: rest pose has {len(rest_np)} points but time code "
                f"{float(times[0])!r} has {point_count}"
            )
        if indices.size and (indices.max() >= point_count or indices.min() < 0):
            raise UsdPipelineError(
                f"{self.path}: prim {path}: faceVertexIndices reach {indices.max()} but there are "
                f"{point_count} points"
            )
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
            has_velocities=has_vel,
        )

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

    def used_layer_paths(self) -> set[str]:
        """Real paths of every file layer the stage uses (the output must not replace any of them)."""
        paths = {os.path.realpath(self.path)}
        for layer in self.stage.GetUsedLayers():
            real = layer.realPath
            if real:
                # a usdz member resolves to "archive.usdz[member]"
                paths.add(os.path.realpath(real.split("[", 1)[0]))
        return paths


class OverrideWriter:
    """Author the corrected frames as a sparse ``over``-only layer, then the root (or flattened) file.

    Args:
        reader: the StageReader of the input (its stage gives metadata and the baked session layer).
        out_path: the file users open (``X.usda``; with ``flatten`` any USD extension).
        flatten: write one standalone file instead of ``[X.wvp.usdc, X.usda]``.
        normals_mode: ``recompute`` (write the normals passed to :meth:`write_frames`), ``block`` (block
            authored normals), ``keep`` (leave them).
        source_path: how the root file's sublayer names the input (``SOURCE_PATH_MODES``).
    """

    def __init__(
        self,
        reader: StageReader,
        out_path,
        *,
        flatten: bool = False,
        normals_mode: str = "recompute",
        source_path: str = "as-given",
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
        if self.out_path.suffix.lower() not in (".usd", ".usda", ".usdc"):
            raise UsdPipelineError(
                f"{self.out_path}: output must end in .usda, .usdc or .usd (usdz is read-only)"
            )
        self.override_path = override_path_for(self.out_path)
        targets = [self.out_path] if self.flatten else [self.out_path, self.override_path]
        used = reader.used_layer_paths()
        for target in targets:
            if os.path.realpath(target) in used:
                raise UsdPipelineError(
                    f"{target}: refusing to write over an input file of {reader.path} (choose another -o)"
                )
        self._tmp_files: list[Path] = []
        self._created_dirs = _make_parents(self.out_path.parent)
        token = f".wvp-tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        if self.flatten:
            self.layer = Sdf.Layer.CreateAnonymous("wvp-override.usdc")
        else:
            tmp = self.override_path.with_name(self.override_path.stem + token + ".usdc")
            self._tmp_files.append(tmp)
            self.layer = Sdf.Layer.CreateNew(str(tmp))
            if self.layer is None:
                raise UsdPipelineError(f"{tmp}: cannot create layer")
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
        """Create the ``over`` spec of ``mesh`` with blocked velocities/normals as configured."""
        with Sdf.ChangeBlock():
            prim_spec = self._prim_spec(mesh.path)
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
        self._written[mesh.path] = mesh
        self._written_times[mesh.path] = []

    def discard_mesh(self, mesh: MeshSource) -> None:
        """Remove what was authored for ``mesh`` (a mesh skipped half-way leaves nothing behind)."""
        self._written.pop(mesh.path, None)
        self._written_times.pop(mesh.path, None)
        spec = self.layer.GetPrimAtPath(mesh.path)
        if spec is None:
            return
        with Sdf.ChangeBlock():
            for attr in list(spec.attributes):
                spec.RemoveProperty(attr)
            path = Sdf.Path(mesh.path)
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
        base = Sdf.Path(mesh.path)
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
            if not self.layer.Save():
                raise UsdPipelineError(f"{self.override_path}: cannot save layer")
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
            prim_spec = self._prim_spec(mesh.path)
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
                if session.GetAttributeAtPath(path) is not None and not Sdf.CopySpec(
                    session, path, self.layer, path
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
        purposes = [UsdGeom.Tokens.default_, UsdGeom.Tokens.render, UsdGeom.Tokens.proxy, UsdGeom.Tokens.guide]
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
            if self.flatten:
                return [self._commit_flat()]
            return self._commit_layers()
        except BaseException:
            self.abort()
            raise

    def _source_asset_path(self, relative_to: Path) -> str:
        return source_asset_path(self.reader.identifier, relative_to, mode=self.source_path_mode)

    def _commit_layers(self) -> list[Path]:
        if not self.layer.Save():
            raise UsdPipelineError(f"{self.override_path}: cannot save layer")
        tmp_override = self._tmp_files[0]
        root_tmp = self.out_path.with_name(self.out_path.stem + self._token + self.out_path.suffix)
        self._tmp_files.append(root_tmp)
        root = Sdf.Layer.CreateNew(str(root_tmp))
        if root is None:
            raise UsdPipelineError(f"{root_tmp}: cannot create layer")
        UsdUtils.CopyLayerMetadata(self.reader.stage.GetRootLayer(), root, True, True)
        self._default_prim(root)
        self._fill_metadata(root)
        root.comment = "wvp: open this file; it layers the volume correction over the original"
        root.subLayerPaths.append("./" + self.override_path.name)
        root.subLayerPaths.append(self._source_asset_path(self.out_path.parent))
        if not root.Save():
            raise UsdPipelineError(f"{self.out_path}: cannot save layer")
        os.replace(tmp_override, self.override_path)
        os.replace(root_tmp, self.out_path)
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
        tmp = self.out_path.with_name(self.out_path.stem + self._token + self.out_path.suffix)
        self._tmp_files.append(tmp)
        if not flat.Export(str(tmp)):
            raise UsdPipelineError(f"{self.out_path}: cannot export flattened stage")
        os.replace(tmp, self.out_path)
        self._tmp_files.clear()
        return self.out_path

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
