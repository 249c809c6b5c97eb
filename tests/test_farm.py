"""Issue 18, farm scale: `--layer-only` chunk jobs, `wvp merge`, and `wvp batch` on Dask distributed agree
with `wvp correct` run over the whole shot; failures and killed workers end in complete layers or a clear
report. Inputs stay byte-identical."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from usd_helpers import bake_moves, digest, real

pytest.importorskip("pxr", reason="usd-core is not installed")
from pxr import Sdf, Usd, Vt

from wvp import farm, pipeline, scenes, usd
from wvp.cli import main

FRAMES = 200
METHODS = {
    "global": {"method": "global"},
    "deformation": {"method": "deformation"},
    "p2p": {"method": "deformation", "reference": "previous"},
}


def _points(path, times, prim="/Root/Mesh"):
    stage = Usd.Stage.Open(str(path))
    attr = stage.GetPrimAtPath(prim).GetAttribute("points")
    return np.stack([np.asarray(attr.Get(Usd.TimeCode(float(t))), dtype=np.float64) for t in times])


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    """Two generated 200-frame shots of a small (50-point) capped cylinder: an LBS bend and a twist."""
    folder = tmp_path_factory.mktemp("shots")
    pts, counts, idx = scenes.capped_cylinder(8, 6)
    paths = []
    for name, anim in (("bend", scenes.lbs_bend(pts, frames=FRAMES)), ("twist", scenes.lbs_twist(pts, frames=FRAMES))):
        paths.append(usd.write_point_cache(folder / f"{name}.usda", np.asarray(anim, np.float32), counts, idx))
    return paths


@pytest.fixture(scope="module")
def whole(shots, tmp_path_factory):
    """`wvp correct` over each whole shot, per method: {method: {shot name: composed points [F, V, 3]}}."""
    folder = tmp_path_factory.mktemp("whole")
    times = np.arange(1, FRAMES + 1, dtype=float)
    out = {}
    for key, options in METHODS.items():
        out[key] = {}
        for shot in shots:
            target = folder / key / f"{farm.shot_name(shot)}.usda"
            pipeline.correct_stage(shot, target, device="cpu", **options)
            out[key][farm.shot_name(shot)] = _points(target, times)
    return out


@pytest.fixture(scope="module")
def cluster():
    """A Dask LocalCluster of 2 worker processes (one thread each), shared by the batch tests."""
    distributed = pytest.importorskip("distributed", reason="wvp[dask] is not installed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=logging.CRITICAL) as local:
        yield local


@pytest.mark.parametrize("key", list(METHODS))
def test_batch_equals_whole(tmp_path, shots, whole, cluster, key):
    """`wvp batch` of the two shots on 2 workers (mesh x 60-frame chunks) gives, per shot, the points of
    `wvp correct` run whole to 1e-6, for global, deformation and P2P; a re-run keeps every chunk."""
    before = digest(shots)
    lines = []
    summary = farm.batch(shots, tmp_path, scheduler=cluster.scheduler_address, chunk_frames=60,
                         progress=lines.append, **METHODS[key])
    assert farm.batch_exit_status(summary) == 0, summary
    assert sum(ln.startswith("wvp batch: ") and " written in " in ln for ln in lines) == 8  # 4 chunks a shot
    times = np.arange(1, FRAMES + 1, dtype=float)
    for shot in summary["shots"]:
        name = farm.shot_name(shot["shot"])
        assert shot["output"] == str(tmp_path / f"{name}.usda")
        np.testing.assert_allclose(_points(shot["output"], times), whole[key][name], atol=1e-6, rtol=0)
    again = farm.batch(shots, tmp_path, scheduler=cluster.scheduler_address, chunk_frames=60, **METHODS[key])
    assert {c["status"] for s in again["shots"] for c in s["chunks"]} == {"kept"}
    assert json.loads((tmp_path / farm.SUMMARY_NAME).read_text())["shots"][0]["status"] == "merged"
    assert digest(shots) == before


@pytest.mark.parametrize("key", list(METHODS))
def test_chunked_correct_then_merge_equals_whole(tmp_path, capsys, shots, whole, key):
    """`wvp correct -f A:B --layer-only` pieces merged with `wvp merge` give the whole run's points to 1e-6;
    the merged stage keeps the shot's time codes per second and frame range."""
    shot = shots[1]
    before = digest([shot])
    flags = {"global": ["--method", "global"], "deformation": ["--method", "deformation"],
             "p2p": ["--method", "deformation", "--reference", "previous"]}[key]
    chunks = []
    for spec in ("1:70", "71:140", "141:200"):
        layer = tmp_path / f"twist.{spec.replace(':', '-')}.wvp.usdc"
        rc = main(["correct", str(shot), "-f", spec, "--layer-only", "-o", str(layer), "--device", "cpu", *flags])
        assert rc == 0
        chunks.append(str(layer))
    assert not (tmp_path / "twist.1-70.usda").exists()  # a chunk job writes its layer only
    rc = main(["merge", *chunks, "-o", str(tmp_path / "m" / "twist.usda")])
    out, _ = capsys.readouterr()
    assert rc == 0 and "wrote" in out
    merged = tmp_path / "m" / "twist.usda"
    np.testing.assert_allclose(_points(merged, range(1, FRAMES + 1)), whole[key]["twist"], atol=1e-6, rtol=0)
    stage = Usd.Stage.Open(str(merged))
    assert (stage.GetTimeCodesPerSecond(), stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (24.0, 1.0, 200.0)
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "m" / "twist.wvp.usdc"))
    assert layer.timeCodesPerSecond == 24.0 and usd.CHUNK_INFO_KEY not in layer.customLayerData
    assert digest([shot]) == before


