"""The report's figures: one matplotlib drawing function per section, drawn from report.json's data."""

from __future__ import annotations

import numpy as np

from .measures import METHODS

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
    values = sorted(ticks)
    # a tick within 1.5× of the one before is labelled two lines lower, so neighbours do not overlap
    labels = [("\n\n" if k and v < 1.5 * values[k - 1] else "") + f"{ticks[v]}\n{v:,}" for k, v in enumerate(values)]
    ax.set_xscale("log")
    ax.set_xticks(values)
    ax.set_xticklabels(labels, fontsize=7)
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


#: One colour per stage name in both panels of Fig. 5.10 (``upload`` and ``download`` are in both).
STAGE_COLORS = {s: f"C{k}" for k, s in enumerate(dict.fromkeys(STAGES_THESIS + STAGES_OTHER))}


def draw_fig5_10(fig, data):
    recs = [r for r in data["records"] if r.get("timings") and r["path"] in ("thesis", "improved")]
    axes = fig.subplots(1, 2, squeeze=False)[0]
    for ax, path, stages in ((axes[0], "thesis", STAGES_THESIS), (axes[1], "improved", STAGES_OTHER)):
        rows = [r for r in recs if r["path"] == path]
        labels = [f"{r['model']}\n{r['device']}" for r in rows]
        bottom = np.zeros(len(rows))
        for s in stages:
            share = np.array([stage_shares(r)[s] for r in rows])
            ax.bar(range(len(rows)), share, bottom=bottom, label=s, color=STAGE_COLORS[s])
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


def _matplotlib():
    from ...plot import _matplotlib as load

    return load(needed_by="wvp bench thesis")


# ---- the local method (Figs. 5.4–5.7) --------------------------------------------------------------------
_MODE_STYLE = {"paper": ("s--", "C1"), "wvp": ("o-", "C0")}


def draw_fig5_4(fig, data):
    ax, ax2 = fig.subplots(1, 2, squeeze=False)[0]
    for dev in dict.fromkeys(r["device"] for r in data["rows"]):
        for mode, (style, color) in _MODE_STYLE.items():
            rows = [r for r in data["rows"] if r["device"] == dev and r["mode"] == mode]
            if not rows:
                continue
            ks = [r["clusters"] for r in rows]
            label = f"local · {mode} ({dev})"
            ax.plot(ks, [1e3 * r["seconds_per_frame"] for r in rows], style, color=color, label=label)
            ref = _lookup(data["reference"], device=dev, mode=mode)
            ax.axhline(1e3 * ref["seconds_per_frame"], color=color, lw=0.8, ls=":",
                       label=f"{data['reference_label']} · {mode} ({dev})")
            ax2.plot(ks, [r["cluster_seconds"] for r in rows], style, color=color, label=label)
    ax.set_ylabel("ms per corrected frame")
    ax.set_yscale("log")
    ax2.set_ylabel("s to build the clusters (once per shot)")
    _cluster_axes((ax, ax2), data["rows"])
    fig.suptitle(f"Fig. 5.4: time vs clusters ({data['model']}, {data['points']:,} points, "
                 f"{data['frames']} frames; local S=0; wvp: joint solve, paper: per cluster)", fontsize=9)


def _cluster_axes(axes, rows):
    """Figs. 5.4–5.5: a log cluster-count x axis ticked at the swept counts, grid and legend, on each axis."""
    ks = sorted({r["clusters"] for r in rows})
    for a in axes:
        a.set_xlabel("clusters")
        a.set_xscale("log")
        a.set_xticks(ks)
        a.set_xticklabels([str(k) for k in ks])
        a.minorticks_off()
        a.grid(alpha=0.3)
        a.legend(fontsize=6)


