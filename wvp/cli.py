"""The ``wvp`` command line: ``correct``, ``inspect``, ``check``, ``demo``, ``plot``, ``preview``, ``scenes``
and ``bench``.

``main(argv=None) -> int`` parses kebab-case flags with argparse, prints errors to stderr as one line
(``wvp: error: ...``, no traceback unless ``-v``) and returns the exit status. Every command takes ``-v``
(Warp's start-up and module-load messages, tracebacks of unexpected errors) and ``-q`` (nothing on stdout;
warnings and errors still go to stderr). Exit statuses:

- 0: done; skipped meshes are warnings (``--strict`` makes them failures).
- 1: an error (one line on stderr: file, prim, time code); nothing was written, inputs untouched.
- 2: bad usage (argparse).
- 3: ``wvp correct`` wrote its output but a mesh did not converge (its worst volume error is above the
  tolerance and the float32 floor; a warning line names it, the report says ``"converged": false``).
  ``--strict`` turns it into 1.
- 130: interrupted (SIGINT), 143: terminated (SIGTERM); temporary files are removed, nothing replaced.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import os
import sys
import time
from pathlib import Path

__all__ = ["build_parser", "main", "resolve_device"]

DEMO_SCENE = "demo.usda"


class CliError(Exception):
    """A user-facing error: printed as ``wvp: error: ...``, exit status 1."""


#: Exit status of a run that wrote its output but left a mesh unconverged (see the module docstring).
EXIT_NOT_CONVERGED = 3
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143


class Terminated(BaseException):
    """Raised in the main thread on SIGTERM, like KeyboardInterrupt on SIGINT, so clean-up runs."""


#: The signal received by this run of :func:`main`, if any (see :func:`_install_signal_handlers`).
_SIGNALLED: list = []


def _signal_exception() -> BaseException:
    """KeyboardInterrupt for SIGINT, :class:`Terminated` for SIGTERM (the signal in ``_SIGNALLED``)."""
    import signal

    return KeyboardInterrupt() if _SIGNALLED and _SIGNALLED[0] == signal.SIGINT else Terminated()


def _install_signal_handlers() -> dict:
    """SIGINT raises KeyboardInterrupt and SIGTERM raises :class:`Terminated` in the main thread, once:
    a second signal during the clean-up is ignored, so the clean-up finishes and the exit status is
    130 / 143 every time. Returns the previous handlers (for :func:`main` to restore)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    _SIGNALLED.clear()

    def handler(signum, frame):
        if _SIGNALLED:
            return
        _SIGNALLED.append(signum)
        raise _signal_exception()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return previous


# ---- helpers ------------------------------------------------------------------------------------
_warm_up_thread = None
_warp_ready = None  # threading.Event, set once the warm-up thread's wp.init() returned (or failed)


def _warm_up() -> None:
    """Warp's device start-up (CUDA driver and context, ~0.3 s of mostly native calls), run while the main
    thread opens the stage and builds the first mesh's topology."""
    try:
        from .runtime import init_warp

        init_warp()
    finally:
        _warp_ready.set()


def start_warm_up() -> None:
    """Run :func:`_warm_up` on a background thread (once). Nothing else may start Warp until
    :func:`resolve_device` returned (it waits for the thread's ``wp.init()``). Only Warp: the main thread
    imports SciPy itself, as two threads importing one package can deadlock in importlib."""
    global _warm_up_thread, _warp_ready
    if _warm_up_thread is None:
        import threading

        _warp_ready = threading.Event()
        _warm_up_thread = threading.Thread(target=_warm_up, name="wvp-warm-up", daemon=True)
        _warm_up_thread.start()


def resolve_device(text: str | None) -> str:
    """``auto`` -> ``cuda`` when Warp sees a CUDA device, else ``cpu`` (said once on stderr); an explicit
    ``cuda[:N]`` that is absent is an error; ``cpu`` and ``opencl[:P:D]`` pass through."""
    text = (text or "auto").strip()
    if text == "cpu" or text.startswith("opencl"):
        return text
    if text == "auto" or text.startswith("cuda"):
        import warp as wp

        from .runtime import init_warp

        if _warp_ready is not None:
            _warp_ready.wait()
        init_warp()  # returns at once after the warm-up's; raises here if that one failed
        if text == "auto":
            if wp.is_cuda_available():
                return "cuda"
            print("wvp: no CUDA device found, falling back to --device cpu", file=sys.stderr)
            return "cpu"
        if not wp.is_cuda_available():
            raise CliError(f"--device {text}: no CUDA device is available (use --device cpu or auto)")
        try:
            wp.get_device(text)
        except (RuntimeError, ValueError) as exc:
            raise CliError(f"--device {text}: {exc}") from None
        return text
    raise CliError(f"--device {text!r}: expected auto, cpu, cuda, cuda:N, opencl or opencl:P:D")


