"""``wvp plot``: volume before, after and target over time, one panel per mesh, from a report's JSON.

Drawn with matplotlib's Agg canvas (no display, no global backend switch); matplotlib is the optional
extra ``wvp[plot]``, imported only here, when a plot is drawn.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

__all__ = ["plot_report", "read_report"]


def _matplotlib(needed_by: str = "wvp plot"):
    """matplotlib's ``(Figure, FigureCanvasAgg)``; ImportError naming ``needed_by`` and the extra if missing."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError(
            f"{needed_by} needs matplotlib: pip install 'wvp[plot]' (or pip install matplotlib)"
        ) from None
    return Figure, FigureCanvasAgg


def read_report(path) -> dict:
    """The report JSON at ``path`` (what ``wvp correct --report`` writes). Raises ValueError, one line
    naming the file, when it cannot be read, is not JSON or is not a wvp report (no ``schema`` of the
    form ``wvp.report/N``)."""
    from .pipeline.report import REPORT_SCHEMA

    family = REPORT_SCHEMA.rsplit("/", 1)[0] + "/"
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        reason = exc.strerror or str(exc)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        reason = f"not JSON: {' '.join(str(exc).split())}"
    else:
        if isinstance(data, dict) and str(data.get("schema", "")).startswith(family):
            return data
        reason = f"no \"schema\": \"{REPORT_SCHEMA}\" in it"
    raise ValueError(f"{path}: not a readable wvp report ({reason}; write one with wvp correct --report)")


def plot_report(report, out, *, dpi: int = 100) -> Path:
    """Draw ``report`` (a report JSON path, or its dict) to the PNG ``out``; returns the path.

    One panel per corrected mesh: volume per time code before (red) and after (blue) correction, and the
    rest (target) volume (dashed), with the worst relative error before and after in the title. The PNG
    is written to a temporary name and renamed. Raises ValueError (one line naming the file) for a file
    that is not a readable wvp report (:func:`read_report`) or a report without corrected meshes.
    """
    data = report if isinstance(report, dict) else read_report(report)
    meshes = [m for m in data.get("meshes", []) if m.get("status") == "corrected" and m.get("frames")]
    if not meshes:
        raise ValueError(f"{report if not isinstance(report, dict) else 'report'}: no corrected mesh to plot")
    Figure, FigureCanvasAgg = _matplotlib()
    fig = Figure(figsize=(8.0, 2.6 * len(meshes)), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    for k, mesh in enumerate(meshes):
        ax = fig.add_subplot(len(meshes), 1, k + 1)
        frames = mesh["frames"]

        def column(key, frames=frames):
            return [float("nan") if f.get(key) is None else float(f[key]) for f in frames]

        t = column("time_code")
        ax.plot(t, column("volume_before"), color="#c0392b", label="before")
        ax.plot(t, column("volume_after"), color="#2c6fbb", label="after")
        ax.plot(t, column("volume_target"), color="0.3", linestyle="--", linewidth=1.0, label="target (rest)")
        before = max((abs(e) for e in column("relative_error_before") if not math.isnan(e)), default=math.nan)
        after = max((abs(e) for e in column("relative_error_after") if not math.isnan(e)), default=math.nan)
        ax.set_title(f"{mesh['path']}: worst volume error {before:.2%} -> {after:.1e}", fontsize=9)
        ax.set_xlabel("time code")
        ax.set_ylabel("volume")
        ax.legend(fontsize=8, loc="best")
        ax.grid(alpha=0.3)
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, format="png")
    os.replace(tmp, out)
    return out
