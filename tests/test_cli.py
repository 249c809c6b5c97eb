"""The wvp command line: exit codes and messages of correct / inspect / check / demo / bench."""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest
from usd_helpers import REPO, real, write_cache

pytest.importorskip("pxr", reason="usd-core is not installed")
from pxr import Usd, UsdGeom

from wvp.cli import main


def _run(capsys, *argv):
    rc = main(list(map(str, argv)))
    out, err = capsys.readouterr()
    return rc, out, err


def test_correct_writes_layers_and_report(tmp_path, capsys):
    """`wvp correct IN -o OUT --report R` exits 0, writes OUT, OUT.wvp.usdc and the JSON, and says where."""
    path, _, _ = write_cache(tmp_path / "in.usdc", frames=4)
    out = tmp_path / "out.usda"
    rc, stdout, _ = _run(
        capsys, "correct", path, "-o", out, "--device", "cpu", "--report", tmp_path / "r.json"
    )
    assert rc == 0
    assert out.exists() and (tmp_path / "out.wvp.usdc").exists()
    assert f"wrote {out}" in stdout and f"look at it with: wvp inspect {out}; wvp preview {path} {out}" in stdout
    assert json.loads((tmp_path / "r.json").read_text())["meshes"][0]["path"] == "/Root/Mesh"


def test_how_to_look_names_usdview_only_when_installed_and_nothing_for_chunks(tmp_path, capsys, monkeypatch):
    """The closing hint suggests usdview only where it is on PATH (usd-core ships none); a --layer-only
    chunk gets no hint at all (it is for `wvp merge`, not to be opened)."""
    import shutil

    path, _, _ = write_cache(tmp_path / "in.usdc", frames=4)
    monkeypatch.setattr(shutil, "which", lambda name: None)
    rc, stdout, _ = _run(capsys, "correct", path, "-o", tmp_path / "a.usda", "--device", "cpu")
    assert rc == 0 and "look at it with: wvp inspect" in stdout and "; usdview" not in stdout, stdout
    monkeypatch.setattr(shutil, "which", lambda name: f"/opt/usd/bin/{name}")
    rc, stdout, _ = _run(capsys, "correct", path, "-o", tmp_path / "b.usda", "--device", "cpu")
    assert rc == 0 and f"; usdview {tmp_path / 'b.usda'}" in stdout, stdout
    rc, stdout, _ = _run(capsys, "correct", path, "-o", tmp_path / "c.wvp.usdc", "--device", "cpu", "--layer-only")
    assert rc == 0 and "look at it" not in stdout, stdout


def test_settings_docs_describe_the_exact_step():
    """CorrectionSettings's docstring describes wvp mode as the exact step the core runs (docs/method.md
    §4), not the clamped step it replaced."""
    from wvp import CorrectionSettings

    doc = " ".join(CorrectionSettings.__doc__.split())
    assert "exact step" in doc and "clamped" not in doc, doc


def test_strict_help_names_every_refusal(capsys):
    """`wvp correct --help` says what --strict refuses: open, degenerate, mis-wound and unconverged meshes,
    as the README does."""
    with pytest.raises(SystemExit):
        main(["correct", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    strict = text[text.rindex("--strict"):][:300]  # its help, after the usage line
    assert all(word in strict for word in ("open", "degenerate", "mis-wound", "converge")), strict


def test_log_progress_lines(tmp_path, capsys):
    """--log-progress prints plain per-chunk progress lines on stderr (no bar when not a terminal)."""
    path, _, _ = write_cache(tmp_path / "in.usdc", frames=5)
    rc, _, err = _run(
        capsys,
        "correct",
        path,
        "-o",
        tmp_path / "o.usda",
        "--device",
        "cpu",
        "--log-progress",
        "--chunk-frames",
        "2",
    )
    assert rc == 0
    lines = [ln for ln in err.splitlines() if ln.startswith("wvp: /Root/Mesh:")]
    assert lines[0].startswith("wvp: /Root/Mesh: 2/5 frames") and lines[-1].startswith("wvp: /Root/Mesh: 5/5")


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--mask", "/Root/Nope"], "prim /Root/Nope not found"),
        (["--mask", "/Root", "--exclude", "/Root/Mesh"], "--exclude leaves no mesh of --mask to correct"),
        (["-f", "bad"], "invalid frame spec 'bad'"),
        (["-f", "48", "--strict"], "open mesh"),
        (["--reference", "99"], "--reference time code 99.0 is not an authored time sample"),
    ],
    ids=["missing-prim", "all-excluded", "bad-framespec", "strict-open", "reference-out-of-range"],
)
def test_correct_errors_exit_1_with_message(tmp_path, capsys, extra, message):
    """Each user error exits 1 and prints `wvp: error:` with file/prim context; nothing is written."""
    if "--strict" in extra:
        path = real("openusd/animated_top.usd")  # an open mesh
    else:
        path, _, _ = write_cache(tmp_path / "in.usda", frames=4)
    out = tmp_path / "o.usda"
    rc, _, err = _run(capsys, "correct", path, "-o", out, "--device", "cpu", *extra)
    assert rc == 1
    assert "wvp: error:" in err and message in err, err
    if "-f" not in extra or "--strict" in extra:
        assert str(path) in err
    assert not out.exists() and not (tmp_path / "o.wvp.usdc").exists()


