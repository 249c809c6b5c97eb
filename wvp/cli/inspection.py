"""The reading commands: ``wvp inspect`` (what would be corrected) and ``wvp check`` (validation)."""

from __future__ import annotations

import os
import sys


def _cmd_inspect(args) -> int:
    import numpy as np

    import wvp

    from .. import pipeline, usd

    reader = usd.StageReader(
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
    from .. import usd

    errors, warnings = usd.validate_stage(args.file)
    inherited = []
    if args.baseline:
        base_errors, _ = usd.validate_stage(args.baseline)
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
