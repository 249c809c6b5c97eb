"""Headless ray casting for ``wvp preview``: one orthographic ray per pixel against a ``wp.Mesh`` BVH.

Pixel ``(y, x)`` of an H × W image casts the ray ``o(y, x) = corner + (x + ½)·right + (y + ½)·down`` along
the unit ``direction`` (``right`` and ``down`` are one pixel long, in world units; image rows grow
downwards). A hit shades two-sided Lambert with the light at the camera, ``0.25 + 0.75·|n̂ · direction|``
(n̂ the unit face normal: winding does not matter), and interpolates a per-point value with the hit's
barycentrics in Warp's convention, ``u·v₀ + v·v₁ + (1 − u − v)·v₂`` for the face's points
``(p₀, p₁, p₂)``. A miss writes shade −1 (the caller paints the background). Degenerate faces never hit.
"""

import warp as wp

from . import KERNEL_OPTIONS

wp.set_module_options(KERNEL_OPTIONS)


@wp.kernel
def cast_orthographic(
    mesh: wp.uint64,
    indices: wp.array(dtype=wp.int32),
    point_values: wp.array(dtype=wp.float32),
    corner: wp.vec3,
    right: wp.vec3,
    down: wp.vec3,
    direction: wp.vec3,
    max_t: float,
    shade: wp.array2d(dtype=wp.float32),
    value: wp.array2d(dtype=wp.float32),
):
    """Launch [H, W]. ``indices``: int32 [3·triangles] of the mesh; ``point_values``: float32 [points];
    ``shade``/``value``: float32 [H, W] outputs (value 0 where nothing is hit)."""
    y, x = wp.tid()
    origin = corner + (float(x) + 0.5) * right + (float(y) + 0.5) * down
    query = wp.mesh_query_ray(mesh, origin, direction, max_t)
    if query.result:
        n = wp.normalize(query.normal)
        shade[y, x] = 0.25 + 0.75 * wp.abs(wp.dot(n, direction))
        f = query.face
        u = query.u
        v = query.v
        value[y, x] = (
            u * point_values[indices[3 * f]]
            + v * point_values[indices[3 * f + 1]]
            + (1.0 - u - v) * point_values[indices[3 * f + 2]]
        )
    else:
        shade[y, x] = -1.0
        value[y, x] = 0.0
