"""The ``wvp`` command line: ``correct``, ``inspect``, ``check``, ``demo`` and ``bench``.

``main(argv=None) -> int`` parses kebab-case flags with argparse, prints errors to stderr and returns a
non-zero exit status on failure (2: bad usage, 1: the input or a mesh could not be processed).
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time
from pathlib import Path

__all__ = ["build_parser", "main", "resolve_device"]

DEMO_SCENE = "demo.usda"


class CliError(Exception):
    """A user-facing error: printed as ``wvp: error: ...``, exit status 1."""


# ---- helpers ------------------------------------------------------------------------------------
_warm_up_thread = None
_warp_ready = None  # threading.Event, set once the warm-up thread's wp.init() returned (or failed)


def _warm_up() -> None:
    """Warp's device start-up (CUDA driver and context, ~0.3 s of mostly native calls), run while the main
    thread opens the stage and builds the first mesh's topology."""
    try:
        import warp as wp

        wp.init()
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

        if _warp_ready is not None:
            _warp_ready.wait()
        wp.init()  # returns at once after the warm-up's; raises here if that one failed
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


def _print_correct_summary(report, out=sys.stdout) -> None:
    for m in report.meshes:
        if m.status != "corrected":
            print(f"  {m.path}: SKIPPED ({m.reason})", file=out)
            continue
        print(
            f"  {m.path}: {m.point_count} points, {len(m.time_codes)} frames, rest volume {m.volume_target:.6g}; "
            f"max volume error {100 * m.max_relative_error('before'):.3g}% -> "
            f"{m.max_relative_error('after'):.2e} (relative)",
            file=out,
        )


# ---- subcommands --------------------------------------------------------------------------------
def _cmd_correct(args) -> int:
    from . import pipeline
    from .core.settings import settings_from_args

    if args.report and not os.path.isdir(os.path.dirname(os.path.abspath(args.report))):
        # checked before any work, so a bad --report leaves no corrected stage behind
        raise CliError(f"--report {args.report}: report directory does not exist")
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
            frames=args.frames,
            device=device,
            weld=not args.no_weld,
            normals=args.normals,
            flatten=args.flatten,
            strict=args.strict,
            report_path=args.report,
            chunk_frames=args.chunk_frames,
            workers=args.workers,
            progress=progress,
            log=lambda msg: print(f"wvp: warning: {msg}", file=sys.stderr),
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
    return 0


def _cmd_inspect(args) -> int:
    import numpy as np

    import wvp

    from . import pipeline, usd_io

    reader = usd_io.StageReader(
        args.input,
        mask=args.mask,
        frames=None if args.frames is None else usd_io.parse_frame_spec(args.frames),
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
                f"{100 * lo:+.3f}%",
                f"{100 * hi:+.3f}%",
            )
        )
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)))
    print(
        "(vol min/max: volume relative to the rest pose across the animation; welded: points merged at seams)"
    )
    for w in reader.warnings:
        print(f"wvp: warning: {w}", file=sys.stderr)
    return 0


def _cmd_check(args) -> int:
    from . import usd_io

    errors, warnings, filtered = usd_io.validate_stage(args.file)
    inherited = []
    if args.baseline:
        base_errors, _, _ = usd_io.validate_stage(args.baseline)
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
    if filtered:
        print(
            f"filtered {len(filtered)} UsdSkel binding error(s) that are expected on baked output "
            "(SkelBindingAPI kept on meshes whose SkelRoot became an Xform, as UsdSkel.BakeSkinning leaves it):"
        )
        for f in filtered:
            print(f"  filtered {f}")
    status = "FAILED" if errors else "passed"
    print(
        f"wvp check {args.file}: {status} ({len(errors)} error(s), {len(warnings)} warning(s)"
        + (f", {len(inherited)} inherited" if args.baseline else "")
        + ")"
    )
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
    print(
        f"  {'mesh':32s} {'frames':>6s} {'rest volume':>12s} {'before (worst)':>15s} {'after (worst)':>14s}"
    )
    for m in report.meshes:
        if m.status != "corrected":
            print(f"  {m.path:32s} skipped: {m.reason}")
            continue
        import numpy as np

        before = np.asarray(m.volume_before)
        after = np.asarray(m.volume_after)
        worst = int(np.argmax(np.abs(before - m.volume_target)))
        print(
            f"  {m.path:32s} {len(m.time_codes):6d} {m.volume_target:12.6f} {before[worst]:15.6f} "
            f"{after[worst]:14.6f}   (time code {m.time_codes[worst]:g}: "
            f"{100 * (before[worst] / m.volume_target - 1):+.2f}% -> "
            f"{100 * (after[worst] / m.volume_target - 1):+.1e}%)"
        )
    print(f"wrote {out} (open this one: usdview {out})")
    for p in report.written[1:]:
        print(f"wrote {p} (the sparse corrected layer)")
    print(f"wrote {report_path}")
    return 0


