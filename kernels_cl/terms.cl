/* terms.cl -- the correction's maths, once (docs/method.md); every wvp kernel of kernels_cl/ calls these.
 *
 * Warp twin: wvp/kernels/terms.py; each function here is the term of the same name there with a wvp_
 * prefix, and tests/test_terms.py checks both against a NumPy float64 transcription.
 * Conventions: triangle (a, b, c) counter-clockwise seen from outside; o is the shell's rest centroid;
 * acc_t is double with cl_khr_fp64, else float (common.cl). Plain functions: OpenCL 1.1 C has no inline.
 */

/* Thesis Eq. 2.1: the prism between the triangle and the xy plane (summed over a closed surface: its volume). */
acc_t wvp_prism_volume(acc3_t a, acc3_t b, acc3_t c)
{
    return (a.z + b.z + c.z) * ((b.x - a.x) * (c.y - a.y) - (c.x - a.x) * (b.y - a.y)) / (acc_t)6;
}

/* The signed tetrahedron 1/6 (a-o).((b-o)x(c-o)) with apex o, in acc_t. */
acc_t wvp_cone_volume(acc3_t a, acc3_t b, acc3_t c, acc3_t o)
{
    acc3_t ao = a - o, bo = b - o, co = c - o;
    return (ao.x * (bo.y * co.z - bo.z * co.y) + ao.y * (bo.z * co.x - bo.x * co.z)
            + ao.z * (bo.x * co.y - bo.y * co.x)) / (acc_t)6;
}

/* A virtual cap's volume from its loop sums: 1/6 (sum (b - o) / count) . sum (b_{i+1} - o) x (b_i - o). */
acc_t wvp_cap_volume(acc3_t loop_sum, acc3_t loop_cross, acc_t count)
{
    return dot(loop_sum / count, loop_cross) / (acc_t)6;
}

/* The volume gradient g_v = 1/6 sum_{t containing v} n_t from the ring's normal sum. */
float3 wvp_gradient(float3 normal_sum)
{
    return normal_sum * (1.0f / 6.0f);
}

/* Vertex v's share w_v |g_v|^2 of the step's denominator. */
acc_t wvp_denominator_term(float w, float3 g)
{
    return (acc_t)w * (acc_t)dot(g, g);
}

/* ---- the exact step (docs/method.md §4); in acc_t (double with cl_khr_fp64) ---- */

#define WVP_HUGE ((acc_t)1e30)
/* A one-sided reach that bounds nothing: farther than any step, finite in float (Warp twin: terms.NO_REACH). */
#define WVP_NO_REACH 3.0e38f

/* The triangle's normal along t d as a polynomial n(t) = (e1 + t f1) x (e2 + t f2) = n0 + t m1 + t^2 m2. */
void wvp_normal_motion(acc3_t a, acc3_t b, acc3_t c, acc3_t da, acc3_t db, acc3_t dc, acc3_t* n0, acc3_t* m1,
                       acc3_t* m2)
{
    acc3_t e1 = b - a, e2 = c - a, f1 = db - da, f2 = dc - da;
    *n0 = cross(e1, e2);
    *m1 = cross(e1, f2) + cross(f1, e2);
    *m2 = cross(f1, f2);
}

/* 6 x one triangle's volume coefficients along t d (points relative to the shell origin):
 * det(a + t da, b + t db, c + t dc) = (a + t da) . n(t) = c0 + c1 t + c2 t^2 + c3 t^3; out = (c0, c1, c2, c3). */
void wvp_cubic_triangle(acc3_t a, acc3_t b, acc3_t c, acc3_t da, acc3_t db, acc3_t dc, acc_t* out)
{
    acc3_t n0, m1, m2;
    wvp_normal_motion(a, b, c, da, db, dc, &n0, &m1, &m2);
    out[0] = dot(a, n0);
    out[1] = dot(a, m1) + dot(da, n0);
    out[2] = dot(a, m2) + dot(da, m1);
    out[3] = dot(da, m2);
}

/* 6 x a virtual cap's coefficients (c1, c2, c3) from its loop centroid m, its mean direction dm and the loop
 * sums s0 = sum b_{i+1} x b_i, s1 = sum d_{i+1} x b_i + b_{i+1} x d_i, s2 = sum d_{i+1} x d_i. */
