"""The QC heat ramp: displacement lengths -> RGB, shared by ``--qc``'s displayColor and ``wvp preview``.

``t = clip(value / scale, 0, 1)`` (``scale`` ≤ 0: t = 0) maps to ``(t, 1 − |2t − 1|, 1 − t)``: blue where
nothing moved, green half-way, red at ``scale``. The red channel is ``t`` itself, so
``red × scale`` gives the displacement back (:func:`heat_values`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["heat_colors", "heat_values"]


def heat_colors(values, scale: float) -> np.ndarray:
    """float [N] displacement lengths (stage units) -> float32 [N, 3] RGB in [0, 1]."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    t = np.clip(v / scale, 0.0, 1.0) if scale > 0 else np.zeros_like(v)
    return np.stack([t, 1.0 - np.abs(2.0 * t - 1.0), 1.0 - t], axis=1).astype(np.float32)


def heat_values(colors, scale: float) -> np.ndarray:
    """The inverse of :func:`heat_colors` below saturation: float [N, 3] RGB -> float64 [N] lengths."""
    return np.asarray(colors, dtype=np.float64).reshape(-1, 3)[:, 0] * float(scale)
