"""The correction's maths, once: every Warp schedule builds its kernels from these ``@wp.func`` terms.

Each term is the formula of one quantity of ``docs/method.md``; ``kernels_cl/terms.cl`` holds its OpenCL
twin under the same name with a ``wvp_`` prefix, and ``tests/test_terms.py`` checks both against a NumPy
float64 transcription. Warp inlines a ``@wp.func``, so calling a term costs nothing over writing it out.

Conventions: a triangle ``(a, b, c)`` is counter-clockwise seen from outside (a closed shell has positive
volume); ``o`` is the shell's origin (its rest centroid, so float32 points keep their digits); lengths are in
the points' units, volumes in units³; DG values are dimensionless.

- volume (§2 of the method): the signed tetrahedron ``1/6 (a - o) · ((b - a) × (c - a))`` (:func:`cone_volume`,
  :func:`triangle_volume6`, :func:`fan_triangle`), the thesis prism (:func:`prism_volume`, Eq. 2.1) and the
  virtual caps of open shells (:func:`add_cap_terms`, :func:`cap_volume`);
- gradient (§3): ``g_v = 1/6 Σ_{t∋v} n_t``, ``n_t = (b - a) × (c - a)`` (:func:`gradient`);
- step (§4): the direction ``d_v = w_v g_v``, the exact cubic ``V(t) = V + a₁t + a₂t² + a₃t³`` of the
  volume along it (:func:`cubic_triangle`, :func:`cubic_cap`), its first root (:func:`first_root`) and the
  no-flip bound (:func:`flip_bounds`); the thesis's Eq. 2.3 / 3.4 step (:func:`paper_step`);
- deformation (§5): the triangle frame and ``Q = Ṽ V⁻¹`` (:func:`triangle_frame`, :func:`triangle_gradient`,
  Eq. 3.1), its measure without forming ``Q`` (:func:`reference_metric`, :func:`metric_deformation`,
  Eq. 3.2), and the min–max weight (:func:`deformation_weight`).
"""

from typing import Any

import warp as wp

from ..tolerances import tol

MEASURE_FROBENIUS = wp.constant(0)
#: The float32 machine epsilon ``2⁻²³``: the relative rounding of one float32 operation is at most half of it.
FLOAT32_EPSILON = wp.constant(1.1920928955078125e-07)
MEASURE_STRAIN = wp.constant(1)


# -- volume ---------------------------------------------------------------------------------------------


@wp.func
def prism_volume(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d) -> wp.float64:
    """Thesis Eq. 2.1: the prism between the triangle and the xy plane,
    ``1/6 (a_z + b_z + c_z) [(b_x - a_x)(c_y - a_y) - (c_x - a_x)(b_y - a_y)]``. Summed over a closed
    surface it is the enclosed volume."""
    return (
        (a[2] + b[2] + c[2])
        * ((b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]))
        / wp.float64(6.0)
    )


@wp.func
def cone_volume(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, o: wp.vec3d) -> wp.float64:
    """The signed tetrahedron ``1/6 (a-o)·((b-o)×(c-o))`` with apex ``o``, all in float64."""
    return wp.dot(a - o, wp.cross(b - o, c - o)) / wp.float64(6.0)


@wp.func
def triangle_volume6(a: wp.vec3, b: wp.vec3, c: wp.vec3, o: wp.vec3) -> wp.float64:
    """``(a - o) · (b - a) × (c - a)`` (6 × the tetrahedron's volume) from float32 points: the differences in
    float32 (exact enough: they are edges), the products in float64."""
    return wp.dot(wp.vec3d(a - o), wp.cross(wp.vec3d(b - a), wp.vec3d(c - a)))


@wp.func
def fan_triangle(n: wp.vec3, vol: wp.float64, prev: wp.vec3, q: wp.vec3, po: wp.vec3):
    """One triangle of a vertex's fan, from its edge vectors ``prev = q_k - a``, ``q = q_{k+1} - a`` and
    ``po = a - o``: returns ``n + prev × q`` (the ring's normal sum) and ``vol + (a - o) · (prev × q)``
    (6 × the tetrahedron's volume; the float32 term summed in float64)."""
    cr = wp.cross(prev, q)
    return n + cr, vol + wp.float64(wp.dot(po, cr))


