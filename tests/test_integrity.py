"""Issue 14, "nothing lost, nothing wrong": frame ranges, writers, signals, bad meshes, honest results and
composition in the USD pipeline. Every test also checks that its inputs are byte-identical afterwards."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from usd_helpers import digest, write_cache

pytest.importorskip("pxr", reason="usd-core is not installed")
from pxr import Sdf, Usd, UsdGeom, Vt

import wvp
from wvp import pipeline, scenes, usd
from wvp.cli import main

WVP = [sys.executable, "-m", "wvp.cli"]


def _run(capsys, *argv):
    rc = main(list(map(str, argv)))
    out, err = capsys.readouterr()
    return rc, out, err


def _composed(path, prim, times, name="points"):
    stage = Usd.Stage.Open(str(path))
    attr = stage.GetPrimAtPath(prim).GetAttribute(name)
    return np.stack([np.asarray(attr.Get(Usd.TimeCode(float(t))), dtype=np.float64) for t in times])


def _volume(points, counts, indices):
    topo = wvp.Topology.from_faces(counts, indices, weld_points=points[0])
    return np.asarray(wvp.signed_volume(points, topo)).sum(axis=1)


def _temporaries(directory) -> list[str]:
    return sorted(p.name for p in Path(directory).iterdir() if ".wvp-tmp-" in p.name or ".tmp-" in p.name)


def _cylinder_cache(path, *, frames, twist=False, offset=0.0, time_codes=None, **kw):
    pts, counts, idx = scenes.capped_cylinder(8, 6)
    anim = (scenes.lbs_twist if twist else scenes.lbs_bend)(pts, frames=frames)
    anim = np.asarray(anim, dtype=np.float32) + np.float32(offset)
    usd.write_point_cache(path, anim, counts, idx, time_codes=time_codes, **kw)
    return Path(path), anim, counts, idx


# ---- 1. --report never replaces an input or an output ----------------------------------------------
@pytest.mark.parametrize("which", ["input", "output", "layer"])
def test_report_must_differ_from_inputs_and_outputs(tmp_path, capsys, which):
    """`--report` naming the input, OUT or OUT's layer is an error (exit 1) and nothing is written."""
    path, _, _ = write_cache(tmp_path / "shot.usda", frames=4)
    out = tmp_path / "o.usda"
    report = {"input": path, "output": out, "layer": tmp_path / "o.wvp.usdc"}[which]
    before = digest([path])
    rc, _, err = _run(capsys, "correct", path, "-o", out, "--device", "cpu", "--report", report)
    assert rc == 1 and "--report" in err and "input or output" in err, err
    assert not out.exists() and not (tmp_path / "o.wvp.usdc").exists()
    assert digest([path]) == before


# ---- 2. frame ranges: the shot's rest pose, the input kept outside the range -------------------------
def test_frame_range_keeps_the_shots_rest_pose(tmp_path):
    """`-f 6:10` and `-f 1:5` target the rest volume of the whole shot (its first authored sample), and the
    report says where the rest pose came from."""
    path, anim, counts, idx = _cylinder_cache(tmp_path / "c.usda", frames=10)
    before = digest([path])
    rest_volume = _volume(anim[:1].astype(np.float64), counts, idx)[0]
    targets = []
    for spec in ("1:5", "6:10"):
        report = pipeline.correct_stage(path, tmp_path / f"o{spec[0]}.usda", frames=spec, device="cpu")
        (mesh,) = report.meshes
        assert mesh.rest_source == "first-sample" and mesh.rest_time_code == 1.0
        targets.append(mesh.volume_target)
    np.testing.assert_allclose(targets, rest_volume, rtol=1e-9)
    rest5 = pipeline.correct_stage(path, tmp_path / "r.usda", frames="6:10", rest=5, device="cpu").meshes[0]
    assert rest5.rest_source == "frame" and rest5.rest_time_code == 5.0
    np.testing.assert_allclose(rest5.volume_target, _volume(anim[4:5].astype(np.float64), counts, idx)[0], rtol=1e-9)
    assert digest([path]) == before


def test_outside_the_range_the_output_is_the_input(tmp_path):
    """With `-f 3:5` the composed output equals the input at every other authored time (no held corrected
    sample), and the corrected frames are corrected."""
    path, anim, counts, idx = _cylinder_cache(tmp_path / "c.usdc", frames=10)
    before = digest([path])
    out = tmp_path / "o.usda"
    pipeline.correct_stage(path, out, frames="3:5", device="cpu")
    times = np.arange(1, 11, dtype=float)
    got = _composed(out, "/Root/Mesh", times)
    outside = [0, 1, 5, 6, 7, 8, 9]
    np.testing.assert_array_equal(got[outside], anim[outside])
    rest_volume = _volume(anim[:1].astype(np.float64), counts, idx)[0]
    np.testing.assert_allclose(_volume(got[2:5], counts, idx), rest_volume, rtol=1e-6)
    assert not np.allclose(got[2:5], anim[2:5])
    ext = _composed(out, "/Root/Mesh", times[outside], name="extent")
    want = _composed(path, "/Root/Mesh", times[outside], name="extent")
    np.testing.assert_array_equal(ext, want)
    assert digest([path]) == before


