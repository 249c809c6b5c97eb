"""Inside the studio: the stage API on live stages, painted weights, --mask/--exclude, --prefix."""

from __future__ import annotations

import numpy as np
import pytest
from usd_helpers import REPO, write_cache

pytest.importorskip("pxr", reason="usd-core is not installed")
from pxr import Sdf, Usd, UsdGeom, Vt

import wvp
from wvp import pipeline
from wvp.cli import main
from wvp.tolerances import tol
from wvp.usd import UsdPipelineError

DEMO = REPO / "scenes" / "demo.usda"
DEMO_MESHES = ("/Demo/SkinnedBend/Mesh", "/Demo/TwistCache")


def _in_memory_demo():
    """The demo's UsdSkel rig and point cache as an in-memory stage (anonymous root layer)."""
    stage = Usd.Stage.CreateInMemory("studio.usda")
    stage.GetRootLayer().TransferContent(Sdf.Layer.FindOrOpen(str(DEMO)))
    return stage


def _samples(layer, prim_path, name):
    path = Sdf.Path(prim_path).AppendProperty(name)
    return {t: np.asarray(layer.QueryTimeSample(path, t)) for t in layer.ListTimeSamplesForPath(path)}


def _new_sublayer(stage, name):
    """An anonymous layer sublayered by the session layer: stronger than every opinion of the root layer
    (a sublayer of the root would be weaker than the root's own defaults)."""
    layer = Sdf.Layer.CreateAnonymous(name)
    stage.GetSessionLayer().subLayerPaths.append(layer.identifier)
    return layer


def test_in_memory_stage_matches_cli_and_leaves_other_layers_alone(tmp_path, capsys):
    """An in-memory stage (UsdSkel rig + point cache) corrected through the stage API into its edit target
    holds exactly the samples the CLI writes for the same data saved to disk; the root and session layers
    are unchanged, and the composed stage is no longer skinned twice."""
    stage = _in_memory_demo()
    target = _new_sublayer(stage, "wvp-target.usda")
    stage.SetEditTarget(Usd.EditTarget(target))
    disk = tmp_path / "disk.usda"
    stage.GetRootLayer().Export(str(disk))  # the same data on disk
    layers = (stage.GetRootLayer(), stage.GetSessionLayer())
    before = {lyr.identifier: lyr.ExportToString() for lyr in layers}

    report = wvp.correct_stage(stage, device="cpu")  # layer=None: the edit target

    assert report.written == [target.identifier] and report.output == target.identifier
    assert {lyr.identifier: lyr.ExportToString() for lyr in layers} == before
    assert stage.GetPrimAtPath("/Demo/SkinnedBend").GetTypeName() == "SkelRoot"  # kept: validator-clean
    skeleton_rel = stage.GetPrimAtPath("/Demo/SkinnedBend/Mesh").GetRelationship("skel:skeleton")
    assert skeleton_rel.HasAuthoredTargets() and skeleton_rel.GetTargets() == []  # inert: not skinned twice
    assert [m.status for m in report.meshes] == ["corrected", "corrected"]
    assert max(m.max_relative_error() for m in report.meshes) <= tol.volume

    assert main(["correct", str(disk), "-o", str(tmp_path / "out.usda"), "--device", "cpu"]) == 0
    capsys.readouterr()
    cli = Sdf.Layer.FindOrOpen(str(tmp_path / "out.wvp.usdc"))
    for mesh in DEMO_MESHES:
        for name in ("points", "extent"):
            ours, theirs = _samples(target, mesh, name), _samples(cli, mesh, name)
            assert sorted(ours) == sorted(theirs) and len(ours) >= 24, (mesh, name, sorted(ours))
            for t in ours:
                assert np.array_equal(ours[t], theirs[t]), (mesh, name, t)