@wp.func
def add_cap_terms(
    loop_sum: wp.array2d(dtype=wp.vec3d),
    loop_cross: wp.array2d(dtype=wp.vec3d),
    f: int,
    loop: int,
    p: wp.vec3,
    p_next: wp.vec3,
    o: wp.vec3d,
):
    """Add boundary vertex ``p`` (``p_next`` after it along its loop) to the cap sums of ``loop``:
    ``Σ (b - o)`` and ``Σ (b_{i+1} - o) × (b_i - o)`` (float64), from which :func:`cap_volume` forms the
    cap's volume."""
    rel = wp.vec3d(p) - o
    wp.atomic_add(loop_sum, f, loop, rel)
    wp.atomic_add(loop_cross, f, loop, wp.cross(wp.vec3d(p_next) - o, rel))


@wp.func
def cap_volume(loop_sum: wp.vec3d, loop_cross: wp.vec3d, count: wp.float64) -> wp.float64:
    """The volume of a virtual cap, the fan of loop triangles ``(c, b_{i+1}, b_i)`` around the loop's centroid
    ``c``: ``1/6 (c - o) · Σ (b_{i+1} - o) × (b_i - o)`` with ``c - o = Σ (b - o) / count``."""
    return wp.dot(loop_sum / count, loop_cross) / wp.float64(6.0)


# -- gradient and step ----------------------------------------------------------------------------------


@wp.func
def gradient(normal_sum: wp.vec3) -> wp.vec3:
    """The volume gradient ``g_v = ∂Vol/∂p_v = 1/6 Σ_{t∋v} n_t`` from the ring's normal sum."""
    return normal_sum * (1.0 / 6.0)


@wp.func
def gradient(normal_sum: wp.vec3d) -> wp.vec3d:  # noqa: F811  (the float64 overload)
    """:func:`gradient` of a float64 normal sum."""
    return normal_sum / wp.float64(6.0)


@wp.func
def denominator_term(w: float, g: wp.vec3) -> float:
    """Vertex ``v``'s share ``w_v |g_v|²`` of the step's denominator ``Σ w |g|²`` (float32)."""
    return w * wp.dot(g, g)


@wp.func
def denominator_term(w: wp.float64, g: wp.vec3d) -> wp.float64:  # noqa: F811  (the float64 overload)
    """:func:`denominator_term` in float64."""
    return w * wp.dot(g, g)


@wp.func
def paper_step(c: float, w: float, normal_dot_gradient: float, n: wp.vec3) -> wp.vec3:
    """Thesis Eq. 2.3 / 3.4: ``u = p_v n_v``, ``p_v = w_v ΔV ⟨n_v, g_v⟩ / Σ ⟨n_w, g_w⟩²`` with
    ``c = ΔV / Σ ⟨n_w, g_w⟩²`` (the denominator unweighted, as printed)."""
    return (c * w * normal_dot_gradient) * n


# -- the exact step (method §4) -------------------------------------------------------------------------


@wp.func
def normal_motion(a: Any, b: Any, c: Any, da: Any, db: Any, dc: Any):
    """The triangle's normal along ``t·d`` as a polynomial: ``n(t) = (e₁ + t f₁) × (e₂ + t f₂) = n₀ + t m₁ +
    t² m₂`` with edges ``e₁ = b - a``, ``e₂ = c - a`` and their changes ``f``; returns ``(n₀, m₁, m₂)``
    (float32 or float64 vectors, as given: the kernels form float32 terms and sum them in float64)."""
    e1 = b - a
    e2 = c - a
    f1 = db - da
    f2 = dc - da
    return wp.cross(e1, e2), wp.cross(e1, f2) + wp.cross(f1, e2), wp.cross(f1, f2)


@wp.func
def cubic_from_motion(a: Any, da: Any, n0: Any, m1: Any, m2: Any):
    """``det(a + t da, b + t db, c + t dc) = (a + t da) · n(t)`` expanded: the 4-vector ``(a·n₀,
    a·m₁ + da·n₀, a·m₂ + da·m₁, da·m₂)`` (of the inputs' precision)."""
    return wp.vector(wp.dot(a, n0), wp.dot(a, m1) + wp.dot(da, n0), wp.dot(a, m2) + wp.dot(da, m1), wp.dot(da, m2))