void wvp_cubic_cap(acc3_t m, acc3_t dm, acc3_t s0, acc3_t s1, acc3_t s2, acc_t* out)
{
    out[0] = dot(m, s1) + dot(dm, s0);
    out[1] = dot(m, s2) + dot(dm, s1);
    out[2] = dot(dm, s2);
}

/* The largest negative (*neg) and smallest positive (*pos) real root of c0 + c1 t + c2 t^2 (-+WVP_HUGE: none). */
void wvp_quadratic_roots(acc_t c0, acc_t c1, acc_t c2, acc_t* neg, acc_t* pos)
{
    *neg = -WVP_HUGE;
    *pos = WVP_HUGE;
    acc_t r[2];
    int count = 0;
    if (c2 == (acc_t)0) {
        if (c1 != (acc_t)0) {
            r[0] = -c0 / c1;
            count = 1;
        }
    } else {
        acc_t disc = c1 * c1 - (acc_t)4 * c2 * c0;
        if (disc < (acc_t)0)
            return;
        acc_t sq = sqrt(disc);
        acc_t q = (acc_t)-0.5 * (c1 + (c1 < (acc_t)0 ? -sq : sq));
        r[0] = q / c2;
        r[1] = q != (acc_t)0 ? c0 / q : r[0];
        count = 2;
    }
    for (int i = 0; i < count; ++i) {
        if (r[i] > (acc_t)0)
            *pos = fmin(*pos, r[i]);
        else if (r[i] < (acc_t)0)
            *neg = fmax(*neg, r[i]);
    }
}

/* Whether the input triangle's normal n = (rb - ra) x (rc - ra) is more than float32 rounding:
 * |n|^2 > (WVP_NORMAL_RESOLUTION m)^2 2 (|rb - ra|^2 + |rc - ra|^2), m the largest |coordinate|
 * (tol.normal_resolution). A triangle the deformer collapsed is not, and sets no bound. */
int wvp_normal_resolved(acc3_t n, acc3_t ra, acc3_t rb, acc3_t rc)
{
    acc3_t e1 = rb - ra, e2 = rc - ra;
    acc3_t aa = fabs(ra), ab = fabs(rb), ac = fabs(rc);
    acc_t m = fmax(fmax(fmax(fmax(aa.x, aa.y), fmax(aa.z, ab.x)), fmax(ab.y, ab.z)), fmax(fmax(ac.x, ac.y), ac.z))
              * (acc_t)WVP_NORMAL_RESOLUTION;
    return dot(n, n) > m * m * (acc_t)2 * (dot(e1, e1) + dot(e2, e2));
}

/* The first root tau > 0 of q0 + b tau + q2 tau^2 for q0 > 0 and b < 0 or q2 < 0, in float, or -1 where there
 * is none: the coefficients scaled by the largest of q0, |b|, |q2| (at least 1e-30), then the cancellation-free
 * formula (Warp twin: terms.first_positive_root). */
float wvp_first_positive_root(float q0, float b, float q2)
{
    float scale = 1.0f / fmax(fmax(q0, 1.0e-30f), fmax(fabs(b), fabs(q2)));
    float c0 = q0 * scale, c1 = b * scale, c2 = q2 * scale;
    float disc = c1 * c1 - 4.0f * c0 * c2;
    if (disc < 0.0f)
        return -1.0f;
    float sq = sqrt(disc);
    return (c1 < 0.0f ? 2.0f * c0 : c1 + sq) / (c1 < 0.0f ? sq - c1 : -2.0f * c2);
}

/* The no-flip reach tau >= 0 on the one side (+-1) a step goes, from q(t) = q0 + q1 t + q2 t^2 (in float):
 * WVP_NO_REACH where q cannot fall on that side (side q1 >= 0 and q2 >= 0), where q0 <= 0 (already at 90 degrees
 * or more) or where there is no root; the horizon h itself where q provably stays above q0 / 2 up to h
 * (2 (max(-side q1, 0) h + max(-q2, 0) h^2) < q0), so no root is solved; else the first root (Warp twin:
 * terms.side_reach, whose docstring has the proof). */
float wvp_side_reach(float q0, float q1, float q2, float side, float horizon)
{
    float b = side * q1;
    if (!(q0 > 0.0f) || side == 0.0f || (b >= 0.0f && q2 >= 0.0f))
        return WVP_NO_REACH;
    float tau = horizon;
    if (!(horizon > 0.0f && 2.0f * (fmax(-b, 0.0f) * horizon + fmax(-q2, 0.0f) * horizon * horizon) < q0))
        tau = wvp_first_positive_root(q0, b, q2);
    return tau < 0.0f ? WVP_NO_REACH : tau;
}

