"""wvp.pipeline: correct_stage on real assets (issue-4 acceptance), the Python API, streaming, reports."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from usd_helpers import REAL, bake_moves, digest, real, write_cache

pytest.importorskip("pxr", reason="usd-core is not installed")
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel

import wvp
from wvp import pipeline, usd


def _all_real_files():
    return [p for p in REAL.rglob("*") if p.is_file()] if REAL.exists() else []


def _composed_points(out, mesh, times):
    stage = Usd.Stage.Open(str(out))
    attr = stage.GetPrimAtPath(mesh.path).GetAttribute("points")
    return np.stack([np.asarray(attr.Get(Usd.TimeCode(float(t))), dtype=np.float32) for t in times]), stage


def _relative_volume_error(points, rest, mesh):
    topo = pipeline.build_topology(
        mesh.face_vertex_counts,
        mesh.face_vertex_indices,
        orientation=mesh.orientation,
        rest_points=rest,
        point_count=mesh.point_count,
    )
    v0 = float(np.sum(wvp.signed_volume(rest, topo)))
    return np.abs(np.asarray(wvp.signed_volume(points, topo)).sum(axis=1) / v0 - 1.0)


def _only_overs(layer_path) -> bool:
    layer = Sdf.Layer.FindOrOpen(str(layer_path))
    specs = []
    layer.Traverse("/", lambda p: specs.append(layer.GetPrimAtPath(p).specifier) if p.IsPrimPath() else None)
    return bool(specs) and all(s == Sdf.SpecifierOver for s in specs)


ACCEPTANCE = [
    # file, mask (None: all), meshes expected
    ("openusd/bend_twist_lbs.usda", None, 1),
    ("usdwg/RiggedSimple.usdz", None, 1),
    ("usdwg/CesiumMan.usdz", None, 1),
    ("fox/Fox_Run.lbs.usdc", None, 1),
    ("fox/Fox_Walk.lbs.usdc", None, 1),
    ("fox/Fox_Survey.lbs.usdc", None, 1),
    ("openusd/bend_twist_dqs.usda", None, 1),
    ("usdwg/SoC-ElephantWithMonochord.usdc", None, 2),
]


@pytest.mark.parametrize("relative,mask,count", ACCEPTANCE, ids=[a[0].split("/")[-1] for a in ACCEPTANCE])
def test_correct_stage_acceptance(tmp_path, relative, mask, count):
    """Issue 4 on real assets: every composed output frame within 1e-5 of the rest volume, time codes exactly
    those of the input (the elephant's drifting ones included), the SkelRoot kept while UsdSkel baking the
    output moves no point (no double skinning), an override layer of `over` specs only, no validation
    errors beyond the input's (stock validators, unfiltered), and every input file byte-identical."""
    path = real(relative)
    before = digest(_all_real_files())
    out = tmp_path / "out.usda"
    report = pipeline.correct_stage(path, out, mask=mask, device="cpu", report_path=tmp_path / "r.json")
    assert [m.status for m in report.meshes] == ["corrected"] * count, report.warnings
    reader = usd.StageReader(path, mask=mask)
    for mesh in reader.meshes:
        pin = reader.read(mesh, mesh.time_codes)
        rest = mesh.rest_points if mesh.rest_points is not None else pin[0]
        pout, stage = _composed_points(out, mesh, mesh.time_codes)
        err = _relative_volume_error(pout, rest, mesh)
        assert err.max() <= 1e-5, f"{mesh.path}: worst relative volume error {err.max():.3g}"
        attr = stage.GetPrimAtPath(mesh.path).GetAttribute("points")
        out_times = np.array([t for t in attr.GetTimeSamples() if t in set(mesh.time_codes.tolist())])
        assert out_times.tolist() == mesh.time_codes.tolist()  # exactly, bit for bit
        if mesh.skinned:
            assert UsdSkel.Root.Find(stage.GetPrimAtPath(mesh.path)), "SkelRoot lost"
    moved, roots = bake_moves(out)
    assert moved == 0.0, f"UsdSkel skins the corrected points again: moved by {moved}"
    assert roots >= any(m.skinned for m in reader.meshes)
    assert _only_overs(usd.override_path_for(out))
    errors, _ = usd.validate_stage(out)
    base_errors, _ = usd.validate_stage(path)
    norm = lambda e, p: e.replace(str(p), "<stage>")
    new = {norm(e, out) for e in errors} - {norm(e, path) for e in base_errors}
    assert not new, new
    assert digest(_all_real_files()) == before, "an input file changed"


def test_bend_twist_rest_frames_unchanged_and_check_clean(tmp_path):
    """bend_twist_lbs: frames 60 and 120 (rest pose) come out unchanged within 1e-6 and the output has no
    validation error or warning at all from the stock validators (nothing filtered)."""
    path = real("openusd/bend_twist_lbs.usda")
    out = tmp_path / "X.usda"
    pipeline.correct_stage(path, out, device="cpu")
    reader = usd.StageReader(path)
    mesh = reader.meshes[0]
    pin = reader.read(mesh, [60.0, 120.0])
    pout, _ = _composed_points(out, mesh, [60.0, 120.0])
    np.testing.assert_allclose(pout, pin, atol=1e-6, rtol=0)
    assert usd.validate_stage(out) == ([], [])


def test_rigid_motion_comes_out_unchanged(tmp_path):
    """animated_top (transform animation, rigid): the corrected points equal the input points."""
    path = real("openusd/animated_top.usd")
    out = tmp_path / "top.usda"
    report = pipeline.correct_stage(path, out, device="cpu")
    reader = usd.StageReader(path)
    for mesh in reader.meshes:
        pin = reader.read(mesh, mesh.time_codes)
        pout, _ = _composed_points(out, mesh, mesh.time_codes)
        np.testing.assert_allclose(pout, pin, atol=1e-6 * np.abs(pin).max(), rtol=0)
    assert all(m.status == "corrected" for m in report.meshes)


def test_degenerate_mesh_is_skipped_and_reported(tmp_path):
    """A flat mesh (no enclosed volume) is skipped with a reason, the others still corrected; --strict fails."""
    good, _, _ = write_cache(tmp_path / "good.usdc", frames=4)
    stage = Usd.Stage.Open(str(good))
    flat = stage.DefinePrim("/Root/Flat", "Mesh")
    m = UsdGeom.Mesh(flat)
    m.CreateFaceVertexCountsAttr([4, 4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 3, 2, 1, 0])
    for t in (1.0, 2.0):
        m.CreatePointsAttr().Set([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, t * 0.0)], t)
    stage.GetRootLayer().Save()
    report = pipeline.correct_stage(good, tmp_path / "o.usda", device="cpu")
    status = {r.path: r.status for r in report.meshes}
    assert status == {"/Root/Mesh": "corrected", "/Root/Flat": "skipped"}
    assert "degenerate" in report.meshes[1].reason and any("/Root/Flat" in w for w in report.warnings)
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "o.wvp.usdc"))
    assert layer.GetPrimAtPath("/Root/Flat") is None
    with pytest.raises(usd.UsdPipelineError, match="/Root/Flat"):
        pipeline.correct_stage(good, tmp_path / "o2.usda", device="cpu", strict=True)
    assert not (tmp_path / "o2.usda").exists() and not (tmp_path / "o2.wvp.usdc").exists()