def test_per_frame_loop_equals_batch():
    """Correcting one frame a call into the same layer (a Python LOP cooking frame by frame) gives the
    batch's samples bit for bit: the stage is read with the target muted, so earlier frames never feed
    back."""
    batch_stage, loop_stage = _in_memory_demo(), _in_memory_demo()
    batch, loop = _new_sublayer(batch_stage, "batch.usda"), _new_sublayer(loop_stage, "loop.usda")
    wvp.correct_stage(batch_stage, layer=batch, device="cpu")
    times = sorted(_samples(batch, DEMO_MESHES[0], "points"))
    for t in times:
        wvp.correct_stage(loop_stage, layer=loop, frames=[t], device="cpu")
    for mesh in DEMO_MESHES:
        want, got = _samples(batch, mesh, "points"), _samples(loop, mesh, "points")
        # the cache has 24 samples; a call for a frame past them skips it (with a warning)
        assert set(want) == set(got), mesh
        for t in want:
            assert np.array_equal(want[t], got[t]), (mesh, t)
    moved = _samples(loop, DEMO_MESHES[1], "points")[24.0]  # the cache's rest pose is its frame 1, not t
    assert not np.array_equal(moved, np.asarray(Sdf.Layer.FindOrOpen(str(DEMO)).QueryTimeSample(
        Sdf.Path(DEMO_MESHES[1]).AppendProperty("points"), 24.0)))


def test_stage_sources_identifier_layer_and_read_usd(tmp_path):
    """An Ar identifier, an Sdf.Layer and a Usd.Stage all read like the file; read_usd(stage) equals
    read_usd(path); authoring into the root layer, or out= for an in-memory stage, is a clear error."""
    path, _, _ = write_cache(tmp_path / "c.usda", frames=4)
    layer = Sdf.Layer.CreateAnonymous("copy.usda")
    layer.TransferContent(Sdf.Layer.FindOrOpen(str(path)))
    by_file = wvp.read_usd(path)[0]
    for source in (layer.identifier, layer, Usd.Stage.Open(layer)):
        got = wvp.read_usd(source)[0]
        assert got.path == by_file.path and np.array_equal(got.points, by_file.points)
    targets = []
    for source in (layer.identifier, layer):
        targets.append(Sdf.Layer.CreateAnonymous("t.usda"))
        wvp.correct_stage(source, layer=targets[-1], device="cpu")
    a, b = (_samples(t, "/Root/Mesh", "points") for t in targets)
    assert sorted(a) == [1.0, 2.0, 3.0, 4.0] and all(np.array_equal(a[t], b[t]) for t in a)
    stage = Usd.Stage.Open(layer)
    with pytest.raises(UsdPipelineError, match="is the stage's root layer"):
        wvp.correct_stage(stage, device="cpu")  # the edit target is the root layer
    with pytest.raises(UsdPipelineError, match="in-memory stage has no file"):
        wvp.correct_stage(stage, tmp_path / "o.usda", device="cpu")
    with pytest.raises(UsdPipelineError, match="no such file"):
        wvp.read_usd(tmp_path / "missing.usda")


def _cache_with_weights(path, weights, *, interpolation="vertex", type_name=None, name="wvp:weight"):
    """A bent-cylinder cache with the primvar ``name`` = ``weights``; returns (path, frames)."""
    path, frames, _ = write_cache(path, frames=6)
    stage = Usd.Stage.Open(str(path))
    mesh = stage.GetPrimAtPath("/Root/Mesh")
    api = UsdGeom.PrimvarsAPI(mesh)
    pv = api.CreatePrimvar(name, type_name or Sdf.ValueTypeNames.FloatArray, interpolation)
    pv.Set(Vt.FloatArray([float(w) for w in weights]) if type_name is None else weights)
    stage.GetRootLayer().Save()
    return path, frames


