"""OpenCL backend: wvp's volume correction with the kernels of ``kernels_cl/`` through pyopencl.

``pyopencl`` is imported by :mod:`wvp.opencl.runtime` only, and lazily: ``import wvp.opencl`` works without
it. Devices are ``"opencl"`` (the first GPU of any platform, else the first device) or ``"opencl:P:D"``.

- :func:`correct_points` (:mod:`wvp.opencl.improved`): every frame of a chunk in one launch, data kept on the
  device, the stop test in a kernel; the same method and settings as the Warp core.
- :func:`thesis_correct_points` (:mod:`wvp.opencl.thesis`): the thesis's design (appendix B), one frame at a
  time with a host loop, the reference for ``wvp bench opencl``.
- :mod:`wvp.opencl.layout`: the kernels' padded slot layout, built by the Warp layout's own builder.
"""

from .improved import CHUNK_BYTES, correct_points
from .runtime import (
    INSTALL_HINT,
    KERNEL_FILES,
    Backend,
    build_options,
    devices,
    get_backend,
    kernel_source,
    select_devices,
)
from .thesis import thesis_correct_points

__all__ = [
    "CHUNK_BYTES",
    "INSTALL_HINT",
    "KERNEL_FILES",
    "Backend",
    "build_options",
    "correct_points",
    "devices",
    "get_backend",
    "kernel_source",
    "select_devices",
    "thesis_correct_points",
]