@pytest.mark.parametrize("quiet", [[], ["-q"]], ids=["plain", "quiet"])
def test_reader_warnings_are_printed_on_stderr(tmp_path, capsys, quiet):
    """What the reader notices (here: -f 20:30 lies partly outside the demo's 24-frame point cache) is a
    `wvp: warning:` line on stderr, also with -q (which silences stdout only), not only in the report."""
    rc, out, err = _run(capsys, "correct", REPO / "scenes" / "demo.usda", "-f", "20:30", "-o", tmp_path / "o.usda",
                        "--device", "cpu", *quiet)
    assert rc == 0, err
    line = ("wvp: warning: /Demo/TwistCache: frames 20:30 lie partly outside its authored time samples 1..24; "
            "corrected at its samples only")
    assert err.count(line) == 1, err
    assert (out == "") == bool(quiet), out


def test_correct_refuses_to_overwrite_input(tmp_path, capsys):
    """-o naming the input exits 1 and leaves the input byte-identical."""
    path, _, _ = write_cache(tmp_path / "in.usda", frames=3)
    before = path.read_bytes()
    rc, _, err = _run(capsys, "correct", path, "-o", path, "--device", "cpu", "--flatten")
    assert rc == 1 and "refusing to write over an input file" in err
    assert path.read_bytes() == before


def test_missing_input_and_point_count_change(tmp_path, capsys):
    """A missing file and a changing point count both exit 1, the latter naming prim and time code."""
    rc, _, err = _run(capsys, "correct", tmp_path / "nope.usda", "-o", tmp_path / "o.usda", "--device", "cpu")
    assert rc == 1 and "no such file" in err
    path, frames, _ = write_cache(tmp_path / "in.usda", frames=3)
    stage = Usd.Stage.Open(str(path))
    UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Mesh")).GetPointsAttr().Set(frames[1][:-2], 2.0)
    stage.GetRootLayer().Save()
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "cpu")
    assert (
        rc == 1 and "point count changes over time" in err and "time code 2.0" in err and "/Root/Mesh" in err
    )


def test_empty_frame_range_exit_1(tmp_path, capsys):
    """A mask whose mesh has no sample inside the stage range exits 1 (empty frame range)."""
    from pxr import Sdf

    path, _, _ = write_cache(tmp_path / "in.usda", frames=3)
    layer = Sdf.Layer.FindOrOpen(str(path))
    layer.startTimeCode, layer.endTimeCode = 50.0, 60.0
    layer.Save()
    rc, _, err = _run(
        capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "cpu", "--mask", "/Root/Mesh"
    )
    assert rc == 1 and "empty frame range" in err


def test_usage_errors_exit_2(tmp_path, capsys):
    """argparse usage errors (missing -o, bad choice) exit with status 2."""
    with pytest.raises(SystemExit) as exc:
        main(["correct", str(tmp_path / "x.usda")])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["correct", "x.usda", "-o", "y.usda", "--normals", "nope"])
    assert exc.value.code == 2