def test_painted_weights_pin_points_and_restore_volume(tmp_path, capsys):
    """--weights wvp:weight: points of weight 0 are bit-identical to the input, the others restore every
    frame's volume to ≤ tol.volume; both primvar spellings and the API's weights= agree."""
    path, frames = write_cache(tmp_path / "probe.usda", frames=6)[:2]
    rest = frames[0]
    weights = np.where(rest[:, 2] < np.median(rest[:, 2]), 0.0, 1.0)
    weights[::7] = 0.5
    path, frames = _cache_with_weights(tmp_path / "w.usda", weights)
    out = tmp_path / "o.usda"
    assert main(["correct", str(path), "-o", str(out), "--device", "cpu", "--weights", "wvp:weight"]) == 0
    capsys.readouterr()
    corrected = _samples(Sdf.Layer.FindOrOpen(str(tmp_path / "o.wvp.usdc")), "/Root/Mesh", "points")
    pinned = weights == 0.0
    moved = False
    for f, t in enumerate(sorted(corrected)):
        assert np.array_equal(corrected[t][pinned], frames[f][pinned]), t
        moved |= not np.array_equal(corrected[t][~pinned], frames[f][~pinned])
    assert moved
    mesh = wvp.read_usd(path)[0]
    topo = pipeline.build_topology(mesh.face_vertex_counts, mesh.face_vertex_indices, rest_points=rest)
    v0 = float(np.sum(wvp.signed_volume(rest, topo)))
    every = np.stack([corrected[t] for t in sorted(corrected)])
    vols = np.asarray(wvp.signed_volume(every, topo)).sum(axis=1)
    assert np.max(np.abs(vols / v0 - 1.0)) <= tol.volume, vols / v0 - 1.0
    layer = Sdf.Layer.CreateAnonymous("w.usda")
    wvp.correct_stage(path, layer=layer, weights="primvars:wvp:weight", device="cpu")
    api = _samples(layer, "/Root/Mesh", "points")
    assert all(np.array_equal(api[t], corrected[t]) for t in corrected)


@pytest.mark.parametrize(
    "weights,kw,message",
    [
        (np.ones(3), {}, "has 3 values at time code 1.0 but the mesh has"),
        (None, {"interpolation": "faceVarying"}, "has faceVarying interpolation; weights need vertex"),
        ("range", {}, "value 1.5 at point 4 is outside [0, 1]"),
        ("nan", {}, "value nan at point 0 is outside [0, 1]"),
        ("color", {"type_name": Sdf.ValueTypeNames.Color3fArray}, "is color3f[]; weights need float[]"),
        ("missing", {"name": "paint"}, "weights primvar primvars:wvp:weight not found"),
    ],
    ids=["length", "interpolation", "range", "nan", "type", "missing"],
)
def test_bad_weights_name_prim_primvar_and_problem(tmp_path, capsys, weights, kw, message):
    """A bad weights primvar exits 1 naming the file, prim, primvar and what is wrong; nothing is written."""
    probe, frames, _ = write_cache(tmp_path / "probe.usda", frames=2)
    count = frames.shape[1]
    if weights is None:
        weights = np.ones(int(np.sum(wvp.read_usd(probe)[0].face_vertex_counts)))
    elif isinstance(weights, str):
        weights = {
            "range": np.where(np.arange(count) == 4, 1.5, 1.0),
            "nan": np.where(np.arange(count) == 0, np.nan, 1.0),
            "color": Vt.Vec3fArray([(1.0, 1.0, 1.0)] * count),
            "missing": np.ones(count),
        }[weights]
    path, _ = _cache_with_weights(tmp_path / "bad.usda", weights, **kw)
    out = tmp_path / "o.usda"
    rc = main(["correct", str(path), "-o", str(out), "--device", "cpu", "--weights", "wvp:weight"])
    err = capsys.readouterr().err
    assert rc == 1 and message in err and f"{path}: prim /Root/Mesh: weights primvar" in err, err
    assert not out.exists() and not (tmp_path / "o.wvp.usdc").exists()


