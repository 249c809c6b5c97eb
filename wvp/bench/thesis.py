"""``wvp bench thesis``: the thesis's Chapter 5 redone with wvp's own numbers, as a report with figures.

    wvp bench thesis [--quick | --smoke] --out DIR [--devices cpu,cuda:0] [--opencl-devices all] [--no-preview]

writes ``DIR/report.md``, ``DIR/report.json`` (schema ``wvp.bench.thesis/1``) and one PNG per figure.
Every figure is drawn from the data in ``report.json`` (the JSON is written first and the figures are
drawn from it), so the pictures, the Markdown tables and the JSON say the same thing.

The scenes are :data:`wvp.scenes.SCENES` (the thesis's models of Tables 5.1–5.2 with their motions). The
sections, in :data:`FIGURES` order:

- ``fig5_1`` / ``fig5_2``: worst relative volume error and frames/s per scene for the input and every
  method of the package (global and deformation; paper and wvp mode; rest and previous (P2P) DG
  references; the strain/direct option), at the package defaults (``iterations=8``, ``tolerance=1e-7``);
- ``fig5_3``: time of a volume computation against a whole correction, per model;
- ``fig5_8`` / ``fig5_10``: ``wvp bench opencl`` (the thesis design, the improved OpenCL path and Warp,
  paper mode, 3 fixed steps) over LD–UHD, and the share of each stage of a frame;
- ``fig5_9``: frames/s and the error reached against the number of iterations;
- ``where``: motion away from the deforming region per method (volume put back where nothing deformed);
- ``truth``: RMS and largest distance to the volume-exact analytic bend (``wvp.scenes.analytic_bend``);
- ``accuracy``: frames/s to a relative volume error ≤ 1e-6 per backend and mesh size (``wvp bench
  opencl --mode wvp --tolerance 1e-6 --iterations 16``; the thesis design in its own paper mode);
- ``previews``: a rendered strip per Table 5.1 scene, input | corrected | displacement (``wvp preview``).

Figs. 5.4–5.7 (clusters and the local method) need the local method of the thesis's Ch. 4, which the
package does not have yet: they are listed in :data:`FIGURES` without a builder, and the report says so.
Adding one is one entry there: a function ``(ctx) -> dict`` that measures, and one ``(ax, data)`` that draws.

Frames/s here never include rendering (the thesis's do); upload, setup, iterations and download do.
A benchmark: it measures and reports, it never asserts.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["FIGURES", "METHODS", "PROFILES", "Profile", "main", "run_thesis"]

SCHEMA = "wvp.bench.thesis/1"


@dataclass(frozen=True)
class Profile:
    """How much work a run does. ``frames``: frames per scene (quality and frames/s); ``timing_frames``:
    frames per model in the OpenCL / time-to-accuracy / iteration sweeps; ``repeat``: timed calls, the
    fastest counts; ``sizes``: the ``wvp bench opencl`` models; ``sweep_model``: the model of Fig. 5.9;
    ``resolution``: replace every model's resolution (``{"cylinder": (s, r), "sphere": (s, r)}``), for
    the smoke run only; ``preview_size``: pixels of one preview panel."""

    name: str
    frames: int
    timing_frames: int
    repeat: int
    iterations: tuple[int, ...]
    sizes: str = "LD,MD,HD,UHD"
    sweep_model: str = "HD"
    resolution: dict | None = None
    preview_size: tuple[int, int] = (240, 180)


PROFILES = {
    "full": Profile("full", frames=24, timing_frames=32, repeat=3, iterations=(1, 2, 3, 4, 6, 8, 12, 16)),
    "quick": Profile("quick", frames=8, timing_frames=8, repeat=1, iterations=(1, 2, 4, 8), sweep_model="MD"),
    "smoke": Profile("smoke", frames=3, timing_frames=3, repeat=1, iterations=(1, 3), sizes="12x16,16x24",
                     sweep_model="LD", resolution={"cylinder": (12, 24), "sphere": (12, 10)},
                     preview_size=(64, 48)),
}


@dataclass(frozen=True)
class Method:
    """One configuration of :func:`wvp.correct_points` (``options``), shown as ``label``."""

    label: str
    options: dict = field(default_factory=dict)


#: Every method of the package, as Figs. 5.1–5.2 compare them (the thesis: input, normals, DG rest, DG P2P).
METHODS = [
    Method("global · paper", {"method": "global", "mode": "paper"}),
    Method("global · wvp", {"method": "global", "mode": "wvp"}),
    Method("DG rest · paper", {"method": "deformation", "mode": "paper", "reference": "rest"}),
    Method("DG rest · wvp", {"method": "deformation", "mode": "wvp", "reference": "rest"}),
    Method("DG P2P · paper", {"method": "deformation", "mode": "paper", "reference": "previous"}),
    Method("DG P2P · wvp", {"method": "deformation", "mode": "wvp", "reference": "previous"}),
    Method("DG rest · wvp · strain/direct", {"method": "deformation", "mode": "wvp", "reference": "rest",
                                              "deformation_measure": "strain", "deformation_weighting": "direct"}),
]

#: Scenes of Table 5.1 (one per model and motion): the quality figures' previews.
TABLE_5_1 = ("multi", "cylinder1", "sphere", "cylinder2")

ACCURACY = 1e-6  # the time-to-accuracy target: worst relative volume error


# ---- the run context --------------------------------------------------------------------------------
class _Context:
    """What the sections share: the profile, the output folder, devices, built scenes, progress."""

    def __init__(self, profile: Profile, out: Path, devices, opencl_devices: str, log):
        self.profile, self.out, self.devices, self.opencl_devices, self.log = profile, out, devices, opencl_devices, log
        self._scenes: dict = {}
        self._topologies: dict = {}

    def scene(self, name: str):
        """``(SceneData, Topology)`` of scene ``name`` at this profile's frames and resolution (cached)."""
        from .. import scenes
        from ..mesh import Topology

        if name not in self._scenes:
            shape = scenes.THESIS_MODELS[scenes.SCENES[name].model][0]
            res = None if self.profile.resolution is None else self.profile.resolution[shape]
            data = scenes.build_scene(name, frames=self.profile.frames, resolution=res)
            key = (scenes.SCENES[name].model, res)
            if key not in self._topologies:
                self._topologies[key] = Topology.from_faces(data.face_vertex_counts, data.face_vertex_indices)
            self._scenes[name] = (data, self._topologies[key])
        return self._scenes[name]

    def model_scene(self, model: str) -> str:
        """The first scene of ``model`` (its bend where it has one)."""
        from .. import scenes

        return next(n for n, s in scenes.SCENES.items() if s.model == model)