/* A reach along side (the least over a work-group's triangles) as two-sided bounds *neg < 0 < *pos, the one on
 * the other side -+WVP_HUGE, both for WVP_NO_REACH (Warp twin: terms.reach_bounds). */
void wvp_reach_bounds(float reach, float side, acc_t* neg, acc_t* pos)
{
    *neg = -WVP_HUGE;
    *pos = WVP_HUGE;
    if (reach >= WVP_NO_REACH || side == 0.0f)
        return;
    if (side > 0.0f)
        *pos = (acc_t)reach;
    else
        *neg = -(acc_t)reach;
}

/* A stepping triangle's no-flip reach on the side of the linear step t_lin (Warp twin: the reach of
 * correction.triangle_step_terms): wvp_side_reach of q(t) = r . n(t), r = (rb - ra) x (rc - ra) the input
 * normal, n(t) = n0 + t m1 + t^2 m2 the normal along t d (wvp_normal_motion of the points relative to the
 * shell origin), the horizon WVP_FLIP_HORIZON |t_lin| (tol.flip_horizon); the dots in acc_t, the reach in
 * float. A reach nearer than the horizon only where the input triangle is resolved (wvp_normal_resolved): a
 * collapsed one sets none. */
float wvp_triangle_reach(acc3_t ra, acc3_t rb, acc3_t rc, acc3_t a, acc3_t b, acc3_t c, acc3_t da, acc3_t db,
                         acc3_t dc, acc_t t_lin)
{
    acc3_t n0, m1, m2;
    wvp_normal_motion(a, b, c, da, db, dc, &n0, &m1, &m2);
    acc3_t r = cross(rb - ra, rc - ra);
    float side = sign((float)t_lin);
    float horizon = (float)((acc_t)WVP_FLIP_HORIZON * fabs(t_lin));
    float reach = wvp_side_reach((float)dot(r, n0), (float)dot(r, m1), (float)dot(r, m2), side, horizon);
    if (reach < horizon && !wvp_normal_resolved(r, ra, rb, rc))
        reach = WVP_NO_REACH;
    return reach;
}

/* c1 x + c2 x^2 + c3 x^3 - target */
acc_t wvp_cubic_value(acc_t c1, acc_t c2, acc_t c3, acc_t target, acc_t x)
{
    return ((c3 * x + c2) * x + c1) * x - target;
}

/* The first tau > 0 where c1 tau + c2 tau^2 + c3 tau^3 reaches target > 0 (c1 > 0), at most limit; the end of
 * the rising part (or limit) when it never does. Newton's method inside a shrinking bracket. */
acc_t wvp_first_root(acc_t c1, acc_t c2, acc_t c3, acc_t target, acc_t limit)
{
    acc_t neg, crit;
    wvp_quadratic_roots(c1, (acc_t)2 * c2, (acc_t)3 * c3, &neg, &crit);
    acc_t end = fmin(crit, limit);
    if (end >= WVP_HUGE) {
        end = target / c1;
        for (int i = 0; i < 200 && wvp_cubic_value(c1, c2, c3, target, end) < (acc_t)0; ++i)
            end *= (acc_t)2;
    }
    if (wvp_cubic_value(c1, c2, c3, target, end) < (acc_t)0)
        return end;
    acc_t lo = 0, hi = end, x = fmin(target / c1, end);
    for (int i = 0; i < 64; ++i) {
        acc_t fx = wvp_cubic_value(c1, c2, c3, target, x);
        if (fx < (acc_t)0)
            lo = x;
        else
            hi = x;
        acc_t slope = ((acc_t)3 * c3 * x + (acc_t)2 * c2) * x + c1;
        acc_t nx = (acc_t)0.5 * (lo + hi);
        if (slope > (acc_t)0) {
            nx = x - fx / slope;
            if (!(nx > lo && nx < hi))
                nx = (acc_t)0.5 * (lo + hi);
        }
        if (fabs(nx - x) <= (acc_t)1e-15 * fabs(x))
            return nx;
        x = nx;
    }
    return x;
}

/* The exact step size along d: the first root of a1 t + a2 t^2 + a3 t^3 = dv in the direction of dv, within
 * margin x the no-flip bound on that side; 0 when dv = 0 or a1 <= 0. */
