"""Farm chunk layers: the description a chunk layer carries, and merging chunks into one output."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pxr import Sdf, UsdUtils  # Tf.ErrorException is a RuntimeError

from .commit import CHUNK_FORMAT, CHUNK_INFO_KEY
from .errors import UsdPipelineError, tf_message
from .reader import StageReader
from .writer import OverrideWriter


def read_chunk_info(path) -> tuple[dict, Sdf.Layer]:
    """The description a ``--layer-only`` run stored in the chunk layer ``path`` and the layer (opened
    anonymously, so a re-written file is read afresh), checked: a wvp chunk of :data:`CHUNK_FORMAT` whose
    every listed mesh has exactly its listed ``points`` samples.

    The description: ``{"format", "source" (absolute path or identifier), "frames" (the FrameSpec),
    "options" {...}, "meshes" {prim path: {"spec_path", "time_codes" [...]}}}``.
    Raises UsdPipelineError naming the file when it is missing, unreadable, not a chunk or incomplete."""
    path = Path(path)
    if not path.is_file():
        raise UsdPipelineError(f"{path}: no such chunk layer")
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
    except RuntimeError as exc:
        raise UsdPipelineError(f"{path}: cannot open chunk layer: {tf_message(exc)}") from None
    if layer is None:
        raise UsdPipelineError(f"{path}: cannot open chunk layer")
    text = layer.customLayerData.get(CHUNK_INFO_KEY)
    if not text:
        raise UsdPipelineError(f"{path}: not a wvp chunk layer (written by `wvp correct --layer-only`?)")
    try:
        info = json.loads(text)
    except ValueError:
        raise UsdPipelineError(f"{path}: unreadable chunk description") from None
    if info.get("format") != CHUNK_FORMAT:
        raise UsdPipelineError(f"{path}: chunk format {info.get('format')!r}, expected {CHUNK_FORMAT}")
    for mesh, entry in info["meshes"].items():
        points = Sdf.Path(entry["spec_path"]).AppendProperty("points")
        authored = [float(t) for t in layer.ListTimeSamplesForPath(points)]
        if authored != [float(t) for t in entry["time_codes"]]:
            raise UsdPipelineError(
                f"{path}: incomplete chunk: prim {mesh} holds {len(authored)} of its "
                f"{len(entry['time_codes'])} frames"
            )
    return info, layer


def merge_chunk_layers(chunks, out_path, *, source_path: str = "as-given", check_tiling=None) -> list[Path]:
    """Stitch the chunk layers of one shot (``wvp correct --layer-only``) into ``OUT.wvp.usdc`` and write
    ``OUT.usda`` sublayering it over the original, as ``wvp correct`` does for the whole shot.

    Every chunk must come from one source with one set of options. ``check_tiling(coverage, authored)``
    (:func:`wvp.farm.check_tiling`) refuses gaps and overlaps: ``coverage`` {mesh: [(chunk name, time
    codes)]}, ``authored`` {mesh: float64 authored time codes of the source}. The layers are combined with
    ``UsdUtils.StitchLayers`` into a layer carrying the source's metadata (time codes per second, frame
    range); at the authored times no chunk holds, the input is held (``OverrideWriter.adopt``).
    Returns the paths written (``[OUT.usda, OUT.wvp.usdc]``)."""
    loaded = [(Path(p), *read_chunk_info(p)) for p in chunks]
    if not loaded:
        raise UsdPipelineError("wvp merge: no chunk layers given")
    first_path, first, _ = loaded[0]
    for path, info, _ in loaded[1:]:
        if info["source"] != first["source"]:
            raise UsdPipelineError(
                f"{path}: chunk of {info['source']}, but {first_path} is of {first['source']} (one shot per merge)")
        for key in [*first["options"], *(k for k in info["options"] if k not in first["options"])]:
            if info["options"].get(key) != first["options"].get(key):
                raise UsdPipelineError(
                    f"{path}: option {key} = {info['options'].get(key)!r} differs from {first_path}'s "
                    f"{first['options'].get(key)!r}; chunks of one shot must share every option")
    meshes = sorted({m for _, info, _ in loaded for m in info["meshes"]})
    reader = StageReader(first["source"], mask=meshes, rest=first["options"].get("rest"))
    coverage = {m: [(p.name, info["meshes"][m]["time_codes"]) for p, info, _ in loaded if m in info["meshes"]]
                for m in meshes}
    if check_tiling is not None:
        check_tiling(coverage, {src.path: np.asarray(src.authored_time_codes) for src in reader.meshes})
    writer = OverrideWriter(reader, out_path, normals_mode=first["options"].get("normals", "recompute"),
                            source_path=source_path)
    try:
        for _, _, layer in loaded:
            UsdUtils.StitchLayers(writer.layer, layer)
        data = dict(writer.layer.customLayerData)
        data.pop(CHUNK_INFO_KEY, None)
        writer.layer.customLayerData = data
        for src in reader.meshes:
            src.time_codes = np.unique(np.concatenate([np.asarray(t, np.float64) for _, t in coverage[src.path]]))
            writer.adopt(src)
        return writer.commit()
    except BaseException:
        writer.abort()
        raise