@wp.func
def cubic_triangle(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, da: wp.vec3d, db: wp.vec3d, dc: wp.vec3d) -> wp.vec4d:
    """6 × the coefficients of one triangle's volume term along ``t·d``: with points relative to the shell
    origin, ``det(a + t da, b + t db, c + t dc) = c₀ + c₁t + c₂t² + c₃t³`` (``det(x, y, z) = x · y × z``);
    returns ``(c₀, c₁, c₂, c₃)`` in float64 (:func:`normal_motion`, :func:`cubic_from_motion`)."""
    n0, m1, m2 = normal_motion(a, b, c, da, db, dc)
    return cubic_from_motion(a, da, n0, m1, m2)


@wp.func
def cubic_cap(m: wp.vec3d, dm: wp.vec3d, s0: wp.vec3d, s1: wp.vec3d, s2: wp.vec3d) -> wp.vec3d:
    """6 × the coefficients ``(c₁, c₂, c₃)`` of a virtual cap along ``t·d``: the fan of ``(m, b_{i+1}, b_i)``
    around the loop centroid ``m`` (moving by the mean ``dm`` of the loop's directions), from the loop sums
    ``s0 = Σ b_{i+1} × b_i``, ``s1 = Σ d_{i+1} × b_i + b_{i+1} × d_i``, ``s2 = Σ d_{i+1} × d_i`` (points
    relative to the shell origin): ``(m + t dm) · (s0 + t s1 + t² s2)``."""
    return wp.vec3d(wp.dot(m, s1) + wp.dot(dm, s0), wp.dot(m, s2) + wp.dot(dm, s1), wp.dot(dm, s2))


@wp.func
def quadratic_roots(c0: wp.float64, c1: wp.float64, c2: wp.float64) -> wp.vec2d:
    """The largest negative and the smallest positive real root of ``c0 + c1 t + c2 t²`` (``∓1e300`` where
    there is none), by the cancellation-free formula."""
    neg = wp.float64(-1.0e300)
    pos = wp.float64(1.0e300)
    if c2 == wp.float64(0.0):
        if c1 != wp.float64(0.0):
            r = -c0 / c1
            if r > wp.float64(0.0):
                pos = r
            elif r < wp.float64(0.0):
                neg = r
        return wp.vec2d(neg, pos)
    disc = c1 * c1 - wp.float64(4.0) * c2 * c0
    if disc < wp.float64(0.0):
        return wp.vec2d(neg, pos)
    sq = wp.sqrt(disc)
    q = wp.float64(-0.5) * (c1 + wp.sign(c1) * sq)
    if c1 == wp.float64(0.0):
        q = wp.float64(-0.5) * sq
    r1 = q / c2
    r2 = r1
    if q != wp.float64(0.0):
        r2 = c0 / q
    for r in range(2):
        root = r1
        if r == 1:
            root = r2
        if root > wp.float64(0.0):
            pos = wp.min(pos, root)
        elif root < wp.float64(0.0):
            neg = wp.max(neg, root)
    return wp.vec2d(neg, pos)


@wp.func
def bounds_from_motion(r: wp.vec3d, n0: wp.vec3d, m1: wp.vec3d, m2: wp.vec3d) -> wp.vec2d:
    """:func:`flip_bounds` from the input normal ``r`` and the normal's polynomial (:func:`normal_motion`)."""
    q0 = wp.dot(r, n0)
    if not (q0 > wp.float64(0.0)):
        return wp.vec2d(wp.float64(-1.0e300), wp.float64(1.0e300))
    return quadratic_roots(q0, wp.dot(r, m1), wp.dot(r, m2))


@wp.func
def first_positive_root(q0: float, b: float, q2: float) -> float:
    """The first root ``τ > 0`` of ``q0 + b τ + q2 τ²`` for ``q0 > 0`` and ``b < 0`` or ``q2 < 0``, in float32
    (:func:`side_reach`), or -1 where there is none."""
    scale = 1.0 / wp.max(wp.max(q0, 1.0e-30), wp.max(wp.abs(b), wp.abs(q2)))
    c0 = q0 * scale
    c1 = b * scale
    c2 = q2 * scale
    disc = c1 * c1 - 4.0 * c0 * c2
    if disc < 0.0:
        return -1.0
    sq = wp.sqrt(disc)
    return wp.where(c1 < 0.0, 2.0 * c0, c1 + sq) / wp.where(c1 < 0.0, sq - c1, -2.0 * c2)


