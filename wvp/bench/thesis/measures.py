"""What the report measures: run profiles, the methods compared, and one measuring function per section."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..timing import best_of

SCHEMA = "wvp.bench.thesis/1"


@dataclass(frozen=True)
class Profile:
    """How much work a run does. ``frames``: frames per scene (quality and frames/s); ``timing_frames``:
    frames per model in the OpenCL / time-to-accuracy / iteration sweeps; ``repeat``: timed calls, the
    fastest counts; ``sizes``: the ``wvp bench opencl`` models; ``sweep_model``: the model of Fig. 5.9;
    ``resolution``: replace every model's resolution (``{"cylinder": (s, r), "sphere": (s, r)}``), for
    the smoke run only; ``preview_size``: pixels of one preview panel; ``local_models``: the ``(model,
    clusters)`` of Figs. 5.6–5.7 and ``local_frames`` their frames (and of Figs. 5.4–5.5);
    ``cluster_model``: the model of Figs. 5.4–5.5."""

    name: str
    frames: int
    timing_frames: int
    repeat: int
    iterations: tuple[int, ...]
    sizes: str = "LD,MD,HD,UHD"
    sweep_model: str = "HD"
    resolution: dict | None = None
    preview_size: tuple[int, int] = (240, 180)
    local_models: tuple = (("multi", 14), ("cylinder1", 14), ("sphere", 35), ("cylinder2", 35))
    local_frames: int = 8
    cluster_model: str = "cylinder2"


PROFILES = {
    "full": Profile("full", frames=24, timing_frames=32, repeat=3, iterations=(1, 2, 3, 4, 6, 8, 12, 16)),
    "quick": Profile("quick", frames=8, timing_frames=8, repeat=1, iterations=(1, 2, 4, 8), sweep_model="MD",
                     local_frames=4, cluster_model="cylinder1"),
    "smoke": Profile("smoke", frames=3, timing_frames=3, repeat=1, iterations=(1, 3), sizes="12x16,16x24",
                     sweep_model="LD", resolution={"cylinder": (12, 24), "sphere": (12, 10)},
                     preview_size=(64, 48), local_models=(("multi", 14),), local_frames=3, cluster_model="multi"),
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

#: The modes of the local-method figures, side by side (the thesis's equations, then wvp's exact step).
MODES = ("paper", "wvp")

#: Figs. 5.6–5.7's baseline, global DG P2P (what the thesis compares them with), then every local row of
#: ``wvp bench local`` (:data:`wvp.bench.local.CONFIGS`), each in both :data:`MODES`.
LOCAL_BASELINE = ("DG P2P", {"method": "deformation", "reference": "previous"})


# ---- the run context --------------------------------------------------------------------------------
class _Context:
    """What the sections share: the profile, the output folder, devices, built scenes, progress."""

    def __init__(self, profile: Profile, out: Path, devices, opencl_devices: str, log):
        self.profile, self.out, self.devices, self.opencl_devices, self.log = profile, out, devices, opencl_devices, log
        self._scenes: dict = {}
        self._topologies: dict = {}

    def scene(self, name: str):
        """``(SceneData, Topology)`` of scene ``name`` at this profile's frames and resolution (cached)."""
        from ... import scenes
        from ...mesh import Topology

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
        from ... import scenes

        return next(n for n, s in scenes.SCENES.items() if s.model == model)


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
    from ... import correct_points, scenes

    rows = []
    for name in scenes.SCENES:
        data, topo = ctx.scene(name)
        ctx.log(f"methods: {name} ({len(data.rest)} points, {len(data.frames)} frames)")
        outside = ~data.deforming
        before = None
        for dev_index, dev in enumerate(ctx.devices):
            for m in METHODS:
                seconds, res = best_of(
                    lambda m=m, dev=dev: correct_points(data.frames, topo, device=dev, **m.options),  # noqa: B023
                    ctx.profile.repeat, warm_up=True)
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

    from ... import scenes

    rows = []
    for model in scenes.THESIS_MODELS:
        if model == "cylinder2":
            continue  # the same mesh as HD
        data, topo = ctx.scene(ctx.model_scene(model))
        for dev in ctx.devices:
            ctx.log(f"volume vs correction: {model} on {dev}")
            frames = len(data.frames)
            t_vol, _ = best_of(lambda d=data, t=topo, dev=dev: wvp.signed_volume(d.frames, t, device=dev),
                               ctx.profile.repeat, warm_up=True)
            row = {"model": model, "points": len(data.rest), "device": dev, "volume": t_vol / frames}
            for m in (METHODS[1], METHODS[3]):
                t_cor, _ = best_of(
                    lambda d=data, t=topo, dev=dev, m=m: wvp.correct_points(d.frames, t, device=dev, **m.options),
                    ctx.profile.repeat, warm_up=True)
                row[m.label] = t_cor / frames
            rows.append(row)
    return {"rows": rows, "corrections": [METHODS[1].label, METHODS[3].label]}


