"""Warp kernels and device functions only: no launches, no allocation, no I/O.

Layout shared by every kernel (see :class:`wvp.slots.BlockLayout`): points are ``[frames, slots]`` vec3
arrays whose inner size is a multiple of :data:`wvp.tolerances.BLOCK_DIM`, each block of slots belonging to
one shell; reductions go through ``wp.tile_sum`` + ``wp.tile_atomic_add`` into flat ``[frames * shells]``
float64 accumulators (one atomic per block, never one per element).
"""