def _best_seconds(call, repeat: int) -> tuple[float, object]:
    """``(fastest seconds, last result)`` of ``repeat`` calls of ``call()``, after one warm-up call."""
    call()
    best, result = math.inf, None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        result = call()
        best = min(best, time.perf_counter() - t0)
    return best, result


def _rms(a, b, rows=None) -> float:
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if rows is not None:
        d = d[:, rows]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=-1)))) if d.size else math.nan


def _largest(a, b, rows=None) -> float:
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if rows is not None:
        d = d[:, rows]
    return float(np.sqrt(np.sum(d * d, axis=-1)).max()) if d.size else math.nan


# ---- sections: measure --------------------------------------------------------------------------------
def measure_methods(ctx: _Context) -> dict:
    """Figs. 5.1, 5.2, where the volume went and shape against truth: every scene × method on each Warp
    device (quality from the first device; frames/s from each)."""
    from .. import correct_points, scenes

    rows = []
    for name in scenes.SCENES:
        data, topo = ctx.scene(name)
        ctx.log(f"methods: {name} ({len(data.rest)} points, {len(data.frames)} frames)")
        outside = ~data.deforming
        before = None
        for dev_index, dev in enumerate(ctx.devices):
            for m in METHODS:
                seconds, res = _best_seconds(
                    lambda m=m, dev=dev: correct_points(data.frames, topo, device=dev, **m.options),  # noqa: B023
                    ctx.profile.repeat)
                row = {"scene": name, "device": dev, "method": m.label, "seconds": seconds,
                       "fps": len(data.frames) / seconds}
                if dev_index == 0:
                    before = float(res.relative_error_before.max())
                    row.update(
                        error=float(res.relative_error.max()), iterations=float(res.iterations[1:].mean()),
                        far_rms=_rms(res.points, data.frames, outside) if outside.any() else None,
                        far_max=_largest(res.points, data.frames, outside) if outside.any() else None,
                        truth_rms=None if data.truth is None else _rms(res.points, data.truth),
                        truth_max=None if data.truth is None else _largest(res.points, data.truth))
                rows.append(row)
        inputs = {"scene": name, "device": ctx.devices[0], "method": "input", "error": before,
                  "far_rms": 0.0 if outside.any() else None, "far_max": 0.0 if outside.any() else None,
                  "truth_rms": None if data.truth is None else _rms(data.frames, data.truth),
                  "truth_max": None if data.truth is None else _largest(data.frames, data.truth)}
        rows.insert(len(rows) - len(METHODS) * len(ctx.devices), inputs)
    scene_rows = []
    for name, sc in scenes.SCENES.items():
        data, topo = ctx.scene(name)
        scene_rows.append({"scene": name, "model": sc.model, "motion": sc.motion, "points": len(data.rest),
                           "triangles": int(topo.triangle_count), "frames": len(data.frames),
                           "deforming_points": int(data.deforming.sum()), "description": sc.description})
    return {"scenes": scene_rows, "rows": rows, "methods": ["input"] + [m.label for m in METHODS],
            "settings": "package defaults: iterations 8, tolerance 1e-7"}