@pytest.mark.parametrize("spec", ["500:600", "40:60", "1:100000000"])
def test_frames_outside_the_authored_samples_are_an_error(tmp_path, capsys, monkeypatch, spec):
    """`-f` beyond the authored samples is an error naming the authored range, and the FrameSpec is never
    enumerated frame by frame (`1:100000000` would be a list of 1e8 time codes); nothing is written."""
    from wvp.usd import frames

    class _Unlisted:
        """A TimeCodeRange that refuses to be iterated (listing its frames)."""

        def __init__(self, rng):
            self._rng = rng

        def __getattr__(self, name):
            return getattr(self._rng, name)

        def __iter__(self):
            raise AssertionError(f"FrameSpec {spec!r} enumerated frame by frame")

    real = frames.UsdUtils.TimeCodeRange.CreateFromFrameSpec
    stand_in = type("TimeCodeRange", (), {"CreateFromFrameSpec": staticmethod(lambda t: _Unlisted(real(t)))})
    monkeypatch.setattr(frames, "UsdUtils", type("UsdUtils", (), {"TimeCodeRange": stand_in}))
    path, _, _, _ = _cylinder_cache(tmp_path / "c.usda", frames=48)
    before = digest([path])
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "cpu", "-f", spec)
    assert rc == 1 and "authored time samples 1..48" in err, err
    assert not (tmp_path / "o.usda").exists()
    assert digest([path]) == before


def test_drifting_time_codes_are_corrected(tmp_path):
    """A last sample at 5.0000004 with endTimeCode 5 is corrected (not left a copy of frame 4), at its
    exact authored time code."""
    times = [1.0, 2.0, 3.0, 4.0, 5.0000004]
    path, anim, counts, idx = _cylinder_cache(tmp_path / "c.usda", frames=5, time_codes=times)
    layer = Sdf.Layer.FindOrOpen(str(path))
    layer.endTimeCode = 5.0
    layer.Save()
    before = digest([path])
    out = tmp_path / "o.usda"
    report = pipeline.correct_stage(path, out, device="cpu")
    assert report.meshes[0].time_codes == times
    got = _composed(out, "/Root/Mesh", times)
    rest_volume = _volume(anim[:1].astype(np.float64), counts, idx)[0]
    np.testing.assert_allclose(_volume(got, counts, idx), rest_volume, rtol=1e-6)
    assert not np.array_equal(got[4], got[3])
    assert digest([path]) == before


@pytest.mark.parametrize(
    "options",
    [{"method": "global"}, {"method": "deformation"}, {"method": "deformation", "reference": "previous"}],
    ids=["global", "deformation", "previous"],
)
def test_whole_and_pieces_agree(tmp_path, options):
    """The shot corrected whole and as `-f` pieces (1:4, 5:7, 8:12) has the same target volume and, frame
    for frame, the same corrected points (the pose-to-pose reference reads the input frame before a
    piece)."""
    path, _, _, _ = _cylinder_cache(tmp_path / "c.usda", frames=12, twist=True)
    before = digest([path])
    whole = pipeline.correct_stage(path, tmp_path / "whole.usda", device="cpu", chunk_frames=3, **options)
    times = np.arange(1, 13, dtype=float)
    want = _composed(tmp_path / "whole.usda", "/Root/Mesh", times)
    for spec in ("1:4", "5:7", "8:12"):
        out = tmp_path / f"piece{spec.replace(':', '-')}.usda"
        piece = pipeline.correct_stage(path, out, frames=spec, device="cpu", **options)
        assert piece.meshes[0].volume_target == whole.meshes[0].volume_target
        lo, hi = (int(x) for x in spec.split(":"))
        got = _composed(out, "/Root/Mesh", times[lo - 1 : hi])
        np.testing.assert_allclose(got, want[lo - 1 : hi], atol=1e-6, rtol=0)
    assert digest([path]) == before


# ---- 3. one writer per output -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def long_cache(tmp_path_factory):
    """A 2,000-frame point cache of a small (50-point) cylinder."""
    path = tmp_path_factory.mktemp("long") / "long.usdc"
    pts, counts, idx = scenes.capped_cylinder(8, 6)
    anim = np.asarray(scenes.lbs_bend(pts, frames=2000), dtype=np.float32)
    usd.write_point_cache(path, anim, counts, idx)
    return path


def _start(args, tmp_path, name):
    log = open(tmp_path / f"{name}.err", "w+")  # noqa: SIM115 - closed by the caller after the process ends
    proc = subprocess.Popen([*WVP, *map(str, args)], stdout=subprocess.DEVNULL, stderr=log, text=True)
    return proc, log


