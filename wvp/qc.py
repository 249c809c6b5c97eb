"""The QC colours: the heat ramp (displacement lengths -> RGB, shared by ``--qc``'s displayColor and ``wvp
preview``) and the clusters' colours of ``--display cluster``.

``t = clip(value / scale, 0, 1)`` (``scale`` ≤ 0: t = 0) maps to ``(t, 1 − |2t − 1|, 1 − t)``: blue where
nothing moved, green half-way, red at ``scale``. The red channel is ``t`` itself, so
``red × scale`` gives the displacement back (:func:`heat_values`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["cluster_colors", "heat_colors", "heat_values"]


def heat_colors(values, scale: float) -> np.ndarray:
    """float [N] displacement lengths (stage units) -> float32 [N, 3] RGB in [0, 1]."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    t = np.clip(v / scale, 0.0, 1.0) if scale > 0 else np.zeros_like(v)
    return np.stack([t, 1.0 - np.abs(2.0 * t - 1.0), 1.0 - t], axis=1).astype(np.float32)


def heat_values(colors, scale: float) -> np.ndarray:
    """The inverse of :func:`heat_colors` below saturation: float [N, 3] RGB -> float64 [N] lengths."""
    return np.asarray(colors, dtype=np.float64).reshape(-1, 3)[:, 0] * float(scale)


def cluster_colors(labels) -> np.ndarray:
    """int [N] cluster ids -> float32 [N, 3] RGB: hue ``(0.618034 c) mod 1`` (the golden ratio spreads any
    number of neighbouring ids apart), saturation 0.65, value 0.95; a negative id (no cluster) is grey."""
    c = np.asarray(labels, dtype=np.int64).reshape(-1)
    h = (0.6180339887498949 * np.maximum(c, 0)) % 1.0 * 6.0
    i = np.floor(h).astype(np.int64) % 6
    f = h - np.floor(h)
    v, s = 0.95, 0.65
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    rgb = np.select([i[:, None] == k for k in range(6)],
                    [np.stack(x, 1) for x in ((np.full_like(f, v), t, np.full_like(f, p)),
                                              (q, np.full_like(f, v), np.full_like(f, p)),
                                              (np.full_like(f, p), np.full_like(f, v), t),
                                              (np.full_like(f, p), q, np.full_like(f, v)),
                                              (t, np.full_like(f, p), np.full_like(f, v)),
                                              (np.full_like(f, v), np.full_like(f, p), q))])
    rgb[c < 0] = 0.5
    return rgb.astype(np.float32)