def test_merge_refuses_gaps_overlaps_and_mixed_chunks(tmp_path, capsys, shots):
    """`wvp merge` names the gap, the overlap, the option that differs or the other source (exit 1) and
    writes nothing."""
    bend, twist = shots
    before = digest(shots)

    def chunk(shot, spec, *extra):
        layer = tmp_path / f"{farm.shot_name(shot)}.{spec.replace(':', '-')}{'.x' if extra else ''}.wvp.usdc"
        assert main(["correct", str(shot), "-f", spec, "--layer-only", "-o", str(layer), "--device", "cpu",
                     *extra]) == 0
        return str(layer)

    a, b, c = chunk(bend, "1:100"), chunk(bend, "90:200"), chunk(bend, "111:200")
    other, mixed = chunk(twist, "101:200"), chunk(bend, "101:200", "--method", "deformation")
    capsys.readouterr()
    cases = [([a, b], "overlap at time code 90.0"), ([a, c], "gap: 10 authored time code(s) 101.0..110.0"),
             ([a, other], "one shot per merge"), ([a, mixed], "option method")]
    for parts, message in cases:
        rc = main(["merge", *parts, "-o", str(tmp_path / "o.usda")])
        _, err = capsys.readouterr()
        assert rc == 1 and message in err, err
        assert not (tmp_path / "o.usda").exists() and not (tmp_path / "o.wvp.usdc").exists()
    assert digest(shots) == before


def _assert_inert_and_whole(merged, whole_out, mesh="/Root/Mesh"):
    """``merged`` composes to ``whole_out``'s points at every time code, the skinned mesh's binding is inert
    (skel:skeleton explicitly empty, joint primvars value-blocked) and UsdSkel baking moves no point."""
    stage = Usd.Stage.Open(str(merged))
    prim = stage.GetPrimAtPath(mesh)
    for name in ("primvars:skel:jointIndices", "primvars:skel:jointWeights"):
        attr = prim.GetAttribute(name)
        assert attr and attr.Get() is None and not attr.HasAuthoredValue(), f"{name} not blocked"
    assert prim.GetRelationship("skel:skeleton").GetTargets() == []
    whole = Usd.Stage.Open(str(whole_out))
    times = whole.GetPrimAtPath(mesh).GetAttribute("points").GetTimeSamples()
    np.testing.assert_allclose(_points(merged, times, mesh), _points(whole_out, times, mesh), atol=1e-6, rtol=0)
    moved, roots = bake_moves(merged)
    assert roots >= 1 and moved == 0.0, f"UsdSkel skins the merged output again: moved by {moved}"


