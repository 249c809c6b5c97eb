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

/* u shortened to length r when longer (the per-step safeguard). */
float3 wvp_clamped(float3 u, float r)
{
    float length_u = length(u);
    return length_u > r ? u * (r / length_u) : u;
}

/* The wvp displacement u = c w g clamped to length r (c = dV / sum w |g|^2). */
float3 wvp_step(float c, float w, float3 g, float r)
{
    return wvp_clamped((c * w) * g, r);
}

/* The clamp radius fraction * sqrt(shortest_sq), shortest_sq the squared shortest incident edge. */
float wvp_clamp_radius(float shortest_sq, float fraction)
{
    return fraction * sqrt(shortest_sq);
}

/* Thesis Eq. 2.3 / 3.4: u = p_v n_v, p_v = w_v dV <n_v, g_v> / sum <n_w, g_w>^2, c = dV / sum <n_w, g_w>^2. */
float3 wvp_paper_step(float c, float w, float normal_dot_gradient, float3 n)
{
    return (c * w * normal_dot_gradient) * n;
}

/* Eq. 3.1: the rows q0, q1, q2 of Q = V~ V^-1 with V = [b - a, c - a, n / sqrt|n|] (Sumner-Popovic fourth
 * vertex); the identity when the reference triangle's doubled area |n| is at most min_area. */
void wvp_triangle_gradient(float3 ra, float3 rb, float3 rc, float3 pa, float3 pb, float3 pc, float min_area,
                           float3* q0, float3* q1, float3* q2)
{
    float3 e1 = rb - ra, e2 = rc - ra;
    float3 c = cross(e1, e2);
    float clen = length(c);
    *q0 = (float3)(1.0f, 0.0f, 0.0f);
    *q1 = (float3)(0.0f, 1.0f, 0.0f);
    *q2 = (float3)(0.0f, 0.0f, 1.0f);
    if (!(clen > min_area))
        return;
    float3 e3 = c / sqrt(clen);
    float inv_det = 1.0f / dot(e3, c);
    float3 r0 = cross(e2, e3) * inv_det, r1 = cross(e3, e1) * inv_det, r2 = c * inv_det;
    float3 d1 = pb - pa, d2 = pc - pa;
    float3 dc = cross(d1, d2);
    float dlen = length(dc);
    float3 d3 = dlen > 0.0f ? dc / sqrt(dlen) : (float3)(0.0f);
    /* Q = d1 r0^T + d2 r1^T + d3 r2^T, by rows */
    *q0 = d1.x * r0 + d2.x * r1 + d3.x * r2;
    *q1 = d1.y * r0 + d2.y * r1 + d3.y * r2;
    *q2 = d1.z * r0 + d2.z * r1 + d3.z * r2;
}

/* Eq. 3.2 ||Q||_F (measure 0) or the rotation-free strain ||Q^T Q - I||_F (measure 1), Q given by rows. */
float wvp_deformation_measure(float3 q0, float3 q1, float3 q2, int measure)
{
    if (measure == 1) {
        float3 c0 = (float3)(q0.x, q1.x, q2.x), c1 = (float3)(q0.y, q1.y, q2.y), c2 = (float3)(q0.z, q1.z, q2.z);
        float e00 = dot(c0, c0) - 1.0f, e11 = dot(c1, c1) - 1.0f, e22 = dot(c2, c2) - 1.0f;
        float e01 = dot(c0, c1), e02 = dot(c0, c2), e12 = dot(c1, c2);
        return sqrt(e00 * e00 + e11 * e11 + e22 * e22 + 2.0f * (e01 * e01 + e02 * e02 + e12 * e12));
    }
    return sqrt(dot(q0, q0) + dot(q1, q1) + dot(q2, q2));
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
