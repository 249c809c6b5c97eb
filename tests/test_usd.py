"""wvp.usd: reading animated / skinned stages, FrameSpecs, error cases, and the sparse override writer."""

from __future__ import annotations

import numpy as np
import pytest
from usd_helpers import digest, real, write_cache

pxr = pytest.importorskip("pxr", reason="usd-core is not installed")
from pxr import Sdf, Usd, UsdGeom, UsdSkel

from wvp import usd
from wvp.usd import (
    FrameRange,
    OverrideWriter,
    StageReader,
    UsdPipelineError,
    parse_frame_ranges,
    select_authored,
)


# ---- FrameSpec --------------------------------------------------------------------------------------
def test_frame_spec_strides_and_lists():
    """FrameSpecs go through UsdUtils.TimeCodeRange into ranges (never a list of frames): strides, single
    frames and comma lists; select_authored picks the authored samples they name; time codes given as
    numbers become single-frame ranges."""
    assert parse_frame_ranges("1:10x2") == [FrameRange(1.0, 10.0, 2.0)]
    assert parse_frame_ranges("1:3,7") == [FrameRange(1.0, 3.0), FrameRange(7.0, 7.0)]
    assert parse_frame_ranges("101") == [FrameRange(101.0, 101.0)]
    assert parse_frame_ranges("1:100000000") == [FrameRange(1.0, 1e8)]
    assert parse_frame_ranges([3.0, 1.0, 3.0]) == [FrameRange(1.0, 1.0), FrameRange(3.0, 3.0)]
    samples = np.arange(1.0, 11.0)
    np.testing.assert_array_equal(select_authored(samples, parse_frame_ranges("1:10x2")), [1, 3, 5, 7, 9])
    np.testing.assert_array_equal(select_authored(samples, parse_frame_ranges("1:3,7")), [1, 2, 3, 7])
    np.testing.assert_array_equal(select_authored(np.r_[samples, 101.0], parse_frame_ranges("101")), [101])


def test_frame_spec_invalid_is_a_clear_error():
    """A malformed FrameSpec raises UsdPipelineError quoting the spec."""
    with pytest.raises(UsdPipelineError, match="invalid frame spec 'bad'"):
        parse_frame_ranges("bad")
    with pytest.raises(UsdPipelineError, match="empty frame range"):
        parse_frame_ranges(" , ")
    with pytest.raises(UsdPipelineError, match="empty frame range"):
        parse_frame_ranges([])


# ---- point caches -----------------------------------------------------------------------------------
def test_point_cache_rest_pose_default_or_first_frame(tmp_path):
    """A cache's rest pose is its default `points` value when authored, else its first authored sample."""
    path, _, rest = write_cache(tmp_path / "with_rest.usdc", rest=True)
    mesh = StageReader(path).meshes[0]
    assert mesh.rest_source == "default" and not mesh.skinned
    np.testing.assert_allclose(mesh.rest_points, rest.astype(np.float32))
    path2, _, _ = write_cache(tmp_path / "no_rest.usda", rest=False)
    mesh2 = StageReader(path2).meshes[0]
    assert mesh2.rest_source == "first-sample" and mesh2.rest_time_code == 1.0
    np.testing.assert_array_equal(mesh2.rest_points, StageReader(path2).read(mesh2, [1.0])[0])