@pytest.fixture(scope="module")
def skinned_whole(tmp_path_factory):
    """OpenUSD's bend_twist_lbs (a UsdSkel rig, 120 frames) corrected whole by `wvp correct`: (shot, OUT)."""
    shot = real("openusd/bend_twist_lbs.usda")
    out = tmp_path_factory.mktemp("skinned") / "whole.usda"
    pipeline.correct_stage(shot, out, device="cpu")
    return shot, out


def test_merge_of_skinned_chunks_keeps_the_binding_inert(tmp_path, capsys, skinned_whole):
    """`wvp correct -f … --layer-only` chunks of a UsdSkel shot merged by `wvp merge` (exit 0) equal the
    whole run, with the joint primvars blocked and nothing skinned a second time by UsdSkel baking."""
    shot, whole_out = skinned_whole
    before = digest([shot])
    chunks = []
    for spec in ("1:60", "61:120"):
        layer = tmp_path / f"lbs.{spec.replace(':', '-')}.wvp.usdc"
        assert main(["correct", str(shot), "-f", spec, "--layer-only", "-o", str(layer), "--device", "cpu"]) == 0
        chunks.append(str(layer))
    rc = main(["merge", *chunks, "-o", str(tmp_path / "m" / "lbs.usda")])
    _, err = capsys.readouterr()
    assert rc == 0, err
    _assert_inert_and_whole(tmp_path / "m" / "lbs.usda", whole_out)
    assert digest([shot]) == before


def test_batch_of_a_skinned_shot_keeps_the_binding_inert(tmp_path, cluster, skinned_whole):
    """`wvp batch` of a UsdSkel shot (60-frame chunks on 2 workers) merges it (exit 0) into the whole
    run's points, with the joint primvars blocked and nothing skinned a second time."""
    shot, whole_out = skinned_whole
    source = tmp_path / "in" / "lbs.usda"  # the shot's own folder: batch names the output after the file
    source.parent.mkdir()
    source.write_bytes(shot.read_bytes())
    lines = []
    summary = farm.batch([source], tmp_path / "out", scheduler=cluster.scheduler_address, chunk_frames=60,
                         progress=lines.append)
    assert farm.batch_exit_status(summary) == 0, lines
    (result,) = summary["shots"]
    assert result["status"] == "merged" and len(result["chunks"]) == 2, lines
    _assert_inert_and_whole(result["output"], whole_out)


def test_killed_worker_still_writes_every_chunk(tmp_path, shots, whole):
    """Killing one of 2 workers while it runs a chunk: Dask re-runs that task elsewhere, so every chunk is
    written complete, every shot is merged and equals the whole run, and no temporary file is left."""
    distributed = pytest.importorskip("distributed", reason="wvp[dask] is not installed")
    before = digest(shots)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=logging.CRITICAL) as local:
        killed = []

        def kill_a_busy_worker(done, total):
            """After a chunk finishes, SIGKILL the first worker the scheduler has a task running on."""
            if killed:
                return
            state = local.scheduler.workers
            for nanny in local.workers.values():
                busy = state.get(nanny.worker_address)
                if busy is not None and busy.processing:
                    killed.append((nanny.process.process.pid, sorted(t.key for t in busy.processing)))
                    os.kill(killed[0][0], signal.SIGKILL)
                    return

        summary = farm.batch(shots, tmp_path, scheduler=local.scheduler_address, chunk_frames=20,
                             on_chunk=kill_a_busy_worker, method="global")
    assert killed, "no worker was busy when a chunk finished"
    chunks = [c for s in summary["shots"] for c in s["chunks"]]
    assert len(chunks) == 20 and {c["status"] for c in chunks} == {"written"}, (killed, chunks)
    for entry in chunks:
        usd.read_chunk_info(entry["layer"])  # complete, or it raises
    assert [s["status"] for s in summary["shots"]] == ["merged", "merged"], (killed, summary["shots"])
    for shot in summary["shots"]:
        name = farm.shot_name(shot["shot"])
        np.testing.assert_allclose(_points(shot["output"], range(1, FRAMES + 1)), whole["global"][name],
                                   atol=1e-6, rtol=0)
    # a re-run of a killed chunk removes its temporary file before writing the layer
    assert [p for p in tmp_path.rglob("*") if ".wvp-tmp-" in p.name] == []
    assert digest(shots) == before