def measure_volume_vs_correction(ctx: _Context) -> dict:
    """Fig. 5.3: seconds per frame of a volume computation (:func:`wvp.signed_volume`, every frame in one
    call) and of a whole correction (``global · wvp`` and ``DG rest · wvp`` at the defaults), per model."""
    import wvp

    from .. import scenes

    rows = []
    for model in scenes.THESIS_MODELS:
        if model == "cylinder2":
            continue  # the same mesh as HD
        data, topo = ctx.scene(ctx.model_scene(model))
        for dev in ctx.devices:
            ctx.log(f"volume vs correction: {model} on {dev}")
            frames = len(data.frames)
            t_vol, _ = _best_seconds(lambda d=data, t=topo, dev=dev: wvp.signed_volume(d.frames, t, device=dev),
                                     ctx.profile.repeat)
            row = {"model": model, "points": len(data.rest), "device": dev, "volume": t_vol / frames}
            for m in (METHODS[1], METHODS[3]):
                t_cor, _ = _best_seconds(
                    lambda d=data, t=topo, dev=dev, m=m: wvp.correct_points(d.frames, t, device=dev, **m.options),
                    ctx.profile.repeat)
                row[m.label] = t_cor / frames
            rows.append(row)
    return {"rows": rows, "corrections": [METHODS[1].label, METHODS[3].label]}


def _bench_opencl(ctx: _Context, extra: list[str]) -> list[dict]:
    """Records of ``wvp bench opencl`` (:mod:`wvp.bench.opencl`) on this profile's sizes and devices."""
    from .opencl import run

    warp = ",".join(ctx.devices) if ctx.devices else "none"
    argv = ["--sizes", ctx.profile.sizes, "--frames", str(ctx.profile.timing_frames), "--repeat",
            str(ctx.profile.repeat), "--warp-devices", warp, "--opencl-devices", ctx.opencl_devices, *extra]
    path = ctx.out / f".bench-opencl-{os.getpid()}.json"
    log = io.StringIO()
    try:
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            status = run([*argv, "--json", str(path)])
        if status != 0 or not path.exists():
            ctx.log(f"wvp bench opencl {' '.join(argv)}: nothing ran ({log.getvalue().strip()[-200:]})")
            return []
        records = json.loads(path.read_text())["records"]
    finally:
        path.unlink(missing_ok=True)
    for rec in records:
        rec["argv"] = "wvp bench opencl " + " ".join(argv)
    return records


def measure_opencl(ctx: _Context) -> dict:
    """Figs. 5.8 and 5.10: ``wvp bench opencl`` at its defaults (paper mode, 3 fixed steps) over LD–UHD."""
    ctx.log(f"wvp bench opencl over {ctx.profile.sizes}")
    records = _bench_opencl(ctx, ["--iterations", "3"])
    return {"records": records, "settings": "paper mode, global, 3 steps per frame, tolerance 0"}


def measure_accuracy(ctx: _Context) -> dict:
    """Time to accuracy: frames/s of each backend with the stop test at 1e-6 (at most 16 steps), and
    whether every frame ended ≤ 1e-6 (float64 host volumes, the same yardstick for every path)."""
    ctx.log(f"time to accuracy over {ctx.profile.sizes}")
    records = _bench_opencl(ctx, ["--mode", "wvp", "--tolerance", f"{ACCURACY:g}", "--iterations", "16"])
    for rec in records:
        rec["reached"] = rec.get("max_rel_error") is not None and rec["max_rel_error"] <= ACCURACY
    return {"records": records, "target": ACCURACY,
            "settings": "wvp mode (the thesis design: paper), stop at 1e-6, at most 16 steps"}