def _wait_for_line(log, text, proc, timeout=300.0):
    """Wait until the subprocess's stderr log holds ``text``; False if it exits first."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        log.seek(0)
        if text in log.read():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def _slow_run(cache, out):
    """A `wvp correct` of the long cache that takes seconds (one frame per chunk), printing progress."""
    return ["correct", cache, "-o", out, "--device", "cpu", "--chunk-frames", "1", "--workers", "1",
            "--method", "deformation", "--reference", "previous", "--log-progress"]


_HOLD_LOCK = (
    "import sys\n"
    "from wvp.outputs import OutputLock\n"
    "with OutputLock(sys.argv[1]):\n"
    "    print('locked', flush=True)\n"
    "    sys.stdin.readline()\n"
)


def _lock_holder(out) -> subprocess.Popen:
    """A real process holding ``OutputLock(out)`` until a line arrives on its stdin (or it is killed)."""
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(out)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    if holder.stdout.readline().strip() != "locked":
        holder.kill()
        holder.communicate(timeout=60)
        pytest.fail("the helper process never took the lock")
    return holder


def test_second_writer_fails_at_once_naming_the_holder(tmp_path, long_cache):
    """While another real process holds the output's lock (and waits on its stdin until we are done), a
    `wvp correct` to that output fails (exit 1) naming the holder's pid and writes nothing."""
    before = digest([long_cache])
    out = tmp_path / "o.usda"
    holder = _lock_holder(out)
    try:
        second = subprocess.run([*WVP, "correct", str(long_cache), "-o", str(out), "--device", "cpu"],
                                capture_output=True, text=True, timeout=300, check=False)
        assert second.returncode == 1, second.stderr
        assert "another wvp run is writing this output" in second.stderr, second.stderr
        assert f"pid {holder.pid}" in second.stderr, second.stderr
        assert len(second.stderr.strip().splitlines()) == 1, second.stderr
        assert sorted(p.name for p in tmp_path.iterdir()) == [".o.wvp.lock"]  # the holder's, nothing else
    finally:
        holder.communicate("done\n", timeout=60)
    assert holder.returncode == 0
    assert digest([long_cache]) == before


def test_a_run_after_a_killed_holder_finishes_complete(tmp_path, capsys, long_cache):
    """A holder killed while it held the lock leaves its lock file; the next `wvp correct` takes the lock
    (the OS dropped the holder's), writes every one of the 2,000 samples, and leaves no lock or temporary
    file."""
    before = digest([long_cache])
    out = tmp_path / "o.usda"
    holder = _lock_holder(out)
    holder.kill()
    holder.communicate(timeout=60)
    assert (tmp_path / ".o.wvp.lock").exists()
    rc, _, err = _run(capsys, "correct", long_cache, "-o", out, "--device", "cpu", "-q")
    assert rc == 0, err
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "o.wvp.usdc"))
    assert len(layer.ListTimeSamplesForPath("/Root/Mesh.points")) == 2000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.usda", "o.wvp.usdc"]
    assert digest([long_cache]) == before


# ---- 4. interrupts and errors -----------------------------------------------------------------------
@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_signal_exits_cleanly_without_temporaries(tmp_path, long_cache, sig, code):
    """SIGINT / SIGTERM to a real `wvp correct` mid-run: exit 130 / 143, no traceback, no temporary file
    left, no output written; the input is untouched. Every failure shows the run's stderr."""
    before = digest([long_cache])
    out = tmp_path / "o.usda"
    proc, log = _start(_slow_run(long_cache, out), tmp_path, "run")

    def err() -> str:
        log.seek(0)
        return log.read()

    try:
        started = _wait_for_line(log, "frames (", proc, timeout=300.0)
        assert started, f"the run never started correcting (exit {proc.poll()}):\n{err()}"
        assert proc.poll() is None, f"the run ended (exit {proc.poll()}) before it could be signalled:\n{err()}"
        proc.send_signal(sig)
        try:
            rc = proc.wait(timeout=300)
        except subprocess.TimeoutExpired:
            pytest.fail(f"no exit 300 s after the signal:\n{err()}")
        text = err()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=60)
    log.close()
    assert rc == code, f"exit {rc}, expected {code}:\n{text}"
    assert "Traceback" not in text and "CancelledError" not in text, text
    left = sorted(p.name for p in tmp_path.iterdir() if p.name != "run.err")
    assert left == [], f"left behind: {left}\n{text}"
    assert digest([long_cache]) == before, text


def test_an_interrupt_inside_a_finalizer_prints_nothing(monkeypatch):
    """A signal landing in a finalizer (a Warp array's ``__del__``: Python prints what it raises as "Exception
    ignored in …" with a traceback) is silent during a signalled run, which still exits 130; any other
    exception raised in a finalizer still reaches the previous hook, and the hook is put back afterwards."""
    from wvp.cli import guard

    class Finalised:
        def __init__(self, exc):
            self.exc = exc

        def __del__(self):
            raise self.exc

    before = sys.unraisablehook
    previous = guard._install_signal_handlers()
    outer = guard._PREVIOUS_UNRAISABLE[0]
    seen = []
    try:
        guard._PREVIOUS_UNRAISABLE[0] = lambda unraisable: seen.append(type(unraisable.exc_value))
        monkeypatch.setattr(guard, "_SIGNALLED", [signal.SIGINT])
        Finalised(KeyboardInterrupt())  # collected at once: its __del__ raises into sys.unraisablehook
        assert seen == []
        Finalised(RuntimeError("not the signal"))
        assert seen == [RuntimeError]
        assert guard._run_guarded(lambda: 0, verbose=False, quiet=False) == 130
    finally:
        guard._PREVIOUS_UNRAISABLE[0] = outer
        guard.restore_signal_handlers(previous)
    assert sys.unraisablehook is before


