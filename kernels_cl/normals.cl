/* normals.cl -- face normals, vertex normals and the volume gradient (docs/method.md §3; thesis §2.1.3, §2.3).
 *
 * Warp twin: wvp/kernels/normals.py paper_normals / ring_normal_sum (and the gradient pass of
 * wvp/kernels/correction.py measure): one-ring sums, tiled |g|^2 denominators (terms from terms.cl).
 *
 *   n_t = (b-a) x (c-a)               (length = 2 * area; caps never contribute)
 *   g_v = 1/6 sum_{t containing v} n_t = dVol/dv
 *   n_v = normalize(sum n_t)          (0 when the sum vanishes), so <n_v, g_v> = |g_v|
 *
 * vertex_gradients: 2D NDRange (vp, frames), local (WVP_BLOCK, 1); vertices grouped by shell, each shell
 *   padded to a multiple of WVP_BLOCK (vertex_shell = -1 on padding).
 *   Buffers: points float4 [F, vp]; tri int [3 * tp]; vt_offsets int [vp + 1], vt_triangles int [nnz]
 *   (CSR vertex -> incident triangles); weight float [F, vp]; grad float4 [F, vp] (xyz = g_v,
 *   w = <n_v, g_v>); partials acc_t [F, vp / WVP_BLOCK], the tile sums of the constraint denominator:
 *     wvp mode   S = sum_v w_v |g_v|^2            (exact weighted Lagrange step)
 *     paper mode S = sum_v <n_v, g_v>^2           (Eq. 2.3 / 3.4: the denominator is NOT weighted)
 */

kernel void vertex_gradients(global const float4* points,
                             global const int* tri,
                             global const int* vt_offsets,
                             global const int* vt_triangles,
                             global const int* vertex_shell,
                             global const float* weight,
                             int vp,
                             int paper,
                             global float4* grad,
                             global acc_t* partials)
{
    local acc_t scratch[WVP_BLOCK];
    int v = get_global_id(0);
    int f = get_global_id(1);
    size_t fv = (size_t)f * vp + v;
    acc_t value = 0;
    if (vertex_shell[v] >= 0) {
        global const float4* p = points + (size_t)f * vp;
        float3 nsum = (float3)(0.0f);
        for (int k = vt_offsets[v]; k < vt_offsets[v + 1]; ++k) {
            int t = vt_triangles[k];
            float3 a = p[tri[3 * t]].xyz, b = p[tri[3 * t + 1]].xyz, c = p[tri[3 * t + 2]].xyz;
            nsum += cross(b - a, c - a);
        }
        float3 g = wvp_gradient(nsum);
        float len = length(nsum);
        float3 n = len > 0.0f ? nsum / len : (float3)(0.0f);
        float ng = dot(n, g);
        grad[fv] = (float4)(g, ng);
        value = paper ? (acc_t)ng * (acc_t)ng : wvp_denominator_term(weight[fv], g);
    }
    acc_t total = wvp_group_sum(scratch, value);
    if (get_local_id(0) == 0)
        partials[(size_t)f * (vp / WVP_BLOCK) + get_group_id(0)] = total;
}
