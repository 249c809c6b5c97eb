"""Helpers of the USD/CLI tests: real assets (from conftest), small generated stages, file hashes."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from conftest import REAL
from conftest import real_asset as real

__all__ = ["REAL", "REPO", "bake_moves", "bent_cylinder", "digest", "real", "write_cache"]

REPO = Path(__file__).resolve().parents[1]


def digest(paths) -> dict:
    """sha256 of every file (to prove inputs stay byte-identical)."""
    return {str(p): hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths}


def bake_moves(out) -> tuple[float, int]:
    """Largest |ΔP| UsdSkel.BakeSkinning of the stage ``out`` gives any mesh's points at any of its time
    samples (0: nothing is skinned a second time), and the number of SkelRoots baked."""
    from pxr import Gf, Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(str(out))
    meshes = [UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    before = {m.GetPath(): {t: np.asarray(m.GetPointsAttr().Get(t)) for t in m.GetPointsAttr().GetTimeSamples()}
              for m in meshes}
    stage.SetEditTarget(stage.GetSessionLayer())
    roots = [UsdSkel.Root(p) for p in stage.Traverse() if p.IsA(UsdSkel.Root)]
    for root in roots:
        assert UsdSkel.BakeSkinning(root, Gf.Interval.GetFullInterval())
    moved = 0.0
    for m in meshes:
        for t, p in before[m.GetPath()].items():
            moved = max(moved, float(np.abs(np.asarray(m.GetPointsAttr().Get(t)) - p).max(initial=0.0)))
    return moved, len(roots)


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