def test_a_swallowed_interrupt_still_ends_the_run(monkeypatch):
    """pxr's module loader can swallow the KeyboardInterrupt the SIGINT handler raises: the next progress
    call raises it again, and a command that returns anyway exits 130 (143 for SIGTERM)."""
    from wvp.cli import correct, guard

    def signalled(signum):  # the list both modules read (guard owns it)
        monkeypatch.setattr(guard, "_SIGNALLED", [signum])
        monkeypatch.setattr(correct, "_SIGNALLED", guard._SIGNALLED)

    signalled(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        correct._Progress(log_lines=True)("/Root/Mesh", 1, 2)
    assert guard._run_guarded(lambda: 0, verbose=False, quiet=False) == 130
    signalled(signal.SIGTERM)
    with pytest.raises(guard.Terminated):
        guard._run_guarded(lambda: 0, verbose=False, quiet=False)


def test_stale_temporaries_are_removed_by_the_next_run(tmp_path, capsys):
    """Temporary files a killed run left beside OUT (OpenUSD's sibling temporary of one of ours too) are
    removed by the next run of that output; other files are left alone."""
    path, _, _ = write_cache(tmp_path / "in.usda", frames=4)
    stale = [tmp_path / "o.wvp.wvp-tmp-999999-deadbeef.usdc", tmp_path / "o.wvp-tmp-999999-0badf00d.usda",
             tmp_path / "o.wvp.wvp-tmp-999999-deadbeef.8YozgO"]  # OpenUSD's own temporary, killed mid-save
    for p in stale:
        p.write_text("left by a killed run")
    keep = tmp_path / "other.wvp.wvp-tmp-999999-deadbeef.usdc"
    keep.write_text("another output's")
    before = digest([path])
    rc, _, _ = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "cpu")
    assert rc == 0
    assert not any(p.exists() for p in stale) and keep.exists()
    assert digest([path]) == before


def test_strict_nan_surfaces_the_real_error(tmp_path, capsys):
    """`--strict` with a NaN frame: exit 1 with the one-line error naming the time code, never a
    CancelledError or a traceback; without --strict the good mesh is written."""
    path, frames, _ = write_cache(tmp_path / "c.usda", frames=8)
    write_cache(tmp_path / "good.usda", frames=8, prim_path="/Root/Good")
    stage = Usd.Stage.Open(str(path))
    stage.GetRootLayer().subLayerPaths.append("./good.usda")
    bad = frames[5].copy()
    bad[3] = np.nan
    stage.GetPrimAtPath("/Root/Mesh").GetAttribute("points").Set(Vt.Vec3fArray.FromNumpy(bad), 6.0)
    stage.GetRootLayer().Save()
    before = digest([path, tmp_path / "good.usda"])
    for _ in range(3):
        rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "s.usda", "--device", "cpu", "--strict",
                          "--chunk-frames", "2", "--workers", "2")
        assert rc == 1 and "time code 6.0: point 3 is NaN or Inf" in err, err
        assert "CancelledError" not in err and "Traceback" not in err
        assert not (tmp_path / "s.usda").exists()
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "cpu",
                      "--chunk-frames", "2", "--workers", "2")
    assert rc == 0 and "prim /Root/Mesh skipped: time code 6.0" in err, err
    assert Sdf.Layer.FindOrOpen(str(tmp_path / "o.wvp.usdc")).GetPrimAtPath("/Root/Good") is not None
    assert digest([path, tmp_path / "good.usda"]) == before


def test_nan_message_names_the_authored_time_code(tmp_path):
    """A NaN at time code 150 of a 200-frame cache is reported at time code 150.0 (not the chunk's)."""
    path, anim, _, _ = _cylinder_cache(tmp_path / "c.usdc", frames=200)
    stage = Usd.Stage.Open(str(path))
    bad = anim[149].copy()
    bad[7, 2] = np.inf
    stage.GetPrimAtPath("/Root/Mesh").GetAttribute("points").Set(Vt.Vec3fArray.FromNumpy(bad), 150.0)
    stage.GetRootLayer().Save()
    before = digest([path])
    with pytest.raises(usd.UsdPipelineError, match=r"time code 150\.0: point 7 is NaN or Inf"):
        pipeline.correct_stage(path, tmp_path / "o.usda", device="cpu", strict=True)
    assert digest([path]) == before


def test_output_directory_in_the_way_writes_nothing(tmp_path, capsys):
    """OUT being a directory is one error line and neither file of the pair is written."""
    path, _, _ = write_cache(tmp_path / "in.usda", frames=4)
    (tmp_path / "o.usda").mkdir()
    before = digest([path])
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "cpu")
    assert rc == 1 and "is a directory" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o.wvp.usdc").exists() and _temporaries(tmp_path) == []
    assert digest([path]) == before


def test_pair_is_replaced_together(tmp_path, monkeypatch):
    """When the second rename fails, the first output is restored: OUT and its layer stay a pair."""
    from wvp import outputs

    path, _, _ = write_cache(tmp_path / "in.usda", frames=4)
    out = tmp_path / "o.usda"
    pipeline.correct_stage(path, out, device="cpu")
    old = digest([out, tmp_path / "o.wvp.usdc"])
    real_replace = os.replace

    def failing(src, dst):
        if str(dst) == str(out):
            raise OSError(28, "No space left on device", str(dst))
        return real_replace(src, dst)

    monkeypatch.setattr(outputs.os, "replace", failing)
    with pytest.raises(OSError, match="No space left"):
        pipeline.correct_stage(path, out, device="cpu", iterations=1)
    assert digest([out, tmp_path / "o.wvp.usdc"]) == old
    monkeypatch.setattr(outputs.os, "replace", real_replace)
    assert _temporaries(tmp_path) == []