class _Progress:
    """Per-mesh progress: a tqdm bar on stderr when it is a terminal, plain lines with --log-progress."""

    def __init__(self, *, log_lines: bool, stream=None):
        self.stream = stream or sys.stderr
        self.log_lines = log_lines
        self.use_bar = (not log_lines) and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._bars: dict[str, object] = {}
        self._t0 = time.perf_counter()

    def __call__(self, path: str, done: int, total: int) -> None:
        if _SIGNALLED:  # an interrupt that a pxr module loader swallowed ends the run here
            raise _signal_exception()
        if self.log_lines:
            pct = 100.0 * done / max(total, 1)
            print(
                f"wvp: {path}: {done}/{total} frames ({pct:.0f}%) {time.perf_counter() - self._t0:.1f} s",
                file=self.stream,
                flush=True,
            )
        elif self.use_bar:
            from tqdm import tqdm

            bar = self._bars.get(path)
            if bar is None:
                bar = self._bars[path] = tqdm(
                    total=total, desc=path, unit="frame", file=self.stream, leave=False
                )
            bar.update(done - bar.n)
            if done >= total:
                bar.close()

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()


def _print_correct_summary(report, out=None) -> None:
    """One line per mesh: counts, rest volume, worst relative volume error |V - V0| / |V0| before -> after
    (scientific notation, as every relative error wvp prints)."""
    out = out or sys.stdout
    for m in report.meshes:
        if m.status != "corrected":
            print(f"  {m.path}: SKIPPED ({m.reason})", file=out)
            continue
        print(
            f"  {m.path}: {m.point_count} points, {len(m.time_codes)} frames, rest volume {m.volume_target:.6g}; "
            f"worst relative volume error {m.max_relative_error('before'):.2e} -> "
            f"{m.max_relative_error('after'):.2e}",
            file=out,
        )


# ---- subcommands --------------------------------------------------------------------------------
def _cmd_correct(args) -> int:
    from . import pipeline
    from .core.settings import settings_from_args

    text = (args.device or "auto").strip()
    if text == "cpu" or text.startswith("opencl"):
        device = resolve_device(text)
    else:  # resolved once the stage is open, while CUDA starts up on the warm-up thread
        device = functools.partial(resolve_device, text)
    progress = _Progress(log_lines=args.log_progress)
    try:
        report = pipeline.correct_stage(
            args.input,
            args.output,
            settings=settings_from_args(args),
            mask=args.mask,
            exclude=args.exclude,
            weights=args.weights,
            prefix=args.prefix,
            qc=args.qc,
            frames=args.frames,
            device=device,
            weld=not args.no_weld,
            normals=args.normals,
            flatten=args.flatten,
            source_path=args.source_path,
            strict=args.strict,
            report_path=args.report,
            chunk_frames=args.chunk_frames,
            workers=args.workers,
            progress=progress,
            log=lambda msg: print(f"wvp: warning: {msg}", file=sys.stderr),
            rest=args.rest,
            layer_only=args.layer_only,
        )
    finally:
        progress.close()
    total, used = report.timings.get("total", 0.0), report.options["device"]
    print(f"wvp: corrected {args.input} in {total:.2f} s (device {used})")
    _print_correct_summary(report)
    for path in report.written:
        print(f"wrote {path}")
    if args.report:
        print(f"wrote {args.report}")
    if not args.flatten and report.written:
        print(f"open it with: usdview {report.written[0]}")
    if report.not_converged:
        print(
            f"wvp: {len(report.not_converged)} mesh(es) did not converge (exit status {EXIT_NOT_CONVERGED}): "
            + ", ".join(m.path for m in report.not_converged),
            file=sys.stderr,
        )
        return EXIT_NOT_CONVERGED
    return 0