def test_device_callable_resolved_after_first_topology(tmp_path):
    """A device callable (what `wvp correct` passes while CUDA starts) is called once, after the first mesh's
    topology is built, and gives the same result as the device string; a topology error of that first mesh
    is still reported (strict: raised, nothing written)."""
    good, _, _ = write_cache(tmp_path / "good.usdc", frames=4)
    calls = []

    def device():
        calls.append(1)
        return "cpu"

    lazy = pipeline.correct_stage(good, tmp_path / "a.usda", device=device)
    plain = pipeline.correct_stage(good, tmp_path / "b.usda", device="cpu")
    assert calls == [1] and lazy.options["device"] == "cpu"
    np.testing.assert_array_equal(lazy.meshes[0].volume_after, plain.meshes[0].volume_after)
    stage = Usd.Stage.CreateNew(str(tmp_path / "open.usda"))
    m = UsdGeom.Mesh.Define(stage, "/Root/Open")
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    for t in (1.0, 2.0):
        m.CreatePointsAttr().Set([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, t)], t)
    stage.GetRootLayer().Save()
    with pytest.raises(usd.UsdPipelineError, match="/Root/Open.*open mesh"):
        pipeline.correct_stage(tmp_path / "open.usda", tmp_path / "c.usda", device=device, strict=True)
    assert not (tmp_path / "c.usda").exists() and not (tmp_path / "c.wvp.usdc").exists()


