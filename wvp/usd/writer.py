"""Override writing: a sparse layer (or a given target layer) of ``over`` specs with corrected points, extents and normals."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdUtils, Vt  # Tf.ErrorException is a RuntimeError

from ..outputs import SOURCE_PATH_MODES, temporary_token
from .commit import _create_layer, _LayerFiles, _save_layer
from .errors import UsdPipelineError
from .frames import uncorrected_times
from .layers import merge_layer, remap_prefixes
from .paths import _make_parents, override_path_for
from .reader import MeshSource, StageReader

#: The override layer is saved (appended to its temporary usdc file) whenever this many points have been
#: authored since the last save: Sdf then drops the in-memory copies, so writing a long cache keeps
#: about 100 MB of samples in memory instead of the whole animation.
SAVE_EVERY_POINT_FRAMES = 8_000_000


class OverrideWriter(_LayerFiles):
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

    def adopt(self, mesh: MeshSource) -> None:
        """Take ``mesh`` as written, its overrides already in :attr:`layer` (chunk layers stitched into it:
        ``wvp merge``); ``mesh.time_codes`` are the times they correct. Holds the input at the mesh's other
        authored times (:meth:`_hold_input`, when this writer holds input), and :meth:`commit` makes its
        skeleton binding inert and recomputes the extentsHints above it as for a mesh written here."""
        prim_spec = self.layer.GetPrimAtPath(mesh.layer_path)
        if prim_spec is None:
            raise UsdPipelineError(f"prim {mesh.path}: nothing authored at {mesh.layer_path} to adopt")
        self._written[mesh.path] = mesh
        self._written_times[mesh.path] = [np.asarray(mesh.time_codes, dtype=np.float64)]  # hints recomputed there
        if self.hold_input:
            with Sdf.ChangeBlock():
                self._hold_input(mesh, prim_spec)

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
        input), so a hint over skinned meshes and rigidly bound transforms covers their animation too.

        A writer that holds the input (:attr:`hold_input`: a ``-f`` run, a merge) also authors the hint at
        the meshes' other authored times and at the input hint's own samples: the hint's samples here hide
        the input's, and USD would otherwise hold the nearest corrected frame's hint outside the corrected
        frames. A chunk layer (or a LayerWriter) authors its corrected times only; ``wvp merge`` recomputes
        the hints of the stitched shot."""
        times_by_mesh = {path: np.unique(np.concatenate(t)) for path, t in self._written_times.items() if t}
        if not times_by_mesh:
            return
        stage = self.reader.stage
        hinted = {}
        for mesh_path, times in times_by_mesh.items():
            mesh = self._written.get(mesh_path)
            if self.hold_input and mesh is not None and mesh.authored_time_codes is not None:
                times = np.union1d(times, np.asarray(mesh.authored_time_codes, dtype=np.float64))
            prim = stage.GetPrimAtPath(mesh_path).GetParent()
            while prim and not prim.IsPseudoRoot():
                attr = prim.GetAttribute(UsdGeom.Tokens.extentsHint)
                if attr and attr.HasAuthoredValue():
                    own = np.asarray(attr.GetTimeSamples() if self.hold_input else [], dtype=np.float64)
                    hinted.setdefault(prim.GetPath(), []).extend([times, own])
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