def test_prefix_remaps_the_override_into_a_shot(tmp_path, capsys):
    """--prefix /Root=/Shot/Hero moves the override's prims; sublayered over a shot that references the
    asset at /Shot/Hero it composes the corrected points there, leaving no orphan overs at /Root."""
    path, _, _ = write_cache(tmp_path / "asset.usda", frames=4)
    out = tmp_path / "o.usda"
    assert main(["correct", str(path), "-o", str(out), "--device=cpu", "--prefix", "/Root=/Shot/Hero"]) == 0
    capsys.readouterr()
    override = Sdf.Layer.FindOrOpen(str(tmp_path / "o.wvp.usdc"))
    assert override.GetPrimAtPath("/Root") is None and override.GetPrimAtPath("/Shot/Hero/Mesh")
    shot = Usd.Stage.CreateNew(str(tmp_path / "shot.usda"))
    shot.GetRootLayer().subLayerPaths.append("./o.wvp.usdc")
    shot.DefinePrim("/Shot/Hero").GetReferences().AddReference("./asset.usda", "/Root")
    plain = Usd.Stage.Open(str(tmp_path / "o.usda"))  # /Root there is the uncorrected input now
    for t in (3.0, 4.0):  # bent frames
        got = np.asarray(shot.GetPrimAtPath("/Shot/Hero/Mesh").GetAttribute("points").Get(t))
        want = np.asarray(override.QueryTimeSample("/Shot/Hero/Mesh.points", t))
        assert np.array_equal(got, want)
        uncorrected = plain.GetPrimAtPath("/Root/Mesh").GetAttribute("points").Get(t)
        assert not np.array_equal(got, np.asarray(uncorrected))
    rc = main(["correct", str(path), "-o", str(tmp_path / "p.usda"), "--device", "cpu", "--prefix", "/N=/X"])
    assert rc == 1 and "the override has no prim at /N" in capsys.readouterr().err


def test_qc_layer_validates_and_heat_map_encodes_the_displacement(tmp_path, capsys):
    """--qc writes OUT.wvp.qc.usdc, sublayered first by OUT.usda: primvars:wvp:displacement equals
    |corrected − input| per point and frame, displayColor's heat ramp gives those lengths back
    (red × wvp:heatScale), and `wvp check` (UsdValidation) passes."""
    from wvp.qc import heat_values
    from wvp.usd import QC_HEAT_SCALE

    out = tmp_path / "o.usda"
    assert main(["correct", str(DEMO), "-o", str(out), "--device", "cpu", "--qc"]) == 0
    qc = tmp_path / "o.wvp.qc.usdc"
    root = Sdf.Layer.FindOrOpen(str(out))
    assert list(root.subLayerPaths)[:2] == ["./o.wvp.qc.usdc", "./o.wvp.usdc"]
    assert main(["check", str(out)]) == 0, capsys.readouterr().out
    capsys.readouterr()
    stage, source = Usd.Stage.Open(str(out)), wvp.read_usd(DEMO)
    for mesh in source:
        prim = stage.GetPrimAtPath(mesh.path)
        disp = UsdGeom.PrimvarsAPI(prim).GetPrimvar("wvp:displacement")
        color = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
        assert disp.GetInterpolation() == color.GetInterpolation() == "vertex"
        scale = color.GetAttr().GetCustomDataByKey(QC_HEAT_SCALE)
        largest = 0.0
        for f, t in enumerate(mesh.time_codes):
            corrected = np.asarray(prim.GetAttribute("points").Get(t), np.float64)
            want = np.linalg.norm(corrected - mesh.points[f], axis=1)
            got = np.asarray(disp.Get(t), np.float64)
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(heat_values(color.Get(t), scale), got, rtol=1e-6, atol=1e-6 * scale)
            largest = max(largest, float(got.max()))
        assert scale == pytest.approx(largest) and scale > 0
    assert Sdf.Layer.FindOrOpen(str(qc)).GetPrimAtPath(DEMO_MESHES[1]) is not None


def test_qc_with_a_frame_subset_shows_no_displacement_at_held_frames(tmp_path, capsys):
    """--qc with -f: at the authored frames not corrected (the input held there) the displacement is 0,
    so the heat map does not hold a corrected frame's colours over them."""
    path, _, _ = write_cache(tmp_path / "c.usda", frames=6)
    out = tmp_path / "o.usda"
    assert main(["correct", str(path), "-o", str(out), "--device", "cpu", "--qc", "-f", "4:6", "-q"]) == 0
    stage = Usd.Stage.Open(str(out))
    disp = stage.GetPrimAtPath("/Root/Mesh").GetAttribute("primvars:wvp:displacement")
    assert np.max(np.asarray(disp.Get(2.0))) == 0.0 and np.max(np.asarray(disp.Get(5.0))) > 0.0
