"""Stage authoring for scenes and tests: point caches and a skinned bend, written from NumPy."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt  # Tf.ErrorException is a RuntimeError

from .errors import UsdPipelineError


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
