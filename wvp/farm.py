"""Farm-scale runs: chunk layers merged into one shot, and a Dask runner for many shots.

A shot splits into independent, idempotent jobs, ``wvp correct IN -f A:B --layer-only -o CHUNK`` (one per
frame range, optionally one per mesh with ``--mask``), that any queue (OpenCue, Deadline, Tractor, SLURM)
runs; they agree with a run over the whole shot because the target volume is the rest pose of the whole
shot and ``--reference previous`` reads the input frame before a chunk. :func:`merge` (``wvp merge``)
stitches the chunk layers, refusing gaps and overlaps, and writes ``OUT.usda`` over the original.
:func:`batch` (``wvp batch``) plans mesh × frame-range chunks of many shots, runs them on Dask
distributed (a ``LocalCluster`` or a scheduler address) and merges each shot.

With ``method="local"`` every mesh's clusters come from all authored samples of the shot, as in a whole
run, so the chunks agree with it. A chunk without a clusters file computes them itself (each chunk reads
the whole shot); a queue computes them once, ``wvp cluster IN -o clusters.json``, and passes
``--clusters-from clusters.json`` to every chunk; :func:`batch` does so with a clusters task per shot
(:class:`ClusterTask`, ``DIR/<shot>/clusters.json``) that runs before that shot's chunks.

Tasks carry paths, prim paths, FrameSpecs and options only (USD objects do not pickle). Dask is the
optional extra ``wvp[dask]``: only :func:`batch` imports it.
"""

from __future__ import annotations

import glob
import json
import logging
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["ChunkTask", "ClusterTask", "TilingError", "batch", "check_tiling", "merge", "plan_shot", "run_chunk",
           "run_clusters"]

#: Authored samples per chunk of `wvp batch` unless ``chunk_frames`` says otherwise.
DEFAULT_CHUNK_FRAMES = 100
#: Times a failed chunk is tried again before it is reported.
DEFAULT_RETRIES = 2
#: The file `wvp batch` writes its JSON summary to, in the output folder.
SUMMARY_NAME = "wvp-batch.json"
#: The clusters file of a shot's ``method="local"`` chunks, in the shot's chunk folder ``DIR/<shot>/``.
CLUSTERS_NAME = "clusters.json"
#: The options of :func:`wvp.pipeline.correct_stage` that are not CorrectionSettings fields, and their defaults.
PIPELINE_DEFAULTS = {"weld": True, "normals": "recompute", "weights": None, "rest": None}


class TilingError(ValueError):
    """Chunk layers that leave a gap or overlap; names the mesh, the chunks and the time codes."""


class ChunkFailed(RuntimeError):
    """A chunk task that did not write its layer; the message names shot, mesh, frames and the error.
    Plain text only, so Dask can send it back (pxr errors do not pickle)."""


def _pipeline_error():
    from .usd import UsdPipelineError

    return UsdPipelineError


# ---- merging ---------------------------------------------------------------------------------------
def check_tiling(coverage: dict, authored: dict) -> None:
    """Raise :class:`TilingError` unless, for every mesh, the chunks cover each authored time code
    between their first and last one exactly once.

    Args:
        coverage: {mesh path: [(chunk name, time codes)]}.
        authored: {mesh path: float64 [n] authored time codes of the mesh in the source}.
    """
    for mesh, parts in sorted(coverage.items()):
        owner: dict[float, str] = {}
        for name, times in parts:
            for t in times:
                t = float(t)
                if t in owner:
                    raise TilingError(f"prim {mesh}: chunks {owner[t]} and {name} overlap at time code {t!r}")
                owner[t] = name
        if not owner:
            continue
        lo, hi = min(owner), max(owner)
        times = np.asarray(authored.get(mesh, []), dtype=np.float64)
        missing = [float(t) for t in times[(times >= lo) & (times <= hi)] if float(t) not in owner]
        if missing:
            before = max((t for t in owner if t < missing[0]), default=None)
            after = min((t for t in owner if t > missing[-1]), default=None)
            where = (f" (between {owner[before]} and {owner[after]})"
                     if before is not None and after is not None else "")
            raise TilingError(
                f"prim {mesh}: gap: {len(missing)} authored time code(s) {missing[0]!r}..{missing[-1]!r} "
                f"are in no chunk{where}"
            )


