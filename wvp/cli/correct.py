"""The correcting commands: ``wvp correct``, ``wvp merge`` and ``wvp batch``."""

from __future__ import annotations

import functools
import shutil
import sys
import time
from pathlib import Path

from .device import resolve_device
from .guard import _SIGNALLED, EXIT_NOT_CONVERGED, _signal_exception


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


def _look_hint(out, *, source=None) -> str:
    """The line saying how to look at the written stage ``out``: ``wvp inspect``, ``wvp preview`` against
    ``source`` when given, and usdview only where it is installed (the usd-core wheel ships none)."""
    ways = [f"wvp inspect {out}"]
    if source is not None:
        ways.append(f"wvp preview {source} {out} -o preview.png")
    if shutil.which("usdview"):
        ways.append(f"usdview {out}")
    return "look at it with: " + "; ".join(ways)


# ---- subcommands --------------------------------------------------------------------------------
def _cmd_cluster(args) -> int:
    from .. import pipeline
    from ..core.settings import settings_from_args

    settings = settings_from_args(args)
    found = pipeline.stage_clusters(args.input, args.output, mask=args.mask, exclude=args.exclude,
                                    settings=settings, device=resolve_device(args.device),
                                    weld=not args.no_weld, rest=args.rest)
    for path, c in found.items():
        merged = settings.clusters - c.count
        asked = f" of {settings.clusters} asked, {merged} enclave(s) merged" if merged > 0 else ""
        print(f"  {path}: {c.count} clusters{asked} ({c.rounds} VRG round(s), {c.stop}), "
              f"{int(c.triangle_counts.min())}..{int(c.triangle_counts.max())} triangles each")
    print(f"wrote {args.output}")
    return 0


def _cmd_correct(args) -> int:
    from .. import pipeline
    from ..core.settings import settings_from_args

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
            qc=args.display or args.qc,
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
            clusters_from=args.clusters_from,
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
    if report.written and not args.layer_only:  # a chunk layer is for `wvp merge`, not to be looked at
        print(_look_hint(report.written[0], source=args.input))
    if report.not_converged:
        print(
            f"wvp: {len(report.not_converged)} mesh(es) did not converge (exit status {EXIT_NOT_CONVERGED}): "
            + ", ".join(m.path for m in report.not_converged),
            file=sys.stderr,
        )
        return EXIT_NOT_CONVERGED
    return 0


def _cmd_merge(args) -> int:
    from .. import farm

    written = farm.merge(args.chunks, args.output, source_path=args.source_path)
    print(f"wvp merge: stitched {len(args.chunks)} chunk layer(s)")
    for path in written:
        print(f"wrote {path}")
    print(_look_hint(written[0]))
    return 0


def _cmd_batch(args) -> int:
    from .. import farm
    from ..core.settings import settings_from_args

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