def _bench_opencl(ctx: _Context, extra: list[str]) -> list[dict]:
    """Records of ``wvp bench opencl`` (:mod:`wvp.bench.opencl`) on this profile's sizes and devices."""
    from ..opencl import run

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
    from ... import correct_points

    name = ctx.model_scene(ctx.profile.sweep_model)
    data, topo = ctx.scene(name)
    rows = []
    for dev in ctx.devices:
        for m in (METHODS[0], METHODS[1], METHODS[3]):
            ctx.log(f"iterations: {m.label} on {dev}")
            for k in ctx.profile.iterations:
                seconds, res = best_of(
                    lambda m=m, dev=dev, k=k: correct_points(data.frames, topo, device=dev, iterations=k,
                                                             tolerance=0.0, **m.options),
                    ctx.profile.repeat, warm_up=True)
                rows.append({"device": dev, "method": m.label, "iterations": k, "fps": len(data.frames) / seconds,
                             "iterations_mean": float(res.iterations[1:].mean()),
                             "error": float(res.relative_error.max())})
    return {"scene": name, "points": len(data.rest), "frames": len(data.frames), "rows": rows}


def _local_variants() -> list[tuple[str, dict]]:
    """``(label, options)`` of Figs. 5.6–5.7 without the mode: :data:`LOCAL_BASELINE`, then the local
    rows of :data:`wvp.bench.local.CONFIGS` (their ``local`` prefix dropped)."""
    from ..local import CONFIGS

    return [LOCAL_BASELINE] + [(label.removeprefix("local "), opts) for label, opts in CONFIGS
                               if opts["method"] == "local"]


def _settings(base, mode: str, options: dict):
    """The :class:`wvp.CorrectionSettings` of one variant row: ``base`` (``method="local"``, its clusters)
    with ``options`` in ``mode``. Paper mode has only Eq. 4.2's own step per cluster (the joint solve is
    wvp mode's; ``solver`` changes nothing in the paper step), so its local rows run ``solver="cluster"``."""
    from ...core.settings import CorrectionSettings

    if options["method"] != "local":
        return CorrectionSettings(mode=mode, **options)
    return CorrectionSettings.build(base, **{"mode": mode, **options, **({"solver": "cluster"} if mode == "paper"
                                                                          else {})})


