"""Helpers of the USD/CLI tests: real assets (from conftest), small generated stages, file hashes."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from conftest import REAL
from conftest import real_asset as real

__all__ = ["REAL", "REPO", "bent_cylinder", "digest", "real", "write_cache"]

REPO = Path(__file__).resolve().parents[1]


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
    from wvp.usd import write_point_cache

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