def draw_fig5_5(fig, data):
    ax, ax2 = fig.subplots(1, 2, squeeze=False)[0]
    for dev in dict.fromkeys(r["device"] for r in data["rows"]):
        for mode, (style, color) in _MODE_STYLE.items():
            rows = [r for r in data["rows"] if r["device"] == dev and r["mode"] == mode]
            if not rows:
                continue
            ks = [r["clusters"] for r in rows]
            ax.plot(ks, [r["fps"] for r in rows], style, color=color, label=f"local · {mode} ({dev})")
            ref = _lookup(data["reference"], device=dev, mode=mode)
            ax.axhline(ref["fps"], color=color, lw=0.8, ls=":", label=f"{data['reference_label']} · {mode} ({dev})")
            ax2.plot(ks, [max(r["shell_error"], _FLOOR) for r in rows], style, color=color,
                     label=f"local · {mode} ({dev})")
    ax.set_ylabel("frames/s")
    ax.set_yscale("log")
    ax2.set_ylabel("worst relative shell volume error")
    ax2.set_yscale("log")
    ax2.axhline(1e-4, color="k", lw=0.6, ls=":")
    _cluster_axes((ax, ax2), data["rows"])
    fig.suptitle(f"Fig. 5.5: frames/s and error vs clusters ({data['model']}, {data['points']:,} points; "
                 "dotted: global DG P2P)", fontsize=9)


def _variant_bars(ax, data, model, key, dev, *, log=True):
    """Bars of ``key`` per local variant of ``model``: paper and wvp mode side by side."""
    x = np.arange(len(data["variants"]))
    for k, mode in enumerate(data["modes"]):
        vals = [(_lookup(data["rows"], model=model, device=dev, variant=v, mode=mode) or {}).get(key)
                for v in data["variants"]]
        mask = np.array([v is not None for v in vals], dtype=bool)
        ys = np.array([max(v, _FLOOR) if log else v for v in vals if v is not None])
        ax.bar(x[mask] + (k - 0.5) * 0.4, ys, 0.4, label=f"{mode} mode", color=_MODE_STYLE[mode][1])
    ax.set_xticks(x)
    ax.set_xticklabels(data["variants"], rotation=60, ha="right", fontsize=6)
    if log:
        ax.set_yscale("log")
    ax.grid(axis="y", alpha=0.3)
    ax.tick_params(axis="y", labelsize=6)


def draw_fig5_6(fig, data):
    models = data["models"]
    dev = data["rows"][0]["device"]
    metrics = (("shell_error", "worst shell error"), ("far_motion", "far motion (radii)"), ("seam", "seam (radii)"))
    axes = fig.subplots(len(metrics), len(models), squeeze=False)
    for j, m in enumerate(models):
        for i, (key, label) in enumerate(metrics):
            ax = axes[i, j]
            if key == "far_motion" and not m["joint"]:
                ax.text(0.5, 0.5, "no joint: no far region", ha="center", va="center", fontsize=7,
                        transform=ax.transAxes)
                ax.set_xticks([])
                ax.set_yticks([])
            else:
                _variant_bars(ax, data, m["model"], key, dev)
            if key == "shell_error":
                ax.axhline(1e-4, color="k", lw=0.6, ls=":")
                ax.set_title(f"{m['model']} ({m['clusters']} clusters)", fontsize=8)
            if j == 0:
                ax.set_ylabel(label, fontsize=7)
            if i < len(metrics) - 1:
                ax.set_xticklabels([])
    axes[0, 0].legend(fontsize=6)
    fig.suptitle("Fig. 5.6: local variants against global DG P2P (first bar pair): error, motion away from "
                 f"the joint, seam ({dev})", fontsize=9)


def draw_fig5_7(fig, data):
    models = data["models"]
    devices = list(dict.fromkeys(r["device"] for r in data["rows"]))
    axes = fig.subplots(len(devices), len(models), squeeze=False)
    for i, dev in enumerate(devices):
        for j, m in enumerate(models):
            ax = axes[i, j]
            _variant_bars(ax, data, m["model"], "fps", dev)
            if i == 0:
                ax.set_title(f"{m['model']} ({m['clusters']} clusters)", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"frames/s ({dev})", fontsize=7)
            if i < len(devices) - 1:
                ax.set_xticklabels([])
    axes[0, 0].legend(fontsize=6)
    fig.suptitle("Fig. 5.7: frames/s of the local variants and global DG P2P (first bar pair; no rendering)",
                 fontsize=9)