@pytest.mark.parametrize("reference", ["rest", "previous", 3.0])
def test_streaming_chunks_match_one_batch(tmp_path, reference):
    """Chunked streaming (chunk 2) gives the same points as one batch, for every deformation reference."""
    path, _, _ = write_cache(tmp_path / "c.usdc", frames=7)
    outs = []
    for chunk in (2, 64):
        out = tmp_path / f"o{chunk}.usda"
        pipeline.correct_stage(
            path, out, device="cpu", method="deformation", reference=reference, chunk_frames=chunk
        )
        mesh = usd.StageReader(path).meshes[0]
        outs.append(_composed_points(out, mesh, mesh.time_codes)[0])
    np.testing.assert_allclose(outs[0], outs[1], rtol=1e-6, atol=1e-6)


def test_python_api_round_trip(tmp_path):
    """read_usd -> correct -> write_usd gives the same composed result as correct_stage."""
    path = real("usdwg/RiggedSimple.usdz")
    meshes = wvp.read_usd(path)
    assert isinstance(meshes[0], wvp.AnimatedMesh) and meshes[0].points.dtype == np.float32
    fixed = [wvp.correct(m, device="cpu") for m in meshes]
    assert fixed[0].correction["volume_after"].shape == (50, 1)
    assert meshes[0].correction is None  # input untouched
    written = wvp.write_usd(fixed, tmp_path / "api.usda", source=path)
    assert written[0].exists() and written[1].exists()
    pipeline.correct_stage(path, tmp_path / "stage.usda", device="cpu")
    a, _ = _composed_points(tmp_path / "api.usda", meshes[0], meshes[0].time_codes)
    b, _ = _composed_points(tmp_path / "stage.usda", meshes[0], meshes[0].time_codes)
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a, fixed[0].points, rtol=1e-6, atol=1e-6)


def test_read_usd_frame_spec_and_mask(tmp_path):
    """read_usd accepts a FrameSpec string and a comma-separated mask."""
    path, frames, _ = write_cache(tmp_path / "c.usdc", frames=6)
    (mesh,) = wvp.read_usd(path, mask="/Root/Mesh", frames="2:6x2")
    np.testing.assert_array_equal(mesh.time_codes, [2, 4, 6])
    np.testing.assert_array_equal(mesh.points, frames[[1, 3, 5]])


def _strict_json(path):
    """Parse ``path`` as strict JSON: NaN, Infinity and -Infinity are refused."""

    def refuse(token):
        raise ValueError(f"{path}: non-standard JSON constant {token}")

    return json.loads(Path(path).read_text(), parse_constant=refuse)