def test_failed_chunk_is_reported_while_the_rest_finishes(tmp_path, shots, cluster):
    """A chunk that cannot be corrected (a NaN at time code 150) is retried, then reported with its shot and
    frames; its shot is not merged, the other shot is; a re-run after the fix redoes only what is missing."""
    bad = tmp_path / "in" / "nan.usda"
    bad.parent.mkdir()
    layer = Sdf.Layer.FindOrOpen(str(shots[0]))
    copy = Sdf.Layer.CreateNew(str(bad))
    copy.TransferContent(layer)
    frame = np.asarray(copy.QueryTimeSample("/Root/Mesh.points", 150.0), np.float32).copy()
    frame[3] = np.nan
    copy.SetTimeSample("/Root/Mesh.points", 150.0, Vt.Vec3fArray.FromNumpy(frame))
    copy.Save()
    before = digest([bad, shots[1]])
    lines = []
    summary = farm.batch([bad, shots[1]], tmp_path / "out", scheduler=cluster.scheduler_address, chunk_frames=100,
                         retries=1, progress=lines.append, method="global")
    status = {farm.shot_name(s["shot"]): s for s in summary["shots"]}
    assert status["twist"]["status"] == "merged" and status["nan"]["status"] == "incomplete"
    failed = [c for c in status["nan"]["chunks"] if c["status"] == "failed"]
    assert [c["frames"] for c in failed] == ["101.0:200.0"] and "time code 150.0" in failed[0]["error"]
    assert any("nan: not merged, 1 chunk(s) missing: /Root/Mesh frames 101.0:200.0" in ln for ln in lines), lines
    assert farm.batch_exit_status(summary) == 1
    assert digest([bad, shots[1]]) == before


def test_batch_without_dask_says_how_to_install(tmp_path, shots, monkeypatch):
    """Without `distributed`, `wvp batch` is one error naming the extra to install."""
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(usd.UsdPipelineError, match=r'pip install "wvp\[dask\]"'):
        farm.batch(shots, tmp_path)


