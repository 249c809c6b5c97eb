/* deformation.cl -- deformation gradient and Frobenius weights (docs/method.md §5; thesis Eq. 3.1-3.3).
 *
 * Warp twins: wvp/kernels/deformation.py triangle_deformation (reference_metric, metric_deformation),
 * vertex_deformation and deformation_weights (the measuring pass is
 * wvp/kernels/correction.py measure; every formula from terms.cl (wvp/kernels/terms.py).
 *
 * triangle_dg: 2D NDRange (tp, frames). Per triangle, reference v1 v2 v3 and deformed w1 w2 w3:
 *   v4 = v1 + (v2-v1)x(v3-v1) / sqrt(|(v2-v1)x(v3-v1)|)   (likewise w4; Sumner & Popovic 2004)
 *   V = [v2-v1, v3-v1, v4-v1] (columns), W likewise, Q = W V^-1 (Eq. 3.1), DG_t = ||Q||_F (Eq. 3.2).
 *   Q is never formed: the measures come from the deformed edges mapped through the reference's triangle
 *   factor (wvp_reference_metric, wvp_metric_deformation; docs/method.md §5).
 *   measure 0: ||Q||_F (Eq. 3.2, paper); measure 1: the rotation-free strain ||Q^T Q - I||_F (wvp).
 *   A degenerate reference triangle (|e1 x e2| <= degenerate_area) has no Q: the identity is used.
 *   Buffers: reference float4 [Fr, vp] read at frame f * ref_frame_stride (0: one shared reference,
 *   1: one reference per frame, e.g. the previous input frame); points float4 [F, vp]; tri int [3 * tp];
 *   tri_shell int [tp] (-1 padding); dg float [F, tp].
 *
 * vertex_setup: 2D NDRange (vp, frames), local (WVP_BLOCK, 1), on the INPUT frame.
 *   deformation: DGV_v = sum_{t containing v} DG_t / |T_v| (Eq. 3.3), and per tile the (min, max) of
 *   DGV over real vertices with at least one triangle -> minmax_partials float2 [F, vp / WVP_BLOCK].
 * frame_minmax: NDRange [frames]; reduces the tiles to minmax float2 [F].
 * vertex_weights: 2D NDRange (vp, frames). global: w_v = mask_v. deformation: x = (DGV_v - min) / (max - min)
 *   clamped to [0, 1]; a field with max - min <= min_range (tol.deformation_range) is constant and gives
 *   uniform weights w_v = mask_v (min-max would blow a rigid frame's float32 noise up to [0, 1]); else
 *   w_v = mask_v * (1 - x) with complement
 *   (the thesis: maximum deformation -> minimum participation), else mask_v * x.
 *   Computed once per frame from the input frame, never per iteration.
 */

kernel void triangle_dg(global const float4* reference,
                        int ref_frame_stride,
                        global const float4* points,
                        global const int* tri,
                        global const int* tri_shell,
                        int vp,
                        int tp,
                        float degenerate_area,
                        int measure,
                        global float* dg)
{
    int t = get_global_id(0);
    int f = get_global_id(1);
    if (tri_shell[t] < 0)
        return;
    global const float4* r = reference + (size_t)f * ref_frame_stride * vp;
    global const float4* p = points + (size_t)f * vp;
    int i0 = tri[3 * t], i1 = tri[3 * t + 1], i2 = tri[3 * t + 2];
    float4 metric = wvp_reference_metric(r[i0].xyz, r[i1].xyz, r[i2].xyz, degenerate_area);
    dg[(size_t)f * tp + t] = wvp_metric_deformation(p[i0].xyz, p[i1].xyz, p[i2].xyz, metric, measure);
}

kernel void vertex_setup(global const float4* points,
                         global const int* tri,
                         global const int* vt_offsets,
                         global const int* vt_triangles,
                         global const int* vertex_shell,
                         global const float* dg,
                         int vp,
                         int tp,
                         int deformation,
                         global float* dgv,
                         global float2* minmax_partials)
{
    local float lo[WVP_BLOCK];
    local float hi[WVP_BLOCK];
    int v = get_global_id(0);
    int f = get_global_id(1);
    int lid = get_local_id(0);
    size_t fv = (size_t)f * vp + v;
    float vmin = INFINITY, vmax = -INFINITY;
    if (vertex_shell[v] >= 0) {
        float dsum = 0.0f;
        int begin = vt_offsets[v], end = vt_offsets[v + 1];
        if (deformation)
            for (int k = begin; k < end; ++k)
                dsum += dg[(size_t)f * tp + vt_triangles[k]];
        if (deformation) {
            float mean = end > begin ? dsum / (float)(end - begin) : 0.0f;
            dgv[fv] = mean;
            if (end > begin) {
                vmin = mean;
                vmax = mean;
            }
        }
    }
    if (!deformation)
        return; /* uniform across the work-group: no barrier follows for anyone */
    lo[lid] = vmin;
    hi[lid] = vmax;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int s = WVP_BLOCK / 2; s > 0; s >>= 1) {
        if (lid < s) {
            lo[lid] = fmin(lo[lid], lo[lid + s]);
            hi[lid] = fmax(hi[lid], hi[lid + s]);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0)
        minmax_partials[(size_t)f * (vp / WVP_BLOCK) + get_group_id(0)] = (float2)(lo[0], hi[0]);
}

kernel void frame_minmax(global const float2* minmax_partials, int tile_count, global float2* minmax)
{
    int f = get_global_id(0);
    float2 m = (float2)(INFINITY, -INFINITY);
    for (int j = 0; j < tile_count; ++j) {
        float2 x = minmax_partials[(size_t)f * tile_count + j];
        m = (float2)(fmin(m.x, x.x), fmax(m.y, x.y));
    }
    minmax[f] = m;
}

kernel void vertex_weights(global const float* dgv,
                           global const float2* minmax,
                           global const float* mask,
                           global const int* vertex_shell,
                           int vp,
                           int deformation,
                           int complement,
                           float min_range,
                           global float* weight)
{
    int v = get_global_id(0);
    int f = get_global_id(1);
    size_t fv = (size_t)f * vp + v;
    if (vertex_shell[v] < 0) {
        weight[fv] = 0.0f;
        return;
    }
    float w = mask[v];
    if (deformation) {
        float2 m = minmax[f];
        w *= wvp_deformation_weight(dgv[fv], m.x, m.y, complement, min_range);
    }
    weight[fv] = w;
}
