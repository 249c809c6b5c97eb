/* volume.cl -- signed volume of the animated mesh.
 *
 * Part 1: the thesis kernels of appendix B (Tziomakis 2012), kept as they were: OpenCL 1.1 C, float,
 *   prism volume of Eq. 2.1, one work-group reducing the whole mesh in local memory, and the point
 *   update kernel. Reconstructed from the OCR copy; two repairs, both needed to build and to be defined:
 *     - `global read_only int* ind`: the read_only access qualifier is only legal on images (clang
 *       rejects it); it is written `global const int* ind`, which is what it meant.
 *     - the reduction's barrier: the OCR shows it inside `if (tid < s)`; a barrier that not every
 *       work-item reaches is undefined behaviour, so it closes the loop body (the braces the OCR
 *       dropped).
 *   Launch: VolumeComputation with global = local = one work-group (a power of two), `temp` = local
 *   float[local size], `size` = triangle count, `ind` = int[3 * size], `ver` = float4[V]; c = float[1].
 *   Correction with global >= n, ver/u = float4[n].
 *
 * Part 2: wvp's multi-work-group reduction. Warp twins: wvp/kernels/volume.py shell_volume_sums
 *   (prism_volume / cone_volume) and loop_centroids; wvp/kernels/baseline.py atomic_volume is the
 *   one-address float atomic design this replaces.
 *   2D NDRange (padded triangles, frames), local (WVP_BLOCK, 1). Triangles are grouped by shell and
 *   each shell's range is padded to a multiple of WVP_BLOCK (padding: tri = -1), so tile j belongs to
 *   exactly one shell. Each work-group writes one partial sum: partials[f * tile_count + j].
 *     wvp mode:   vol(t) = 1/6 (a-o).((b-o)x(c-o)), o = the shell's rest-pose centroid (origin[s]);
 *                 the terms are evaluated in acc_t from the float32 points.
 *     paper mode: vol(t) = Eq. 2.1, 1/6 (a_z+b_z+c_z)[(b_x-a_x)(c_y-a_y) - (c_x-a_x)(b_y-a_y)].
 *   Buffers: points float4 [F, vp]; tri int [3 * tp] (internal vertex ids); tri_shell int [tp]
 *   (-1 = padding); origin float4 [shell_count]; partials acc_t [F, tp / WVP_BLOCK].
 *   Caps (cap_volumes): each boundary loop L of a shell is closed by the fan (c_L, loop[i+1], loop[i]),
 *   c_L = mean of the loop vertices; wvp mode: its cone volume (1/3)(c_L - o).A_L, A_L = 1/2 sum_i
 *   b_{i+1} x b_i; paper mode: the Eq. 2.1 prism of each fan triangle. Evaluated in acc_t.
 *   NDRange (loop_count, frames); one work-item walks one loop; caps acc_t [F, loop_count].
 */

/* ---------------- Part 1: appendix B ---------------- */

float volume_computation(float4 v0, float4 v1, float4 v2)
{
    float tmp1 = 0;
    float tmp2 = 0;
    float tmp3 = 0;
    float tmp4 = 0;
    float tmp5 = 0;
    tmp1 = v0.z + v1.z + v2.z;
    tmp2 = v1.x - v0.x;
    tmp3 = v2.y - v0.y;
    tmp4 = v2.x - v0.x;
    tmp5 = v1.y - v0.y;
    return ((1.0f / 6.0f) * (((tmp2 * tmp3) - (tmp4 * tmp5)) * tmp1));
}

kernel void VolumeComputation(global float4* ver,
                              global const int* ind,
                              local float* temp,
                              long size,
                              global float* c)
{
    int tid = get_local_id(0);
    int index = get_global_id(0);
    float sum = 0;

    for (int i = tid; i < size; i += get_local_size(0))
    {
        float4 v0 = ver[ind[i * 3]];
        float4 v1 = ver[ind[(i * 3) + 1]];
        float4 v2 = ver[ind[(i * 3) + 2]];
        sum += volume_computation(v0, v1, v2);
    }

    temp[tid] = sum;
    barrier(CLK_LOCAL_MEM_FENCE);

    for (int s = get_local_size(0) / 2; s > 0; s >>= 1)
    {
        if (tid < s)
        {
            temp[tid] += temp[tid + s];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }

    if (tid == 0)
    {
        c[0] = temp[0];
    }
}

kernel void Correction(long n,
                       global float4 *ver,
                       global float4 *u)
{
    int index = get_global_id(0);
    if (index < n)
        ver[index] += u[index];
}

/* ---------------- Part 2: wvp ---------------- */

kernel void volume_partials(global const float4* points,
                            global const int* tri,
                            global const int* tri_shell,
                            global const float4* origin,
                            int vp,
                            int tp,
                            int paper,
                            global acc_t* partials)
{
    local acc_t scratch[WVP_BLOCK];
    int t = get_global_id(0);
    int f = get_global_id(1);
    int s = tri_shell[t];
    acc_t value = 0;
    if (s >= 0) {
        global const float4* p = points + (size_t)f * vp;
        acc3_t a = wvp_acc3(p[tri[3 * t]].xyz), b = wvp_acc3(p[tri[3 * t + 1]].xyz);
        acc3_t c = wvp_acc3(p[tri[3 * t + 2]].xyz);
        value = paper ? wvp_prism_volume(a, b, c) : wvp_cone_volume(a, b, c, wvp_acc3(origin[s].xyz));
    }
    acc_t total = wvp_group_sum(scratch, value);
    if (get_local_id(0) == 0)
        partials[(size_t)f * (tp / WVP_BLOCK) + get_group_id(0)] = total;
}

kernel void cap_volumes(global const float4* points,
                        global const int* loop_offsets,
                        global const int* loop_vertices,
                        global const int* loop_shell,
                        global const float4* origin,
                        int vp,
                        int loop_count,
                        int paper,
                        global acc_t* caps)
{
    int l = get_global_id(0);
    int f = get_global_id(1);
    if (l >= loop_count)
        return;
    global const float4* p = points + (size_t)f * vp;
    acc3_t o = wvp_acc3(origin[loop_shell[l]].xyz);
    int begin = loop_offsets[l], end = loop_offsets[l + 1];
    int n = end - begin;
    acc3_t centre = (acc3_t)((acc_t)0);
    for (int i = begin; i < end; ++i)
        centre += wvp_acc3(p[loop_vertices[i]].xyz);
    centre /= (acc_t)n;
    acc_t vol = 0;
    if (paper) {
        /* Eq. 2.1 prism of every fan triangle (c, loop[i+1], loop[i]) */
        for (int i = 0; i < n; ++i)
            vol += wvp_prism_volume(centre, wvp_acc3(p[loop_vertices[begin + (i + 1) % n]].xyz),
                                    wvp_acc3(p[loop_vertices[begin + i]].xyz));
    } else {
        /* the fan's cone volume from the loop sums sum (b - o) and sum (b_{i+1} - o) x (b_i - o) */
        acc3_t sum = (acc3_t)((acc_t)0), area = (acc3_t)((acc_t)0);
        for (int i = 0; i < n; ++i) {
            acc3_t bi = wvp_acc3(p[loop_vertices[begin + i]].xyz) - o;
            acc3_t bn = wvp_acc3(p[loop_vertices[begin + (i + 1) % n]].xyz) - o;
            sum += bi;
            area += cross(bn, bi);
        }
        vol = wvp_cap_volume(sum, area, (acc_t)n);
    }
    caps[(size_t)f * loop_count + l] = vol;
}