def test_report_json_per_frame(tmp_path):
    """--report JSON: per mesh and frame volume before/after/target, relative errors, iterations, the float32
    floor (at most 1e-6) and converged, and stage timings; frames converge at the recorded tolerance."""
    path, _, _ = write_cache(tmp_path / "c.usdc", frames=5)
    pipeline.correct_stage(path, tmp_path / "o.usda", device="cpu", report_path=tmp_path / "r.json")
    data = _strict_json(tmp_path / "r.json")
    (mesh,) = data["meshes"]
    assert len(mesh["frames"]) == 5
    assert set(mesh["frames"][0]) == {
        "time_code",
        "volume_before",
        "volume_after",
        "volume_target",
        "relative_error_before",
        "relative_error_after",
        "iterations",
        "converged",
        "float32_floor",
    }
    assert all(0 < f["float32_floor"] <= 1e-6 for f in mesh["frames"]), mesh["frames"]
    assert mesh["max_relative_error_after"] <= 1e-5 < mesh["max_relative_error_before"]
    assert all(f["converged"] for f in mesh["frames"]), mesh["frames"]
    assert all(f["relative_error_after"] <= data["options"]["tolerance"] for f in mesh["frames"])
    assert {"read", "correct", "write", "total"} <= set(data["timings_s"])


def test_report_validates_against_its_schema_with_skipped_meshes(tmp_path):
    """A run with a skipped (flat) mesh writes strict JSON (null, not NaN) that validates against the
    shipped schema, with schema wvp.report/1 and every option resolved to a value (no None for a default)."""
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is in the dev extra")
    good, _, _ = write_cache(tmp_path / "good.usdc", frames=4)
    stage = Usd.Stage.Open(str(good))
    m = UsdGeom.Mesh(stage.DefinePrim("/Root/Flat", "Mesh"))
    m.CreateFaceVertexCountsAttr([4, 4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 3, 2, 1, 0])
    for t in (1.0, 2.0):
        m.CreatePointsAttr().Set([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], t)
    stage.GetRootLayer().Save()
    pipeline.correct_stage(good, tmp_path / "o.usda", device="cpu", method="deformation",
                           report_path=tmp_path / "r.json")
    data = _strict_json(tmp_path / "r.json")
    jsonschema.Draft202012Validator.check_schema(pipeline.report_schema())
    jsonschema.validate(data, pipeline.report_schema(), cls=jsonschema.Draft202012Validator)
    assert data["schema"] == pipeline.REPORT_SCHEMA == "wvp.report/1"
    skipped = [x for x in data["meshes"] if x["status"] == "skipped"]
    assert [x["path"] for x in skipped] == ["/Root/Flat"] and skipped[0]["volume_target"] is None
    options = data["options"]
    assert options["method"] == "deformation" and options["mode"] == "wvp"
    assert options["iterations"] == 8 and options["tolerance"] == 1e-7
    assert (options["deformation_measure"], options["deformation_weighting"]) == ("frobenius", "complement")
    assert options["source_path"] == "as-given" and options["mask"] is None and options["frames"] is None
    assert options["correction"] == {"method": "deformation", "mode": "wvp", "reference": "rest", "iterations": 8,
                                     "tolerance": 1e-7, "deformation_measure": "frobenius",
                                     "deformation_weighting": "complement", "clusters": 14, "smooth": 0,
                                     "influence": "none", "seeding": "farthest", "cluster_seed": 0,
                                     "solver": "joint"}
    required = pipeline.report_schema()["$defs"]["options"]["required"]
    assert all(options[k] is not None for k in required if k not in ("mask", "frames", "chunk_frames"))


def test_recomputed_normals_keep_interpolation(tmp_path):
    """Authored faceVarying normals are written per face corner for every corrected frame (unit length)."""
    path = real("openusd/bake_lbs.usda")
    out = tmp_path / "o.usda"
    pipeline.correct_stage(path, out, device="cpu", mask="/Root/MeshWithFaceVaryingNormals")
    stage = Usd.Stage.Open(str(out))
    attr = stage.GetPrimAtPath("/Root/MeshWithFaceVaryingNormals").GetAttribute("normals")
    assert attr.GetMetadata("interpolation") == "faceVarying"
    n = np.asarray(attr.Get(10.0))
    counts = stage.GetPrimAtPath("/Root/MeshWithFaceVaryingNormals").GetAttribute("faceVertexIndices").Get()
    assert n.shape == (len(counts), 3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=1e-5)


