"""Clusters files: the clusters of a shot's meshes as JSON, so that farm chunks use the clusters of the whole.

``wvp cluster IN -o clusters.json`` writes one; ``wvp correct --clusters-from clusters.json`` (and
``wvp.correct_stage(clusters_from=...)``) reads it. The file holds, per mesh prim path, what VRG decided
(labels per triangle of the welded triangulation, seeds, values, rounds, stop) and the mesh's triangle
and face counts; everything else (:class:`wvp.cluster.Clusters`) is derived again from the mesh's rest
pose (:func:`wvp.cluster.clusters_from_labels`). Format ``wvp.clusters/1``::

    {"schema": "wvp.clusters/1", "settings": {the CorrectionSettings}, "enclaves": "merge" | "keep" | null,
     "source": FILE or null, "meshes": {PATH: {
        "triangle_count": T, "face_count": N, "count": k, "labels": [T ints], "seeds": [k], "values": [k],
        "rounds": r, "stop": "..."}}}

``source``: the absolute path of the shot the clusters were computed from (``wvp cluster`` writes it;
``wvp batch`` keeps a clusters file only for its own shot and settings). ``enclaves``: what the clustering did
with enclaves (``CorrectionSettings.enclaves``; absent, read as None, in files written before it was
recorded, which ``wvp batch`` computes again).
"""

from __future__ import annotations

import json
import os
import tempfile

import numpy as np

SCHEMA = "wvp.clusters/1"

__all__ = ["SCHEMA", "read_clusters", "read_clusters_file", "write_clusters"]


def write_clusters(path, clusters: dict, *, settings=None, face_counts: dict | None = None, source=None) -> None:
    """Write ``clusters`` (``{prim path: Clusters}``) to ``path`` atomically (a temporary file renamed).
    ``face_counts``: ``{prim path: authored face count}``, checked again on reading; ``source``: the shot's
    file (recorded as an absolute path)."""
    meshes = {}
    for prim, c in clusters.items():
        meshes[str(prim)] = {
            "triangle_count": len(c.labels), "face_count": int((face_counts or {}).get(prim, -1)),
            "count": int(c.count), "labels": c.labels.astype(int).tolist(), "seeds": c.seeds.astype(int).tolist(),
            "values": [float(v) for v in c.values], "rounds": int(c.rounds), "stop": str(c.stop),
        }
    doc = {"schema": SCHEMA, "settings": settings.to_dict() if settings is not None else None,
           "enclaves": settings.enclaves if settings is not None else None,
           "source": None if source is None else os.path.abspath(source), "meshes": meshes}
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".clusters-", suffix=".json", dir=folder)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(doc, fh)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def read_clusters(path) -> dict:
    """``{prim path: entry}`` of a clusters file (entries as written; see the module docstring).

    Raises:
        ValueError: not a ``wvp.clusters/1`` file (naming the file and what is wrong).
    """
    return read_clusters_file(path)["meshes"]


def read_clusters_file(path) -> dict:
    """The whole document of a clusters file: ``schema``, ``settings`` and ``source`` (None when not
    recorded) and ``meshes`` as :func:`read_clusters` returns them.

    Raises:
        ValueError: not a ``wvp.clusters/1`` file (naming the file and what is wrong).
    """
    try:
        with open(path) as fh:
            doc = json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable clusters file: {exc}") from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA or not isinstance(doc.get("meshes"), dict):
        raise ValueError(f"{path}: not a {SCHEMA} clusters file")
    for prim, entry in doc["meshes"].items():
        for key in ("triangle_count", "count", "labels", "seeds", "values", "rounds", "stop"):
            if key not in entry:
                raise ValueError(f"{path}: mesh {prim}: missing {key!r}")
        entry["labels"] = np.asarray(entry["labels"], dtype=np.int32)
        entry["seeds"] = np.asarray(entry["seeds"], dtype=np.int32)
        entry["values"] = np.asarray(entry["values"], dtype=np.float64)
    doc.setdefault("source", None)
    doc.setdefault("enclaves", None)
    return doc