def measure_iterations(ctx: _Context) -> dict:
    """Fig. 5.9: frames/s and worst error against the iteration budget, tolerance 0 (every step runs,
    but wvp mode still stops a frame whose error stopped falling: the mean iterations say so)."""
    from .. import correct_points

    name = ctx.model_scene(ctx.profile.sweep_model)
    data, topo = ctx.scene(name)
    rows = []
    for dev in ctx.devices:
        for m in (METHODS[0], METHODS[1], METHODS[3]):
            ctx.log(f"iterations: {m.label} on {dev}")
            for k in ctx.profile.iterations:
                seconds, res = _best_seconds(
                    lambda m=m, dev=dev, k=k: correct_points(data.frames, topo, device=dev, iterations=k,
                                                             tolerance=0.0, **m.options), ctx.profile.repeat)
                rows.append({"device": dev, "method": m.label, "iterations": k, "fps": len(data.frames) / seconds,
                             "iterations_mean": float(res.iterations[1:].mean()),
                             "error": float(res.relative_error.max())})
    return {"scene": name, "points": len(data.rest), "frames": len(data.frames), "rows": rows}


def measure_previews(ctx: _Context) -> dict:
    """A strip per Table 5.1 scene: the scene written as a point cache, ``wvp correct`` (defaults) and
    ``wvp preview`` of input | corrected | displacement. The USD files live in a temporary folder, removed
    afterwards: only the PNGs stay in the output folder."""
    import tempfile

    from .. import pipeline, scenes
    from ..preview import render_strip

    rows = []
    with tempfile.TemporaryDirectory(prefix="wvp-thesis-") as tmp:
        for name, sc in scenes.SCENES.items():
            if sc.model not in TABLE_5_1:
                continue
            ctx.log(f"preview: {name}")
            shape = scenes.THESIS_MODELS[sc.model][0]
            res = None if ctx.profile.resolution is None else ctx.profile.resolution[shape]
            src = scenes.write_scene(name, Path(tmp) / f"{name}.usdc", frames=ctx.profile.frames, resolution=res)
            fixed = Path(tmp) / "corrected" / f"{name}.usda"
            pipeline.correct_stage(src, fixed, device=ctx.devices[0])
            png = render_strip(src, fixed, ctx.out / f"preview_{name}.png", width=ctx.profile.preview_size[0],
                               height=ctx.profile.preview_size[1], device=ctx.devices[0])
            shrink_png(png)
            rows.append({"scene": name, "file": png.name})
    return {"rows": rows}


# ---- sections: draw --------------------------------------------------------------------------------
_FLOOR = 1e-12  # an error of exactly 0 drawn on a log axis


def _color(label: str) -> str:
    """One colour per method in every figure (the input first, then :data:`METHODS` in order)."""
    labels = ["input"] + [m.label for m in METHODS]
    return f"C{labels.index(label) % 10}" if label in labels else "k"


def _legend(ax):
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.0, 1.0))


def _grouped_bars(ax, groups, series, value, *, log=True, ylabel=""):
    """Bars ``value(group, series)`` (None: not drawn), one cluster per group, a colour per series."""
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(groups))
    for k, s in enumerate(series):
        vals = [value(g, s) for g in groups]
        ys = [max(v, _FLOOR) if (v is not None and log) else (v if v is not None else 0.0) for v in vals]
        mask = np.array([v is not None for v in vals], dtype=bool)
        ax.bar(x[mask] + (k - (len(series) - 1) / 2) * width, np.asarray(ys)[mask], width, label=s,
               color=_color(s))
    ax.set_xticks(x)
    ax.set_xticklabels(groups, rotation=30, ha="right", fontsize=7)
    if log:
        ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)


def _model_axis(ax, records):
    """A log x axis of points, ticked at the models of ``records`` by name."""
    ticks = {r["vertices"]: r["model"] for r in records}
    ax.set_xscale("log")
    ax.set_xticks(sorted(ticks))
    ax.set_xticklabels([f"{ticks[v]}\n{v:,}" for v in sorted(ticks)], fontsize=7)
    ax.minorticks_off()
    ax.set_xlabel("model (points)")