acc_t wvp_exact_step(acc_t dv, acc_t a1, acc_t a2, acc_t a3, acc_t t_neg, acc_t t_pos, acc_t margin)
{
    if (dv == (acc_t)0 || !(a1 > (acc_t)0))
        return 0;
    if (dv > (acc_t)0)
        return wvp_first_root(a1, a2, a3, dv, margin * t_pos);
    return -wvp_first_root(a1, -a2, a3, -dv, -margin * t_neg);
}

/* How much of the linear step t_lin a triangle whose no-flip reach on the step's side is reach
 * (wvp_triangle_reach) allows its corners: min(1, margin reach / |t_lin|), in float (Warp twin:
 * terms.reach_factor). */
float wvp_reach_factor(float reach, acc_t t_lin, float margin)
{
    float step = (float)fabs(t_lin);
    if (t_lin == (acc_t)0 || margin * reach >= step)
        return 1.0f;
    return fmax(margin * reach / step, 0.0f);
}

/* Thesis Eq. 2.3 / 3.4: u = p_v n_v, p_v = w_v dV <n_v, g_v> / sum <n_w, g_w>^2, c = dV / sum <n_w, g_w>^2. */
float3 wvp_paper_step(float c, float w, float normal_dot_gradient, float3 n)
{
    return (c * w * normal_dot_gradient) * n;
}

/* What wvp_metric_deformation needs of a reference triangle (a, b, c): (k0, k1, k2, 1 / s0), the inverse
 * R^-1 = [[k0, k1], [0, k2]] of the triangle factor of its edges [e1, e2] = U R (e1 = b - a, e2 = c - a, U
 * orthonormal): k0 = 1 / |e1|, k1 = -(e1.e2) / (|e1| s0), k2 = |e1| / s0, s0 = |e1 x e2|; formed in acc_t
 * (double where the device has it) and rounded once; zero when s0 is at most min_area (degenerate: Q = I). */
float4 wvp_reference_metric(float3 a, float3 b, float3 c, float min_area)
{
    acc3_t e1 = wvp_acc3(b) - wvp_acc3(a), e2 = wvp_acc3(c) - wvp_acc3(a);
    acc_t s = length(cross(e1, e2));
    if (!(s > (acc_t)min_area))
        return (float4)(0.0f);
    acc_t l1 = length(e1);
    return (float4)((float)((acc_t)1 / l1), (float)(-dot(e1, e2) / (l1 * s)), (float)(l1 / s),
                    (float)((acc_t)1 / s));
}

/* Eq. 3.2 ||Q||_F (measure 0) or the rotation-free strain ||Q^T Q - I||_F (measure 1) of Q = V~ V^-1 (Eq. 3.1)
 * for the triangle (a, b, c) against the reference of metric, without forming Q: with [f1, f2] = [e1~, e2~] R^-1
 * and sigma = |e1~ x e2~| / s0, ||Q||^2 = |f1|^2 + |f2|^2 + sigma and ||Q^T Q - I||^2 = (|f1|^2 - 1)^2
 * + 2 (f1.f2)^2 + (|f2|^2 - 1)^2 + (sigma - 1)^2. */
float wvp_metric_deformation(float3 a, float3 b, float3 c, float4 metric, int measure)
{
    if (metric.w == 0.0f)
        return measure == 1 ? 0.0f : sqrt(3.0f);
    float3 e1 = b - a, e2 = c - a;
    float3 f1 = e1 * metric.x, f2 = e1 * metric.y + e2 * metric.z;
    float g11 = dot(f1, f1), g12 = dot(f1, f2), g22 = dot(f2, f2);
    float sigma = length(cross(e1, e2)) * metric.w;
    if (measure == 1) {
        float d1 = g11 - 1.0f, d2 = g22 - 1.0f, d3 = sigma - 1.0f;
        return sqrt(d1 * d1 + 2.0f * g12 * g12 + d2 * d2 + d3 * d3);
    }
    return sqrt(g11 + g22 + sigma);
}

/* A vertex's weight from its DG value: x = (value - lo) / (hi - lo) clamped to [0, 1], then 1 - x
 * (complement) or x; a field of range at most min_range is constant and gives 1. */
float wvp_deformation_weight(float value, float lo, float hi, int complement, float min_range)
{
    if (!(hi - lo > min_range))
        return 1.0f;
    float x = clamp((value - lo) / (hi - lo), 0.0f, 1.0f);
    return complement ? 1.0f - x : x;
}
