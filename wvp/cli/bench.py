"""``wvp bench``: forwards to the benchmark suites in :mod:`wvp.bench`."""

from __future__ import annotations


def _cmd_bench(args, rest) -> int:
    from .. import bench  # the benchmark suites (wvp.bench): kernels, passes, methods, opencl, usd, cluster

    return int(bench.main(list(rest)) or 0)
