"""The scene commands: ``wvp demo``, ``wvp scenes``, and the pictures ``wvp plot`` / ``wvp preview``."""

from __future__ import annotations

import argparse
from pathlib import Path

from .correct import _look_hint, _Progress
from .device import resolve_device
from .guard import CliError

DEMO_SCENE = "demo.usda"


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
    candidate = Path(__file__).resolve().parents[2] / "scenes" / DEMO_SCENE
    return candidate if candidate.is_file() else None


def _cmd_demo(args) -> int:
    from .. import pipeline

    out_dir = Path(args.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scene = demo_scene_path()
    if scene is None:
        # installed without the scene: generate the same stage from wvp.scenes
        from ..demo import make_demo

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
    print(f"wrote {out} (open this one)")
    for p in report.written[1:]:
        print(f"wrote {p} (the sparse corrected layer)")
    print(f"wrote {report_path}")
    print(_look_hint(out, source=scene))
    return 0


def _cmd_picture(args) -> int:
    """``wvp plot`` and ``wvp preview``: write a PNG, say where; a missing optional extra is a CliError."""
    try:
        if args.command == "plot":
            from ..plot import plot_report

            path = plot_report(args.report, args.output, dpi=args.dpi)
        else:
            from ..preview import render_strip

            if (args.device or "auto").strip().startswith("opencl"):
                raise CliError("--device: wvp preview casts rays with Warp (cpu or cuda)")
            device = resolve_device(args.device)
            path = render_strip(args.input, args.corrected, args.output, frames=args.frames, width=args.width,
                                height=args.height, device=device)
    except ImportError as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {path}")
    return 0


def _frame_count(text: str) -> int:
    """argparse type of ``wvp scenes build --frames``: an integer >= 2 (the rest pose and one more)."""
    from ..core.settings import positive_int

    value = positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"expected at least 2 frames (the rest pose and one more), got {text!r}")
    return value


def _cmd_scenes(args) -> int:
    """``wvp scenes list`` / ``wvp scenes build NAME -o FILE``: the thesis's animated scenes (wvp.scenes)."""
    from .. import scenes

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