def _lookup(rows, **keys):
    for r in rows:
        if all(r.get(k) == v for k, v in keys.items()):
            return r
    return None


def draw_fig5_1(fig, data):
    ax = fig.subplots()
    rows, dev = data["rows"], data["rows"][0]["device"]
    groups = [s["scene"] for s in data["scenes"]]
    _grouped_bars(ax, groups, data["methods"],
                  lambda g, s: (_lookup(rows, scene=g, method=s, device=dev) or {}).get("error"),
                  ylabel="worst relative volume error")
    ax.axhline(1e-4, color="k", lw=0.6, ls=":")
    ax.set_title("Fig. 5.1: volume error per scene (dotted: the thesis's axis floor, 1e-4)", fontsize=9)
    _legend(ax)


def draw_fig5_2(fig, data):
    devices = sorted({r["device"] for r in data["rows"]}, key=[r["device"] for r in data["rows"]].index)
    axes = fig.subplots(len(devices), 1, squeeze=False)[:, 0]
    groups = [s["scene"] for s in data["scenes"]]
    for ax, dev in zip(axes, devices):
        _grouped_bars(ax, groups, data["methods"][1:],
                      lambda g, s, dev=dev: (_lookup(data["rows"], scene=g, method=s, device=dev) or {}).get("fps"),
                      ylabel=f"frames/s ({dev})")
    axes[0].set_title("Fig. 5.2: frames/s per scene and method (no rendering)", fontsize=9)
    _legend(axes[0])


def draw_fig5_3(fig, data):
    ax = fig.subplots()
    for dev in dict.fromkeys(r["device"] for r in data["rows"]):
        rows = sorted((r for r in data["rows"] if r["device"] == dev), key=lambda r: r["points"])
        pts = [r["points"] for r in rows]
        ax.plot(pts, [1e3 * r["volume"] for r in rows], "o-", label=f"volume ({dev})")
        for label in data["corrections"]:
            ax.plot(pts, [1e3 * r[label] for r in rows], "s--", label=f"correction {label} ({dev})")
    _model_axis(ax, [{"vertices": r["points"], "model": r["model"]} for r in data["rows"]])
    ax.set_yscale("log")
    ax.set_ylabel("ms per frame")
    ax.set_title("Fig. 5.3: volume computation vs whole correction", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)


def _path_label(rec) -> str:
    return f"{rec['path']} · {rec['device_label'] if rec['path'] != 'warp' else rec['device']}"


def draw_fig5_8(fig, data):
    ax = fig.subplots()
    recs = [r for r in data["records"] if r.get("fps")]
    for label in dict.fromkeys(_path_label(r) for r in recs):
        rows = sorted((r for r in recs if _path_label(r) == label), key=lambda r: r["vertices"])
        ax.plot([r["vertices"] for r in rows], [r["fps"] for r in rows], "o-", label=label[:60])
    _model_axis(ax, recs)
    ax.set_yscale("log")
    ax.set_ylabel("frames/s")
    ax.set_title("Fig. 5.8: thesis OpenCL design vs improved OpenCL vs Warp (paper mode, 3 steps)", fontsize=9)
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)


#: Fig. 5.10's stages: the thesis design's own split of a frame, and the other paths' stages.
STAGES_THESIS = ("upload", "iterate.volume", "iterate.readback", "iterate.host", "iterate.correction", "download")
STAGES_OTHER = ("upload", "setup", "iterate", "download")


def stage_shares(rec) -> dict:
    """Share of each stage of ``rec``'s timings (``wvp bench opencl`` record) in their sum."""
    stages = STAGES_THESIS if rec["path"] == "thesis" else STAGES_OTHER
    t = {s: float(rec.get("timings", {}).get(s, 0.0)) for s in stages}
    total = sum(t.values())
    return {s: (v / total if total > 0 else 0.0) for s, v in t.items()}


