"""The USD pipeline: read animated meshes from a stage, correct their volume, write a corrected layer.

``correct_stage`` (what ``wvp correct`` runs, :mod:`.stage`) streams every mesh in chunks of frames — read,
correct, write (:mod:`.streaming`) — so memory stays bounded on long caches, and overlaps reading the next
chunk and writing the previous one with the correction of the current one. ``read_usd`` / ``correct`` /
``write_usd`` (:mod:`.animation`) are the same steps on whole in-memory animations for Python users.
:mod:`.prepare` builds each mesh's topology and normals once; :mod:`.report` holds the run report.

This package does not import ``pxr`` at import time: USD access goes through :mod:`wvp.usd`, loaded on
first use, so ``import wvp`` stays light.
"""

from .animation import AnimatedMesh, correct, read_usd, write_usd
from .prepare import build_topology, compute_normals, surface_faces
from .report import REPORT_SCHEMA, MeshReport, Report, report_schema
from .stage import CHUNK_OPTIONS, correct_stage, effective_options, stage_clusters
from .streaming import auto_chunk_frames, default_workers

__all__ = [
    "CHUNK_OPTIONS",
    "REPORT_SCHEMA",
    "AnimatedMesh",
    "MeshReport",
    "Report",
    "auto_chunk_frames",
    "build_topology",
    "compute_normals",
    "correct",
    "correct_stage",
    "default_workers",
    "effective_options",
    "read_usd",
    "report_schema",
    "stage_clusters",
    "surface_faces",
    "write_usd",
]
