"""Helpers of the USD/CLI tests: real assets in ../shared, small generated stages, file hashes."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
REPO = Path(__file__).resolve().parents[1]


def real(relative: str) -> Path:
    """A file under ../shared/real, or skip the test with the reason."""
    path = REAL / relative
    if not path.exists():
        pytest.skip(f"real asset {path} not present (CI has ../shared beside the clone)")
    return path


def digest(paths) -> dict:
    """sha256 of every file (to prove inputs stay byte-identical)."""
    return {str(p): hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths}


def bent_cylinder(frames: int = 6, segments: int = 8, rings: int = 6):
    """A small LBS-bent capped cylinder: (frames float32 [F, V, 3], rest float64, counts, indices)."""
    from wvp import scenes

    pts, counts, idx = scenes.capped_cylinder(segments, rings)
    return scenes.lbs_bend(pts, frames=frames, angle=np.pi / 2), pts, counts, idx


def write_cache(path, *, frames: int = 6, time_codes=None, rest: bool = False, prim_path="/Root/Mesh", **kw):
    """Write a small bent-cylinder point cache; returns (path, frames, rest points)."""
    from wvp.usd_io import write_point_cache

    pts_f, rest_pts, counts, idx = bent_cylinder(frames)
    write_point_cache(
        path,
        pts_f,
        counts,
        idx,
        time_codes=time_codes,
        rest_points=rest_pts if rest else None,
        prim_path=prim_path,
        **kw,
    )
    return Path(path), pts_f, rest_pts