def test_batch_command_on_a_local_cluster(tmp_path, shots, whole):
    """`wvp batch SHOT... --out-dir DIR --workers 2` (its own LocalCluster) exits 0, writes DIR/<shot>.usda
    per shot equal to the whole run and the JSON summary."""
    pytest.importorskip("distributed", reason="wvp[dask] is not installed")
    before = digest(shots)
    proc = subprocess.run([sys.executable, "-m", "wvp.cli", "batch", *map(str, shots), "--out-dir", str(tmp_path),
                           "--workers", "2", "--chunk-frames", "100", "--method", "global"],
                          capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "wvp batch: 4/4 chunks" in proc.stderr
    summary = json.loads((tmp_path / farm.SUMMARY_NAME).read_text())
    assert [s["status"] for s in summary["shots"]] == ["merged", "merged"]
    for name in ("bend", "twist"):
        np.testing.assert_allclose(_points(tmp_path / f"{name}.usda", range(1, FRAMES + 1)), whole["global"][name],
                                   atol=1e-6, rtol=0)
    assert Path(tmp_path / "bend").is_dir()
    assert digest(shots) == before


@pytest.fixture(scope="module")
def whole_local(shots, tmp_path_factory):
    """`wvp correct --method local` over each whole shot: {shot name: (OUT, composed points [F, V, 3], report)}."""
    folder = tmp_path_factory.mktemp("whole-local")
    out = {}
    for shot in shots:
        target = folder / f"{farm.shot_name(shot)}.usda"
        report = pipeline.correct_stage(shot, target, device="cpu", method="local")
        out[farm.shot_name(shot)] = (target, _points(target, range(1, FRAMES + 1)), report)
    return out


def test_batch_local_computes_clusters_once_per_shot(tmp_path, shots, whole_local, cluster):
    """`wvp batch --method local` on 2 workers: one clusters task per shot writes DIR/<shot>/clusters.json
    (the whole run's clusters) before the shot's chunks, which read it; the merged shots equal `wvp correct
    --method local` run whole to 1e-6; a re-run keeps the clusters file and every chunk."""
    from wvp import cluster as clusters_module

    before = digest(shots)
    lines = []
    summary = farm.batch(shots, tmp_path, scheduler=cluster.scheduler_address, chunk_frames=60,
                         progress=lines.append, method="local")
    # exit 3 where the whole run does not converge either (the local method on the 50-point bend)
    expected = 0 if all(r.meshes[0].mesh_converged for _, _, r in whole_local.values()) else 3
    assert farm.batch_exit_status(summary) == expected, lines
    assert {s["status"] for s in summary["shots"]} == {"merged"}, lines
    for shot in summary["shots"]:
        name = farm.shot_name(shot["shot"])
        _, points, report = whole_local[name]
        path = tmp_path / name / farm.CLUSTERS_NAME
        assert shot["clusters"]["status"] == "written" and shot["clusters"]["path"] == str(path)
        assert any(ln.startswith(f"wvp batch: {Path(shot['shot']).name} clusters written in ") for ln in lines), lines
        doc = clusters_module.read_clusters_file(path)
        assert doc["source"] == shot["shot"]
        np.testing.assert_array_equal(doc["meshes"]["/Root/Mesh"]["labels"], report.meshes[0].clusters.labels)
        np.testing.assert_allclose(_points(shot["output"], range(1, FRAMES + 1)), points, atol=1e-6, rtol=0)
    again = farm.batch(shots, tmp_path, scheduler=cluster.scheduler_address, chunk_frames=60, method="local")
    assert [s["clusters"]["status"] for s in again["shots"]] == ["kept", "kept"]
    assert {c["status"] for s in again["shots"] for c in s["chunks"]} == {"kept"}
    # other local settings: the clusters file and the chunks are redone, not kept
    other = farm.batch(shots[:1], tmp_path, scheduler=cluster.scheduler_address, chunk_frames=60, method="local",
                       clusters=6)
    assert other["shots"][0]["clusters"]["status"] == "written"
    assert {c["status"] for c in other["shots"][0]["chunks"]} == {"written"}
    assert clusters_module.read_clusters(tmp_path / "bend" / farm.CLUSTERS_NAME)["/Root/Mesh"]["count"] == 6
    assert digest(shots) == before


def test_a_clusters_file_without_the_enclave_rule_is_computed_again(tmp_path):
    """``farm.clusters_are_valid``: a clusters file of this shot and settings is kept; one written before the
    file recorded what the clustering did with enclaves (no ``enclaves``), or with the other rule, is not."""
    from wvp import Topology
    from wvp import cluster as cl
    from wvp.core.settings import CorrectionSettings

    pts, counts, idx = scenes.capped_cylinder(16, 8)
    topo = Topology.from_faces(counts, idx, weld_points=pts)
    c = cl.build_clusters(topo, pts, np.zeros(topo.triangle_count), clusters=2)
    shot, path = tmp_path / "shot.usda", tmp_path / "clusters.json"
    settings = CorrectionSettings(method="local", clusters=2)
    cl.write_clusters(path, {"/Mesh": c}, settings=settings, source=shot)
    task = farm.ClusterTask(str(shot), str(path))
    assert farm.clusters_are_valid(task, settings.to_dict())
    doc = json.loads(path.read_text())
    assert doc["enclaves"] == "merge"
    for stale in (None, "keep"):
        doc["enclaves"] = stale
        path.write_text(json.dumps(doc))
        assert not farm.clusters_are_valid(task, settings.to_dict())


def test_batch_local_failed_clusters_fail_their_shot(tmp_path, shots, cluster):
    """A clusters task that cannot build the clusters (more clusters than triangles) is reported with its
    shot; that shot's chunks are reported failed with its error, not run, and the shot is not merged."""
    lines = []
    summary = farm.batch(shots[:1], tmp_path, scheduler=cluster.scheduler_address, chunk_frames=100, retries=0,
                         progress=lines.append, method="local", clusters=1000)
    (shot,) = summary["shots"]
    assert shot["status"] == "incomplete" and shot["clusters"]["status"] == "failed"
    assert "must not exceed the number of triangles" in shot["clusters"]["error"]
    assert [c["status"] for c in shot["chunks"]] == ["failed", "failed"]
    assert all(c["error"].startswith("no clusters: bend.usda clusters: ") for c in shot["chunks"])
    assert any("bend.usda clusters FAILED after 1 tries" in ln for ln in lines), lines
    assert not (tmp_path / "bend" / farm.CLUSTERS_NAME).exists() and farm.batch_exit_status(summary) == 1


@pytest.mark.parametrize("name", ["bend", "twist"])
def test_local_chunks_on_the_shots_clusters_merge_to_the_whole(tmp_path, capsys, shots, whole_local, name):
    """`wvp cluster IN -o clusters.json`, then `wvp correct --method local -f A:B --layer-only --clusters-from
    clusters.json` pieces merged by `wvp merge` equal the whole local run to 1e-6; the local method is
    deterministic for one clusters file: a chunk run twice, and the whole run on the file, give the same
    points bit for bit."""
    shot = {farm.shot_name(s): s for s in shots}[name]
    target, points, _ = whole_local[name]
    before = digest([shot])
    clusters = tmp_path / "clusters.json"
    assert main(["cluster", str(shot), "-o", str(clusters), "-q"]) == 0
    chunks = []
    for spec in ("1:70", "71:140", "141:200", "71:140"):
        layer = tmp_path / f"{name}.{spec.replace(':', '-')}.{len(chunks)}.wvp.usdc"
        rc = main(["correct", str(shot), "-f", spec, "--layer-only", "-o", str(layer), "--device", "cpu",
                   "--method", "local", "--clusters-from", str(clusters), "-q"])
        assert rc in (0, 3)  # 3: not converged, as the whole bend run (the merge below checks the points)
        chunks.append(layer)
    capsys.readouterr()
    # a clusters file of other local settings (or of another method) is refused, naming the setting
    assert main(["correct", str(shot), "-f", "1:70", "--layer-only", "-o", str(tmp_path / "x.wvp.usdc"), "--device",
                 "cpu", "--method", "local", "--clusters", "6", "--clusters-from", str(clusters)]) == 1
    assert "computed with clusters 14, this run uses 6" in capsys.readouterr().err
    assert main(["correct", str(shot), "-f", "1:70", "--layer-only", "-o", str(tmp_path / "x.wvp.usdc"), "--device",
                 "cpu", "--method", "local", "--mode", "paper", "--deformation-measure", "strain", "--clusters-from",
                 str(clusters)]) == 1
    assert "computed with mode 'wvp', this run uses 'paper'" in capsys.readouterr().err
    assert main(["cluster", str(shot), "-o", str(tmp_path / "g.json"), "--method", "global"]) == 1
    assert "method 'local'" in capsys.readouterr().err
    assert not (tmp_path / "x.wvp.usdc").exists() and not (tmp_path / "g.json").exists()
    assert main(["merge", *map(str, chunks[:3]), "-o", str(tmp_path / "m" / f"{name}.usda")]) == 0
    np.testing.assert_allclose(_points(tmp_path / "m" / f"{name}.usda", range(1, FRAMES + 1)), points, atol=1e-6, rtol=0)
    twice = [Sdf.Layer.FindOrOpen(str(c)) for c in (chunks[1], chunks[3])]
    for t in range(71, 141):
        a, b = (np.asarray(layer.QueryTimeSample("/Root/Mesh.points", float(t))) for layer in twice)
        np.testing.assert_array_equal(a, b)
    again = pipeline.correct_stage(shot, tmp_path / "again.usda", device="cpu", method="local", clusters_from=clusters)
    assert again.meshes[0].clusters.count == 14
    np.testing.assert_array_equal(_points(tmp_path / "again.usda", range(1, FRAMES + 1)), _points(target, range(1, FRAMES + 1)))
    assert digest([shot]) == before


def _hint_shot(path, frames=20):
    """A 50-point bend cylinder under /Root whose input authors /Root's extentsHint at every frame."""
    from pxr import UsdGeom

    pts, counts, idx = scenes.capped_cylinder(8, 6)
    usd.write_point_cache(path, np.asarray(scenes.lbs_bend(pts, frames=frames), np.float32), counts, idx)
    stage = Usd.Stage.Open(str(path))
    model = UsdGeom.ModelAPI.Apply(stage.GetPrimAtPath("/Root"))
    cache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), [UsdGeom.Tokens.default_], useExtentsHint=False)
    for t in range(1, frames + 1):
        cache.SetTime(Usd.TimeCode(t))
        model.SetExtentsHint(model.ComputeExtentsHint(cache), Usd.TimeCode(t))
    stage.Save()
    return path


