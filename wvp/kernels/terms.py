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
- step (§4): ``u_v = c w_v g_v`` with ``c = ΔV / Σ w |g|²`` (:func:`step`, :func:`denominator_term`), its
  length clamped to ``r_v`` (:func:`clamped`), ``r_v = fraction × shortest incident edge``
  (:func:`clamp_radius`); the thesis's Eq. 2.3 / 3.4 step (:func:`paper_step`);
- deformation (§5): the triangle frame and ``Q = Ṽ V⁻¹`` (:func:`triangle_frame`, :func:`triangle_gradient`,
  Eq. 3.1), its measure (:func:`deformation_measure`, Eq. 3.2), and the min–max weight
  (:func:`deformation_weight`).
"""

import warp as wp

MEASURE_FROBENIUS = wp.constant(0)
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
def clamped(u: wp.vec3, r: float) -> wp.vec3:
    """``u`` shortened to length ``r`` when longer (the per-step safeguard)."""
    length = wp.length(u)
    if length > r:
        return u * (r / length)
    return u


@wp.func
def step(c: float, w: float, g: wp.vec3, r: float) -> wp.vec3:
    """The wvp displacement ``u = c w g``, clamped to length ``r``: the weighted least-norm solution of the
    linearised constraint ``Σ ⟨g_v, u_v⟩ = ΔV`` for ``c = ΔV / Σ w |g|²``."""
    return clamped((c * w) * g, r)


@wp.func
def clamp_radius(shortest_sq: float, fraction: float) -> float:
    """The clamp radius ``fraction × √shortest_sq``, ``shortest_sq`` the squared shortest incident edge."""
    return fraction * wp.sqrt(shortest_sq)


@wp.func
def paper_step(c: float, w: float, normal_dot_gradient: float, n: wp.vec3) -> wp.vec3:
    """Thesis Eq. 2.3 / 3.4: ``u = p_v n_v``, ``p_v = w_v ΔV ⟨n_v, g_v⟩ / Σ ⟨n_w, g_w⟩²`` with
    ``c = ΔV / Σ ⟨n_w, g_w⟩²`` (the denominator unweighted, as printed)."""
    return (c * w * normal_dot_gradient) * n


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
def deformation_measure(q: wp.mat33, measure: int) -> float:
    """Eq. 3.2 ``‖Q‖_F`` (``MEASURE_FROBENIUS``) or the rotation-free strain ``‖QᵀQ - I‖_F``
    (``MEASURE_STRAIN``, 0 for a rigid motion)."""
    if measure == MEASURE_STRAIN:
        e = wp.transpose(q) * q - wp.identity(n=3, dtype=float)
        return wp.sqrt(wp.ddot(e, e))
    return wp.sqrt(wp.ddot(q, q))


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