def draw_fig5_10(fig, data):
    recs = [r for r in data["records"] if r.get("timings") and r["path"] in ("thesis", "improved")]
    axes = fig.subplots(1, 2, squeeze=False)[0]
    for ax, path, stages in ((axes[0], "thesis", STAGES_THESIS), (axes[1], "improved", STAGES_OTHER)):
        rows = [r for r in recs if r["path"] == path]
        labels = [f"{r['model']}\n{r['device']}" for r in rows]
        bottom = np.zeros(len(rows))
        for s in stages:
            share = np.array([stage_shares(r)[s] for r in rows])
            ax.bar(range(len(rows)), share, bottom=bottom, label=s)
            bottom += share
        ax.set_xticks(range(len(rows)))
        ax.set_xticklabels(labels, fontsize=6)
        ax.set_ylim(0, 1)
        ax.set_title(f"{path} OpenCL path", fontsize=8)
        ax.legend(fontsize=6)
    axes[0].set_ylabel("share of a frame's time")
    fig.suptitle("Fig. 5.10: where a frame's time goes (read-back, correction, volume, …)", fontsize=9)


def draw_fig5_9(fig, data):
    ax, ax2 = fig.subplots(1, 2, squeeze=False)[0]
    for dev in dict.fromkeys(r["device"] for r in data["rows"]):
        for label in dict.fromkeys(r["method"] for r in data["rows"]):
            rows = [r for r in data["rows"] if r["device"] == dev and r["method"] == label]
            ks = [r["iterations"] for r in rows]
            style = "o-" if dev == "cpu" else "s--"
            ax.plot(ks, [r["fps"] for r in rows], style, color=_color(label), label=f"{label} ({dev})")
            ax2.plot(ks, [max(r["error"], _FLOOR) for r in rows], style, color=_color(label),
                     label=f"{label} ({dev})")
    ax.set_xlabel("iterations (budget)")
    ax.set_ylabel("frames/s")
    ax.set_yscale("log")
    ax2.set_xlabel("iterations (budget)")
    ax2.set_ylabel("worst relative volume error")
    ax2.set_yscale("log")
    for a in (ax, ax2):
        a.grid(alpha=0.3)
        a.legend(fontsize=6)
    fig.suptitle(f"Fig. 5.9: frames/s and error vs iterations ({data['scene']}, {data['points']} points)",
                 fontsize=9)


def draw_where(fig, data):
    ax = fig.subplots()
    rows, dev = data["rows"], data["rows"][0]["device"]
    groups = [s["scene"] for s in data["scenes"] if s["deforming_points"] < s["points"]]
    _grouped_bars(ax, groups, data["methods"][1:],
                  lambda g, s: (_lookup(rows, scene=g, method=s, device=dev) or {}).get("far_rms"),
                  ylabel="RMS motion away from the deforming region")
    ax.set_title("Where the volume went: motion of the points the animation did not deform", fontsize=9)
    _legend(ax)


def draw_truth(fig, data):
    ax, ax2 = fig.subplots(1, 2, squeeze=False)[0]
    rows, dev = data["rows"], data["rows"][0]["device"]
    groups = [s["scene"] for s in data["scenes"] if s["motion"] == "bend"]

    def get(g, s, key):
        return (_lookup(rows, scene=g, method=s, device=dev) or {}).get(key)

    _grouped_bars(ax, groups, data["methods"], lambda g, s: get(g, s, "truth_rms"), log=False,
                  ylabel="RMS distance to the analytic bend")
    ax.set_title("RMS distance to the volume-exact arc bend", fontsize=8)

    def change(g, s):
        value, base = get(g, s, "truth_rms"), get(g, "input", "truth_rms")
        return None if value is None or base is None else value - base

    _grouped_bars(ax2, groups, data["methods"][1:], change, log=False,
                  ylabel="Δ RMS against the input (> 0: worse)")
    ax2.axhline(0.0, color="k", lw=0.6)
    ax2.set_title("Change against the uncorrected LBS input", fontsize=8)
    _legend(ax2)
    fig.suptitle("Shape against truth (the arc bend, analytic_bend)", fontsize=9)


def draw_accuracy(fig, data):
    ax = fig.subplots()
    for label in dict.fromkeys(_path_label(r) for r in data["records"]):
        rows = sorted((r for r in data["records"] if _path_label(r) == label and r.get("fps")),
                      key=lambda r: r["vertices"])
        if not rows:
            continue
        (line,) = ax.plot([r["vertices"] for r in rows], [r["fps"] for r in rows], "-", label=label[:60])
        for r in rows:
            ax.plot(r["vertices"], r["fps"], "o", color=line.get_color(),
                    fillstyle="full" if r["reached"] else "none")
    _model_axis(ax, [r for r in data["records"] if r.get("fps")])
    ax.set_yscale("log")
    ax.set_ylabel("frames/s")
    ax.set_title(f"Time to accuracy: frames/s to ≤ {data['target']:g} (hollow: not reached)", fontsize=9)
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)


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