def merge(chunks, out_path, *, source_path: str = "as-given") -> list[Path]:
    """Stitch chunk layers of one shot into ``OUT.usda`` + ``OUT.wvp.usdc`` (what ``wvp merge`` runs),
    holding the output's lock (:class:`wvp.outputs.OutputLock`); see
    :func:`wvp.usd.merge_chunk_layers`. Raises TilingError or UsdPipelineError naming the chunk."""
    from . import outputs, usd

    with outputs.OutputLock(out_path):
        outputs.remove_stale(out_path)
        return usd.merge_chunk_layers(chunks, out_path, source_path=source_path, check_tiling=check_tiling)


# ---- planning and running chunks ------------------------------------------------------------------
@dataclass(frozen=True)
class ChunkTask:
    """One mesh × frame-range job of a shot: what a worker needs, as plain data."""

    shot: str
    mesh: str
    frames: str  # FrameSpec "first:last" of authored time codes
    time_codes: tuple  # the authored time codes it corrects
    layer: str  # the chunk layer it writes

    def describe(self) -> str:
        return f"{Path(self.shot).name} {self.mesh} frames {self.frames}"


def _slug(mesh: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", mesh.strip("/")) or "root"


def shot_name(shot) -> str:
    """``DIR/<name>.usda`` is a shot's merged output: the file name without its extension."""
    name = Path(shot).name
    return name[: -len(Path(name).suffix)] if Path(name).suffix else name


def plan_shot(shot, out_dir, *, chunk_frames: int = DEFAULT_CHUNK_FRAMES, mask=None, frames=None) -> list:
    """The :class:`ChunkTask` s of ``shot``: every animated mesh's authored time samples (in ``frames``,
    else the stage's range) in runs of ``chunk_frames``, each written to
    ``out_dir/<shot>/<mesh>.<first>-<last>.wvp.usdc``."""
    from .usd import StageReader

    if int(chunk_frames) < 1:
        raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames!r}")
    reader = StageReader(shot, mask=mask, frames=frames)
    folder = Path(out_dir) / shot_name(shot)
    tasks = []
    for src in reader.meshes:
        times = np.asarray(src.time_codes, dtype=np.float64)
        for i in range(0, len(times), int(chunk_frames)):
            part = times[i : i + int(chunk_frames)]
            spec = f"{float(part[0])!r}:{float(part[-1])!r}"
            name = f"{_slug(src.path)}.{part[0]:g}-{part[-1]:g}.wvp.usdc"
            tasks.append(ChunkTask(str(shot), src.path, spec, tuple(float(t) for t in part), str(folder / name)))
    return tasks


def chunk_is_valid(task: ChunkTask, options: dict) -> bool:
    """True when ``task.layer`` is a complete chunk of this shot, mesh, frames and options (re-runs skip it)."""
    from .pipeline import CHUNK_OPTIONS
    from .usd import UsdPipelineError, read_chunk_info

    try:
        info, _ = read_chunk_info(task.layer)
    except UsdPipelineError:
        return False
    entry = info["meshes"].get(task.mesh)
    want = {k: options.get(k) for k in CHUNK_OPTIONS}
    return (
        entry is not None
        and info["source"] == os.path.abspath(task.shot)
        and [float(t) for t in entry["time_codes"]] == list(task.time_codes)
        and all(info["options"].get(k) == v for k, v in want.items())
    )


def run_chunk(task: ChunkTask, options: dict, clusters_from=None) -> dict:
    """Run one chunk job (on a worker): ``correct_stage(shot, layer, mask=mesh, frames=..., layer_only=True,
    clusters_from=clusters_from, **options)`` (``clusters_from``: ``method="local"``, the shot's clusters
    file). Returns ``{"seconds", "converged", "worst_relative_error"}``; raises when the mesh could not be
    corrected in these frames (so the task fails and is retried, then reported)."""
    from .pipeline import correct_stage

    t0 = time.perf_counter()
    error = None
    try:
        report = correct_stage(task.shot, task.layer, mask=[task.mesh], frames=task.frames, layer_only=True,
                               clusters_from=clusters_from, **options)
    except Exception as exc:  # noqa: BLE001 - sent back as text: the chain may hold unpicklable pxr errors
        error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    if error is not None:
        raise ChunkFailed(f"{task.describe()}: {error}")
    (mesh,) = [m for m in report.meshes if m.path == task.mesh]
    if mesh.status != "corrected":
        raise ChunkFailed(f"{task.describe()}: {mesh.reason}")
    return {"seconds": time.perf_counter() - t0, "converged": mesh.mesh_converged,
            "worst_relative_error": mesh.worst_relative_error}