def _cmd_merge(args) -> int:
    from . import farm

    written = farm.merge(args.chunks, args.output, source_path=args.source_path)
    print(f"wvp merge: stitched {len(args.chunks)} chunk layer(s)")
    for path in written:
        print(f"wrote {path}")
    print(f"open it with: usdview {written[0]}")
    return 0


def _cmd_batch(args) -> int:
    from . import farm
    from .core.settings import settings_from_args

    summary = farm.batch(
        args.shots,
        args.out_dir,
        workers=args.workers,
        scheduler=args.scheduler,
        chunk_frames=args.chunk_frames,
        retries=args.retries,
        device=args.device,
        source_path=args.source_path,
        progress=lambda line: print(line, file=sys.stderr, flush=True),
        **settings_from_args(args).to_dict(),
    )
    for shot in summary["shots"]:
        print(f"  {shot['shot']}: {shot['status']}" + (f" -> {shot['output']}" if shot["output"] else ""))
    print(f"wrote {Path(args.out_dir) / farm.SUMMARY_NAME}")
    return farm.batch_exit_status(summary)


def _cmd_inspect(args) -> int:
    import numpy as np

    import wvp

    from . import pipeline, usd_io

    reader = usd_io.StageReader(
        args.input,
        mask=args.mask,
        frames=args.frames,
    )
    stage = reader.stage
    print(
        f"{args.input}: {len(reader.meshes)} animated mesh(es); time codes {stage.GetStartTimeCode():g}.."
        f"{stage.GetEndTimeCode():g} at {stage.GetTimeCodesPerSecond():g} per second"
    )
    header = (
        "mesh",
        "kind",
        "points",
        "faces",
        "shells",
        "open",
        "loops",
        "welded",
        "frames",
        "time range",
        "vol min",
        "vol max",
    )
    rows = []
    for src in reader.meshes:
        if src.problem is not None:
            rows.append((src.path, "skel" if src.skinned else "cache", str(src.point_count),
                         str(len(src.face_vertex_counts)), *["-"] * 6, "error", src.problem))
            continue
        first = reader.read(src, src.time_codes[:1])[0]
        rest = src.rest_points if src.rest_points is not None else first
        try:
            topo = pipeline.build_topology(
                src.face_vertex_counts,
                src.face_vertex_indices,
                orientation=src.orientation,
                rest_points=rest,
                weld=not args.no_weld,
                point_count=src.point_count,
            )
        except ValueError as exc:
            rows.append(
                (
                    src.path,
                    "skel" if src.skinned else "cache",
                    str(src.point_count),
                    str(len(src.face_vertex_counts)),
                    "-",
                    "-",
                    "-",
                    "-",
                    str(len(src.time_codes)),
                    "-",
                    "error",
                    str(exc),
                )
            )
            continue
        target = float(np.sum(wvp.signed_volume(rest, topo)))
        lo, hi = np.inf, -np.inf
        times = src.time_codes
        for i in range(0, len(times), 64):
            vols = np.asarray(wvp.signed_volume(reader.read(src, times[i : i + 64]), topo)).sum(axis=1)
            rel = vols / target - 1.0 if target else np.full_like(vols, np.nan)
            lo, hi = min(lo, float(np.min(rel))), max(hi, float(np.max(rel)))
        rows.append(
            (
                src.path,
                ("skel" if src.skinned else "cache") + f"/{src.rest_source}",
                str(src.point_count),
                str(topo.face_count),
                str(topo.shell_count),
                str(len(topo.open_shells)),
                str(topo.loop_count),
                str(topo.welded_point_count),
                str(len(times)),
                f"{times[0]:.10g}..{times[-1]:.10g}",
                f"{lo:+.2e}",
                f"{hi:+.2e}",
            )
        )
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)))
    print(
        "(vol min/max: relative volume change V / V0 - 1 across the animation; welded: points merged at seams)"
    )
    for w in reader.warnings:
        print(f"wvp: warning: {w}", file=sys.stderr)
    return 0