_LOCAL = "needs the thesis's local method (Ch. 4: clusters, issue 13), which wvp does not have yet"

FIGURES = [
    Figure("fig5_1", "Volume error per scene and method", "Fig. 5.1: volume error per model for the input, "
           "normals, DG rest and DG P2P (log axis 1e-1 … 1e-4)", "methods", measure_methods, draw_fig5_1),
    Figure("fig5_2", "Frames/s per scene and method", "Fig. 5.2: frames/s of the same methods, rendering "
           "included (GTX 560)", "methods", measure_methods, draw_fig5_2, size=(10, 6)),
    Figure("fig5_3", "Volume computation vs correction", "Fig. 5.3: time of the volume computation against "
           "the correction", "volume_vs_correction", measure_volume_vs_correction, draw_fig5_3, size=(7, 4.5)),
    Figure("fig5_4", "Time vs clusters", "Fig. 5.4: time against clusters (15 … 120)", "local", reason=_LOCAL),
    Figure("fig5_5", "Frames/s vs clusters", "Fig. 5.5: frames/s against clusters", "local", reason=_LOCAL),
    Figure("fig5_6", "Local variants: volume error", "Fig. 5.6: local variants (14 / 35 clusters, smooth "
           "factor 0 and 2, distance metric) against global DG P2P", "local", reason=_LOCAL),
    Figure("fig5_7", "Local variants: frames/s", "Fig. 5.7: the same variants' frames/s", "local", reason=_LOCAL),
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

    from ..runtime import init_warp

    init_warp()
    versions = {}
    for dist in ("wvp", "warp-lang", "numpy", "usd-core", "pyopencl", "pocl-binary-distribution", "matplotlib",
                 "pillow"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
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
            rows = [[r["model"], r["path"], r["device"]] + [f"{100 * v:.0f} %" for v in stage_shares(r).values()]
                    for r in data["records"] if r.get("timings") and r["path"] == "thesis"]
            lines += _table(["model", "path", "device", *STAGES_THESIS], rows)
        else:
            rows = [[r["model"], r["vertices"], r["path"], r["device_label"], fmt(r.get("fps"), "f"),
                     fmt(r.get("max_rel_error"))] + ([("yes" if r["reached"] else "**no**")]
                                                      if fig.data == "accuracy" else [])
                    for r in data["records"]]
            lines += _table(["model", "points", "path", "device", "frames/s", "worst error"]
                            + (["≤ 1e-6"] if fig.data == "accuracy" else []), rows)
        if data["records"]:
            lines += ["", f"Command: `{data['records'][0]['argv']}`."]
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
         "the worst frame. Figures 5.4–5.7 are not produced: they need the local method (see below)."), "",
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


def _matplotlib():
    from ..plot import _matplotlib as load

    return load(needed_by="wvp bench thesis")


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


def shrink_png(path) -> None:
    """Rewrite the PNG at ``path`` with an adaptive palette of 96 colours (figures and strips a third of
    the size, so a report can be committed). Pillow comes with matplotlib."""
    from PIL import Image

    with Image.open(path) as im:
        small = im.convert("RGB").quantize(colors=96, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)


# ---- the run --------------------------------------------------------------------------------------------
def run_thesis(out, *, profile: str = "full", devices=None, opencl_devices: str = "all", preview: bool = True,
               command: str = "", log=None) -> dict:
    """Run every available section (module docstring) and write ``out``/report.json, report.md and the
    PNGs. Returns the report dict (as written to report.json)."""
    import warp as wp

    from ..runtime import init_warp

    _matplotlib()  # fail before the work when the extra is missing
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    init_warp()
    if devices is None:
        devices = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
    try:
        from ..opencl import devices as opencl_list

        opencl = opencl_list()
    except (ImportError, RuntimeError):
        opencl = []
    if opencl_devices != "all":
        wanted = {d.strip() for d in opencl_devices.split(",")}
        opencl = [d for d in opencl if d["device"] in wanted]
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
                   help="'all' or a comma list of opencl:P:D (default: all)")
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


if __name__ == "__main__":
    sys.exit(main())