#: A one-sided reach (:func:`side_reach`) that bounds nothing: farther than any step, and finite in float32.
NO_REACH = wp.constant(3.0e38)


@wp.func
def side_reach(q0: float, q1: float, q2: float, side: float, horizon: float) -> float:
    """:func:`flip_bounds` on the one side ``side = ±1`` a step goes, from the quadratic ``q(t) = q0 + q1 t +
    q2 t²`` (float32 dots), as the reach ``τ ≥ 0`` along that side: the bound is ``t⁺ = τ`` (``side > 0``) or
    ``t⁻ = −τ`` (:func:`reach_bounds`); ``NO_REACH`` for none. Where ``q`` cannot fall on that side
    (``side·q1 ≥ 0`` and ``q2 ≥ 0``, a growing triangle) there is no bound and no root is solved for.

    Horizon: with ``h = horizon > 0``, a triangle whose ``q`` provably stays positive up to ``h`` on that side
    gets ``h`` as its bound, and no root is solved. The proof is ``q(τ) ≥ q0 − β τ − γ τ² ≥ q0 − β h − γ h²``
    for ``0 ≤ τ ≤ h``, with ``β = max(−b, 0)`` and ``γ = max(−q2, 0)``; it is required to exceed half of
    ``q0``, so float32 rounding cannot fake it. ``h`` is no farther than the root, so the guarantee holds. On a
    cylinder, ``q2`` of most triangles is float32 noise of either sign, and their roots lie thousands of linear
    steps away (docs/performance.md).

    The root is solved in float32 (the dots' own precision; float64 division and square root cost a GPU
    several times as much), on the coefficients divided by the largest of ``q0, |b|, |q2|`` (``b = side·q1``;
    at least 1e-30; the roots are unchanged, and no square under- or overflows float32: a sliver's ``q0`` is
    ~1e-20 on a unit-sized mesh). With ``q0 > 0`` the first root on that side is ``2 q0 / (|b| + √(b² − 4 q0 q2))`` when
    ``b < 0`` (none when the discriminant is negative) and ``(b + √(b² − 4 q0 q2)) / (2 |q2|)`` when
    ``b ≥ 0 > q2``: both free of cancellation, a few float32 ulps against the safeguard's margin of 1/2."""
    b = side * q1
    if not (q0 > 0.0) or side == 0.0 or (b >= 0.0 and q2 >= 0.0):
        return NO_REACH
    tau = horizon
    if not (horizon > 0.0 and 2.0 * (wp.max(-b, 0.0) * horizon + wp.max(-q2, 0.0) * horizon * horizon) < q0):
        tau = first_positive_root(q0, b, q2)
    if tau < 0.0:
        return NO_REACH
    return tau


@wp.func
def reach_bounds(reach: float, side: float) -> wp.vec2d:
    """A reach along ``side`` (:func:`side_reach`; the least over a thread's triangles) as the two-sided
    bounds of :func:`flip_bounds`: ``(-1e300, τ)`` or ``(−τ, 1e300)``, and ``(∓1e300)`` for ``NO_REACH``."""
    if reach >= NO_REACH or side == 0.0:
        return wp.vec2d(wp.float64(-1.0e300), wp.float64(1.0e300))
    if side > 0.0:
        return wp.vec2d(wp.float64(-1.0e300), wp.float64(reach))
    return wp.vec2d(wp.float64(-reach), wp.float64(1.0e300))


@wp.func
def side_bound(q0: float, q1: float, q2: float, side: float, horizon: float) -> wp.vec2d:
    """:func:`side_reach` as the two-sided bounds ``(t⁻, t⁺)`` (:func:`reach_bounds`)."""
    return reach_bounds(side_reach(q0, q1, q2, side, horizon), side)


#: ``tol.normal_resolution``: below it an input triangle's normal is float32 rounding (:func:`normal_resolved`).
NORMAL_RESOLUTION = wp.constant(tol.normal_resolution)