def _cmd_check(args) -> int:
    """Every stock UsdValidation validator, unfiltered: exit 1 on an error the input (``--baseline``) does
    not already have, 0 with warnings or inherited errors only."""
    from . import usd_io

    errors, warnings = usd_io.validate_stage(args.file)
    inherited = []
    if args.baseline:
        base_errors, _ = usd_io.validate_stage(args.baseline)
        paths = (args.file, args.baseline)
        known = {_normalise(e, paths) for e in base_errors}
        inherited = [e for e in errors if _normalise(e, paths) in known]
        errors = [e for e in errors if _normalise(e, paths) not in known]
    for e in errors:
        print(f"ERROR {e}")
    for e in inherited:
        print(f"inherited (also in {args.baseline}) {e}")
    for w in warnings:
        print(f"warning {w}")
    status = "FAILED" if errors else "passed"
    print(
        f"wvp check {args.file}: {status} ({len(errors)} error(s), {len(warnings)} warning(s)"
        + (f", {len(inherited)} inherited" if args.baseline else "")
        + ")"
    )
    if errors and args.quiet:
        print(f"wvp: error: {args.file}: {len(errors)} validation error(s)", file=sys.stderr)
    return 1 if errors else 0


def _normalise(message: str, paths) -> str:
    """The message with the checked and the baseline file names replaced, so the two can be compared."""
    for path in sorted({str(p) for p in paths} | {os.path.realpath(p) for p in paths}, key=len, reverse=True):
        message = message.replace(path, "<stage>")
    return message


def demo_scene_path() -> Path | None:
    """The committed demo stage: package data ``wvp/demo_scenes`` (installed) or ``scenes/`` beside the
    package (source checkout / editable install); None when neither is there."""
    try:
        from importlib import resources

        candidate = resources.files("wvp.demo_scenes") / DEMO_SCENE
        if candidate.is_file():
            return Path(str(candidate))
    except (ModuleNotFoundError, TypeError, FileNotFoundError):
        pass
    candidate = Path(__file__).resolve().parent.parent / "scenes" / DEMO_SCENE
    return candidate if candidate.is_file() else None


def _cmd_demo(args) -> int:
    from . import pipeline

    out_dir = Path(args.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scene = demo_scene_path()
    if scene is None:
        # installed without the scene: generate the same stage from wvp.scenes
        from .demo import make_demo

        scene = make_demo(out_dir / "input" / DEMO_SCENE)
        print(f"wvp demo: committed scene not found, generated {scene}")
    device = resolve_device(args.device)
    out = out_dir / "demo.usda"
    report_path = out_dir / "report.json"
    progress = _Progress(log_lines=args.log_progress)
    try:
        report = pipeline.correct_stage(scene, out, device=device, report_path=report_path, progress=progress)
    finally:
        progress.close()
    print(f"wvp demo: corrected {scene}")
    # worst relative volume error |V - V0| / |V0| over the frames, before and after, each at its own frame
    print(f"  {'mesh':32s} {'frames':>6s} {'rest volume':>12s} {'worst rel. error before':>23s} "
          f"{'after':>9s}")
    for m in report.meshes:
        if m.status != "corrected":
            print(f"  {m.path:32s} skipped: {m.reason}")
            continue
        print(
            f"  {m.path:32s} {len(m.time_codes):6d} {m.volume_target:12.6f} "
            f"{m.max_relative_error('before'):23.2e} {m.max_relative_error('after'):9.2e}"
        )
    print(f"wrote {out} (open this one: usdview {out})")
    for p in report.written[1:]:
        print(f"wrote {p} (the sparse corrected layer)")
    print(f"wrote {report_path}")
    return 0


def _cmd_picture(args) -> int:
    """``wvp plot`` and ``wvp preview``: write a PNG, say where; a missing optional extra is a CliError."""
    try:
        if args.command == "plot":
            from .plot import plot_report

            path = plot_report(args.report, args.output, dpi=args.dpi)
        else:
            from .preview import render_strip

            device = resolve_device(args.device)
            if device.startswith("opencl"):
                raise CliError("--device: wvp preview casts rays with Warp (cpu or cuda)")
            path = render_strip(args.input, args.corrected, args.output, frames=args.frames, width=args.width,
                                height=args.height, device=device)
    except ImportError as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {path}")
    return 0


def _frame_count(text: str) -> int:
    """argparse type of ``wvp scenes build --frames``: an integer >= 2 (the rest pose and one more)."""
    from .core.settings import positive_int

    value = positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"expected at least 2 frames (the rest pose and one more), got {text!r}")
    return value