def _assert_hints_bound_the_output(out, frames=20):
    """At every authored time code, /Root's composed extentsHint in ``out`` is the bound of the composed
    (corrected or held) geometry at that time, not a value held from the nearest corrected frame."""
    from pxr import UsdGeom

    stage = Usd.Stage.Open(str(out))
    model = UsdGeom.ModelAPI(stage.GetPrimAtPath("/Root"))
    cache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), [UsdGeom.Tokens.default_], useExtentsHint=False)
    for t in range(1, frames + 1):
        cache.SetTime(Usd.TimeCode(t))
        np.testing.assert_allclose(np.asarray(model.GetExtentsHintAttr().Get(Usd.TimeCode(t))),
                                   np.asarray(model.ComputeExtentsHint(cache)), atol=1e-6, rtol=0,
                                   err_msg=f"{out}: /Root extentsHint at time code {t}")


def test_extents_hints_outside_the_corrected_frames(tmp_path):
    """A `-f` run and a merge of chunks that tile part of the shot: the ancestor's extentsHint bounds the
    composed output at every authored time, inside and outside the corrected frames."""
    shot = _hint_shot(tmp_path / "hint.usda")
    before = digest([shot])
    assert main(["correct", str(shot), "-f", "5:8", "-o", str(tmp_path / "range.usda"), "--device", "cpu", "-q"]) == 0
    _assert_hints_bound_the_output(tmp_path / "range.usda")
    chunks = []
    for spec in ("5:8", "9:12"):
        chunks.append(str(tmp_path / f"hint.{spec.replace(':', '-')}.wvp.usdc"))
        assert main(["correct", str(shot), "-f", spec, "--layer-only", "-o", chunks[-1], "--device", "cpu", "-q"]) == 0
    assert main(["merge", *chunks, "-o", str(tmp_path / "m" / "hint.usda"), "-q"]) == 0
    _assert_hints_bound_the_output(tmp_path / "m" / "hint.usda")
    assert digest([shot]) == before
