"""USD in and out: find animated meshes on a stage, read their frames, write a sparse corrected layer.

This package is the only part of wvp that imports ``pxr`` (the usdview plugin in :mod:`wvp.usdview`
imports it by nature). It speaks NumPy to the rest of wvp:

- :class:`StageReader` (:mod:`.reader`) opens a stage (``.usd/.usda/.usdc/.usdz``) read-only, bakes UsdSkel
  skinning into the stage's in-memory session layer (``UsdSkel.BakeSkinning``; nothing is ever saved, so
  the input files are never touched), finds the meshes to correct and reads their points per time code with
  composed ``UsdAttribute.Get`` (references, value clips and layer offsets apply).
- :class:`OverrideWriter` (:mod:`.writer`) authors, with the Sdf API inside ``Sdf.ChangeBlock``, a layer of
  ``over`` specs only: corrected ``points`` and ``extent`` per time sample, recomputed (or blocked) normals,
  blocked ``velocities``/``accelerations``, recomputed ``extentsHint`` where the input has one, and for
  skinned meshes an inert binding that stops every reader from skinning the corrected points a second time
  while the SkelRoot stays (validator-clean UsdSkel). A small root layer sublayers ``[override, original]``.
  Files are written to a temporary name in the output directory and renamed, so a failure never leaves a
  half-written output.
- :mod:`.frames` (FrameSpecs), :mod:`.paths` (output and asset paths), :mod:`.layers` (prefix remapping,
  layer merging), :mod:`.chunks` (farm chunk layers), :mod:`.qc` (QC layer), :mod:`.check`
  (validation), :mod:`.authoring` (point caches and demo scenes), :mod:`.xforms` (world transforms),
  :mod:`.errors` (the error type and readable pxr messages).
"""

from .authoring import write_point_cache, write_skinned_bend
from .check import validate_stage
from .chunks import merge_chunk_layers, read_chunk_info
from .commit import CHUNK_FORMAT, CHUNK_INFO_KEY
from .errors import UsdPipelineError, tf_message
from .frames import FrameRange, parse_frame_ranges, select_authored
from .layers import parse_prefixes
from .paths import override_path_for, source_asset_path
from .qc import QC_HEAT_SCALE, QcWriter
from .reader import MeshSource, NormalsSource, StageReader, open_source
from .writer import LayerWriter, OverrideWriter
from .xforms import world_transforms

__all__ = [
    "CHUNK_FORMAT",
    "CHUNK_INFO_KEY",
    "QC_HEAT_SCALE",
    "FrameRange",
    "LayerWriter",
    "MeshSource",
    "NormalsSource",
    "OverrideWriter",
    "QcWriter",
    "StageReader",
    "UsdPipelineError",
    "merge_chunk_layers",
    "open_source",
    "override_path_for",
    "parse_frame_ranges",
    "parse_prefixes",
    "read_chunk_info",
    "select_authored",
    "source_asset_path",
    "tf_message",
    "validate_stage",
    "world_transforms",
    "write_point_cache",
    "write_skinned_bend",
]