@wp.func
def normal_resolved(n: Any, ra: Any, rb: Any, rc: Any) -> bool:
    """Whether the input triangle ``(ra, rb, rc)``'s normal ``n = (rb − ra) × (rc − ra)`` is more than float32
    rounding: ``|n|² > (NORMAL_RESOLUTION · m)² · 2 (|rb − ra|² + |rc − ra|²)``, ``m`` the largest
    ``|coordinate|``. Where it is not (a triangle the deformer collapsed, e.g. on the inside of a deep bend),
    its direction is the rounding's, and a no-flip bound against it would hold its corners back at random:
    such a triangle sets no bound, as a folded one sets none. The bound functions test it only where they
    found a bound (it is rare, and the test is not free on a GPU). ``vec3`` or ``vec3d`` (the coordinates are
    float32 data all the same), in that precision."""
    e1 = rb - ra
    e2 = rc - ra
    m = wp.max(wp.max(wp.max(wp.abs(ra)), wp.max(wp.abs(rb))), wp.max(wp.abs(rc)))
    m = m * type(m)(NORMAL_RESOLUTION)
    return wp.dot(n, n) > m * m * type(m)(2.0) * (wp.dot(e1, e1) + wp.dot(e2, e2))


@wp.func
def flip_bounds(ra: wp.vec3d, rb: wp.vec3d, rc: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d,
                da: wp.vec3d, db: wp.vec3d, dc: wp.vec3d) -> wp.vec2d:
    """The step sizes ``(t⁻ < 0 < t⁺)`` at which the triangle's normal turns 90° away from its input normal.

    The normal along ``t·d`` is ``n(t) = (e₁ + t f₁) × (e₂ + t f₂) = n₀ + t m₁ + t² m₂`` (``e`` the edges,
    ``f`` their changes), so its dot with the input normal ``r`` is the quadratic
    ``q(t) = r·n₀ + t r·m₁ + t² r·m₂``; ``t⁻, t⁺`` are its roots nearest 0 (``∓1e300`` when there is none).
    A triangle already turned by 90° or more (``q(0) ≤ 0``: degenerate in the input, or folded there) sets
    no bound. Proof sketch of the safeguard: ``q`` is continuous and ``q(0) > 0``; it has no root in
    ``(t⁻, t⁺)``, so every step ``t`` strictly inside keeps ``r·n(t) > 0``; steps start where the previous one
    ended, so by induction no triangle's normal ever turns 90° against the input. A uniform push along the
    normals of a convex surface only grows its triangles (``q`` increases for ``t > 0``): it is never held
    back, while a sharp change of ``d`` across an edge shears the triangle and is."""
    n0, m1, m2 = normal_motion(a, b, c, da, db, dc)
    r = wp.cross(rb - ra, rc - ra)
    bounds = bounds_from_motion(r, n0, m1, m2)
    if bounds[0] > wp.float64(-1.0e300) or bounds[1] < wp.float64(1.0e300):  # noqa: SIM102 (Warp evaluates both operands of `and`)
        if not normal_resolved(r, ra, rb, rc):  # collapsed in the input: no bound
            return wp.vec2d(wp.float64(-1.0e300), wp.float64(1.0e300))
    return bounds


@wp.func
def cubic_value(c1: wp.float64, c2: wp.float64, c3: wp.float64, target: wp.float64, x: wp.float64) -> wp.float64:
    """``c₁x + c₂x² + c₃x³ − target`` (Horner)."""
    return ((c3 * x + c2) * x + c1) * x - target


@wp.func
def first_root(c1: wp.float64, c2: wp.float64, c3: wp.float64, target: wp.float64, limit: wp.float64) -> wp.float64:
    """The first ``τ > 0`` where ``f(τ) = c₁τ + c₂τ² + c₃τ³`` reaches ``target > 0`` (``c₁ > 0``), at most
    ``limit``.

    ``f`` rises from 0 until its first critical point ``τ_c``; if ``f`` does not reach ``target`` before
    ``min(τ_c, limit)`` that end is returned (the most volume the direction can give, or the safeguard's
    bound); otherwise the root, where ``f`` is monotone, by Newton's method kept inside a shrinking bracket
    (bisection when a step leaves it)."""
    crit = quadratic_roots(c1, wp.float64(2.0) * c2, wp.float64(3.0) * c3)[1]
    end = wp.min(crit, limit)
    if end >= wp.float64(1.0e300):  # f increases without bound: find a finite bracket
        end = target / c1
        for _ in range(200):
            if cubic_value(c1, c2, c3, target, end) >= wp.float64(0.0):
                break
            end = end * wp.float64(2.0)
    if cubic_value(c1, c2, c3, target, end) < wp.float64(0.0):
        return end
    lo = wp.float64(0.0)
    hi = end
    x = wp.min(target / c1, end)
    for _ in range(64):
        fx = cubic_value(c1, c2, c3, target, x)
        if fx < wp.float64(0.0):
            lo = x
        else:
            hi = x
        slope = (wp.float64(3.0) * c3 * x + wp.float64(2.0) * c2) * x + c1
        nx = wp.float64(0.5) * (lo + hi)
        if slope > wp.float64(0.0):
            nx = x - fx / slope
            if not (nx > lo and nx < hi):
                nx = wp.float64(0.5) * (lo + hi)
        if wp.abs(nx - x) <= wp.float64(1.0e-15) * wp.abs(x):
            return nx
        x = nx
    return x