def _cmd_scenes(args) -> int:
    """``wvp scenes list`` / ``wvp scenes build NAME -o FILE``: the thesis's animated scenes (wvp.scenes)."""
    from . import scenes

    if args.scenes_command == "list":
        print(f"{'scene':<22} {'model':<10} {'points':>7} {'triangles':>9}  motion")
        for name, sc in scenes.SCENES.items():
            _, segments, rings = scenes.THESIS_MODELS[sc.model]
            print(f"{name:<22} {sc.model:<10} {segments * rings + 2:>7} {2 * segments * rings:>9}  "
                  f"{sc.description}")
        return 0
    if args.name not in scenes.SCENES:
        raise CliError(f"unknown scene {args.name!r} (`wvp scenes list` shows them)")
    path = scenes.write_scene(args.name, args.output, frames=args.frames)
    print(f"wrote {path} ({args.name}, {args.frames} frames, time codes 1..{args.frames})")
    return 0


def _cmd_bench(args, rest) -> int:
    from . import bench  # the benchmark suites (wvp.bench): kernels, passes, methods, opencl, usd, cluster

    return int(bench.main(list(rest)) or 0)


# ---- parser -------------------------------------------------------------------------------------
def _common_options() -> argparse.ArgumentParser:
    """``-v`` / ``-q``, shared by every command."""
    common = argparse.ArgumentParser(add_help=False)
    group = common.add_mutually_exclusive_group()
    group.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="also show Warp's start-up banner, module loads and CUDA probe, and the traceback of an "
        "unexpected error (default: off)",
    )
    group.add_argument(
        "-q", "--quiet", action="store_true", help="nothing on stdout; warnings and errors still go to stderr"
    )
    return common


