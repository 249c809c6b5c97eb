"""What a studio gets from `wvp correct`: portable sublayer paths, Ar identifiers, created output folders."""

from __future__ import annotations

import os

import numpy as np
import pytest
from usd_helpers import REPO, real, write_cache

pytest.importorskip("pxr", reason="usd-core is not installed")
from pxr import Sdf, Usd

from wvp import pipeline
from wvp.cli import main


def _sublayers(path):
    layer = Sdf.Layer.FindOrOpen(str(path))
    return list(layer.subLayerPaths)


def test_linked_folder_input_is_sublayered_as_given_relative_to_out(tmp_path, monkeypatch):
    """IN given through a linked folder (`assets` -> a storage folder) is sublayered by the path as given,
    relative to OUT (`../assets/cube.usda`), not by its resolved real path; --source-path relative gives the
    same, absolute the absolute path through the link; the output composes the corrected points."""
    store = tmp_path / "store"
    store.mkdir()
    write_cache(store / "cube.usda", frames=3)
    shot = tmp_path / "shot"
    shot.mkdir()
    os.symlink(store, shot / "assets", target_is_directory=True)
    monkeypatch.chdir(shot)
    assert main(["correct", "assets/cube.usda", "-o", "out/cube.usda", "--device", "cpu", "-q"]) == 0
    assert _sublayers(shot / "out" / "cube.usda") == ["./cube.wvp.usdc", "../assets/cube.usda"]
    assert main(["correct", "assets/cube.usda", "-o", "out/rel.usda", "--device", "cpu", "-q",
                 "--source-path", "relative"]) == 0
    assert _sublayers(shot / "out" / "rel.usda")[1] == "../assets/cube.usda"
    assert main(["correct", "assets/cube.usda", "-o", "out/abs.usda", "--device", "cpu", "-q",
                 "--source-path", "absolute"]) == 0
    assert _sublayers(shot / "out" / "abs.usda")[1] == str(shot / "assets" / "cube.usda")
    # the show mounted elsewhere: move the shot folder (link and all) and the output still composes
    moved = tmp_path / "elsewhere"
    os.rename(shot, moved)
    stage = Usd.Stage.Open(str(moved / "out" / "cube.usda"))
    points = stage.GetPrimAtPath("/Root/Mesh").GetAttribute("points")
    assert points.GetNumTimeSamples() == 3 and stage.GetPrimAtPath("/Root/Mesh").GetTypeName() == "Mesh"


def test_package_relative_identifier_is_accepted(tmp_path, monkeypatch):
    """An Ar package-relative identifier (`RiggedSimple.usdz[member.usdc]`, not a file on disk) is read,
    and sublayered with its package path made relative to OUT."""
    src = real("usdwg/RiggedSimple.usdz")
    monkeypatch.chdir(src.parent)
    identifier = f"{src.name}[RiggedSimple.imported.usdc]"
    out = tmp_path / "o" / "x.usda"
    report = pipeline.correct_stage(identifier, out, device="cpu")
    assert [m.status for m in report.meshes] == ["corrected"]
    expected = os.path.relpath(src, out.parent).replace(os.sep, "/")
    assert _sublayers(out)[1] == f"{expected}[RiggedSimple.imported.usdc]"
    mesh = report.meshes[0]
    stage = Usd.Stage.Open(str(out))
    got = np.asarray(stage.GetPrimAtPath(mesh.path).GetAttribute("points").Get(mesh.time_codes[-1]))
    assert got.shape == (mesh.point_count, 3)


def _python(code: str, *args, cwd=None):
    """Run ``python -c code args`` in a fresh interpreter (Warp not started yet); (rc, stdout, stderr)."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "WVP_VERBOSE"}
    proc = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, check=False)
    return proc.returncode, proc.stdout, proc.stderr


def test_api_prints_nothing_on_import_and_first_use():
    """`import wvp` and a first correction print nothing (no Warp banner, module loads or CUDA probe);
    wvp.set_verbose(True) brings Warp's start-up banner back."""
    code = (
        "import sys, wvp\n"
        "from wvp import scenes\n"
        "if sys.argv[1] == 'v': wvp.set_verbose(True)\n"
        "p, c, i = scenes.capped_cylinder(8, 6)\n"
        "t = wvp.Topology.from_faces(c, i)\n"
        "wvp.correct_points(scenes.lbs_bend(p, frames=2), t, device='cpu')\n"
    )
    rc, out, err = _python(code, "q")
    assert rc == 0 and out == "" and err == "", (out, err)
    rc, out, err = _python(code, "v")
    assert rc == 0 and "Warp" in out + err, (out, err)


