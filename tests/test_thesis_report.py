"""`wvp bench thesis --smoke`: the report, its JSON and every figure exist, are non-empty and agree."""

import json

import numpy as np
import pytest

import wvp
from wvp import scenes
from wvp.bench import main as bench_main
from wvp.bench import thesis
from wvp.mesh import Topology


@pytest.fixture(scope="module")
def smoke_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("thesis")
    assert bench_main(["thesis", "--smoke", "--out", str(out)]) == 0
    return out, json.loads((out / "report.json").read_text())


def test_every_figure_exists_or_says_why_not(smoke_report):
    """Every figure of FIGURES is in report.json, produced (Figs. 5.4–5.7 of the local method too), as a
    non-empty PNG that report.md shows; every Table 5.1 scene has its rendered strip."""
    out, report = smoke_report
    md = (out / "report.md").read_text()
    assert report["schema"] == thesis.SCHEMA
    assert sorted(p.name for p in out.iterdir() if not p.name.endswith(".png")) == ["report.json", "report.md"]
    assert [f["key"] for f in report["figures"]] == [f.key for f in thesis.FIGURES]
    for fig in report["figures"]:
        assert fig["status"] == "done", fig
        png = out / fig["file"]
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 2000, png
        assert f"]({fig['file']})" in md
    shown = {r["scene"] for r in report["data"]["previews"]["rows"]}
    assert shown == {n for n, s in scenes.SCENES.items() if s.model in thesis.TABLE_5_1}
    for r in report["data"]["previews"]["rows"]:
        assert (out / r["file"]).stat().st_size > 500 and f"]({r['file']})" in md


def test_report_numbers_agree_with_the_json_and_the_scenes(smoke_report):
    """report.md's tables print the JSON's numbers; every scene × method has a row; the input's error is
    the scene's own volume loss; wvp mode reaches the tolerance; the environment names commit and versions."""
    out, report = smoke_report
    md = (out / "report.md").read_text()
    methods = report["data"]["methods"]
    assert methods["methods"] == ["input"] + [m.label for m in thesis.METHODS]
    assert len(methods["scenes"]) == len(scenes.SCENES)
    cpu = [r for r in methods["rows"] if r["device"] == "cpu"]
    assert len(cpu) == len(methods["scenes"]) * len(methods["methods"])
    for s in methods["scenes"]:
        rows = {r["method"]: r for r in cpu if r["scene"] == s["scene"]}
        line = next(x for x in md.splitlines() if x.startswith(f"| {s['scene']} | {thesis.fmt(rows['input']['error'])}"))
        assert all(thesis.fmt(rows[m]["error"]) in line for m in methods["methods"]), line
        assert rows["global · wvp"]["error"] <= 1e-6 < rows["input"]["error"]
    # the input error of one scene, recomputed from the scene itself
    data = scenes.build_scene("sphere-press", frames=report["profile"]["frames"], resolution=(12, 10))
    topo = Topology.from_faces(data.face_vertex_counts, data.face_vertex_indices)
    vol = np.asarray(wvp.signed_volume(data.frames, topo)).sum(axis=1)
    row = next(r for r in cpu if r["scene"] == "sphere-press" and r["method"] == "input")
    np.testing.assert_allclose(row["error"], np.abs(vol / vol[0] - 1).max(), rtol=1e-5)
    for rec in report["data"]["accuracy"]["records"]:
        assert rec["reached"] == (rec["max_rel_error"] <= thesis.ACCURACY)
        assert f"| {rec['model']} | {rec['vertices']} | {rec['path']} |" in md
    env = report["environment"]
    assert env["versions"]["warp-lang"] and env["warp_devices"]["cpu"]
    assert env["commit"] is None or env["commit"] in md


def test_local_figures_agree_with_the_json(smoke_report):
    """Figs. 5.4–5.7: every cluster count of the sweep and every local variant × mode × model has a row
    (global DG P2P first), report.md prints the JSON's numbers, and wvp mode's local variants reach the
    tolerance on the smoke model."""
    from wvp.bench.local import CONFIGS, SWEEP

    out, report = smoke_report
    md = (out / "report.md").read_text()
    sweep = report["data"]["clusters"]
    assert sorted({(r["mode"], r["clusters"]) for r in sweep["rows"]}) == sorted(
        (m, k) for m in thesis.MODES for k in SWEEP)
    for r in sweep["rows"]:
        assert r["fps"] > 0 and r["cluster_seconds"] > 0
        assert np.isclose(r["fps"] * r["seconds_per_frame"], 1.0)
        assert f"| {r['device']} | {r['mode']} | {r['clusters']} | {r['cluster_seconds']:.3f} | " \
               f"{thesis.fmt(r['seconds_per_frame'], 'ms')} | {thesis.fmt(r['fps'], 'f')} |" in md
    local = report["data"]["local"]
    assert local["variants"][0] == "DG P2P"
    assert len(local["variants"]) == 1 + sum(o["method"] == "local" for _, o in CONFIGS)
    for m in local["models"]:
        rows = [r for r in local["rows"] if r["model"] == m["model"] and r["device"] == "cpu"]
        assert len(rows) == len(local["variants"]) * len(thesis.MODES)
        for r in rows:
            line = f"| {r['variant']} | {r['mode']} | {thesis.fmt(r['shell_error'])} | {thesis.fmt(r['cluster_error'])}"
            assert line in md, line
            assert r["seam"] >= 0 and (r["far_motion"] is None) == (not m["joint"])
            if r["mode"] == "paper" and r["variant"] != "DG P2P":
                assert r["solver"] == "cluster", r  # paper mode has no joint solve
            if r["mode"] == "wvp" and r["variant"] != "DG P2P":
                assert r["shell_error"] <= 1e-6, r


def test_missing_matplotlib_is_one_line_naming_the_extra(tmp_path, monkeypatch, capsys):
    """Without matplotlib, `wvp bench thesis` fails at once (exit 1) with the pip command, writing nothing."""
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "matplotlib.backends.backend_agg", None)
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    assert bench_main(["thesis", "--smoke", "--out", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert "wvp bench thesis needs matplotlib: pip install 'wvp[plot]'" in err
    assert not (tmp_path / "r").exists()