def build_parser() -> argparse.ArgumentParser:
    from .core.settings import add_correction_args, positive_int
    from .pipeline import SOURCE_PATH_MODES

    common = [_common_options()]
    parser = argparse.ArgumentParser(
        prog="wvp", description="Restore lost volume in animated meshes (USD in, sparse corrected USD out)."
    )
    parser.add_argument("--version", action="version", version=f"wvp {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    c = sub.add_parser(
        "correct",
        parents=common,
        help="correct a USD stage and write a non-destructive corrected layer",
        description="Correct every animated mesh of IN; write OUT (sublayers OUT.wvp.usdc over "
        "IN) or, with --flatten, one standalone file. Missing output folders are created.",
    )
    c.add_argument("input", metavar="IN", help="a USD file (.usd/.usda/.usdc/.usdz) or an Ar identifier")
    c.add_argument("-o", "--output", metavar="OUT", required=True, help="the file to open (e.g. shot.usda)")
    add_correction_args(c)
    c.add_argument(
        "-f",
        "--frames",
        metavar="FRAMESPEC",
        default=None,
        help="authored time samples to correct, e.g. 1:100x2, within the authored ones (default: every "
        "authored time sample in the stage's range); the rest pose stays the shot's",
    )
    c.add_argument(
        "--rest",
        type=float,
        metavar="FRAME",
        default=None,
        help="point caches: the authored time code whose points are the rest pose (default: the authored "
        "default value, else the first authored sample)",
    )
    c.add_argument(
        "--mask",
        metavar="PATHS",
        default=None,
        help="comma-separated prim paths: a mesh, or any prim for the animated meshes beneath it "
        "(default: every animated mesh)",
    )
    c.add_argument(
        "--exclude", metavar="PATHS", default=None, help="comma-separated prims whose meshes are left alone (default: none)"
    )
    c.add_argument(
        "--weights",
        metavar="PRIMVAR",
        default=None,
        help="per-point weights in [0, 1] from this vertex primvar (e.g. wvp:weight; 0: the point does not "
        "move); default: none",
    )
    c.add_argument(
        "--prefix",
        metavar="SRC=DST",
        action="append",
        default=None,
        help="move the override's prims from SRC to DST (repeatable), to sublayer it into a shot "
        "(default: none)",
    )
    c.add_argument(
        "--qc",
        action="store_true",
        help="also write OUT.wvp.qc.usdc: primvars:wvp:displacement and a displayColor heat map (default: off)",
    )
    c.add_argument("--device", default="auto", help="auto|cpu|cuda|cuda:N|opencl|opencl:P:D (default: auto)")
    c.add_argument("--flatten", action="store_true", help="write one standalone flattened file (default: off)")
    c.add_argument(
        "--source-path",
        choices=SOURCE_PATH_MODES,
        default="as-given",
        help="how OUT names IN in its sublayers: as typed (a relative path made relative to OUT's folder, "
        "links kept), always relative, or absolute (default: as-given)",
    )
    c.add_argument(
        "--normals",
        choices=("recompute", "block", "keep"),
        default="recompute",
        help="what to do with authored normals (default: recompute, same interpolation)",
    )
    c.add_argument(
        "--no-weld", action="store_true", help="do not weld coincident points (seams) (default: weld)"
    )
    c.add_argument(
        "--report", metavar="REPORT.json", default=None, help="write a JSON report (default: none)"
    )
    c.add_argument(
        "--strict",
        action="store_true",
        help="fail on any mesh that cannot be corrected (open or degenerate) instead of skipping it "
        "(default: skip)",
    )
    c.add_argument(
        "--chunk-frames",
        type=positive_int,
        default=None,
        help="frames per streamed chunk (default: about 1.5M point-frames, at most 64)",
    )
    c.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="chunks corrected concurrently (default: CPU cores up to 4 on cpu, 1 on a GPU)",
    )
    c.add_argument(
        "--log-progress",
        action="store_true",
        help="plain progress lines for farm logs (default: a bar on a terminal)",
    )
    c.add_argument(
        "--layer-only",
        action="store_true",
        help="farm chunk job: write only the override layer for these frames at OUT (e.g. "
        "shot.1001-1250.wvp.usdc), to be stitched by `wvp merge` (default: off)",
    )

    g = sub.add_parser(
        "merge",
        parents=common,
        help="stitch the chunk layers of one shot into OUT.usda (sublayers OUT.wvp.usdc over the original)",
        description="Stitch chunk layers written by `wvp correct --layer-only` (UsdUtils.StitchLayers; the "
        "source's time codes per second and frame range kept) into OUT.wvp.usdc and write OUT.usda over the "
        "original. The chunks must come from one shot with one set of options and tile its frames without "
        "gaps or overlaps.",
    )
    g.add_argument("chunks", metavar="CHUNK", nargs="+", help="chunk layers of one shot")
    g.add_argument("-o", "--output", metavar="OUT", required=True, help="the file to open (e.g. shot.usda)")
    g.add_argument(
        "--source-path",
        choices=SOURCE_PATH_MODES,
        default="as-given",
        help="how OUT names the original (the chunks record its absolute path) (default: as-given)",
    )

    b = sub.add_parser(
        "batch",
        parents=common,
        help="correct many shots on Dask distributed (needs wvp[dask])",
        description="Split every SHOT into mesh x frame-range chunks, run them on a Dask LocalCluster (or "
        "the cluster at --scheduler), retry failures, keep chunks already written, and merge each shot into "
        "DIR/<shot>.usda; a JSON summary goes to DIR/wvp-batch.json. Exit 0: all merged; 1: a chunk or merge "
        "failed (the summary lists it); 3: merged, a mesh did not converge.",
    )
    b.add_argument("shots", metavar="SHOT", nargs="+", help="USD files or globs (quote globs)")
    b.add_argument("--out-dir", metavar="DIR", required=True, help="where chunks, outputs and the summary go")
    where = b.add_mutually_exclusive_group()
    where.add_argument("--workers", type=positive_int, default=None,
                       help="LocalCluster worker processes (default: CPU cores)")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", default=None,
                       help="an existing Dask scheduler (dask-scheduler, dask-jobqueue, Kubernetes) "
                       "(default: none, a LocalCluster)")
    b.add_argument("--chunk-frames", type=positive_int, default=100,
                   help="authored samples per chunk (default: 100)")
    b.add_argument("--retries", type=int, default=2, help="tries again after a failure (default: 2)")
    b.add_argument("--device", default="cpu",
                   help="cpu|cuda|cuda:N on the workers; cuda tasks ask for resources GPU=1 (default: cpu)")
    add_correction_args(b)
    b.add_argument("--source-path", choices=SOURCE_PATH_MODES, default="as-given",
                   help="how DIR/<shot>.usda names the original (default: as-given)")

    i = sub.add_parser(
        "inspect",
        parents=common,
        help="a table of the animated meshes of a stage",
        description="List every animated mesh of IN: points, faces, shells, open loops, welded seams, frames "
        "and the volume range relative to the rest pose.",
    )
    i.add_argument("input", metavar="IN", help="a USD file or an Ar identifier")
    i.add_argument(
        "--mask", metavar="PATHS", default=None, help="comma-separated mesh prim paths (default: every animated mesh)"
    )
    i.add_argument(
        "-f", "--frames", metavar="FRAMESPEC", default=None, help="frames to measure (default: every authored time sample)"
    )
    i.add_argument(
        "--no-weld", action="store_true", help="do not weld coincident points (seams) (default: weld)"
    )

    k = sub.add_parser(
        "check",
        parents=common,
        help="validate a stage with UsdValidation (non-zero exit on errors)",
        description="Run every registered UsdValidation validator on FILE (no filter); exit 1 on an error, "
        "0 with warnings only.",
    )
    k.add_argument("file", metavar="FILE", help="the USD file to validate")
    k.add_argument(
        "--baseline",
        metavar="IN",
        default=None,
        help="the input stage: errors it has already are reported as inherited, not failures (default: none)",
    )

    d = sub.add_parser(
        "demo", parents=common, help="correct the bundled demo scene and write the result into a directory"
    )
    d.add_argument("-o", "--output-dir", default="wvp-demo-out", help="created when missing (default: ./wvp-demo-out)")
    d.add_argument("--device", default="auto", help="auto|cpu|cuda|cuda:N|opencl|opencl:P:D (default: auto)")
    d.add_argument(
        "--log-progress",
        action="store_true",
        help="plain progress lines for farm logs (default: a bar on a terminal)",
    )

    pl = sub.add_parser(
        "plot",
        parents=common,
        help="draw volume before/after/target over time per mesh from a report (PNG; needs wvp[plot])",
    )
    pl.add_argument("report", metavar="REPORT.json")
    pl.add_argument("-o", "--output", metavar="PNG", required=True, help="the PNG to write")
    pl.add_argument("--dpi", type=positive_int, default=100, help="resolution (default: 100)")

    pv = sub.add_parser(
        "preview",
        parents=common,
        help="render input | corrected | displacement heat map, headless (PNG; needs wvp[preview])",
    )
    pv.add_argument("input", metavar="IN")
    pv.add_argument("corrected", metavar="OUT.usda")
    pv.add_argument("-o", "--output", metavar="PNG", required=True, help="the PNG strip to write")
    pv.add_argument(
        "-f",
        "--frames",
        metavar="FRAMESPEC",
        default=None,
        help="one row per time code, e.g. 6,12,18 (default: the frame where a point moved most)",
    )
    pv.add_argument("--width", type=positive_int, default=320, help="pixels of one panel (default: 320)")
    pv.add_argument("--height", type=positive_int, default=240, help="pixels of one panel (default: 240)")
    pv.add_argument(
        "--device", default="cpu", help="Warp device that casts the rays: cpu|cuda[:N] (default: cpu)"
    )

    sc = sub.add_parser(
        "scenes",
        parents=common,
        help="the thesis's animated scenes: list them, or build one as a USD point cache",
    )
    sc_sub = sc.add_subparsers(dest="scenes_command", metavar="ACTION", required=True)
    sc_sub.add_parser("list", parents=common, help="the scenes: model, points, triangles, motion")
    sb = sc_sub.add_parser("build", parents=common, help="write one scene as a USD point cache")
    sb.add_argument("name", metavar="NAME", help="a scene of `wvp scenes list`, e.g. cylinder1-bend")
    sb.add_argument("-o", "--output", metavar="FILE", required=True, help="the USD file to write (.usdc/.usda)")
    sb.add_argument("--frames", type=_frame_count, default=24,
                    help="frames at time codes 1..N, 24 per second, the rest pose first (default: 24)")

    sub.add_parser(
        "bench",
        help="benchmarks (forwarded to wvp.bench; `wvp bench usd` for the USD cache; -v/-q as everywhere)",
        add_help=False,
    )
    return parser