@wp.func
def exact_step(dv: wp.float64, a1: wp.float64, a2: wp.float64, a3: wp.float64, t_neg: wp.float64,
               t_pos: wp.float64, margin: wp.float64) -> wp.float64:
    """The step size ``t`` along ``d`` that restores the volume: the first root of
    ``a₁t + a₂t² + a₃t³ = ΔV`` in the direction of ``ΔV`` (``a₁ = Σ w|g|² > 0``), kept within ``margin ×`` the
    no-flip bound on that side (:func:`flip_bounds`). 0 when ``ΔV = 0`` or ``a₁ ≤ 0``."""
    if dv == wp.float64(0.0) or not (a1 > wp.float64(0.0)):
        return wp.float64(0.0)
    sign = wp.float64(1.0)
    limit = margin * t_pos
    if dv < wp.float64(0.0):
        sign = wp.float64(-1.0)
        limit = -margin * t_neg
    return sign * first_root(a1, sign * a2, a3, wp.abs(dv), limit)


@wp.func
def reach_factor(reach: float, t_lin: wp.float64, margin: float) -> float:
    """How much of a step ``t_lin`` (the linear estimate ``ΔV / Σ w|g|²``) a triangle whose no-flip reach on the
    step's side is ``reach`` (:func:`side_reach`) allows its corners: ``min(1, margin · reach / |t_lin|)``, in
    float32 (the reach's own precision). The corrector scales each vertex's direction by the least factor of
    its triangles before it solves the exact step, so that a few sliver triangles (a collapsed crease) do not
    hold the whole shell back; the exact step along the scaled directions is then bounded again
    (:func:`flip_bounds`), which keeps the guarantee."""
    step = float(wp.abs(t_lin))
    if t_lin == wp.float64(0.0) or margin * reach >= step:
        return 1.0
    return wp.max(margin * reach / step, 0.0)


# -- deformation ----------------------------------------------------------------------------------------