def test_interrupt_between_the_renames_keeps_the_pair(tmp_path, monkeypatch):
    """A SIGINT landing right after the first final was renamed into place (before the rename is recorded)
    is held until the set is complete: both finals are the new ones, no backup is left, and the interrupt
    is raised once the renames are done."""
    from wvp import outputs

    finals = [tmp_path / "o.wvp.usdc", tmp_path / "o.usda"]
    moves = []
    for final in finals:
        final.write_text(f"old {final.name}")
        tmp = final.with_name(final.stem + outputs.temporary_token() + final.suffix)
        tmp.write_text(f"new {final.name}")
        moves.append((tmp, final))
    real_replace = os.replace

    def interrupted(src, dst):
        real_replace(src, dst)
        if dst == finals[0]:
            signal.raise_signal(signal.SIGINT)  # its handler runs here, before replace_together records it

    monkeypatch.setattr(outputs.os, "replace", interrupted)
    # Python's own SIGINT handler, as in a terminal: pytest started as a background job inherits SIGINT
    # ignored, and signals_held rightly delivers the held signal to the handler it found
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            outputs.replace_together(moves)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert [f.read_text() for f in finals] == ["new o.wvp.usdc", "new o.usda"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.usda", "o.wvp.usdc"]


def test_an_interrupted_run_waits_for_its_writes_before_removing_temporaries(tmp_path, monkeypatch):
    """An interrupt that lands after a chunk's write was submitted but before the run recorded it: the run
    waits for that write before it removes its temporaries, so none is left behind (a `.usda` chunk layer's
    save writes a new file, so a late save would re-create the temporary file)."""
    import threading

    from wvp.pipeline import stage
    from wvp.usd import writer as usd_writer

    monkeypatch.setattr(usd_writer, "SAVE_EVERY_POINT_FRAMES", 1)  # every write saves the temporary layer
    aborted = threading.Event()
    real_abort = usd_writer.OverrideWriter.abort

    def abort(self):
        aborted.set()
        real_abort(self)

    monkeypatch.setattr(usd_writer.OverrideWriter, "abort", abort)

    class InterruptedAfterSubmit:
        """The write executor, with the interrupt arriving just after a write was handed to it."""

        def __init__(self, pool):
            self.pool = pool

        def submit(self, fn, *args):
            def late():  # the write thread is slower than the clean-up: it runs once abort() began, if ever
                aborted.wait(timeout=0.5)
                return fn(*args)

            self.pool.submit(late)
            raise KeyboardInterrupt

        def shutdown(self, **kwargs):
            self.pool.shutdown(**kwargs)

    real_pools = stage._thread_pools

    def pools(*args):
        made = real_pools(*args)
        made["write"] = InterruptedAfterSubmit(made["write"])
        return made

    monkeypatch.setattr(stage, "_thread_pools", pools)
    path, _, _ = write_cache(tmp_path / "in.usda", frames=4)
    with pytest.raises(KeyboardInterrupt):
        pipeline.correct_stage(path, tmp_path / "o.wvp.usda", device="cpu", workers=1, layer_only=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.usda"]


def test_full_disk_is_one_line_exit_1(tmp_path):
    """A write that runs out of space (a file-size limit in the child) is one `wvp: error:` line naming
    the output, exit 1, no temporary file left."""
    import resource

    path, _, _, _ = _cylinder_cache(tmp_path / "c.usdc", frames=200)
    before = digest([path])

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    proc = subprocess.run([*WVP, "correct", str(path), "-o", str(tmp_path / "o.usda"), "--device", "cpu"],
                          capture_output=True, text=True, preexec_fn=limit, timeout=300, check=False)
    assert proc.returncode == 1, proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln]
    assert lines[-1].startswith("wvp: error: ") and "o.wvp.usdc" in lines[-1] and "Traceback" not in proc.stderr
    assert _temporaries(tmp_path) == [] and not (tmp_path / "o.usda").exists()
    assert digest([path]) == before


def _immutable(path, on: bool) -> bool:
    """chattr +i / -i (root on ext4: even root cannot write there); False when not available."""
    import shutil

    if not shutil.which("chattr"):
        return False
    return subprocess.run(["chattr", "+i" if on else "-i", str(path)], capture_output=True, check=False).returncode == 0


def test_permission_denied_is_one_line_and_keeps_the_pair(tmp_path, capsys):
    """A folder nobody may write to (chattr +i: root too) is one `wvp: error:` line, exit 1, nothing written;
    an OUT.usda that cannot be replaced leaves the previous OUT.usda + layer pair as it was."""
    path, _, _ = write_cache(tmp_path / "in.usda", frames=4)
    before = digest([path])
    locked = tmp_path / "locked"
    locked.mkdir()
    if not _immutable(locked, True):
        pytest.skip("chattr +i is not available here")
    try:
        rc, _, err = _run(capsys, "correct", path, "-o", locked / "o.usda", "--device", "cpu")
    finally:
        _immutable(locked, False)
    assert rc == 1 and err.startswith("wvp: error: ") and "Operation not permitted" in err, err
    assert len(err.strip().splitlines()) == 1 and list(locked.iterdir()) == []
    out = tmp_path / "o.usda"
    assert _run(capsys, "correct", path, "-o", out, "--device", "cpu")[0] == 0
    pair = digest([out, tmp_path / "o.wvp.usdc"])
    _immutable(out, True)
    try:
        rc, _, err = _run(capsys, "correct", path, "-o", out, "--device", "cpu", "--method", "deformation")
    finally:
        _immutable(out, False)
    assert rc == 1 and "Operation not permitted" in err and len(err.strip().splitlines()) == 1, err
    assert digest([out, tmp_path / "o.wvp.usdc"]) == pair and _temporaries(tmp_path) == []
    assert digest([path]) == before


# ---- 5. honest results ------------------------------------------------------------------------------
def _flip_quarter(counts, idx, seed=0):
    rng = np.random.default_rng(seed)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    flipped = np.sort(rng.choice(len(counts), len(counts) // 4, replace=False))
    bad = idx.copy()
    for f in flipped:
        a, n = starts[f], counts[f]
        bad[a + 1 : a + n] = bad[a + 1 : a + n][::-1]
    return bad, flipped


def test_inconsistent_winding_is_reoriented_or_refused(tmp_path, capsys):
    """A quarter of the faces flipped: the shell is re-oriented for the volume (reported, faces named), the
    true volume is restored; `--strict` refuses. A consistently inside-out mesh is reported."""
    pts, counts, idx = scenes.capped_cylinder(8, 6)
    anim = np.asarray(scenes.lbs_bend(pts, frames=6), dtype=np.float32)
    bad, flipped = _flip_quarter(counts, idx)
    path = usd.write_point_cache(tmp_path / "c.usda", anim, counts, bad)
    before = digest([path])
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "cpu",
                      "--report", tmp_path / "r.json")
    assert rc == 0 and "re-oriented" in err, err
    winding = json.loads((tmp_path / "r.json").read_text())["meshes"][0]["winding"]
    assert winding["reoriented_shells"] == [0] and winding["flipped_faces"] == flipped.tolist()
    got = _composed(tmp_path / "o.usda", "/Root/Mesh", range(1, 7))
    np.testing.assert_allclose(_volume(got, counts, idx), _volume(anim[:1].astype(np.float64), counts, idx)[0],
                               rtol=1e-6)
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "s.usda", "--device", "cpu", "--strict")
    assert rc == 1 and "wound against their neighbours" in err, err
    reversed_all = np.concatenate([np.r_[f[0], f[1:][::-1]] for f in np.split(idx, np.cumsum(counts)[:-1])])
    inside_out = usd.write_point_cache(tmp_path / "inv.usda", anim, counts, reversed_all)
    report = pipeline.correct_stage(inside_out, tmp_path / "i.usda", device="cpu")
    assert report.meshes[0].inside_out_shells == [0]
    assert any("inside out" in w for w in report.warnings)
    assert digest([path]) == before


def test_python_api_corrects_the_topology_wvp_correct_builds(tmp_path):
    """`wvp.correct()` builds the topology `wvp correct` does: a quarter of the faces flipped is
    re-oriented for the volume (recorded in `correction`, refused with strict) so the true volume is
    restored, and `read_usd` carries `holeIndices`, whose faces are left out (the mesh is open there)."""
    pts, counts, idx = scenes.capped_cylinder(8, 6)
    anim = np.asarray(scenes.lbs_bend(pts, frames=6), dtype=np.float32)
    bad, flipped = _flip_quarter(counts, idx)
    mesh = wvp.AnimatedMesh(path="/Root/Mesh", face_vertex_counts=counts, face_vertex_indices=bad,
                            orientation="rightHanded", time_codes=np.arange(1.0, 7.0), points=anim)
    fixed = wvp.correct(mesh, device="cpu")
    rest_volume = _volume(anim[:1].astype(np.float64), counts, idx)[0]
    err = np.abs(_volume(fixed.points.astype(np.float64), counts, idx) / rest_volume - 1)
    assert err.max() <= 1e-6, f"true volume error {err.max():.3g} after wvp.correct"
    assert fixed.correction["reoriented_shells"] == [0]
    assert fixed.correction["flipped_faces"] == flipped.tolist()
    assert fixed.correction["inside_out_shells"] == []
    with pytest.raises(ValueError, match=r"/Root/Mesh: .*wound against their neighbours"):
        wvp.correct(mesh, device="cpu", strict=True)

    path = usd.write_point_cache(tmp_path / "h.usda", anim, counts, idx)
    stage = Usd.Stage.Open(str(path))
    holes = np.arange(len(counts) - 8, len(counts), dtype=np.int32)  # the last cap's fan
    UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Mesh")).CreateHoleIndicesAttr(Vt.IntArray.FromNumpy(holes))
    stage.GetRootLayer().Save()
    (read,) = wvp.read_usd(path)
    np.testing.assert_array_equal(read.hole_indices, holes)
    fixed = wvp.correct(read, device="cpu")
    assert fixed.correction["open_shells"] == [0]
    topo = wvp.Topology.from_faces(*pipeline.surface_faces(counts, idx, holes), weld_points=pts)
    vol = np.asarray(wvp.signed_volume(fixed.points, topo)).sum(axis=1)
    np.testing.assert_allclose(vol, float(np.sum(wvp.signed_volume(anim[0].astype(np.float64), topo))), rtol=1e-6)


def test_not_converged_warns_and_exits_3(tmp_path, capsys):
    """A mesh left far from its rest volume (one paper-mode iteration on a 175° twist: the wvp mode's exact
    step restores it in one) is a warning, `"converged": false` in the report and exit 3; `--strict` makes
    it exit 1 with nothing written."""
    path, _, _, _ = _cylinder_cache(tmp_path / "c.usda", frames=6, twist=True)
    before = digest([path])
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "cpu", "--iterations", "1",
                      "--mode", "paper", "--report", tmp_path / "r.json")
    assert rc == 3 and "did not converge" in err, err
    mesh = json.loads((tmp_path / "r.json").read_text())["meshes"][0]
    assert mesh["converged"] is False and mesh["worst_relative_error"] > 10 * mesh["tolerance"]
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "s.usda", "--device", "cpu", "--iterations", "1",
                      "--mode", "paper", "--strict")
    assert rc == 1 and "did not converge" in err and not (tmp_path / "s.usda").exists()
    rc, _, _ = _run(capsys, "correct", path, "-o", tmp_path / "g.usda", "--device", "cpu",
                    "--report", tmp_path / "g.json")
    assert rc == 0 and json.loads((tmp_path / "g.json").read_text())["meshes"][0]["converged"] is True
    assert digest([path]) == before