def test_cli_is_quiet_by_default_and_verbose_with_v(tmp_path):
    """`wvp correct --device auto` prints no Warp banner and no native CUDA probe warning (the fallback
    to the CPU is said once, in wvp's words); -v shows Warp's start-up; -q leaves stdout empty."""
    src, _, _ = write_cache(tmp_path / "in.usda", frames=3)
    run = "import sys; from wvp.cli import main; sys.exit(main(sys.argv[1:]))"
    rc, out, err = _python(run, "correct", src, "-o", tmp_path / "a.usda", "--device", "auto")
    assert rc == 0, err
    assert "Warp" not in out + err, (out, err)
    assert "worst relative volume error" in out
    rc, out, err = _python(run, "correct", src, "-o", tmp_path / "b.usda", "--device", "cpu", "-v")
    assert rc == 0 and "Warp" in out + err, (out, err)
    rc, out, err = _python(run, "correct", src, "-o", tmp_path / "c.usda", "--device", "cpu", "-q")
    assert rc == 0 and out == "" and (tmp_path / "c.usda").is_file(), (out, err)


def test_every_command_takes_v_and_q_and_shows_defaults():
    """Every command (bench forwards them itself) accepts -v and -q, and every optional option's help line
    states its default."""
    import argparse

    from wvp.cli import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    assert {"correct", "inspect", "check", "demo", "plot", "preview"} <= set(commands)
    for command, sub in commands.items():
        if command == "bench":
            continue
        flags = {s for a in sub._actions for s in a.option_strings}
        assert {"-v", "-q", "--verbose", "--quiet"} <= flags, command
        for action in sub._actions:
            if not action.option_strings or action.required or action.dest in ("help", "verbose", "quiet"):
                continue
            assert action.help and "default" in action.help, f"{command} {action.option_strings}: {action.help!r}"


def test_shared_options_are_declared_once():
    """An option several commands take (--device, --source-path, --log-progress, --mask, --no-weld) is
    declared in one place in wvp/cli (one helper, one signature), yet every command that takes it has it."""
    import argparse

    from wvp.cli import build_parser

    source = "\n".join(p.read_text() for p in sorted((REPO / "wvp" / "cli").glob("*.py")))
    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices
    takes = {"--device": {"correct", "cluster", "batch", "demo", "preview"},
             "--source-path": {"correct", "merge", "batch"}, "--log-progress": {"correct", "demo"},
             "--mask": {"correct", "cluster", "inspect"}, "--no-weld": {"correct", "cluster", "inspect"}}
    for flag, expected in takes.items():
        count = source.count(f'"{flag}"')
        assert count == 1, f"{flag} is declared {count} times in wvp/cli"
        having = {name for name, sub in commands.items() if any(flag in a.option_strings for a in sub._actions)}
        assert expected <= having, (flag, having)


def test_errors_are_one_clean_line(tmp_path, capsys):
    """A bad FrameSpec, an unreadable stage and `bench kernels --sizes 10` give one `wvp: error` / usage line
    without pxr internals or a traceback."""
    src, _, _ = write_cache(tmp_path / "in.usda", frames=3)
    bad = tmp_path / "bad.usda"
    bad.write_text('#usda 1.0\ndef Mesh "M" (\n')
    for argv in (["correct", src, "-o", tmp_path / "o.usda", "-f", "1:x", "--device", "cpu"],
                 ["inspect", bad], ["check", bad]):
        rc = main(list(map(str, argv)))
        err = capsys.readouterr().err
        assert rc == 1 and err.startswith("wvp: error: ") and err.count("\n") == 1, err
        assert "pxrInternal" not in err and "Traceback" not in err and ".cpp" not in err, err
    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "kernels", "--sizes", "10", "--devices", "cpu"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "SEGMENTSxRINGS" in err and "Traceback" not in err, err


def _usdz_with_validator_warning(folder):
    """A usdz whose root layer sublayers a file outside the package: usdUtilsValidators:
    PackageEncapsulationValidator reports a warning (not an error) for it."""
    external, _, _ = write_cache(folder / "external.usda", frames=3)
    root = Sdf.Layer.CreateNew(str(folder / "root.usda"))
    root.subLayerPaths.append(str(external))
    root.defaultPrim = "Root"
    root.pseudoRoot.SetInfo("metersPerUnit", 1.0)
    root.pseudoRoot.SetInfo("upAxis", "Z")
    root.Save()
    writer = Sdf.ZipFileWriter.CreateNew(str(folder / "warn.usdz"))
    writer.AddFile(str(folder / "root.usda"), "root.usda")
    writer.Save()
    return folder / "warn.usdz"