@wp.func
def triangle_frame(a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.mat33:
    """``V = [b - a, c - a, v4 - a]`` as columns, ``v4 - a = n / √|n|``, ``n = (b - a) × (c - a)`` (the
    Sumner–Popović fourth vertex; zero when the triangle is degenerate)."""
    e1 = b - a
    e2 = c - a
    n = wp.cross(e1, e2)
    length = wp.length(n)
    e3 = wp.vec3()
    if length > 0.0:
        e3 = n / wp.sqrt(length)
    return wp.matrix_from_cols(e1, e2, e3)


@wp.func
def triangle_gradient(
    reference: wp.array2d(dtype=wp.vec3),
    points: wp.array2d(dtype=wp.vec3),
    fr: int,
    f: int,
    tri: wp.vec3i,
    min_area: float,
) -> wp.mat33:
    """Eq. 3.1: ``Q = Ṽ V⁻¹`` of one triangle (the identity when the reference triangle's doubled area is at
    most ``min_area``)."""
    ra = reference[fr, tri[0]]
    rb = reference[fr, tri[1]]
    rc = reference[fr, tri[2]]
    if wp.length(wp.cross(rb - ra, rc - ra)) <= min_area:
        return wp.identity(n=3, dtype=float)
    v = triangle_frame(ra, rb, rc)
    vt = triangle_frame(points[f, tri[0]], points[f, tri[1]], points[f, tri[2]])
    return vt * wp.inverse(v)


@wp.func
def reference_metric(a: wp.vec3, b: wp.vec3, c: wp.vec3, min_area: float) -> wp.vec4:
    """What :func:`metric_deformation` needs of a reference triangle ``(a, b, c)``: ``(k₀, k₁, k₂, 1 / s₀)``,
    the inverse ``R⁻¹ = [[k₀, k₁], [0, k₂]]`` of the triangle factor of its edges ``[e₁, e₂] = U R``
    (``e₁ = b − a``, ``e₂ = c − a``, ``U`` orthonormal): ``k₀ = 1 / |e₁|``, ``k₁ = −(e₁·e₂) / (|e₁| s₀)``,
    ``k₂ = |e₁| / s₀``, with ``s₀ = |e₁ × e₂|``; formed in float64 and rounded once. The zero vector when the
    doubled area ``s₀`` is at most ``min_area``: a degenerate reference, whose ``Q`` is the identity."""
    e1 = wp.vec3d(b) - wp.vec3d(a)
    e2 = wp.vec3d(c) - wp.vec3d(a)
    s = wp.length(wp.cross(e1, e2))
    metric = wp.vec4()
    if s > wp.float64(min_area):
        l1 = wp.length(e1)
        metric = wp.vec4(float(wp.float64(1.0) / l1), float(-wp.dot(e1, e2) / (l1 * s)), float(l1 / s),
                         float(wp.float64(1.0) / s))
    return metric


@wp.func
def metric_deformation(a: wp.vec3, b: wp.vec3, c: wp.vec3, metric: wp.vec4, measure: int) -> float:
    """Eq. 3.2 ``‖Q‖_F`` (``MEASURE_FROBENIUS``) or the rotation-free strain ``‖QᵀQ − I‖_F`` (``MEASURE_STRAIN``,
    0 for a rigid motion) of ``Q = Ṽ V⁻¹`` (Eq. 3.1) for the triangle ``(a, b, c)`` against the reference of
    ``metric`` (:func:`reference_metric`), without forming ``Q``.

    With the reference's edges ``[e₁, e₂] = U R`` and ``n̂`` its unit normal, ``V = [U, n̂] diag(R, √s₀)`` and
    ``[U, n̂]`` is orthogonal, so ``Q`` is ``W = [f₁, f₂, ñ / √(s s₀)]`` in an orthonormal frame, with
    ``[f₁, f₂] = [ẽ₁, ẽ₂] R⁻¹`` the deformed images of ``U`` and ``s = |ẽ₁ × ẽ₂|``; the third column is normal to
    the first two and has squared length ``σ = s / s₀``. Hence ``‖Q‖²_F = |f₁|² + |f₂|² + σ`` and
    ``‖QᵀQ − I‖²_F = (|f₁|² − 1)² + 2 (f₁·f₂)² + (|f₂|² − 1)² + (σ − 1)²``: a sum of squares whose float32
    rounding grows with the reference's condition ``cond(R)``, as ``Ṽ V⁻¹``'s does (a Gram-matrix form,
    ``cond(R)²``, made slivers' strain noise visible far from a joint)."""
    if metric[3] == 0.0:  # a degenerate reference: Q = I
        if measure == MEASURE_STRAIN:
            return 0.0
        return wp.sqrt(3.0)
    e1 = b - a
    e2 = c - a
    f1 = e1 * metric[0]
    f2 = e1 * metric[1] + e2 * metric[2]
    g11 = wp.dot(f1, f1)
    g12 = wp.dot(f1, f2)
    g22 = wp.dot(f2, f2)
    sigma = wp.length(wp.cross(e1, e2)) * metric[3]
    if measure == MEASURE_STRAIN:
        d1 = g11 - 1.0
        d2 = g22 - 1.0
        d3 = sigma - 1.0
        return wp.sqrt(d1 * d1 + 2.0 * g12 * g12 + d2 * d2 + d3 * d3)
    return wp.sqrt(g11 + g22 + sigma)


@wp.func
def deformation_weight(value: float, lo: float, hi: float, complement: int, min_range: float) -> float:
    """A vertex's weight from its DG value: ``x = (value - lo) / (hi - lo)`` clamped to [0, 1] over the
    frame's range, then ``1 - x`` (``complement``: the thesis's "maximum deformation, minimum participation")
    or ``x``. A field of range at most ``min_range`` is constant and gives 1 (uniform weights)."""
    w = float(1.0)
    if hi - lo > min_range:
        x = wp.clamp((value - lo) / (hi - lo), 0.0, 1.0)
        w = x
        if complement != 0:
            w = 1.0 - x
    return w