def test_float32_floor_is_reported(tmp_path):
    """A mesh 1e6 from the origin cannot reach the tolerance in float32: the report gives the float32
    floor above the tolerance and a warning says the result is limited by float32 precision."""
    path, _, _, _ = _cylinder_cache(tmp_path / "c.usda", frames=4, offset=1e6)
    before = digest([path])
    report = pipeline.correct_stage(path, tmp_path / "o.usda", device="cpu")
    mesh = report.meshes[0]
    assert mesh.float32_floor > 1e3 * mesh.tolerance
    assert mesh.worst_relative_error > mesh.tolerance
    assert any("float32" in w for w in report.warnings), report.warnings
    assert digest([path]) == before


# ---- 6. one bad mesh is skipped, the others are written ---------------------------------------------
@pytest.mark.parametrize(
    "case,message",
    [
        ("beyond", "face 5: point index 50 at faceVertexIndices[15] is beyond the 50 points"),
        ("negative", "face 5: negative point index -1 at faceVertexIndices[15]"),
        ("no-faces", "no faces at time code 1.0"),
    ],
)
def test_one_bad_mesh_is_skipped(tmp_path, capsys, case, message):
    """A mesh with an index beyond its points, a negative index or no faces is skipped with a message
    naming prim, time code and face; the good mesh is written (exit 0); `--strict` fails."""
    path, _, _ = write_cache(tmp_path / "good.usda", frames=4, prim_path="/Root/Good")
    pts, counts, idx = scenes.capped_cylinder(8, 6)
    anim = np.asarray(scenes.lbs_bend(pts, frames=4), dtype=np.float32)
    idx = idx.copy()
    if case == "beyond":
        idx[15] = len(pts)
    elif case == "negative":
        idx[15] = -1
    else:
        counts, idx = counts[:0], idx[:0]
    bad = usd.write_point_cache(tmp_path / "bad.usda", anim, counts, idx, prim_path="/Root/Bad")
    stage = Usd.Stage.Open(str(path))
    stage.GetRootLayer().subLayerPaths.append("./bad.usda")
    stage.GetRootLayer().Save()
    before = digest([path, bad])
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "cpu")
    assert rc == 0 and "prim /Root/Bad skipped" in err and message in err, err
    if case != "no-faces":
        assert "time code 1.0" in err
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "o.wvp.usdc"))
    assert layer.GetPrimAtPath("/Root/Good") is not None and layer.GetPrimAtPath("/Root/Bad") is None
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "s.usda", "--device", "cpu", "--strict")
    assert rc == 1 and "/Root/Bad" in err
    assert digest([path, bad]) == before