def test_explicit_cuda_without_gpu_is_an_error(tmp_path, capsys):
    """--device cuda on a machine without CUDA exits 1; --device auto falls back to cpu and says so once."""
    import warp as wp

    if wp.is_cuda_available():
        pytest.skip("a CUDA device is present")
    path, _, _ = write_cache(tmp_path / "in.usdc", frames=3)
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "cuda:0")
    assert rc == 1 and "no CUDA device" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.usdc"]  # nothing written, not even a temp file
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "auto")
    assert rc == 0 and err.count("falling back to --device cpu") == 1


@pytest.mark.parametrize(
    "flag,value,message",
    [("--tolerance", "abc", "expected a positive number, got 'abc'"),
     ("--tolerance", "-1", "expected a positive number, got '-1'"),
     ("--iterations", "abc", "expected a positive integer, got 'abc'"),
     ("--iterations", "1.5", "expected a positive integer, got '1.5'")],
)
def test_numeric_flags_say_what_they_expect(capsys, flag, value, message):
    """A bad --tolerance / --iterations is a usage error (exit 2) saying what the flag expects, not
    argparse's "invalid _positive value"."""
    with pytest.raises(SystemExit) as exc:
        main(["correct", "x.usda", "-o", "y.usda", flag, value])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and f"argument {flag}: {message}" in err, err
    assert "invalid" not in err, err