def test_compute_normals_cube():
    """compute_normals: a unit cube's vertex normals point along the corner diagonals; uniform = face normals."""
    pts = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float
    )
    quads = np.array(
        [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    ).ravel()
    counts = np.full(6, 4)
    vn = pipeline.compute_normals(pts, counts, quads, interpolation="vertex")
    np.testing.assert_allclose(vn, (pts - 0.5) / np.linalg.norm(pts - 0.5, axis=1, keepdims=True), atol=1e-6)
    fn = pipeline.compute_normals(pts, counts, quads, interpolation="uniform")
    np.testing.assert_allclose(fn[0], [0, 0, -1], atol=1e-6)
    assert pipeline.compute_normals(pts, counts, quads, interpolation="faceVarying").shape == (24, 3)


def test_concurrent_workers_match_serial(tmp_path):
    """Two correction workers on small chunks give exactly the single-worker result, chunks in order."""
    path, _, _ = write_cache(tmp_path / "c.usdc", frames=9)
    mesh = usd.StageReader(path).meshes[0]
    outs = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}.usda"
        report = pipeline.correct_stage(path, out, device="cpu", chunk_frames=2, workers=workers)
        assert report.meshes[0].time_codes == mesh.time_codes.tolist()
        outs.append(_composed_points(out, mesh, mesh.time_codes)[0])
    np.testing.assert_array_equal(outs[0], outs[1])


def test_bad_frame_mid_stream_skips_mesh_and_discards_partial_output(tmp_path):
    """A NaN frame in a later chunk skips the mesh (reason names the time code) and removes what was
    already authored for it; with strict it is an error."""
    path, frames, _ = write_cache(tmp_path / "c.usda", frames=8)
    write_cache(tmp_path / "other.usda", frames=8, prim_path="/Root/Good")
    stage = Usd.Stage.Open(str(path))
    stage.GetRootLayer().subLayerPaths.append("./other.usda")
    bad = frames[6].copy()
    bad[0] = np.nan
    stage.GetPrimAtPath("/Root/Mesh").GetAttribute("points").Set(bad, 7.0)
    stage.GetRootLayer().Save()
    out = tmp_path / "o.usda"
    report = pipeline.correct_stage(path, out, device="cpu", chunk_frames=2, workers=2)
    status = {m.path: (m.status, m.reason) for m in report.meshes}
    assert status["/Root/Good"][0] == "corrected"
    assert status["/Root/Mesh"][0] == "skipped" and "time code" in status["/Root/Mesh"][1]
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "o.wvp.usdc"))
    assert layer.GetPrimAtPath("/Root/Mesh") is None and layer.GetPrimAtPath("/Root/Good") is not None
    with pytest.raises(usd.UsdPipelineError, match="/Root/Mesh cannot be corrected: time code 7.0: point 0 is NaN"):
        pipeline.correct_stage(path, tmp_path / "s.usda", device="cpu", chunk_frames=2, strict=True)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_chunk_checks_name_the_point_and_match_numpy(bad):
    """The per-chunk checks of the streamed correction: a NaN, +Inf or -Inf anywhere names its time code and
    point; the chunk's max |coordinate| is NumPy's max(abs(...)) (NaN when a value is NaN)."""
    from wvp.pipeline import prepare

    rng = np.random.default_rng(7)
    chunk = rng.normal(scale=50.0, size=(3, 40, 3)).astype(np.float32)
    times = np.array([11.0, 12.0, 13.0])
    prepare._check_finite(times, chunk)  # finite: no error
    assert prepare._max_abs(chunk) == float(np.max(np.abs(chunk)))
    chunk[1, 17, 2] = bad
    with pytest.raises(ValueError, match=r"^time code 12\.0: point 17 is NaN or Inf$"):
        prepare._check_finite(times, chunk)
    np.testing.assert_equal(prepare._max_abs(chunk), float(np.max(np.abs(chunk))))


def _baked(out):
    """The output stage with UsdSkel.BakeSkinning run into its session layer (what a skinning viewer shows)."""
    stage = Usd.Stage.Open(str(out))
    stage.SetEditTarget(stage.GetSessionLayer())
    for root in [UsdSkel.Root(p) for p in stage.Traverse() if p.IsA(UsdSkel.Root)]:
        assert UsdSkel.BakeSkinning(root, Gf.Interval.GetFullInterval())
    return stage