def test_absurd_index_is_refused_before_allocating():
    """`Topology.from_faces` with an index of 2**40 raises ValueError naming the face at once."""
    with pytest.raises(ValueError, match="face 1: point index 1099511627776 .* is absurd"):
        wvp.Topology.from_faces([3, 3], [0, 1, 2, 0, 2, 2**40])
    with pytest.raises(ValueError, match="beyond int32|absurd"):
        wvp.Topology.from_faces([3], [0, 1, 2**33], point_count=2**34)


# ---- 7. composition -------------------------------------------------------------------------------
def test_variant_override_stays_in_its_variant(tmp_path):
    """A mesh authored inside variant `shape=thin` is overridden inside that variant: switching the
    variant in OUT shows the other variant's input unchanged."""
    pts, counts, idx = scenes.capped_cylinder(8, 6)
    thin = np.asarray(scenes.lbs_bend(pts, frames=4), dtype=np.float32)
    fat = thin * np.float32(2.0)
    path = tmp_path / "v.usda"
    stage = Usd.Stage.CreateNew(str(path))
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(4)
    root = stage.DefinePrim("/Root", "Xform")
    stage.SetDefaultPrim(root)
    vset = root.GetVariantSets().AddVariantSet("shape")
    for name, anim in (("thin", thin), ("fat", fat)):
        vset.AddVariant(name)
        vset.SetVariantSelection(name)
        with vset.GetVariantEditContext():
            mesh = UsdGeom.Mesh.Define(stage, "/Root/Mesh")
            mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts.astype(np.int32)))
            mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(idx.astype(np.int32)))
            for f, frame in enumerate(anim):
                mesh.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(frame), float(f + 1))
    vset.SetVariantSelection("thin")
    stage.GetRootLayer().Save()
    before = digest([path])
    out = tmp_path / "o.usda"
    pipeline.correct_stage(path, out, device="cpu")
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "o.wvp.usdc"))
    assert layer.GetPrimAtPath("/Root{shape=thin}Mesh") is not None
    assert layer.GetPrimAtPath("/Root/Mesh") is None
    composed = Usd.Stage.Open(str(out))
    attr = composed.GetPrimAtPath("/Root/Mesh").GetAttribute("points")
    got = np.stack([np.asarray(attr.Get(float(t))) for t in range(1, 5)])
    np.testing.assert_allclose(_volume(got, counts, idx), _volume(thin[:1].astype(np.float64), counts, idx)[0],
                               rtol=1e-6)
    composed.GetPrimAtPath("/Root").GetVariantSets().GetVariantSet("shape").SetVariantSelection("fat")
    got = np.stack([np.asarray(attr.Get(float(t))) for t in range(1, 5)])
    np.testing.assert_array_equal(got, fat)
    assert digest([path]) == before


