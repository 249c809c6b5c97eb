"""Committing an override: its root, chunk or flattened file, written under a temporary name and moved."""

from __future__ import annotations

import json
import os
from pathlib import Path

from pxr import Sdf, Usd, UsdGeom, UsdUtils  # Tf.ErrorException is a RuntimeError

from ..outputs import check_not_directory, replace_together
from .errors import UsdPipelineError, tf_message
from .paths import source_asset_path

#: customLayerData key of a chunk layer's description (JSON text, :func:`wvp.usd.chunks.read_chunk_info`).
CHUNK_INFO_KEY = "wvp:chunk"
#: Format tag of that description; a change that old merges cannot read bumps the number.
CHUNK_FORMAT = "wvp.chunk/1"


class _LayerFiles:
    """The file-writing half of :class:`wvp.usd.writer.OverrideWriter` (its ``commit`` calls these)."""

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