def test_check_shows_a_validator_warning_and_exits_0(tmp_path, capsys):
    """`wvp check` on a usdz with a validator warning exits 0, shows the warning and counts it."""
    usdz = _usdz_with_validator_warning(tmp_path)
    rc = main(["check", str(usdz)])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "warning [usdUtilsValidators:PackageEncapsulationValidator]" in out and "external.usda" in out, out
    assert "passed (0 error(s), 1 warning(s))" in out, out


@pytest.mark.parametrize("relative", ["openusd/bend_twist_lbs.usda", "usdwg/CesiumMan.usdz", "usdwg/RiggedSimple.usdz"])
def test_skinned_outputs_validate_and_are_not_skinned_twice(tmp_path, relative):
    """Stock UsdValidation (every validator, unfiltered) reports no error on the corrected bend_twist_lbs and
    RiggedSimple, and on CesiumMan only the input's own material error; no UsdSkel validator complains; and
    UsdSkel.BakeSkinning of the output moves no point of the corrected mesh."""
    from pxr import Gf, UsdSkel

    from wvp import usd

    path = real(relative)
    out = tmp_path / "o.usda"
    report = pipeline.correct_stage(path, out, device="cpu")
    errors, warnings = usd.validate_stage(out)
    input_errors, _ = usd.validate_stage(path)
    assert not [e for e in errors + warnings if "usdSkel" in e], errors + warnings
    if relative.endswith("CesiumMan.usdz"):
        assert len(errors) == 1 and "ShaderSdrCompliance" in errors[0], errors  # uvReader_st varname type
        assert any("uvReader_st.inputs:varname" in e for e in input_errors), input_errors
    else:
        assert errors == [], errors
    stage = Usd.Stage.Open(str(out))
    mesh = stage.GetPrimAtPath(report.meshes[0].path)
    times = report.meshes[0].time_codes
    before = [np.asarray(mesh.GetAttribute("points").Get(t)) for t in times]
    stage.SetEditTarget(stage.GetSessionLayer())
    root = UsdSkel.Root.Find(mesh)
    assert root and UsdSkel.BakeSkinning(root, Gf.Interval.GetFullInterval())
    moved = max(float(np.abs(np.asarray(mesh.GetAttribute("points").Get(t)) - b).max()) for t, b in zip(times, before))
    assert moved == 0.0, moved


def test_tinyusdz_reads_the_output(tmp_path):
    """TinyUSDZ (an independent USD reader, test-only) loads the sparse layer and the flattened usdc output:
    it reads every corrected time sample (to its printing precision) and sees the joint primvars of the
    corrected mesh blocked, so a reader binding from primvars finds no weights to skin with."""
    tinyusdz = pytest.importorskip("tinyusdz", reason="tinyusdz (dev extra, Linux x86_64 wheels) not installed")
    path = real("openusd/bend_twist_lbs.usda")
    flat = tmp_path / "flat.usdc"
    report = pipeline.correct_stage(path, flat, device="cpu", flatten=True)
    pipeline.correct_stage(path, tmp_path / "o.usda", device="cpu")
    mesh_path = report.meshes[0].path
    stage = Usd.Stage.Open(str(flat))
    pxr_points = stage.GetPrimAtPath(mesh_path).GetAttribute("points")
    for layer in (flat, tmp_path / "o.wvp.usdc"):
        prim = tinyusdz.load(str(layer)).get_prim_at_path(mesh_path)
        samples = prim.get_attribute_timesamples("points")
        assert [t for t, _ in samples] == report.meshes[0].time_codes
        for t, value in samples[::17]:
            text = value.to_string().replace("(", " ").replace(")", " ").replace("[", " ").replace("]", " ")
            got = np.array([float(x) for x in text.replace(",", " ").split()]).reshape(-1, 3)
            np.testing.assert_allclose(got, np.asarray(pxr_points.Get(t)), rtol=1e-6, atol=1e-6)
        for name in ("primvars:skel:jointIndices", "primvars:skel:jointWeights"):
            value = prim.get_attribute(name).value
            assert not value.is_array and value.to_string() == "None", (layer, name, value.to_string()[:40])