@dataclass(frozen=True)
class ClusterTask:
    """The ``method="local"`` clusters of every animated mesh of one shot, from all its authored samples
    (``wvp cluster SHOT -o path``): one task per shot, before its chunks, which read ``path``."""

    shot: str
    path: str  # the clusters file it writes: DIR/<shot>/clusters.json

    def describe(self) -> str:
        return f"{Path(self.shot).name} clusters"


def plan_clusters(shot, out_dir) -> ClusterTask:
    """The :class:`ClusterTask` of ``shot``: its clusters file next to its chunk layers."""
    return ClusterTask(str(shot), str(Path(out_dir) / shot_name(shot) / CLUSTERS_NAME))


def clusters_are_valid(task: ClusterTask, settings: dict) -> bool:
    """True when ``task.path`` is a clusters file of this shot computed with these CorrectionSettings
    (``settings``: their ``to_dict()``); re-runs keep it."""
    from .cluster import read_clusters_file
    from .core.settings import CorrectionSettings

    try:
        doc = read_clusters_file(task.path)
    except ValueError:
        return False
    return (doc["source"] == os.path.abspath(task.shot) and doc["settings"] == json.loads(json.dumps(settings))
            and doc["enclaves"] == CorrectionSettings(**settings).enclaves)


def run_clusters(task: ClusterTask, options: dict) -> dict:
    """Run one clusters job (on a worker): :func:`wvp.pipeline.stage_clusters` of the whole shot into
    ``task.path`` (written atomically). ``options``: those of a chunk (CorrectionSettings fields, ``device``,
    ``weld``, ``rest``; the others do not change the clusters). Returns ``{"seconds", "meshes": {prim: k}}``;
    raises :class:`ChunkFailed` naming the shot when the clusters cannot be built."""
    from dataclasses import fields as dataclass_fields

    from .core.settings import CorrectionSettings
    from .pipeline import stage_clusters

    names = {f.name for f in dataclass_fields(CorrectionSettings)}
    fields = {k: v for k, v in options.items() if k in names}
    t0 = time.perf_counter()
    error = None
    try:
        found = stage_clusters(task.shot, task.path, device=options.get("device"),
                               weld=options.get("weld", PIPELINE_DEFAULTS["weld"]), rest=options.get("rest"),
                               **fields)
    except Exception as exc:  # noqa: BLE001 - sent back as text (see run_chunk)
        error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    if error is not None:
        raise ChunkFailed(f"{task.describe()}: {error}")
    return {"seconds": time.perf_counter() - t0, "meshes": {path: int(c.count) for path, c in found.items()}}


def resolved_options(**options) -> dict:
    """The chunk options as the report records them (defaults resolved), for :func:`chunk_is_valid`:
    ``options`` are those of :func:`wvp.pipeline.correct_stage` (CorrectionSettings fields, ``weld``,
    ``normals``, ``weights``, ``rest``)."""
    from .core.settings import CorrectionSettings
    from .pipeline import CHUNK_OPTIONS, effective_options

    pipeline_keys = PIPELINE_DEFAULTS
    fields = {k: v for k, v in options.items() if k not in pipeline_keys}
    resolved = effective_options(settings=CorrectionSettings.build(None, **fields), device=None, mask=None,
                                 frames=None)
    for key, default in pipeline_keys.items():
        resolved[key] = options.get(key, default)
    if resolved["rest"] is not None:
        resolved["rest"] = float(resolved["rest"])
    return {k: resolved.get(k) for k in CHUNK_OPTIONS}


# ---- the Dask runner -------------------------------------------------------------------------------
@dataclass
class ShotResult:
    shot: str
    output: str | None = None
    chunks: list = field(default_factory=list)
    status: str = "pending"  # merged | incomplete | failed
    clusters: dict | None = None  # method local: {"path", "status": kept | written | failed | not needed, ...}


def expand_shots(shots) -> list[str]:
    """Files and globs -> absolute file paths (sorted per glob; workers elsewhere need no common working
    folder); a missing file or an empty glob is an error; two shots with one name (one
    ``DIR/<shot>.usda``) are an error."""
    found = []
    for pattern in shots:
        if any(c in str(pattern) for c in "*?["):
            matches = sorted(glob.glob(str(pattern)))
            if not matches:
                raise _pipeline_error()(f"{pattern}: no shot matches")
            found.extend(os.path.abspath(m) for m in matches)
        else:
            if not os.path.isfile(pattern):
                raise _pipeline_error()(f"{pattern}: no such file")
            found.append(os.path.abspath(pattern))
    names: dict[str, str] = {}
    for shot in found:
        name = shot_name(shot)
        if name in names and os.path.abspath(names[name]) != os.path.abspath(shot):
            raise _pipeline_error()(f"{shot} and {names[name]} would both write {name}.usda; rename one")
        names[name] = shot
    return list(dict.fromkeys(found))