def _version() -> str:
    from . import __version__

    return __version__


VERBOSITY_FLAGS = {"-v": "verbose", "--verbose": "verbose", "-q": "quiet", "--quiet": "quiet"}


def main(argv=None) -> int:
    """Run the ``wvp`` command line; returns the exit status (see the module docstring)."""
    import signal

    previous = _install_signal_handlers()
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("wvp: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Terminated:
        print("wvp: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _main(argv) -> int:
    # usdc inputs are read with pread instead of mmap: a long cache streamed once would otherwise stay
    # resident as mapped pages (RSS grows by the whole file). Takes effect when pxr is loaded by this
    # process (a Python caller that already opened usdc files keeps its setting).
    os.environ.setdefault("USDC_USE_PREAD", "1")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bench":
        # bench's own parser is kept as it is (its flags are stable); -v/-q are taken off here
        flags = {VERBOSITY_FLAGS[a] for a in argv[1:] if a in VERBOSITY_FLAGS}
        rest = [a for a in argv[1:] if a not in VERBOSITY_FLAGS]
        return _run_guarded(lambda: _cmd_bench(None, rest), verbose="verbose" in flags, quiet="quiet" in flags)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "correct" and args.layer_only and (args.flatten or args.qc or args.prefix):
        parser.error("--layer-only writes one chunk layer: it cannot be combined with --flatten, --qc or --prefix")
    if args.command == "correct" and args.flatten and (args.qc or args.prefix):
        parser.error("--flatten writes one standalone file: it cannot be combined with --qc or --prefix")
    return _run_guarded(lambda: _dispatch(parser, args), verbose=args.verbose, quiet=args.quiet)


def _dispatch(parser, args) -> int:
    # The device starts up while the stage opens and the topology is built. Only after pxr is imported:
    # its libraries' static initialisers take the GIL while the dynamic loader's lock is held, so another
    # thread loading an extension module (which holds the GIL while it waits for that lock) at the same
    # time deadlocks the process.
    from . import usd_io  # noqa: F401  (pxr first, see above)

    if args.command == "correct" and not (args.device == "cpu" or args.device.startswith("opencl")):
        start_warm_up()
    if args.command == "correct":
        return _cmd_correct(args)
    if args.command == "merge":
        return _cmd_merge(args)
    if args.command == "batch":
        return _cmd_batch(args)
    if args.command == "inspect":
        return _cmd_inspect(args)
    if args.command == "check":
        return _cmd_check(args)
    if args.command == "demo":
        return _cmd_demo(args)
    if args.command in ("plot", "preview"):
        return _cmd_picture(args)
    if args.command == "scenes":
        return _cmd_scenes(args)
    parser.error(f"unknown command {args.command}")
    return 2


def _run_guarded(command, *, verbose: bool, quiet: bool) -> int:
    """Run ``command()`` with the verbosity set; every failure becomes one ``wvp: error:`` line on stderr
    and exit status 1 (an unexpected one names its type; ``-v`` shows its traceback)."""
    from . import runtime

    runtime.set_verbose(verbose)
    out = contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext()
    try:
        with out:
            status = int(command() or 0)
        if _SIGNALLED:  # interrupted, but something swallowed the exception: the run still says so
            raise _signal_exception()
        return status
    except KeyboardInterrupt:
        print("wvp: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit:
        raise
    except Exception as exc:  # noqa: BLE001 - every failure becomes one line (or the interrupt it hides)
        # The signal's exception raised inside a pxr callback (a layer traversal) comes back as another
        # error: the run was interrupted all the same.
        if _SIGNALLED:
            raise _signal_exception() from None
        return _report_error(exc, verbose=verbose)


def _report_error(exc: Exception, *, verbose: bool) -> int:
    """One ``wvp: error:`` line for ``exc`` (with ``-v``: its traceback instead); exit status 1. An error
    that is not a user error (CliError, ValueError, OSError) names its type: the user gets one line, not a
    traceback."""
    if verbose:
        raise exc
    if isinstance(exc, (CliError, ValueError, OSError)):  # UsdPipelineError is a ValueError
        print(f"wvp: error: {_one_line(exc)}", file=sys.stderr)
    else:
        print(f"wvp: error: {type(exc).__name__}: {_one_line(exc)} (run with -v for the traceback)", file=sys.stderr)
    return 1


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line, pxr internals removed (:func:`wvp.usd_io.tf_message`)."""
    text = str(exc)
    if "Error in '" in text:
        from .usd_io import tf_message

        return tf_message(exc)
    return " ".join(text.split())


if __name__ == "__main__":
    sys.exit(main())