def measure_local(ctx: _Context) -> dict:
    """Figs. 5.6–5.7: every local variant and global DG P2P, in both modes, on each ``local_models`` model
    (``wvp bench local``'s shots: the cylinders bent at the two-bone elbow, the sphere squashed), at the
    package defaults (24 passes for the local rows, 8 for global DG P2P; tolerance 1e-7). The clusters are computed once per model (wvp mode's
    measure and enclave merge, as ``wvp bench local`` does), so every row's seam is measured on the same cluster borders.
    Quality (``wvp bench local``'s ``_row``: shell error, cluster error, far motion and seam in radii)
    from the first device; frames/s from each."""
    from ...cluster import shot_clusters
    from ...core.settings import CorrectionSettings
    from .. import local

    models, rows = [], []
    for model, k in ctx.profile.local_models:
        pts, topo, cache, far, radius = local._shot(model, None, ctx.profile.local_frames)
        base = CorrectionSettings(method="local", clusters=k)
        for dev_index, dev in enumerate(ctx.devices):
            ctx.log(f"local variants: {model} ({k} clusters) on {dev}")
            clusters = shot_clusters(topo, pts, cache, settings=base, device=dev)
            for variant, opts in _local_variants():
                for mode in MODES:
                    settings = _settings(base, mode, opts)
                    res, fps = local._run(pts, topo, cache, settings=settings, clusters=clusters, device=dev,
                                          repeat=ctx.profile.repeat)
                    row = {"model": model, "device": dev, "variant": variant, "mode": mode, "fps": fps,
                           "solver": settings.solver if settings.method == "local" else None}
                    if dev_index == 0:
                        row.update(local._row(variant, res, cache, topo, clusters, far, radius, fps))
                        del row["config"], row["frames_per_s"]
                    rows.append(row)
        models.append({"model": model, "clusters": k, "clusters_kept": int(clusters.count), "points": len(pts),
                       "triangles": int(topo.triangle_count),
                       "frames": len(cache), "joint": far is not None})
    return {"models": models, "variants": [v for v, _ in _local_variants()], "modes": list(MODES), "rows": rows,
            "settings": "package defaults: iterations 24 (local) and 8 (global DG P2P), tolerance 1e-7; far motion "
                        "and seam in radii"}


def measure_clusters(ctx: _Context) -> dict:
    """Figs. 5.4–5.5: time and frames/s of the local method (S=0, no influence; the joint solve in wvp
    mode, paper mode's per-cluster step, :func:`_settings`) against the
    number of clusters (:data:`wvp.bench.local.SWEEP`) on ``cluster_model``, in both modes, on each device:
    seconds to build the clusters (Eq. 4.1 and region growing, once per shot; one timed call) and per
    corrected frame, with
    global DG P2P's seconds per frame as the line to beat."""
    from ...cluster import shot_clusters
    from ...core.settings import CorrectionSettings
    from .. import local

    model = ctx.profile.cluster_model
    pts, topo, cache, _, _ = local._shot(model, None, ctx.profile.local_frames)
    rows, reference = [], []
    for dev in ctx.devices:
        ctx.log(f"clusters: {model} on {dev}")
        for mode in MODES:
            settings = CorrectionSettings(mode=mode, **LOCAL_BASELINE[1])
            _, fps = local._run(pts, topo, cache, settings=settings, clusters=None, device=dev,
                                repeat=ctx.profile.repeat)
            reference.append({"device": dev, "mode": mode, "fps": fps, "seconds_per_frame": 1.0 / fps})
            for k in local.SWEEP:
                settings = _settings(CorrectionSettings(method="local", clusters=k), mode, {"method": "local"})
                seconds, clusters = best_of(
                    lambda s=settings, dev=dev: shot_clusters(topo, pts, cache, settings=s, device=dev),
                    1, warm_up=k == local.SWEEP[0])
                res, fps = local._run(pts, topo, cache, settings=settings, clusters=clusters, device=dev,
                                      repeat=ctx.profile.repeat)
                rows.append({"device": dev, "mode": mode, "solver": settings.solver, "clusters": k,
                             "cluster_seconds": seconds,
                             "seconds_per_frame": 1.0 / fps, "fps": fps,
                             "shell_error": float(res.relative_error.max()),
                             "iterations": float(np.mean(res.iterations[1:])) if len(res.iterations) > 1 else 0.0})
    return {"model": model, "points": len(pts), "triangles": int(topo.triangle_count), "frames": len(cache),
            "rows": rows, "reference": reference, "reference_label": f"{LOCAL_BASELINE[0]} (global)"}


def measure_previews(ctx: _Context) -> dict:
    """A strip per Table 5.1 scene: the scene written as a point cache, ``wvp correct`` (defaults) and
    ``wvp preview`` of input | corrected | displacement. The USD files live in a temporary folder, removed
    afterwards: only the PNGs stay in the output folder."""
    import tempfile

    from ... import pipeline, scenes
    from ...preview import render_strip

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


def shrink_png(path) -> None:
    """Rewrite the PNG at ``path`` with an adaptive palette of 96 colours (figures and strips a third of
    the size, so a report can be committed). Pillow comes with matplotlib."""
    from PIL import Image

    with Image.open(path) as im:
        small = im.convert("RGB").quantize(colors=96, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)
