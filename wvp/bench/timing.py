"""The one best-of-N wall-clock timer of the ``wvp bench`` suites."""

from __future__ import annotations

import math
import time

__all__ = ["best_of"]


def best_of(call, repeat: int, *, warm_up: bool = False) -> tuple[float, object]:
    """``(fastest wall-clock seconds, last result)`` of ``max(1, repeat)`` calls of ``call()``, after one
    untimed call when ``warm_up`` (a program build, a module load). ``call`` must finish its device work
    before it returns (a result read back to the host), or the time is only the launch."""
    if warm_up:
        call()
    best, result = math.inf, None
    for _ in range(max(1, int(repeat))):
        t0 = time.perf_counter()
        result = call()
        best = min(best, time.perf_counter() - t0)
    return best, result