def _distributed():
    try:
        import distributed
    except ImportError:
        raise _pipeline_error()(
            "wvp batch runs on Dask distributed, which is not installed: pip install \"wvp[dask]\""
        ) from None
    return distributed


def batch(
    shots,
    out_dir,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_frames: int = DEFAULT_CHUNK_FRAMES,
    retries: int = DEFAULT_RETRIES,
    device: str = "cpu",
    task_workers: int = 1,
    source_path: str = "as-given",
    progress=None,
    on_chunk=None,
    **options,
) -> dict:
    """Correct many shots on Dask distributed (what ``wvp batch`` runs); returns the JSON summary.

    Each shot (files or globs) is planned into mesh × frame-range chunks (:func:`plan_shot`); a chunk whose
    layer is already complete and of the same options is kept (a re-run is idempotent). The rest run as
    tasks (:func:`run_chunk`) on a ``LocalCluster`` of ``workers`` processes (default: CPU cores) or on the
    cluster at ``scheduler`` (``tcp://HOST:PORT``: ``dask-scheduler`` / ``dask-worker``, dask-jobqueue,
    Kubernetes). On a CUDA ``device`` every task asks for ``resources={"GPU": 1}`` (start workers with
    ``--resources GPU=1``; a LocalCluster gets one GPU slot per worker). A failed task is retried
    ``retries`` times, then reported with its shot and frames while the others finish. With
    ``method="local"`` a shot's clusters are one task of their own (:func:`run_clusters`, written to
    ``out_dir/<shot>/clusters.json`` and kept by a re-run like a chunk) that runs before the shot's chunks,
    which all read them (``clusters_from``), so they agree with a whole run; when it fails, the shot's
    chunks are reported failed with its error. ``progress(line)``
    gets one line per finished chunk; ``on_chunk(done, total)`` is called after each (tests use it). Every
    shot whose chunks are all there is merged into ``out_dir/<shot>.usda`` (:func:`merge`); the summary,
    also written to ``out_dir/wvp-batch.json``, lists every chunk's status and every shot's output.
    ``options``: those of :func:`wvp.pipeline.correct_stage` (method, mode, reference, iterations, ...).
    """
    distributed = _distributed()
    t_start = time.perf_counter()
    progress = progress or (lambda line: None)
    out_dir = Path(out_dir).absolute()
    out_dir.mkdir(parents=True, exist_ok=True)
    run_options = dict(options, device=device, workers=int(task_workers))
    want = resolved_options(**options)
    results, tasks, cluster_tasks = [], [], []
    for shot in expand_shots(shots):
        result = ShotResult(shot=shot)
        results.append(result)
        todo = []
        for task in plan_shot(shot, out_dir, chunk_frames=chunk_frames):
            Path(task.layer).parent.mkdir(parents=True, exist_ok=True)
            entry = {"mesh": task.mesh, "frames": task.frames, "layer": task.layer, "status": "pending"}
            result.chunks.append(entry)
            if chunk_is_valid(task, want):
                entry["status"] = "kept"
            else:
                todo.append((task, entry))
        if want["method"] == "local":
            ctask = plan_clusters(shot, out_dir)
            result.clusters = {"path": ctask.path, "status": "pending"}
            if clusters_are_valid(ctask, want["correction"]):
                result.clusters["status"] = "kept"
            elif not todo:
                result.clusters["status"] = "not needed"  # every chunk kept
            else:
                cluster_tasks.append((ctask, result.clusters, todo))
                continue
        tasks.extend((task, entry, result.clusters and result.clusters["path"]) for task, entry in todo)
    total = sum(len(r.chunks) for r in results)
    done = total - len(tasks) - sum(len(todo) for _, _, todo in cluster_tasks)
    if done:
        progress(f"wvp batch: {done}/{total} chunks already written and valid, kept")
    if tasks or cluster_tasks:
        _run_tasks(distributed, tasks, cluster_tasks, run_options, workers=workers, scheduler=scheduler,
                   retries=retries, device=device, progress=progress, on_chunk=on_chunk, done=done, total=total)
    for result in results:
        missing = [c for c in result.chunks if c["status"] not in ("written", "kept")]
        if missing:
            result.status = "incomplete"
            progress(f"wvp batch: {shot_name(result.shot)}: not merged, {len(missing)} chunk(s) missing: "
                     + "; ".join(f"{c['mesh']} frames {c['frames']}" for c in missing))
            continue
        out = out_dir / f"{shot_name(result.shot)}.usda"
        try:
            merge([c["layer"] for c in result.chunks], out, source_path=source_path)
        except ValueError as exc:
            result.status = "failed"
            result.output = None
            progress(f"wvp batch: {shot_name(result.shot)}: merge failed: {exc}")
            continue
        result.status, result.output = "merged", str(out)
        progress(f"wvp batch: {shot_name(result.shot)}: merged {len(result.chunks)} chunk(s) into {out}")
    summary = {
        "format": "wvp.batch/1",
        "scheduler": scheduler or "LocalCluster",
        "workers": None if scheduler else int(workers or os.cpu_count() or 1),
        "chunk_frames": int(chunk_frames),
        "retries": int(retries),
        "options": want,
        "wall_s": round(time.perf_counter() - t_start, 3),
        "shots": [
            {"shot": r.shot, "status": r.status, "output": r.output, "chunks": r.chunks,
             **({"clusters": r.clusters} if r.clusters is not None else {})} for r in results
        ],
    }
    (out_dir / SUMMARY_NAME).write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _run_tasks(distributed, tasks, cluster_tasks, run_options, *, workers, scheduler, retries, device, progress,
               on_chunk, done, total) -> None:
    """Run the chunk tasks ``(task, summary entry, clusters file or None)`` and the clusters tasks
    ``(ClusterTask, clusters entry, [(chunk task, entry)])`` on the cluster, filling in the entries as they
    finish; a clusters task's chunks are submitted once it has written the file (or failed with it)."""
    cluster = None
    gpu = str(device).startswith("cuda")
    resources = {"GPU": 1} if gpu else None
    if scheduler is None:
        cluster = distributed.LocalCluster(
            n_workers=int(workers or os.cpu_count() or 1), threads_per_worker=1, processes=True,
            dashboard_address=":0", resources=resources, silence_logs=logging.CRITICAL,
        )
    client = distributed.Client(cluster if cluster is not None else scheduler)
    tries = f"after {int(retries) + 1} tries"

    def error_text(exc):
        text = " ".join(str(exc).split())
        return text if isinstance(exc, ChunkFailed) else f"{type(exc).__name__}: {text}"

    def finished(task, line):
        nonlocal done
        done += 1
        progress(f"wvp batch: {done}/{total} chunks: {task.describe()} {line}")
        if on_chunk is not None:
            on_chunk(done, total)

    try:
        futures = {}
        pending = distributed.as_completed()

        def submit(function, *args, what):
            fut = client.submit(function, *args, retries=int(retries), resources=resources, pure=False)
            futures[fut] = what
            pending.add(fut)

        for ctask, centry, todo in cluster_tasks:
            submit(run_clusters, ctask, run_options, what=(ctask, centry, todo))
        for task, entry, clusters_from in tasks:
            submit(run_chunk, task, run_options, clusters_from, what=(task, entry))
        for fut in pending:
            what = futures.pop(fut)
            try:
                value = fut.result()
            except Exception as exc:  # noqa: BLE001 - reported per chunk, the others go on
                error = error_text(exc)
            else:
                error = None
            if isinstance(what[0], ClusterTask):
                ctask, centry, todo = what
                if error is None:
                    centry.update(status="written", seconds=round(value["seconds"], 3), meshes=value["meshes"])
                    progress(f"wvp batch: {ctask.describe()} written in {value['seconds']:.2f} s: {ctask.path}")
                    for task, entry in todo:
                        submit(run_chunk, task, run_options, ctask.path, what=(task, entry))
                    continue
                centry.update(status="failed", error=error)
                progress(f"wvp batch: {ctask.describe()} FAILED {tries}: {error}")
                for task, entry in todo:
                    entry.update(status="failed", error=f"no clusters: {error}")
                    finished(task, "not run: its shot's clusters failed")
                continue
            task, entry = what
            if error is not None:
                entry.update(status="failed", error=error)
                finished(task, f"FAILED {tries}: {error}")
            else:
                entry.update(status="written", seconds=round(value["seconds"], 3),
                             converged=value["converged"], worst_relative_error=value["worst_relative_error"])
                finished(task, f"written in {value['seconds']:.2f} s")
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def batch_exit_status(summary: dict) -> int:
    """0: every shot merged and converged; 1: a chunk or a merge failed; 3: merged, a chunk not converged."""
    if any(s["status"] != "merged" for s in summary["shots"]):
        return 1
    if any(c.get("converged") is False for s in summary["shots"] for c in s["chunks"]):
        return 3
    return 0