def test_point_cache_reads_every_frame_exactly(tmp_path):
    """Composed Get returns the authored float32 points of every time sample, in time order."""
    path, frames, _ = write_cache(tmp_path / "c.usdc", frames=5)
    reader = StageReader(path)
    mesh = reader.meshes[0]
    np.testing.assert_array_equal(mesh.time_codes, [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(reader.read(mesh, mesh.time_codes), frames)


def test_non_integer_time_codes_are_kept_exactly(tmp_path):
    """Drifting time codes (1.0000000521 ...) are read back bit for bit, never rounded."""
    times = [1.0000000521, 2.0000001043, 2.5, 3.0000001564]
    path, _, _ = write_cache(tmp_path / "drift.usda", frames=4, time_codes=times)
    mesh = StageReader(path).meshes[0]
    assert mesh.time_codes.tolist() == times


def test_frame_spec_selects_authored_samples(tmp_path):
    """frames= picks the authored time samples it names (a time between samples selects none: an error);
    reading between samples still interpolates linearly."""
    path, frames, _ = write_cache(tmp_path / "c.usdc", frames=5)
    reader = StageReader(path, frames="2:4x2")
    mesh = reader.meshes[0]
    np.testing.assert_array_equal(mesh.time_codes, [2, 4])
    with pytest.raises(UsdPipelineError, match="no authored time samples in the frame range"):
        StageReader(path, frames=[1.5])
    got = reader.read(mesh, [1.5])[0]
    np.testing.assert_allclose(got, 0.5 * (frames[0] + frames[1]), rtol=1e-6, atol=1e-6)


def test_reference_with_layer_offset_is_composed(tmp_path):
    """A cache referenced with a layer offset is read at the shifted, composed time codes."""
    _, frames, _ = write_cache(tmp_path / "cache.usdc", frames=4)
    shot = Usd.Stage.CreateNew(str(tmp_path / "shot.usda"))
    prim = shot.DefinePrim("/Shot")
    prim.GetReferences().AddReference("./cache.usdc", "/Root", Sdf.LayerOffset(offset=100.0))
    shot.GetRootLayer().Save()
    reader = StageReader(tmp_path / "shot.usda")
    mesh = reader.meshes[0]
    assert mesh.path == "/Shot/Mesh"
    np.testing.assert_array_equal(mesh.time_codes, [101, 102, 103, 104])
    np.testing.assert_array_equal(reader.read(mesh, mesh.time_codes), frames)


# ---- skinned meshes (real assets) -------------------------------------------------------------------
def test_skinned_mesh_is_baked_with_bind_rest_pose():
    """A UsdSkel mesh gives skinned points per frame and its bind points as rest; input untouched."""
    path = real("openusd/bend_twist_lbs.usda")
    before = digest([path])
    reader = StageReader(path)
    (mesh,) = reader.meshes
    assert mesh.path == "/Root/Mesh" and mesh.skinned and mesh.rest_source == "bind"
    assert mesh.skel_root == "/Root" and mesh.point_count == 86 and len(mesh.time_codes) == 120
    pts = reader.read(mesh, [30.0, 60.0])
    assert np.abs(pts[0] - mesh.rest_points).max() > 0.1  # bent
    np.testing.assert_allclose(pts[1], mesh.rest_points, atol=1e-6)  # frame 60 is the rest pose
    assert digest([path]) == before
    assert not reader.stage.GetRootLayer().dirty


def test_usdz_is_read_without_touching_the_archive():
    """A .usdz (read-only archive) opens, bakes in memory, and stays byte-identical."""
    path = real("usdwg/RiggedSimple.usdz")
    before = digest([path])
    reader = StageReader(path)
    (mesh,) = reader.meshes
    assert mesh.skinned and mesh.point_count == 160 and len(mesh.time_codes) == 50
    assert mesh.normals is not None and mesh.normals.name == "primvars:normals"
    assert reader.read(mesh, mesh.time_codes[:2]).shape == (2, 160, 3)
    assert digest([path]) == before


def test_elephant_drifting_time_codes_come_from_the_animation():
    """The elephant's skinned frames keep the skeleton animation's drifting time codes within the stage range."""
    path = real("usdwg/SoC-ElephantWithMonochord.usdc")
    reader = StageReader(path, mask=["/SoC_ElephantWithMonochord/Object/Elefant/Elefant1"])
    (mesh,) = reader.meshes
    assert mesh.time_codes[0] == 2.5000001303851604
    assert np.any(mesh.time_codes != np.round(mesh.time_codes))
    assert mesh.time_codes[-1] <= reader.stage.GetEndTimeCode()
    assert np.all(np.diff(mesh.time_codes) > 0)


# ---- error cases -------------------------------------------------------------------------------------
def test_missing_file_is_an_error(tmp_path):
    """A missing input names the file."""
    with pytest.raises(UsdPipelineError, match="no such file"):
        StageReader(tmp_path / "nope.usda")


def test_mask_missing_prim(tmp_path):
    """A --mask path that is not on the stage names the prim."""
    path, _, _ = write_cache(tmp_path / "c.usda")
    with pytest.raises(UsdPipelineError, match=r"prim /Root/Nope not found"):
        StageReader(path, mask="/Root/Nope")


def test_mask_prim_selects_meshes_beneath_and_exclude_removes_them(tmp_path):
    """--mask on a non-mesh prim takes the animated meshes beneath it; one without any names its type;
    --exclude removes meshes at or beneath its prims."""
    path, _, _ = write_cache(tmp_path / "c.usda")
    assert [m.path for m in StageReader(path, mask="/Root").meshes] == ["/Root/Mesh"]
    stage = Usd.Stage.Open(str(path))
    stage.DefinePrim("/Empty", "Scope")
    with pytest.raises(UsdPipelineError, match=r"prim /Empty \(Scope\) has no animated mesh beneath it"):
        StageReader(stage, mask="/Empty")
    assert StageReader(path, exclude="/Root").meshes == []
    with pytest.raises(UsdPipelineError, match="--exclude leaves no mesh"):
        StageReader(path, mask="/Root/Mesh", exclude="/Root")


def test_mask_instance_proxy(tmp_path):
    """A --mask path inside an instance is refused (overs cannot be authored on instance proxies)."""
    write_cache(tmp_path / "cache.usdc")
    stage = Usd.Stage.CreateNew(str(tmp_path / "inst.usda"))
    prim = stage.DefinePrim("/Inst")
    prim.GetReferences().AddReference("./cache.usdc", "/Root")
    prim.SetInstanceable(True)
    stage.GetRootLayer().Save()
    with pytest.raises(UsdPipelineError, match="instance proxy"):
        StageReader(tmp_path / "inst.usda", mask="/Inst/Mesh")
    # without a mask the instanced mesh is not picked (nothing authorable), with no error
    assert StageReader(tmp_path / "inst.usda").meshes == []


def test_empty_frame_range(tmp_path):
    """A masked mesh with no time sample inside the stage's range is an empty-frame-range error."""
    path, _, _ = write_cache(tmp_path / "c.usda")
    layer = Sdf.Layer.FindOrOpen(str(path))
    layer.startTimeCode, layer.endTimeCode = 50.0, 60.0
    layer.Save()
    with pytest.raises(UsdPipelineError, match="empty frame range"):
        StageReader(path, mask="/Root/Mesh")
    with pytest.raises(UsdPipelineError, match="empty frame range"):
        StageReader(path, frames=[])


def test_point_count_change_names_the_time_code(tmp_path):
    """A mesh whose point count changes over time is an error naming prim and time code."""
    path, frames, _ = write_cache(tmp_path / "c.usda", frames=3)
    stage = Usd.Stage.Open(str(path))
    attr = UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Mesh")).GetPointsAttr()
    attr.Set(frames[2][:-1], Usd.TimeCode(3.0))
    stage.GetRootLayer().Save()
    reader = StageReader(path)
    mesh = reader.meshes[0]
    with pytest.raises(
        UsdPipelineError, match=r"/Root/Mesh: point count changes over time .* time code 3\.0"
    ):
        reader.read(mesh, mesh.time_codes)


# ---- writer -----------------------------------------------------------------------------------------
def _write_identity(reader, out, **kw):
    writer = OverrideWriter(reader, out, **kw)
    for mesh in reader.meshes:
        writer.begin_mesh(mesh)
        writer.write_frames(mesh, mesh.time_codes, reader.read(mesh, mesh.time_codes) * 1.5)
    return writer.commit()


def test_override_layer_holds_only_overs_and_sublayers_the_input(tmp_path):
    """OUT.wvp.usdc has only `over` specs (points, extent); OUT.usda sublayers [override, input] with metadata
    (the input relative to OUT with source_path="relative"; an absolute input path stays absolute as given)."""
    path, frames, _ = write_cache(tmp_path / "in.usdc", fps=30.0)
    out = tmp_path / "out" / "shot.usda"
    out.parent.mkdir()
    written = _write_identity(StageReader(path), out, source_path="relative")
    assert written == [out, out.with_name("shot.wvp.usdc")]
    layer = Sdf.Layer.FindOrOpen(str(written[1]))
    specifiers = []
    layer.Traverse(
        "/", lambda p: specifiers.append(layer.GetPrimAtPath(p).specifier) if p.IsPrimPath() else None
    )
    assert specifiers and all(s == Sdf.SpecifierOver for s in specifiers)
    assert set(layer.GetPrimAtPath("/Root/Mesh").attributes.keys()) == {"points", "extent"}
    root = Sdf.Layer.FindOrOpen(str(out))
    assert list(root.subLayerPaths) == ["./shot.wvp.usdc", "../in.usdc"]
    assert root.timeCodesPerSecond == 30.0 and root.defaultPrim == "Root"
    _write_identity(StageReader(path), out.with_name("given.usda"))
    given = Sdf.Layer.FindOrOpen(str(out.with_name("given.usda")))
    assert list(given.subLayerPaths)[1] == str(path)
    stage = Usd.Stage.Open(str(out))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Mesh"))
    np.testing.assert_allclose(np.asarray(mesh.GetPointsAttr().Get(3.0)), frames[2] * 1.5, rtol=1e-6)
    ext = np.asarray(mesh.GetExtentAttr().Get(3.0))
    np.testing.assert_allclose(ext, [frames[2].min(0) * 1.5, frames[2].max(0) * 1.5], rtol=1e-6)
    assert not list(tmp_path.glob("out/*tmp*")), "temporary files left behind"


def test_refuses_to_write_over_the_input(tmp_path):
    """-o naming the input (or a layer it uses) is refused before anything is written."""
    path, _, _ = write_cache(tmp_path / "in.usda")
    before = digest([path])
    with pytest.raises(UsdPipelineError, match="refusing to write over an input file"):
        OverrideWriter(StageReader(path), path)
    with pytest.raises(UsdPipelineError, match="refusing to write over an input file"):
        OverrideWriter(StageReader(path), path, flatten=True)
    assert digest([path]) == before


def test_failure_leaves_no_output(tmp_path, monkeypatch):
    """If saving fails half-way, neither OUT nor OUT.wvp.usdc nor a temporary file remains."""
    path, _, _ = write_cache(tmp_path / "in.usda")
    out = tmp_path / "o" / "x.usda"
    out.parent.mkdir()
    reader = StageReader(path)
    writer = OverrideWriter(reader, out)
    mesh = reader.meshes[0]
    writer.begin_mesh(mesh)
    writer.write_frames(mesh, mesh.time_codes, reader.read(mesh, mesh.time_codes))

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(usd.OverrideWriter, "_commit_layers", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        writer.commit()
    assert list(out.parent.iterdir()) == []


def test_velocities_and_normals_blocked(tmp_path):
    """Authored velocities are blocked and `--normals block` blocks time-sampled normals in the composed stage."""
    path, frames, _ = write_cache(tmp_path / "in.usda", frames=3)
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Mesh"))
    for t, f in zip((1.0, 2.0, 3.0), frames):
        mesh.GetVelocitiesAttr().Set(f, t)
        mesh.GetNormalsAttr().Set(f, t)
    mesh.SetNormalsInterpolation("vertex")
    stage.GetRootLayer().Save()
    out = tmp_path / "o.usda"
    _write_identity(StageReader(path), out, normals_mode="block")
    composed_stage = Usd.Stage.Open(str(out))
    composed = UsdGeom.Mesh(composed_stage.GetPrimAtPath("/Root/Mesh"))
    assert composed.GetVelocitiesAttr().Get(2.0) is None
    assert composed.GetNormalsAttr().Get(2.0) is None
    assert composed.GetPointsAttr().Get(2.0) is not None


def test_skinned_output_is_not_skinned_twice(tmp_path):
    """For a UsdSkel mesh the SkelRoot stays and the mesh's binding is made inert in `over` specs: the
    composed points are the written ones and UsdSkel's skinning query finds no joint influences (the mesh is
    explicitly unbound), so nothing is skinned a second time."""
    path = real("openusd/bend_twist_lbs.usda")
    reader = StageReader(path)
    out = tmp_path / "o.usda"
    _write_identity(reader, out)
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath("/Root/Mesh")
    assert stage.GetPrimAtPath("/Root").GetTypeName() == "SkelRoot"
    cache = UsdSkel.Cache()
    root = UsdSkel.Root.Find(prim)
    cache.Populate(root, Usd.TraverseInstanceProxies())
    bindings = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    targets = [q.GetPrim().GetPath() for b in bindings for q in b.GetSkinningTargets()]
    assert prim.GetPath() not in targets, targets
    layer = Sdf.Layer.FindOrOpen(str(usd.override_path_for(out)))
    assert layer.GetPrimAtPath("/Root/Mesh").specifier == Sdf.SpecifierOver
    assert layer.GetPrimAtPath("/Root").typeName == ""  # no type change: still the input's SkelRoot
    expected = reader.read(reader.meshes[0], [30.0])[0] * 1.5
    np.testing.assert_allclose(np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(30.0)), expected, rtol=1e-6)


def test_flatten_writes_one_standalone_file(tmp_path):
    """--flatten writes a single file with the corrected points and no sublayers."""
    path, frames, _ = write_cache(tmp_path / "in.usdc")
    out = tmp_path / "flat.usda"
    assert _write_identity(StageReader(path), out, flatten=True) == [out]
    assert not out.with_name("flat.wvp.usdc").exists()
    layer = Sdf.Layer.FindOrOpen(str(out))
    assert list(layer.subLayerPaths) == []
    stage = Usd.Stage.Open(layer)
    points = stage.GetPrimAtPath("/Root/Mesh").GetAttribute("points").Get(2.0)
    np.testing.assert_allclose(np.asarray(points), frames[1] * 1.5, rtol=1e-6)


def test_validate_stage_reports_errors(tmp_path):
    """validate_stage returns UsdValidation errors (here a reference to a missing file)."""
    stage = Usd.Stage.CreateNew(str(tmp_path / "broken.usda"))
    stage.DefinePrim("/A").GetReferences().AddReference("./missing.usda")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/A"))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.GetRootLayer().Save()
    errors, _ = usd.validate_stage(tmp_path / "broken.usda")
    assert any("missing.usda" in e for e in errors), errors
