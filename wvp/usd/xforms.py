"""World transforms of prims per time code, for previews."""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom  # Tf.ErrorException is a RuntimeError

from .errors import UsdPipelineError
from .reader import open_source


def world_transforms(source, prim_paths, time_codes) -> tuple[str, dict]:
    """The stage's up axis (``Y`` or ``Z``) and, per prim path, its local-to-world matrices at
    ``time_codes`` -> float64 [F, 4, 4], row-vector convention (``world = [x y z 1] @ M``)."""
    stage = open_source(source)[0]
    out = {}
    for path in prim_paths:
        prim = stage.GetPrimAtPath(path)
        if not prim:
            raise UsdPipelineError(f"prim {path} not found")
        xf = UsdGeom.Imageable(prim)
        out[path] = np.stack([np.array(xf.ComputeLocalToWorldTransform(Usd.TimeCode(float(t))), dtype=np.float64)
                              for t in time_codes])
    return str(UsdGeom.GetStageUpAxis(stage)), out