def test_flattened_output_opens_from_another_folder_with_every_asset_resolved(tmp_path, monkeypatch):
    """--flatten rewrites the asset paths Stage.Flatten anchors to absolute ones relative to OUT
    (UsdUtils.ModifyAssetPaths): after moving the show to another folder and opening the output from a third
    working directory, every asset-valued attribute still resolves."""
    from pxr import UsdShade

    asset = tmp_path / "show" / "asset"
    asset.mkdir(parents=True)
    write_cache(asset / "geo.usda", frames=3)
    (asset / "tex.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    stage = Usd.Stage.CreateNew(str(asset / "shot.usda"))
    stage.GetRootLayer().subLayerPaths.append("./geo.usda")
    tex = UsdShade.Shader.Define(stage, "/Root/Mat/Tex")
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set("./tex.png")
    stage.GetRootLayer().Save()
    out = tmp_path / "show" / "out" / "flat.usda"
    assert main(["correct", str(asset / "shot.usda"), "-o", str(out), "--flatten", "--device", "cpu", "-q"]) == 0
    os.rename(tmp_path / "show", tmp_path / "mounted-elsewhere")
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    moved = Usd.Stage.Open(str(tmp_path / "mounted-elsewhere" / "out" / "flat.usda"))
    assets = [a for p in moved.Traverse() for a in p.GetAttributes() if a.GetTypeName() == Sdf.ValueTypeNames.Asset]
    assert assets, "no asset-valued attribute: the test shows nothing"
    for attr in assets:
        value = attr.Get()
        assert value.path == "../asset/tex.png" and value.resolvedPath, (attr.GetPath(), value)
    assert moved.GetPrimAtPath("/Root/Mesh").GetAttribute("points").GetNumTimeSamples() == 3


def test_search_path_identifier_is_accepted_and_kept(tmp_path):
    """An Ar search-path identifier (`cube.usda`, found through PXR_AR_DEFAULT_SEARCH_PATH, not in the
    working directory) is read and sublayered unchanged, so the output resolves it the same way."""
    store = tmp_path / "store"
    store.mkdir()
    write_cache(store / "cube.usda", frames=3)
    work = tmp_path / "work"
    work.mkdir()
    code = (
        "import os, sys\n"
        "os.environ['PXR_AR_DEFAULT_SEARCH_PATH'] = sys.argv[1]\n"
        "from wvp.cli import main\n"
        "rc = main(['correct', 'cube.usda', '-o', 'out/x.usda', '--device', 'cpu', '-q'])\n"
        "from pxr import Sdf, Usd\n"
        "layer = Sdf.Layer.FindOrOpen('out/x.usda')\n"
        "stage = Usd.Stage.Open('out/x.usda')\n"
        "print(rc, list(layer.subLayerPaths), stage.GetPrimAtPath('/Root/Mesh').IsValid())\n"
    )
    rc, out, err = _python(code, store, cwd=work)
    assert rc == 0 and out.split("\n")[0] == "0 ['./x.wvp.usdc', 'cube.usda'] True", (out, err)


def test_failed_run_removes_the_output_folders_it_created(tmp_path):
    """A run that fails after the writer started (--strict on a flat mesh) leaves no file and none of the
    output folders it created behind."""
    good, _, _ = write_cache(tmp_path / "good.usdc", frames=3)
    stage = Usd.Stage.Open(str(good))
    from pxr import UsdGeom

    flat = UsdGeom.Mesh(stage.DefinePrim("/Root/Flat", "Mesh"))
    flat.CreateFaceVertexCountsAttr([4, 4])
    flat.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 3, 2, 1, 0])
    for t in (1.0, 2.0):
        flat.CreatePointsAttr().Set([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], t)
    stage.GetRootLayer().Save()
    out = tmp_path / "new" / "deeper" / "o.usda"
    with pytest.raises(ValueError, match="/Root/Flat"):
        pipeline.correct_stage(good, out, device="cpu", strict=True)
    assert not (tmp_path / "new").exists()


def test_flattened_skinned_output_stays_explicitly_unbound(tmp_path):
    """--flatten keeps the corrected mesh's skel:skeleton explicitly empty (Stage.Flatten alone drops the
    opinion, which would let an ancestor's binding through): validator-clean, and UsdSkel baking the
    flattened file moves no point."""
    from pxr import Gf, UsdSkel

    from wvp import usd

    out = tmp_path / "flat.usda"
    report = pipeline.correct_stage(real("openusd/bend_twist_lbs.usda"), out, device="cpu", flatten=True)
    stage = Usd.Stage.Open(str(out))
    mesh = stage.GetPrimAtPath(report.meshes[0].path)
    rel = mesh.GetRelationship("skel:skeleton")
    assert rel.HasAuthoredTargets() and rel.GetTargets() == []
    assert usd.validate_stage(out) == ([], [])
    attr = mesh.GetAttribute("points")
    before = {t: np.asarray(attr.Get(t)) for t in attr.GetTimeSamples()}
    stage.SetEditTarget(stage.GetSessionLayer())
    assert UsdSkel.BakeSkinning(UsdSkel.Root.Find(mesh), Gf.Interval.GetFullInterval())
    assert max(float(np.abs(np.asarray(attr.Get(t)) - p).max()) for t, p in before.items()) == 0.0