def test_absent_opencl_device_is_an_error_up_front(tmp_path, capsys):
    """--device opencl:9:9 (no such device) exits 1 with one line naming the flag, before any mesh is read:
    no mesh is skipped for it and nothing is written."""
    path, _, _ = write_cache(tmp_path / "in.usdc", frames=3)
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "opencl:9:9")
    assert rc == 1 and err.startswith("wvp: error: --device opencl:9:9: ") and len(err.splitlines()) == 1, err
    assert "skipped" not in err and ("absent" in err or "pyopencl" in err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.usdc"]


def test_inspect_table(capsys):
    """`wvp inspect` prints one row per mesh with points, faces, shells, welded seams, frames and volume range."""
    path = real("usdwg/RiggedSimple.usdz")
    rc, out, _ = _run(capsys, "inspect", path)
    assert rc == 0
    header = next(ln for ln in out.splitlines() if ln.startswith("mesh"))
    for col in ("points", "faces", "shells", "loops", "welded", "frames", "time range", "vol min", "vol max"):
        assert col in header
    row = next(ln for ln in out.splitlines() if "Cylinder_2" in ln).split()
    assert row[2] == "160" and row[7] == "64" and row[8] == "50"  # 160 points, 64 welded away, 50 frames
    assert -2.8e-2 < float(row[-2]) < -2.6e-2, row  # vol min, relative, in scientific notation


def test_check_clean_output_and_broken_stage(tmp_path, capsys):
    """`wvp check` (every validator, no filter) exits 0 with no error at all on corrected bend_twist output,
    1 on a broken stage."""
    path = real("openusd/bend_twist_lbs.usda")
    out = tmp_path / "X.usda"
    assert _run(capsys, "correct", path, "-o", out, "--device", "cpu")[0] == 0
    rc, stdout, _ = _run(capsys, "check", out)
    assert rc == 0 and "passed (0 error(s), 0 warning(s))" in stdout and "filtered" not in stdout, stdout
    broken = Usd.Stage.CreateNew(str(tmp_path / "broken.usda"))
    broken.DefinePrim("/A").GetReferences().AddReference("./missing.usda")
    broken.GetRootLayer().Save()
    rc, stdout, _ = _run(capsys, "check", tmp_path / "broken.usda")
    assert rc == 1 and "FAILED" in stdout and "missing.usda" in stdout


def test_check_baseline_marks_inherited_errors(tmp_path, capsys):
    """`wvp check OUT --baseline IN` reports errors the input already has as inherited, not failures."""
    path, _, _ = write_cache(tmp_path / "in.usda", frames=3)
    stage = Usd.Stage.Open(str(path))
    stage.DefinePrim("/Other").GetReferences().AddReference("./missing.usda")
    stage.GetRootLayer().Save()
    out = tmp_path / "o.usda"
    assert _run(capsys, "correct", path, "-o", out, "--device", "cpu")[0] == 0
    assert _run(capsys, "check", out)[0] == 1
    rc, stdout, _ = _run(capsys, "check", out, "--baseline", path)
    assert rc == 0 and "inherited" in stdout


def test_demo_from_any_cwd(tmp_path, capsys, monkeypatch):
    """`wvp demo` run from an unrelated directory writes ./wvp-demo-out/{demo.usda, demo.wvp.usdc,
    report.json}, prints before/after volumes per mesh and where the output is."""
    monkeypatch.chdir(tmp_path)
    rc, out, _ = _run(capsys, "demo", "--device", "cpu")
    assert rc == 0
    root = tmp_path / "wvp-demo-out"
    assert (root / "demo.usda").exists() and (root / "demo.wvp.usdc").exists()
    report = json.loads((root / "report.json").read_text())
    assert {m["path"] for m in report["meshes"]} == {"/Demo/SkinnedBend/Mesh", "/Demo/TwistCache"}
    for m in report["meshes"]:
        assert m["max_relative_error_after"] <= 1e-5 < m["max_relative_error_before"]
    assert "/Demo/TwistCache" in out and "wvp-demo-out" in out and "before" in out and "after" in out


def test_demo_generates_scene_when_not_shipped(tmp_path, capsys, monkeypatch):
    """Without the committed scene (a wheel without package data), demo generates the same stage."""
    from wvp.cli import scenes

    monkeypatch.setattr(scenes, "demo_scene_path", lambda: None)
    rc, out, _ = _run(capsys, "demo", "-o", tmp_path / "d", "--device", "cpu")
    assert rc == 0 and "generated" in out
    assert (tmp_path / "d" / "input" / "demo.usda").exists() and (tmp_path / "d" / "demo.usda").exists()


def test_demo_scene_matches_generator(tmp_path):
    """The committed scenes/demo.usda is what wvp.demo.make_demo writes (regenerate with scenes/make_scenes.py)."""
    from wvp.cli import demo_scene_path
    from wvp.demo import make_demo

    committed = demo_scene_path()
    assert committed is not None
    fresh = make_demo(tmp_path / "demo.usda")
    a, b = Usd.Stage.Open(str(committed)), Usd.Stage.Open(str(fresh))
    for path in ("/Demo/SkinnedBend/Mesh", "/Demo/TwistCache"):
        pa, pb = a.GetPrimAtPath(path).GetAttribute("points"), b.GetPrimAtPath(path).GetAttribute("points")
        assert pa.GetTimeSamples() == pb.GetTimeSamples()
        np.testing.assert_allclose(np.asarray(pa.Get(12.0)), np.asarray(pb.Get(12.0)), atol=1e-5)


def test_demo_scene_found_in_a_source_checkout_without_install(monkeypatch):
    """With no installed ``wvp.demo_scenes`` (the tree on PYTHONPATH), the demo stage is the checkout's scenes/."""
    from importlib import resources

    from wvp.cli import demo_scene_path

    def missing(name):
        raise ModuleNotFoundError(name)

    monkeypatch.setattr(resources, "files", missing)
    assert demo_scene_path() == (REPO / "scenes" / "demo.usda").resolve()


def test_bench_forwards_argv(monkeypatch):
    """`wvp bench ...` hands the remaining argv to wvp.bench.main unchanged and returns its status."""
    seen = {}
    fake = types.ModuleType("wvp.bench")
    fake.main = lambda argv: seen.setdefault("argv", argv) and 7
    monkeypatch.setitem(sys.modules, "wvp.bench", fake)
    import wvp

    monkeypatch.setattr(wvp, "bench", fake, raising=False)
    assert main(["bench", "usd", "--frames", "10", "--device", "cuda"]) == 7
    assert seen["argv"] == ["usd", "--frames", "10", "--device", "cuda"]


def test_check_missing_file_is_a_clean_error(tmp_path, capsys):
    """`wvp check` on a file that does not exist exits 1 naming it (no traceback)."""
    missing = tmp_path / "nowhere.usda"
    rc, _, err = _run(capsys, "check", missing)
    assert rc == 1
    assert f"{missing}: no such file" in err


def test_missing_output_folders_are_created(tmp_path, capsys):
    """`correct` creates missing folders of OUT and of --report, as `demo` does."""
    path, _, _ = write_cache(tmp_path / "in.usda")
    out = tmp_path / "new" / "deeper" / "out.usda"
    rc, _, err = _run(capsys, "correct", path, "-o", out, "--device", "cpu", "--report", tmp_path / "rep" / "r.json")
    assert rc == 0, err
    assert out.is_file() and (out.parent / "out.wvp.usdc").is_file() and (tmp_path / "rep" / "r.json").is_file()


def test_deformation_options_reach_the_core(tmp_path, capsys):
    """--deformation-measure strain --deformation-weighting direct runs and still restores the volume."""
    path, _, _ = write_cache(tmp_path / "in.usda")
    out = tmp_path / "out.usda"
    rc, _, err = _run(capsys, "correct", path, "-o", out, "--device", "cpu", "--method", "deformation",
                      "--deformation-measure", "strain", "--deformation-weighting", "direct",
                      "--report", tmp_path / "r.json")
    assert rc == 0, err
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["meshes"][0]["status"] == "corrected"
    with pytest.raises(SystemExit) as exc:
        _run(capsys, "correct", path, "-o", tmp_path / "o2.usda", "--deformation-measure", "bogus")
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_bench_best_of_times_the_fastest_call(monkeypatch):
    """wvp.bench.best_of, the one best-of-N timer of every suite: the fastest of `repeat` timed calls (at
    least one), after one untimed call with warm_up, and the last call's result."""
    from wvp import bench
    from wvp.bench import timing

    ticks = iter([0.0, 5.0, 10.0, 12.0, 20.0, 24.0])  # three calls of 5, 2 and 4 s
    monkeypatch.setattr(timing, "time", types.SimpleNamespace(perf_counter=lambda: next(ticks)))
    calls = []
    seconds, result = bench.best_of(lambda: calls.append(len(calls)) or len(calls), 3, warm_up=True)
    assert (seconds, result, len(calls)) == (2.0, 4, 4), (seconds, result, calls)
    ticks = iter([0.0, 1.5])
    assert bench.best_of(lambda: "once", 0) == (1.5, "once")


def test_bench_usd_runs_one_correct_command_line(tmp_path, monkeypatch, capsys):
    """`wvp bench usd` builds its warm-up and measured `wvp correct` command lines in one place: the same
    interpreter, cache and device; the measured one adds --report, --log-progress and --chunk-frames."""
    from wvp.bench import usd as bench_usd

    (tmp_path / "cylinder_8x6_3f.usdc").write_bytes(b"")  # the cache it would generate: present, so reused
    commands = []

    def measure(cmd):
        commands.append(cmd)
        return {"command": " ".join(cmd), "wall_s": 1.0, "peak_rss_bytes": 0, "rc": 0 if len(commands) == 1 else 5,
                "output_tail": ""}

    monkeypatch.setattr(bench_usd, "_measure", measure)
    rc = bench_usd.run(["--frames", "3", "--segments", "8", "--rings", "6", "--device", "cpu", "--skip-io",
                        "--cache-dir", str(tmp_path), "--chunk-frames", "2"])
    capsys.readouterr()
    assert rc == 1 and len(commands) == 2, commands
    warm, run = commands
    cache = str(tmp_path / "cylinder_8x6_3f.usdc")
    assert warm[:5] == run[:5] == [sys.executable, "-m", "wvp.cli", "correct", cache], commands
    assert warm[5] == run[5] == "-o" and warm[7:] == ["--device", "cpu", "-f", "1:2"], warm
    assert run[7:9] == ["--device", "cpu"] and run[-3:] == ["--log-progress", "--chunk-frames", "2"], run
    assert "--report" in run


def test_bench_passes_times_each_vertex_major_pass(tmp_path, capsys):
    """`wvp bench passes` times the four vertex-major passes on a small cylinder and writes JSON rows."""
    import json

    from wvp import bench

    out = tmp_path / "passes.json"
    assert bench.main(["passes", "--devices", "cpu", "--sizes", "16x8", "--frames", "4", "--repeat", "1",
                       "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["pass"] for r in rows] == ["measure", "volume", "cubic", "apply_step"]
    assert all(r["us_per_frame"] > 0 and r["frames"] == 4 for r in rows)
    assert "| measure |" in capsys.readouterr().out