def _cmd_bench(args, rest) -> int:
    from . import bench  # the core engineer's benchmark driver; `wvp bench usd` reaches wvp.bench_usd

    return int(bench.main(list(rest)) or 0)


# ---- parser -------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    from .core.settings import add_correction_args, positive_int

    parser = argparse.ArgumentParser(
        prog="wvp", description="Restore lost volume in animated meshes (USD in, sparse corrected USD out)."
    )
    parser.add_argument("--version", action="version", version=f"wvp {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    c = sub.add_parser(
        "correct",
        help="correct a USD stage and write a non-destructive corrected layer",
        description="Correct every animated mesh of IN; write OUT (sublayers OUT.wvp.usdc over "
        "IN) or, with --flatten, one standalone file.",
    )
    c.add_argument("input", metavar="IN")
    c.add_argument("-o", "--output", metavar="OUT", required=True, help="the file to open (e.g. shot.usda)")
    add_correction_args(c)
    c.add_argument(
        "-f",
        "--frames",
        metavar="FRAMESPEC",
        default=None,
        help="frames to correct, e.g. 1:100x2 (default: every authored time sample)",
    )
    c.add_argument("--mask", metavar="PATHS", default=None, help="comma-separated mesh prim paths")
    c.add_argument("--device", default="auto", help="auto|cpu|cuda|cuda:N|opencl|opencl:P:D (default auto)")
    c.add_argument("--flatten", action="store_true", help="write one standalone flattened file")
    c.add_argument(
        "--normals",
        choices=("recompute", "block", "keep"),
        default="recompute",
        help="what to do with authored normals (default recompute, same interpolation)",
    )
    c.add_argument("--no-weld", action="store_true", help="do not weld coincident points (seams)")
    c.add_argument("--report", metavar="REPORT.json", default=None, help="write a JSON report")
    c.add_argument(
        "--strict",
        action="store_true",
        help="fail on any mesh that cannot be corrected (open or degenerate) instead of skipping it",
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
    c.add_argument("--log-progress", action="store_true", help="plain progress lines (farm logs)")

    i = sub.add_parser("inspect", help="a table of the animated meshes of a stage")
    i.add_argument("input", metavar="IN")
    i.add_argument("--mask", metavar="PATHS", default=None)
    i.add_argument("-f", "--frames", metavar="FRAMESPEC", default=None)
    i.add_argument("--no-weld", action="store_true")

    k = sub.add_parser("check", help="validate a stage with UsdValidation (non-zero exit on errors)")
    k.add_argument("file", metavar="FILE")
    k.add_argument(
        "--baseline",
        metavar="IN",
        default=None,
        help="the input stage: errors it has already are reported as inherited, not failures",
    )

    d = sub.add_parser("demo", help="correct the bundled demo scene and write the result into a directory")
    d.add_argument("-o", "--output-dir", default="wvp-demo-out", help="default ./wvp-demo-out")
    d.add_argument("--device", default="auto")
    d.add_argument("--log-progress", action="store_true")

    sub.add_parser(
        "bench", help="benchmarks (forwarded to wvp.bench; `wvp bench usd` for the USD cache)", add_help=False
    )
    return parser


def _version() -> str:
    from . import __version__

    return __version__


def main(argv=None) -> int:
    """Run the ``wvp`` command line; returns the exit status."""
    # usdc inputs are read with pread instead of mmap: a long cache streamed once would otherwise stay
    # resident as mapped pages (RSS grows by the whole file). Takes effect when pxr is loaded by this
    # process (a Python caller that already opened usdc files keeps its setting).
    os.environ.setdefault("USDC_USE_PREAD", "1")
    import warp as wp

    # Warp's start-up banner and per-module load lines are noise on a command line (WVP_VERBOSE=1 keeps them).
    if os.environ.get("WVP_VERBOSE") != "1":
        wp.config.quiet = True
        wp.config.log_level = wp.LOG_WARNING
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if argv and argv[0] == "bench":
        try:
            return _cmd_bench(None, argv[1:])
        except KeyboardInterrupt:
            return 130
    args = parser.parse_args(argv)
    from .usd_io import UsdPipelineError

    # The device starts up while the stage opens and the topology is built. Only after pxr is imported:
    # its libraries' static initialisers take the GIL while the dynamic loader's lock is held, so another
    # thread loading an extension module (which holds the GIL while it waits for that lock) at the same
    # time deadlocks the process.
    if args.command == "correct" and not (args.device == "cpu" or args.device.startswith("opencl")):
        start_warm_up()

    try:
        if args.command == "correct":
            return _cmd_correct(args)
        if args.command == "inspect":
            return _cmd_inspect(args)
        if args.command == "check":
            return _cmd_check(args)
        if args.command == "demo":
            return _cmd_demo(args)
        parser.error(f"unknown command {args.command}")
    except CliError as exc:
        print(f"wvp: error: {exc}", file=sys.stderr)
        return 1
    except (UsdPipelineError, ValueError, OSError) as exc:
        print(f"wvp: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("wvp: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