def test_mask_keeps_other_skinned_prims_skinned(tmp_path):
    """Masking one skinned mesh of a SkelRoot: the SkelRoot stays, the corrected mesh's binding is inert
    (explicitly empty skel:skeleton, blocked joint primvars) and the other skinned meshes and rigidly bound
    prims are still skinned live by UsdSkel: they move exactly as in the input."""
    path = real("openusd/bake_lbs.usda")
    out = tmp_path / "mask.usda"
    pipeline.correct_stage(path, out, mask="/Root/Mesh", device="cpu")
    reader = usd.StageReader(path)
    stage = Usd.Stage.Open(str(out))
    assert stage.GetPrimAtPath("/Root").GetTypeName() == "SkelRoot"
    binding = UsdSkel.BindingAPI(stage.GetPrimAtPath("/Root/Mesh"))
    assert binding.GetSkeletonRel().GetTargets() == [] and binding.GetSkeletonRel().HasAuthoredTargets()
    assert not binding.GetJointIndicesAttr().HasAuthoredValue()
    assert not binding.GetJointWeightsAttr().HasAuthoredValue()
    baked = _baked(out)
    for mesh in reader.meshes:
        pin = reader.read(mesh, [10.0])[0]
        pout = np.asarray(baked.GetPrimAtPath(mesh.path).GetAttribute("points").Get(10.0))
        if mesh.path == "/Root/Mesh":
            assert np.abs(pout - pin).max() > 1e-4  # corrected
            corrected = np.asarray(stage.GetPrimAtPath(mesh.path).GetAttribute("points").Get(10.0))
            np.testing.assert_array_equal(pout, corrected)  # and not skinned again
        else:
            np.testing.assert_allclose(pout, pin, atol=1e-6)  # skinned live, as in the input
    for path_ in ("/Root/Sphere", "/Root/Cube"):
        a = UsdGeom.Xformable(reader.stage.GetPrimAtPath(path_)).ComputeLocalToWorldTransform(10.0)
        b = UsdGeom.Xformable(baked.GetPrimAtPath(path_)).ComputeLocalToWorldTransform(10.0)
        assert Gf.IsClose(a, b, 1e-9)


def test_extents_hint_recomputed_where_the_input_has_one(tmp_path):
    """bake_lbs's SkelRoot has an extentsHint: the output's hint at every corrected time code is
    UsdGeom.ModelAPI.ComputeExtentsHint of what a skinning viewer shows (corrected meshes, the rest skinned
    live), not the input's stale one."""
    path = real("openusd/bake_lbs.usda")
    out = tmp_path / "o.usda"
    report = pipeline.correct_stage(path, out, device="cpu")
    baked = _baked(out)
    root = baked.GetPrimAtPath("/Root")
    purposes = [UsdGeom.Tokens.default_, UsdGeom.Tokens.render, UsdGeom.Tokens.proxy, UsdGeom.Tokens.guide]
    input_stage = Usd.Stage.Open(str(path))
    stale = input_stage.GetPrimAtPath("/Root").GetAttribute("extentsHint")
    output = Usd.Stage.Open(str(out))  # unbaked: a bake would author its own hint
    hint = output.GetPrimAtPath("/Root").GetAttribute("extentsHint")
    differs = 0
    for t in report.meshes[0].time_codes:
        cache = UsdGeom.BBoxCache(Usd.TimeCode(t), purposes, useExtentsHint=False)
        expected = np.asarray(UsdGeom.ModelAPI(root).ComputeExtentsHint(cache))
        got = np.asarray(hint.Get(t))
        np.testing.assert_allclose(got, expected, atol=1e-6, err_msg=f"time code {t}")
        differs += not np.allclose(got, np.asarray(stale.Get(t)), atol=1e-6)
    assert differs > 0, "the correction moved no bound: the test shows nothing"
