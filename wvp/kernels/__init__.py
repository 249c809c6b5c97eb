"""Warp kernels and device functions only: no launches, no allocation, no I/O.

Layout shared by every kernel (see :class:`wvp.slots.BlockLayout`): points are ``[frames, slots]`` vec3
arrays whose inner size is a multiple of :data:`wvp.tolerances.BLOCK_DIM`, each block of slots belonging to
one shell; reductions go through ``wp.tile_sum`` + ``wp.tile_atomic_add`` into flat ``[frames * shells]``
float64 accumulators (one atomic per block, never one per element).
"""

import inspect

import warp as wp

from ..tolerances import BLOCK_DIM

#: The module options of every kernel module here (``wp.set_module_options(KERNEL_OPTIONS)`` after its imports):
#: no adjoint kernels, since nothing in wvp differentiates through them, so a cold start compiles half the code.
KERNEL_OPTIONS = {"enable_backward": False}


def occupancy_kernel(blocks: int):
    """``@wp.kernel`` whose CUDA build must fit ``blocks`` blocks of ``BLOCK_DIM`` threads on a multiprocessor
    (``__launch_bounds__(BLOCK_DIM, blocks)``: the compiler keeps to 65,536 / (blocks · BLOCK_DIM) registers a
    thread and spills the rest), for a kernel whose register count, not its memory traffic, would otherwise
    bound how many of its blocks run at once (docs/performance.md). Launch it with at most ``BLOCK_DIM``
    threads a block. Plain ``@wp.kernel`` on a Warp without ``launch_bounds``; the CPU build is unchanged."""
    if "launch_bounds" not in inspect.signature(wp.kernel).parameters:
        return wp.kernel
    return wp.kernel(launch_bounds=(BLOCK_DIM, blocks))
