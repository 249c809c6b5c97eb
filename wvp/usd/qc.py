"""QC layer: per-point displacement primvars and a heat-map display colour beside the output."""

from __future__ import annotations

import os
import uuid

import numpy as np
from pxr import Sdf, UsdUtils, Vt  # Tf.ErrorException is a RuntimeError

from .commit import _save_layer
from .errors import UsdPipelineError
from .frames import uncorrected_times
from .layers import remap_prefixes
from .paths import qc_path_for
from .reader import MeshSource, StageReader

#: Name of the QC displacement primvar and the customData key path of the heat map's scale.
QC_DISPLACEMENT = "wvp:displacement"
#: Name of the primvar of ``display="cluster"``: the local method's cluster of every face.
QC_CLUSTER = "wvp:cluster"
#: Name of the primvar of ``display="weight"``: the local method's step weight of every point.
QC_WEIGHT = "wvp:weight"
#: What a QC layer can show (``wvp correct --display``).
DISPLAYS = ("displacement", "cluster", "weight")


QC_HEAT_SCALE = "wvp:heatScale"


class QcWriter:
    """Wrap a writer and record, for every corrected frame, ``primvars:wvp:displacement`` (float per
    point, vertex interpolation: ``|corrected − input|`` in stage units) and, at commit,
    ``primvars:displayColor`` (vertex, :func:`wvp.qc.heat_colors` over 0 .. the mesh's largest
    displacement, that scale stored as the primvar's customData ``wvp:heatScale``).

    ``display="cluster"`` instead writes, for ``method="local"``, ``primvars:wvp:cluster`` (int per face of
    the authored mesh, uniform interpolation, not time-sampled: :meth:`set_face_labels`) and a matching
    uniform ``primvars:displayColor`` (:func:`wvp.qc.cluster_colors`); a mesh without clusters gets neither.
    ``display="weight"``: ``primvars:wvp:weight`` (the local method's step weight, float per point, vertex,
    time-sampled: :meth:`write_weights`) and its ``displayColor`` (:func:`wvp.qc.heat_colors` over 0 .. 1).

    With ``out_path`` (files) they go to their own layer ``OUT.wvp.qc.usdc``, which ``OUT.usda``
    sublayers first (mute it to hide them); without (a :class:`LayerWriter`), into its staging layer.
    """

    def __init__(self, inner, reader: StageReader, *, out_path=None, display: str = "displacement"):
        if display not in DISPLAYS:
            raise UsdPipelineError(f"display must be one of {', '.join(DISPLAYS)}, got {display!r}")
        self.display = display
        self._labels: dict = {}  # mesh path -> int [faces] (display="cluster")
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

    def set_face_labels(self, mesh: MeshSource, labels) -> None:
        """The cluster of every face of ``mesh`` (``display="cluster"``), before :meth:`begin_mesh`."""
        self._labels[mesh.path] = np.asarray(labels, dtype=np.int32)

    def begin_mesh(self, mesh: MeshSource) -> None:
        """The QC primvars of ``mesh``; where the inner writer holds the input (authored times not
        corrected), the displacement is 0 there."""
        self.inner.begin_mesh(mesh)
        if self.display == "cluster":
            self._begin_clusters(mesh)
            return
        if self.display == "weight":
            with Sdf.ChangeBlock():
                prim = Sdf.CreatePrimInLayer(self.layer, Sdf.Path(mesh.layer_path))
                for name, type_name in ((QC_WEIGHT, Sdf.ValueTypeNames.FloatArray),
                                        ("displayColor", Sdf.ValueTypeNames.Color3fArray)):
                    Sdf.AttributeSpec(prim, "primvars:" + name, type_name, Sdf.VariabilityVarying).SetInfo(
                        "interpolation", "vertex")
            self._layer_paths[mesh.path] = mesh.layer_path
            return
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

    def _begin_clusters(self, mesh: MeshSource) -> None:
        from ..qc import cluster_colors

        labels = self._labels.get(mesh.path)
        if labels is None:
            return
        with Sdf.ChangeBlock():
            prim = Sdf.CreatePrimInLayer(self.layer, Sdf.Path(mesh.layer_path))
            for name, type_name, value in (
                    (QC_CLUSTER, Sdf.ValueTypeNames.IntArray, Vt.IntArray.FromNumpy(labels)),
                    ("displayColor", Sdf.ValueTypeNames.Color3fArray, Vt.Vec3fArray.FromNumpy(cluster_colors(labels)))):
                attr = Sdf.AttributeSpec(prim, "primvars:" + name, type_name, Sdf.VariabilityVarying)
                attr.SetInfo("interpolation", "uniform")
                attr.default = value
        self._layer_paths[mesh.path] = mesh.layer_path

    def write_weights(self, mesh: MeshSource, time_codes, weights) -> None:
        """``display="weight"``: the step weights float [F, point_count] of the frames at ``time_codes``."""
        if self.display != "weight":
            return
        from ..qc import heat_colors

        base = Sdf.Path(mesh.layer_path)
        with Sdf.ChangeBlock():
            for t, w in zip(time_codes, np.asarray(weights, dtype=np.float32)):
                self.layer.SetTimeSample(base.AppendProperty("primvars:" + QC_WEIGHT), float(t), Vt.FloatArray.FromNumpy(w))
                self.layer.SetTimeSample(base.AppendProperty("primvars:displayColor"), float(t),
                                         Vt.Vec3fArray.FromNumpy(heat_colors(w, 1.0)))

    def write_frames(self, mesh: MeshSource, time_codes, points, normals=None) -> None:
        self.inner.write_frames(mesh, time_codes, points, normals)
        if self.display != "displacement":
            return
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
            for name in (QC_DISPLACEMENT, QC_CLUSTER, QC_WEIGHT, "displayColor"):
                if "primvars:" + name in spec.properties:
                    spec.RemoveProperty(spec.properties["primvars:" + name])

    def _heat_map(self) -> None:
        from ..qc import heat_colors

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
            if self.display == "displacement":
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
