"""The report: its sections (FIGURES), the run that measures them, and report.json / report.md / PNGs."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .figures import (
    STAGES_OTHER,
    STAGES_THESIS,
    _lookup,
    _matplotlib,
    draw_accuracy,
    draw_fig5_1,
    draw_fig5_2,
    draw_fig5_3,
    draw_fig5_4,
    draw_fig5_5,
    draw_fig5_6,
    draw_fig5_7,
    draw_fig5_8,
    draw_fig5_9,
    draw_fig5_10,
    draw_truth,
    draw_where,
    stage_shares,
)
from .measures import (
    PROFILES,
    SCHEMA,
    _Context,
    measure_accuracy,
    measure_clusters,
    measure_iterations,
    measure_local,
    measure_methods,
    measure_opencl,
    measure_previews,
    measure_volume_vs_correction,
    shrink_png,
)


@dataclass(frozen=True)
class Figure:
    """A section of the report: ``key`` (its file is ``<key>.png``), what the thesis figure shows
    (``thesis``), which data it draws (``data``: a key of report.json's ``data``), how that data is
    measured (``measure``, None: not available yet, with ``reason``) and drawn (``draw``)."""

    key: str
    title: str
    thesis: str
    data: str
    measure: object = None
    draw: object = None
    reason: str = ""
    size: tuple = (10, 4)


FIGURES = [
    Figure("fig5_1", "Volume error per scene and method", "Fig. 5.1: volume error per model for the input, "
           "normals, DG rest and DG P2P (log axis 1e-1 … 1e-4)", "methods", measure_methods, draw_fig5_1),
    Figure("fig5_2", "Frames/s per scene and method", "Fig. 5.2: frames/s of the same methods, rendering "
           "included (GTX 560)", "methods", measure_methods, draw_fig5_2, size=(10, 6)),
    Figure("fig5_3", "Volume computation vs correction", "Fig. 5.3: time of the volume computation against "
           "the correction", "volume_vs_correction", measure_volume_vs_correction, draw_fig5_3, size=(7, 4.5)),
    Figure("fig5_4", "Time vs clusters", "Fig. 5.4: time against clusters (15 … 120)", "clusters",
           measure_clusters, draw_fig5_4, size=(10, 4)),
    Figure("fig5_5", "Frames/s vs clusters", "Fig. 5.5: frames/s against clusters", "clusters",
           measure_clusters, draw_fig5_5, size=(10, 4)),
    Figure("fig5_6", "Local variants: error, far motion, seam", "Fig. 5.6: local variants (14 / 35 clusters, "
           "smooth factor 0 and 2, distance metric) against global DG P2P", "local", measure_local, draw_fig5_6,
           size=(13, 8)),
    Figure("fig5_7", "Local variants: frames/s", "Fig. 5.7: the same variants' frames/s", "local", measure_local,
           draw_fig5_7, size=(13, 3.5)),
    Figure("fig5_8", "OpenCL CPU vs OpenCL GPU vs CPU over LD–UHD", "Fig. 5.8: OpenCL on the CPU, on the GPU "
           "and the CPU implementation over LD–UHD", "opencl", measure_opencl, draw_fig5_8, size=(7, 4.5)),
    Figure("fig5_9", "Frames/s vs iterations", "Fig. 5.9: frames/s against the number of iterations",
           "iterations", measure_iterations, draw_fig5_9, size=(10, 4)),
    Figure("fig5_10", "Where a frame's time goes", "Fig. 5.10: share of read-back, correction and volume",
           "opencl", measure_opencl, draw_fig5_10, size=(10, 4)),
    Figure("where", "Where the volume went", "not in the thesis", "methods", measure_methods, draw_where),
    Figure("truth", "Shape against truth", "not in the thesis", "methods", measure_methods, draw_truth,
           size=(8, 4)),
    Figure("accuracy", "Time to accuracy", "not in the thesis (Fig. 5.8 redone at equal accuracy)", "accuracy",
           measure_accuracy, draw_accuracy, size=(7, 4.5)),
]


# ---- environment, JSON, Markdown ----------------------------------------------------------------------
def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def environment(devices, opencl: list) -> dict:
    """Where and with what the run was made: machine, Warp / OpenCL devices, versions, wvp commit."""
    from importlib import metadata

    import warp as wp

    from ...runtime import init_warp

    init_warp()
    versions = {}
    for dist in ("wvp", "warp-lang", "numpy", "usd-core", "pyopencl", "pocl-binary-distribution", "matplotlib",
                 "pillow"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    if versions["wvp"] is None:  # run from a source tree that is not installed: the tree's own version
        from ...version import __version__ as tree_version

        versions["wvp"] = tree_version
    root = Path(__file__).resolve().parent.parent.parent
    commit, dirty = None, None
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                check=True, timeout=10).stdout.strip() or None
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, check=True, timeout=10).stdout
        dirty = bool(status.strip())
    names = {d: (wp.get_device(d).name if d.startswith("cuda") else f"{_cpu_name()} (Warp CPU)") for d in devices}
    return {"date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": platform.node(), "cpu": _cpu_name(),
            "cores": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
            "warp_devices": names, "opencl_devices": opencl, "versions": versions, "commit": commit,
            "dirty": dirty}


def _strict(value):
    """``value`` with non-finite floats as None (strict JSON) and NumPy scalars as Python numbers."""
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def fmt(value, kind: str = "e") -> str:
    """A report number: ``e`` scientific (errors, distances), ``f`` frames/s, ``ms`` seconds as ms."""
    if value is None:
        return "–"
    if kind == "f":
        return f"{value:,.1f}"
    if kind == "ms":
        return f"{1e3 * value:.3f}"
    return f"{value:.2e}"


def _table(header, rows) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + [
        "| " + " | ".join(str(c) for c in row) + " |" for row in rows]


def _md_section(fig: Figure, report: dict) -> list[str]:
    """The Markdown of one figure: title, picture, what the thesis showed, the numbers drawn."""
    entry = next(f for f in report["figures"] if f["key"] == fig.key)
    lines = [f"## {fig.title} (`{fig.key}`)", "", f"Thesis: {fig.thesis}.", ""]
    if entry["status"] != "done":
        return [*lines, f"**Not produced**: {entry['reason']}.", ""]
    lines += [f"![{fig.title}]({entry['file']})", ""]
    data = report["data"][fig.data]
    if fig.data == "methods":
        dev = data["rows"][0]["device"]
        if fig.key == "fig5_2":
            devs = list(dict.fromkeys(r["device"] for r in data["rows"] if "fps" in r))
            rows = [[s["scene"]] + [fmt((_lookup(data["rows"], scene=s["scene"], method=m, device=d) or {})
                                        .get("fps"), "f") for d in devs for m in data["methods"][1:]]
                    for s in data["scenes"]]
            lines += _table(["scene"] + [f"{m} ({d})" for d in devs for m in data["methods"][1:]], rows)
        else:
            col = {"fig5_1": "error", "where": "far_rms", "truth": "truth_rms"}[fig.key]
            scenes = [s for s in data["scenes"] if (fig.key != "where" or s["deforming_points"] < s["points"])
                      and (fig.key != "truth" or s["motion"] == "bend")]
            rows = [[s["scene"]] + [fmt((_lookup(data["rows"], scene=s["scene"], method=m, device=dev) or {})
                                        .get(col)) for m in data["methods"]] for s in scenes]
            lines += _table(["scene"] + data["methods"], rows)
            if fig.key == "truth":
                def get(scene, m, key, dev=dev):
                    return (_lookup(data["rows"], scene=scene, method=m, device=dev) or {}).get(key)

                rows = [[s["scene"]] + [f"{get(s['scene'], m, 'truth_rms') - get(s['scene'], 'input', 'truth_rms'):+.1e}"
                                        for m in data["methods"][1:]] for s in scenes]
                lines += ["", "RMS distance minus the input's (> 0: the method moved the shape away from the truth):",
                          "", *_table(["scene"] + data["methods"][1:], rows)]
                rows = [[s["scene"]] + [fmt(get(s["scene"], m, "truth_max")) for m in data["methods"]] for s in scenes]
                lines += ["", "Largest distance to the analytic bend:", "", *_table(["scene"] + data["methods"], rows)]
            if fig.key == "fig5_1":
                rows = [[s["scene"]] + [fmt((_lookup(data["rows"], scene=s["scene"], method=m, device=dev) or {})
                                            .get("iterations"), "f") for m in data["methods"][1:]]
                        for s in data["scenes"]]
                lines += ["", "Mean iterations per frame:", "", *_table(["scene"] + data["methods"][1:], rows)]
    elif fig.data == "volume_vs_correction":
        rows = [[r["model"], r["points"], r["device"], fmt(r["volume"], "ms")]
                + [fmt(r[c], "ms") for c in data["corrections"]] for r in data["rows"]]
        lines += _table(["model", "points", "device", "volume ms/frame"] + [f"{c} ms/frame" for c in
                                                                           data["corrections"]], rows)
    elif fig.data in ("opencl", "accuracy"):
        if fig.key == "fig5_10":
            for path, stages in (("thesis", STAGES_THESIS), ("improved", STAGES_OTHER)):
                rows = [[r["model"], r["path"], r["device"]] + [f"{100 * v:.0f} %" for v in stage_shares(r).values()]
                        for r in data["records"] if r.get("timings") and r["path"] == path]
                if rows:
                    lines += ["", *_table(["model", "path", "device", *stages], rows)]
        else:
            rows = [[r["model"], r["vertices"], r["path"], r["device_label"], fmt(r.get("fps"), "f"),
                     fmt(r.get("max_rel_error"))] + ([("yes" if r["reached"] else "**no**")]
                                                      if fig.data == "accuracy" else [])
                    for r in data["records"]]
            lines += _table(["model", "points", "path", "device", "frames/s", "worst error"]
                            + (["≤ 1e-6"] if fig.data == "accuracy" else []), rows)
        if data["records"]:
            lines += ["", f"Command: `{data['records'][0]['argv']}`."]
    elif fig.data == "clusters" and fig.key == "fig5_5":
        lines += ["The same runs as Fig. 5.4: its table holds the numbers (frames/s and worst shell error)."]
    elif fig.data == "clusters":
        lines += [(f"{data['model']}, {data['points']:,} points, {data['frames']} frames; local S=0, no "
                   "influence; wvp mode's joint solve, paper mode's per-cluster step (Eq. 4.2)."), ""]
        rows = [[r["device"], r["mode"], r["clusters"], f"{r['cluster_seconds']:.3f}", fmt(r["seconds_per_frame"], "ms"),
                 fmt(r["fps"], "f"), fmt(r["shell_error"]), f"{r['iterations']:.2f}"] for r in data["rows"]]
        rows += [[r["device"], r["mode"], data["reference_label"], "–", fmt(r["seconds_per_frame"], "ms"),
                  fmt(r["fps"], "f"), "–", "–"] for r in data["reference"]]
        lines += _table(["device", "mode", "clusters", "clustering s", "ms/frame", "frames/s", "worst shell error",
                         "mean iterations"], rows)
    elif fig.data == "local":
        dev = data["rows"][0]["device"]
        lines += [("Paper mode has only Eq. 4.2's per-cluster step (the joint solve is wvp mode's): its local rows "
                   "run `solver=\"cluster\"`, so its per-cluster and joint rows are the same computation."), ""]
        for m in data["models"]:
            lines += ["", f"{m['model']}: {m['points']:,} points, {m['clusters']} clusters, {m['frames']} frames.", ""]
            rows = []
            for v in data["variants"]:
                for mode in data["modes"]:
                    r = _lookup(data["rows"], model=m["model"], device=dev, variant=v, mode=mode)
                    if fig.key == "fig5_6":
                        rows.append([v, mode, fmt(r["shell_error"]), fmt(r["cluster_error"]), fmt(r["far_motion"]),
                                     fmt(r["seam"]), f"{r['iterations']:.2f}"])
                    else:
                        rows.append([v, mode] + [fmt((_lookup(data["rows"], model=m["model"], device=d, variant=v,
                                                              mode=mode) or {}).get("fps"), "f")
                                                 for d in dict.fromkeys(x["device"] for x in data["rows"])])
            if fig.key == "fig5_6":
                lines += _table(["variant", "mode", "shell error", "cluster error", "far motion (radii)",
                                 "seam (radii)", "mean iterations"], rows)
            else:
                lines += _table(["variant", "mode"] + [f"frames/s ({d})" for d in
                                                       dict.fromkeys(x["device"] for x in data["rows"])], rows)
    elif fig.data == "iterations":
        rows = [[r["device"], r["method"], r["iterations"], fmt(r["fps"], "f"), f"{r['iterations_mean']:.2f}",
                 fmt(r["error"])] for r in data["rows"]]
        lines += _table(["device", "method", "iterations", "frames/s", "mean iterations", "worst error"], rows)
    return [*lines, ""]


def write_markdown(report: dict, path: Path, command: str) -> None:
    env = report["environment"]
    lines = [
        "# wvp bench thesis", "",
        f"Profile `{report['profile']['name']}`; command `{command}`.", "",
        f"- commit {env['commit'] or 'unknown'}" + (" (with local changes)" if env["dirty"] else ""),
        f"- {env['date']} on {env['host']}: {env['cpu']}, {env['cores']} cores; Python {env['python']}",
        "- Warp devices: " + ", ".join(f"`{d}` {n}" for d, n in env["warp_devices"].items()),
        "- OpenCL devices: " + (", ".join(f"`{d['device']}` {d['name']} ({d['type']})"
                                         for d in env["opencl_devices"]) or "none"),
        "- versions: " + ", ".join(f"{k} {v}" for k, v in env["versions"].items() if v), "",
        ("Frames/s include upload, setup, iterations and download of the points, never rendering (the "
         "thesis's frames/s included rendering on a GTX 560). Relative volume errors are |V − V0| / |V0| of "
         "the worst frame."), "",
        "## Scenes", "",
        *_table(["scene", "model", "points", "triangles", "frames", "deforming points", "motion"],
                [[s["scene"], s["model"], s["points"], s["triangles"], s["frames"], s["deforming_points"],
                  s["description"]] for s in report["data"]["methods"]["scenes"]]), "",
    ]
    for fig in FIGURES:
        lines += _md_section(fig, report)
    lines += ["## Rendered strips (`wvp preview`): input | corrected | displacement", "",
              ("Each Table 5.1 scene corrected by `wvp correct` at its defaults (global, wvp mode), at the time "
               "code where a point moved most."), ""]
    previews = report["data"].get("previews")
    if previews is None:
        lines += [f"**Not produced**: {report['previews_reason']}.", ""]
    else:
        for r in previews["rows"]:
            lines += [f"### {r['scene']}", "", f"![{r['scene']}]({r['file']})", ""]
    path.write_text("\n".join(lines), encoding="utf-8")


def draw_figures(report: dict, out: Path) -> None:
    """Draw every produced figure of ``report`` (the dict read back from report.json) into ``out``."""
    Figure_, Canvas = _matplotlib()
    for fig in FIGURES:
        entry = next(f for f in report["figures"] if f["key"] == fig.key)
        if entry["status"] != "done":
            continue
        mfig = Figure_(figsize=fig.size, dpi=80)
        fig.draw(mfig, report["data"][fig.data])
        mfig.tight_layout()
        tmp = out / f".{entry['file']}.tmp.png"
        Canvas(mfig).print_png(str(tmp))
        shrink_png(tmp)
        os.replace(tmp, out / entry["file"])


# ---- the run --------------------------------------------------------------------------------------------
def run_thesis(out, *, profile: str = "full", devices=None, opencl_devices: str = "all", preview: bool = True,
               command: str = "", log=None) -> dict:
    """Run every available section (module docstring) and write ``out``/report.json, report.md and the
    PNGs. Returns the report dict (as written to report.json)."""
    import warp as wp

    from ...runtime import init_warp

    _matplotlib()  # fail before the work when the extra is missing
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    init_warp()
    if devices is None:
        devices = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
    from ...opencl import select_devices

    try:
        from ...opencl import devices as opencl_list

        opencl = select_devices(opencl_list(), opencl_devices)
    except (ImportError, RuntimeError):
        opencl = []
    t0 = time.perf_counter()
    say = log or (lambda msg: print(f"wvp bench thesis: {time.perf_counter() - t0:6.1f} s  {msg}",
                                    file=sys.stderr, flush=True))
    ctx = _Context(PROFILES[profile], out, list(devices), opencl_devices, say)
    data, figures = {}, []
    for fig in FIGURES:
        if fig.measure is None:
            figures.append({"key": fig.key, "title": fig.title, "status": "not-produced", "reason": fig.reason})
            continue
        if fig.data not in data:
            data[fig.data] = fig.measure(ctx)
        paths = {r["path"] for r in data[fig.data].get("records", ()) if r.get("fps")}
        ok = fig.data not in ("opencl", "accuracy") or bool(paths - {"warp"})
        figures.append({"key": fig.key, "title": fig.title, "file": f"{fig.key}.png", "data": fig.data,
                        "status": "done" if ok else "not-produced",
                        **({} if ok else {"reason": "no OpenCL device ran (pip install 'wvp[opencl]' and pocl)"})})
    report = {"schema": SCHEMA, "profile": asdict(PROFILES[profile]), "command": command,
              "environment": environment(devices, opencl), "figures": figures, "data": data}
    if preview:
        try:
            data["previews"] = measure_previews(ctx)
        except ImportError as exc:
            report["previews_reason"] = str(exc)
    else:
        report["previews_reason"] = "--no-preview"
    report["seconds"] = time.perf_counter() - t0
    report = _strict(report)
    tmp = out / ".report.json.tmp"
    tmp.write_text(json.dumps(report, indent=1, allow_nan=False), encoding="utf-8")
    os.replace(tmp, out / "report.json")
    report = json.loads((out / "report.json").read_text(encoding="utf-8"))  # the figures draw what was written
    draw_figures(report, out)
    write_markdown(report, out / "report.md", command)
    say(f"wrote {out / 'report.md'}, {out / 'report.json'} and {sum(f['status'] == 'done' for f in figures)} "
        f"figures in {report['seconds']:.0f} s")
    return report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wvp bench thesis",
        description="The thesis's Chapter 5 redone with wvp's own numbers: DIR/report.md, DIR/report.json and "
        "one PNG per figure (needs matplotlib: wvp[plot]; the rendered strips need Pillow: wvp[preview]).")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true",
                      help="8 frames a scene, one timed call, MD for Fig. 5.9: under 5 minutes on 2 CPU cores "
                      "(default: the full run, 24 frames a scene, 32 a timing, best of 3)")
    size.add_argument("--smoke", action="store_true",
                      help="tiny meshes and 3 frames: checks the machinery in seconds; not the thesis's numbers")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for report.md, report.json and the PNGs")
    p.add_argument("--devices", default=None, metavar="LIST",
                   help="comma list of Warp devices (default: cpu, and cuda:0 when present)")
    p.add_argument("--opencl-devices", default="all", metavar="LIST",
                   help="'all', 'none', or a comma list of opencl:P:D and device types (cpu, gpu) (default: all)")
    p.add_argument("--no-preview", action="store_true",
                   help="leave out the rendered strips (default: a strip per Table 5.1 scene)")
    return p


def main(argv=None) -> int:
    """``wvp bench thesis …``; returns the exit status (1 with one line when matplotlib is missing)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "thesis":
        argv = argv[1:]
    args = build_parser().parse_args(argv)
    profile = "quick" if args.quick else "smoke" if args.smoke else "full"
    devices = [d.strip() for d in args.devices.split(",") if d.strip()] if args.devices else None
    try:
        run_thesis(args.out, profile=profile, devices=devices, opencl_devices=args.opencl_devices,
                   preview=not args.no_preview, command="wvp bench thesis " + " ".join(argv))
    except ImportError as exc:
        print(f"wvp bench thesis: error: {exc}", file=sys.stderr)
        return 1
    return 0

