"""Frame selection: FrameSpec parsing and picking authored time samples."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import UsdUtils  # Tf.ErrorException is a RuntimeError

from .errors import UsdPipelineError, tf_message


@dataclass(frozen=True)
class FrameRange:
    """One part of a FrameSpec: ``start:end x stride`` in time codes (a single frame has start == end)."""

    start: float
    end: float
    stride: float = 1.0

    def text(self) -> str:
        if self.start == self.end:
            return f"{self.start:g}"
        return f"{self.start:g}:{self.end:g}" + (f"x{self.stride:g}" if self.stride != 1.0 else "")


def _time_code_ranges(spec):
    """The ``UsdUtils.TimeCodeRange`` of each comma-separated part of the FrameSpec ``spec`` (empty parts
    skipped). Raises UsdPipelineError naming a part that is not a valid FrameSpec."""
    for part in str(spec).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            rng = UsdUtils.TimeCodeRange.CreateFromFrameSpec(part)
        except RuntimeError as exc:  # Tf.ErrorException: message names the spec
            raise UsdPipelineError(f"invalid frame spec {part!r}: {tf_message(exc)}") from None
        if not rng.IsValid():
            raise UsdPipelineError(f"invalid frame spec {part!r}")
        yield rng


def parse_frame_ranges(spec) -> list[FrameRange]:
    """A FrameSpec (``1:100x2``, ``101``, ``1:10,20:30``) -> its ranges, via
    ``UsdUtils.TimeCodeRange.CreateFromFrameSpec``, without enumerating the frames (``1:100000000`` is
    three numbers). Time codes (a sequence of numbers) become single-frame ranges. Raises
    UsdPipelineError on a bad or empty spec."""
    if not isinstance(spec, str):
        times = np.asarray(spec, dtype=np.float64).ravel()
        if times.size == 0:
            raise UsdPipelineError("empty frame range")
        if not np.all(np.isfinite(times)):
            raise UsdPipelineError(f"frame time codes must be finite, got {times[~np.isfinite(times)][0]!r}")
        return [FrameRange(float(t), float(t)) for t in np.unique(times)]
    ranges = []
    for rng in _time_code_ranges(spec):
        start, end = rng.startTimeCode.GetValue(), rng.endTimeCode.GetValue()
        stride = abs(float(rng.stride)) or 1.0
        ranges.append(FrameRange(min(start, end), max(start, end), stride))
    if not ranges:
        raise UsdPipelineError(f"frame spec {spec!r} selects no frames (empty frame range)")
    return ranges


def select_authored(samples, ranges, *, eps: float | None = None) -> np.ndarray:
    """The authored time codes among ``samples`` (float64, sorted) that ``ranges`` select, exactly as
    authored: a stride-1 range takes every sample in ``[start - eps, end + eps]`` (sub-frames and drifting
    codes such as ``5.0000004`` included); a longer stride or a single frame takes the samples within
    ``eps`` of one of its frames. ``eps`` defaults to ``tol.time_code``."""
    from ..tolerances import tol

    eps = tol.time_code if eps is None else float(eps)
    samples = np.asarray(samples, dtype=np.float64)
    keep = np.zeros(samples.shape, dtype=bool)
    for r in ranges:
        inside = (samples >= r.start - eps) & (samples <= r.end + eps)
        if r.stride != 1.0 or r.start == r.end:
            steps = (samples - r.start) / r.stride
            inside &= np.abs(steps - np.round(steps)) * r.stride <= eps
        keep |= inside
    return samples[keep]


def uncorrected_times(corrected, times) -> np.ndarray:
    """The float64 ``times`` farther than tol.time_code from every one of the sorted ``corrected``."""
    from ..tolerances import tol

    corrected = np.asarray(corrected, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    if not times.size or not corrected.size:
        return times
    pos = np.searchsorted(corrected, times)
    below = corrected[np.clip(pos - 1, 0, len(corrected) - 1)]
    above = corrected[np.clip(pos, 0, len(corrected) - 1)]
    return times[np.minimum(np.abs(below - times), np.abs(above - times)) > tol.time_code]