def test_instances_are_corrected_through_their_source_or_listed(tmp_path):
    """An instance of a class on the stage is corrected through the class (every instance follows); an
    instance of another file's asset is listed as skipped with the reason."""
    cache, anim, _ = write_cache(tmp_path / "cache.usdc", frames=4)
    _, counts, idx = scenes.capped_cylinder(8, 6)
    path = tmp_path / "inst.usda"
    stage = Usd.Stage.CreateNew(str(path))
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(4)
    proto = stage.CreateClassPrim("/Proto")
    mesh = UsdGeom.Mesh.Define(stage, "/Proto/Mesh")
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts.astype(np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(idx.astype(np.int32)))
    for f, frame in enumerate(anim):
        mesh.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(frame), float(f + 1))
    for name in ("A", "B"):
        inst = stage.DefinePrim(f"/{name}")
        inst.GetInherits().AddInherit(proto.GetPath())
        inst.SetInstanceable(True)
    ext = stage.DefinePrim("/Ext")
    ext.GetReferences().AddReference("./cache.usdc", "/Root")
    ext.SetInstanceable(True)
    stage.GetRootLayer().Save()
    before = digest([path, cache])
    report = pipeline.correct_stage(path, tmp_path / "o.usda", device="cpu")
    status = {m.path: (m.status, m.reason) for m in report.meshes}
    assert status["/Proto/Mesh"][0] == "corrected"
    assert status["/Ext/Mesh"][0] == "skipped" and "inside instance /Ext" in status["/Ext/Mesh"][1]
    rest_volume = _volume(anim[:1].astype(np.float64), counts, idx)[0]
    for name in ("A", "B"):
        got = _composed(tmp_path / "o.usda", f"/{name}/Mesh", range(1, 5))
        np.testing.assert_allclose(_volume(got, counts, idx), rest_volume, rtol=1e-6)
    assert digest([path, cache]) == before


def test_hole_faces_are_left_out(tmp_path):
    """Faces in `holeIndices` are not surface: the mesh is treated as open there (reported open, closed
    virtually for the volume)."""
    pts, counts, idx = scenes.capped_cylinder(8, 6)
    anim = np.asarray(scenes.lbs_bend(pts, frames=4), dtype=np.float32)
    path = usd.write_point_cache(tmp_path / "h.usda", anim, counts, idx)
    stage = Usd.Stage.Open(str(path))
    holes = np.arange(len(counts) - 8, len(counts), dtype=np.int32)  # the last cap's fan
    UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Mesh")).CreateHoleIndicesAttr(Vt.IntArray.FromNumpy(holes))
    stage.GetRootLayer().Save()
    before = digest([path])
    report = pipeline.correct_stage(path, tmp_path / "o.usda", device="cpu")
    (mesh,) = report.meshes
    assert mesh.status == "corrected" and mesh.open_shells == [0]
    keep = np.setdiff1d(np.arange(len(counts)), holes)
    sc, si = pipeline.surface_faces(counts, idx, holes)
    assert len(sc) == len(keep)
    topo = wvp.Topology.from_faces(sc, si, weld_points=pts)
    got = _composed(tmp_path / "o.usda", "/Root/Mesh", range(1, 5))
    vol = np.asarray(wvp.signed_volume(got, topo)).sum(axis=1)
    np.testing.assert_allclose(vol, float(np.sum(wvp.signed_volume(anim[0].astype(np.float64), topo))), rtol=1e-6)
    assert digest([path]) == before


def test_time_varying_topology_is_skipped(tmp_path, capsys):
    """Time-sampled faceVertexIndices that change are skipped with a message naming the time code."""
    path, _, _ = write_cache(tmp_path / "good.usda", frames=4, prim_path="/Root/Good")
    pts, counts, idx = scenes.capped_cylinder(8, 6)
    anim = np.asarray(scenes.lbs_bend(pts, frames=4), dtype=np.float32)
    tv = usd.write_point_cache(tmp_path / "tv.usda", anim, counts, idx, prim_path="/Root/Topo")
    stage = Usd.Stage.Open(str(tv))
    attr = UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Topo")).GetFaceVertexIndicesAttr()
    attr.Set(Vt.IntArray.FromNumpy(idx.astype(np.int32)), 1.0)
    attr.Set(Vt.IntArray.FromNumpy(np.roll(idx, 3).astype(np.int32)), 3.0)
    stage.GetRootLayer().Save()
    stage = Usd.Stage.Open(str(path))
    stage.GetRootLayer().subLayerPaths.append("./tv.usda")
    stage.GetRootLayer().Save()
    before = digest([path, tv])
    rc, _, err = _run(capsys, "correct", path, "-o", tmp_path / "o.usda", "--device", "cpu")
    assert rc == 0 and "prim /Root/Topo skipped: faceVertexIndices is time-sampled" in err, err
    assert "time code 3.0" in err
    assert digest([path, tv]) == before

