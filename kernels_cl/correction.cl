/* correction.cl -- the stop test, the Lagrange coefficient and the weighted correction
 * (docs/method.md §4-5; thesis Eq. 2.2-2.3, 3.4).
 *
 * Warp twins: wvp/kernels/correction.py step_control (shell_step), apply_step (the wvp-mode update),
 * paper_update (paper mode), flip_factors, scale_directions, cubic, cap_cubic and solve_step.
 *
 * shell_step: NDRange [frames]; one work-item per frame walks its shells (few), so the per-frame
 *   iteration count needs no atomics and the host reads back only one int (any_active) per iteration.
 *   Vol_s = sum of the shell's volume tiles + its caps (compensated sum), dV = V0_s - Vol_s,
 *   err = |dV| / |V0_s|. The shell stops for good when err <= max(tolerance, floor_s) or, wvp mode, when
 *   err >= the previous measurement's err, or when S_s <= 0 (every weight 0). Active shells get
 *   coef_s = dV / S_s (paper mode's step; in wvp mode the linear estimate that vertex_factors reads, replaced
 *   by shell_solve's exact step).
 *   Buffers: vol_partials acc_t [F, tt]; caps acc_t [F, loop_count]; s_partials acc_t [F, vt];
 *   shell_ttile / shell_vtile int [shell_count + 1] (tile ranges of each shell); loop_shell int [L];
 *   target acc_t [shell_count]; volume acc_t [F, shell_count] (written: this measurement);
 *   volume_first acc_t [F, shell_count] (written when iteration == 0); prev_err acc_t, active int,
 *   coef float [F, shell_count]; iterations int [F]; any_active int [1] (set to 1, never cleared here).
 *   iteration < 0 means "final measurement": volumes only, no stop test, no step.
 *
 * apply_correction: 2D NDRange (vp, frames).
 *   wvp mode:   u_v = t_s w_v g_v, t_s the exact step of shell_solve.
 *   paper mode: p_v = w_v dV <n_v, g_v> / sum_w <n_w, g_w>^2, u_v = p_v n_v, no clamp.
 *   points float4 [F, vp] += u (real vertices of active shells only).
 */

acc_t wvp_shell_volume(global const acc_t* vol_partials, global const acc_t* caps,
                              global const int* shell_ttile, global const int* loop_shell,
                              int f, int s, int tt, int loop_count)
{
    acc_t sum = 0, carry = 0;
    for (int j = shell_ttile[s]; j < shell_ttile[s + 1]; ++j)
        wvp_kahan_add(&sum, &carry, vol_partials[(size_t)f * tt + j]);
    for (int l = 0; l < loop_count; ++l)
        if (loop_shell[l] == s)
            wvp_kahan_add(&sum, &carry, caps[(size_t)f * loop_count + l]);
    return sum;
}

kernel void shell_step(global const acc_t* vol_partials,
                       global const acc_t* caps,
                       global const acc_t* s_partials,
                       global const int* shell_ttile,
                       global const int* shell_vtile,
                       global const int* loop_shell,
                       global const acc_t* target,
                       int shell_count,
                       int tt,
                       int vt,
                       int loop_count,
                       int iteration,
                       int paper,
                       float tolerance,
                       global const acc_t* floor,
                       global acc_t* volume,
                       global acc_t* volume_first,
                       global acc_t* prev_err,
                       global int* active,
                       global float* coef,
                       global int* iterations,
                       global int* any_active)
{
    int f = get_global_id(0);
    int stepped = 0;
    for (int s = 0; s < shell_count; ++s) {
        size_t fs = (size_t)f * shell_count + s;
        acc_t vol = wvp_shell_volume(vol_partials, caps, shell_ttile, loop_shell, f, s, tt, loop_count);
        volume[fs] = vol;
        if (iteration < 0)
            continue;
        if (iteration == 0)
            volume_first[fs] = vol;
        acc_t dv = target[s] - vol;
        acc_t scale = fabs(target[s]) > 0 ? fabs(target[s]) : (acc_t)1;
        acc_t err = fabs(dv) / scale;
        int on = active[fs];
        if (on && (err <= fmax((acc_t)tolerance, floor[fs]) || (!paper && iteration > 0 && err >= prev_err[fs])))
            on = 0;
        prev_err[fs] = err;
        float c = 0.0f;
        if (on) {
            acc_t sum = 0, carry = 0;
            for (int j = shell_vtile[s]; j < shell_vtile[s + 1]; ++j)
                wvp_kahan_add(&sum, &carry, s_partials[(size_t)f * vt + j]);
            if (sum > 0) {
                c = (float)(dv / sum);
                stepped = 1;
            } else {
                on = 0; /* nothing can move (all weights 0): the shell is done */
            }
        }
        active[fs] = on;
        coef[fs] = c;
    }
    if (stepped) {
        iterations[f] += 1;
        any_active[0] = 1;
    }
}

kernel void apply_correction(global float4* points,
                             global const float4* grad,
                             global const float* weight,
                             global const int* vertex_shell,
                             global const float* coef,
                             global const int* active,
                             int shell_count,
                             int vp,
                             int paper)
{
    int v = get_global_id(0);
    int f = get_global_id(1);
    int s = vertex_shell[v];
    if (s < 0)
        return;
    size_t fs = (size_t)f * shell_count + s;
    if (!active[fs])
        return;
    size_t fv = (size_t)f * vp + v;
    float4 g = grad[fv];
    float3 u;
    if (paper) {
        float len = length(g.xyz);
        float3 n = len > 0.0f ? g.xyz / len : (float3)(0.0f);
        u = wvp_paper_step(coef[fs], weight[fv], g.w, n);
    } else {
        u = (coef[fs] * weight[fv]) * g.xyz;
    }
    points[fv] += (float4)(u, 0.0f);
}

/* ---- the exact step: factors, cubic sums, caps, solve ---- */

/* The direction of vertex slot v at frame f: w_v g_v (wvp mode). */
acc3_t wvp_direction(global const float4* grad, global const float* weight, size_t fv)
{
    return wvp_acc3(weight[fv] * grad[fv].xyz);
}

/* vertex_factors: 2D NDRange (vp, frames), after cubic_partials stage 0. Each vertex of a flagged shell takes the
 * least factor of its triangles (tri_factor float [F, tp], written by stage 0), 1 elsewhere (Warp twin: the
 * factor lowering of correction.cubic); factor float [F, vp]. */
kernel void vertex_factors(global const float* tri_factor,
                           global const int* vt_offsets,
                           global const int* vt_triangles,
                           global const int* vertex_shell,
                           global const int* flagged,
                           int shell_count,
                           int vp,
                           int tp,
                           global float* factor)
{
    int v = get_global_id(0);
    int f = get_global_id(1);
    int s = vertex_shell[v];
    float phi = 1.0f;
    if (s >= 0 && flagged[(size_t)f * shell_count + s])
        for (int k = vt_offsets[v]; k < vt_offsets[v + 1]; ++k)
            phi = fmin(phi, tri_factor[(size_t)f * tp + vt_triangles[k]]);
    factor[(size_t)f * vp + v] = phi;
}

/* scale_directions: 2D NDRange (vp, frames): g *= factor (Warp twin: correction.scale_directions). */
kernel void scale_directions(global const float* factor, global float4* grad)
{
    size_t fv = (size_t)get_global_id(1) * get_global_size(0) + get_global_id(0);
    float phi = factor[fv];
    if (phi < 1.0f)
        grad[fv] = (float4)(grad[fv].xyz * phi, grad[fv].w);
}

/* cubic_partials: 2D NDRange (tp, frames), local (WVP_BLOCK, 1). Per triangle tile, the sums of
 * wvp_cubic_triangle (c1, c2, c3, |c0|) and the no-flip bounds along d = w g: partials acc_t [F, tt, 4], bounds
 * acc_t [F, tt, 2] (the tile's least wvp_triangle_reach on the side of the linear step coef, as wvp_reach_bounds;
 * Warp twin: correction.cubic). Stage 0 covers the stepping shells (every shell with every_frame, the first pass,
 * for the floors) and writes each triangle's factor wvp_reach_factor for coef into tri_factor float [F, tp],
 * flagging a shell (flagged int [F, shells]) where one is below 1; stage 1 recomputes the flagged shells' tiles
 * along the scaled directions (a work-group is one shell: the others keep stage 0's). */
kernel void cubic_partials(global const float4* points,
                           global const float4* reference,
                           global const float4* grad,
                           global const float* weight,
                           global const int* tri,
                           global const int* tri_shell,
                           global const float4* origin,
                           global const int* active,
                           global const float* coef,
                           int shell_count,
                           int vp,
                           int tp,
                           int every_frame,
                           int stage,
                           float margin,
                           global acc_t* partials,
                           global acc_t* bounds,
                           global float* tri_factor,
                           global int* flagged)
{
    local acc_t scratch[WVP_BLOCK];
    local float least[WVP_BLOCK];
    int t = get_global_id(0);
    int f = get_global_id(1);
    int lid = get_local_id(0);
    int group_shell = tri_shell[get_group_id(0) * WVP_BLOCK];  /* padding rows: -1, a group is one shell */
    int s = tri_shell[t];
    if (stage == 1 && (group_shell < 0 || !flagged[(size_t)f * shell_count + group_shell]))
        return;  /* uniform across the work-group */
    acc_t terms[4] = {0, 0, 0, 0};
    float reach = WVP_NO_REACH;
    float phi = 1.0f;
    size_t fs = (size_t)f * shell_count + (s < 0 ? 0 : s);
    int stepping = s >= 0 && active[fs];
    if (s >= 0 && (every_frame || stepping)) {
        global const float4* p = points + (size_t)f * vp;
        global const float4* r = reference + (size_t)f * vp;
        size_t base = (size_t)f * vp;
        int i0 = tri[3 * t], i1 = tri[3 * t + 1], i2 = tri[3 * t + 2];
        acc3_t o = wvp_acc3(origin[s].xyz);
        acc3_t a = wvp_acc3(p[i0].xyz) - o, b = wvp_acc3(p[i1].xyz) - o, c = wvp_acc3(p[i2].xyz) - o;
        acc3_t da = wvp_direction(grad, weight, base + i0), db = wvp_direction(grad, weight, base + i1);
        acc3_t dc = wvp_direction(grad, weight, base + i2);
        acc_t cubic[4];
        wvp_cubic_triangle(a, b, c, da, db, dc, cubic);
        terms[0] = cubic[1];
        terms[1] = cubic[2];
        terms[2] = cubic[3];
        terms[3] = fabs(cubic[0]);
        if (stepping) {
            reach = wvp_triangle_reach(wvp_acc3(r[i0].xyz), wvp_acc3(r[i1].xyz), wvp_acc3(r[i2].xyz), a, b, c, da, db,
                                       dc, (acc_t)coef[fs]);
            phi = wvp_reach_factor(reach, (acc_t)coef[fs], margin);
        }
    }
    if (stage == 0) {
        tri_factor[(size_t)f * tp + t] = phi;
        if (phi < 1.0f)
            flagged[fs] = 1;
    }
    size_t tile = (size_t)f * (tp / WVP_BLOCK) + get_group_id(0);
    for (int q = 0; q < 4; ++q) {
        acc_t total = wvp_group_sum(scratch, terms[q]);
        if (lid == 0)
            partials[4 * tile + q] = total;
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    least[lid] = reach;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int w = WVP_BLOCK / 2; w > 0; w >>= 1) {
        if (lid < w)
            least[lid] = fmin(least[lid], least[lid + w]);
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) {
        acc_t neg, pos;
        wvp_reach_bounds(least[0], sign(coef[(size_t)f * shell_count + (group_shell < 0 ? 0 : group_shell)]), &neg,
                         &pos);
        bounds[2 * tile] = neg;
        bounds[2 * tile + 1] = pos;
    }
}

/* cap_cubic: NDRange (loop_count, frames). A virtual cap's coefficients along d (wvp_cubic_cap): caps acc_t
 * [F, loop_count, 3] (Warp twin: correction.cap_cubic and the caps' part of solve_step). */
kernel void cap_cubic(global const float4* points,
                      global const float4* grad,
                      global const float* weight,
                      global const int* loop_offsets,
                      global const int* loop_vertices,
                      global const int* loop_shell,
                      global const float4* origin,
                      int vp,
                      int loop_count,
                      global acc_t* caps)
{
    int l = get_global_id(0);
    int f = get_global_id(1);
    if (l >= loop_count)
        return;
    global const float4* p = points + (size_t)f * vp;
    size_t base = (size_t)f * vp;
    acc3_t o = wvp_acc3(origin[loop_shell[l]].xyz);
    int begin = loop_offsets[l], n = loop_offsets[l + 1] - begin;
    acc3_t zero = (acc3_t)((acc_t)0);
    acc3_t m = zero, dm = zero, s0 = zero, s1 = zero, s2 = zero;
    for (int i = 0; i < n; ++i) {
        int vi = loop_vertices[begin + i], vn = loop_vertices[begin + (i + 1) % n];
        acc3_t b = wvp_acc3(p[vi].xyz) - o, bn = wvp_acc3(p[vn].xyz) - o;
        acc3_t d = wvp_direction(grad, weight, base + vi), dn = wvp_direction(grad, weight, base + vn);
        m += b;
        dm += d;
        s0 += cross(bn, b);
        s1 += cross(dn, b) + cross(bn, d);
        s2 += cross(dn, d);
    }
    acc_t out[3];
    wvp_cubic_cap(m / (acc_t)n, dm / (acc_t)n, s0, s1, s2, out);
    for (int q = 0; q < 3; ++q)
        caps[((size_t)f * loop_count + l) * 3 + q] = out[q];
}

/* shell_solve: NDRange [frames], after cubic_partials and cap_cubic. Per shell: the exact step size of a
 * stepping shell into coef (wvp_exact_step on a_i = c_i / 6, the caps included), 0 otherwise; on the first
 * pass (iteration 0) the float32 floor FLT_EPSILON sum|c0| / (6 |V0|) (Warp twin: correction.solve_step). */
kernel void shell_solve(global const acc_t* partials,
                        global const acc_t* bounds,
                        global const acc_t* caps,
                        global const int* shell_ttile,
                        global const int* loop_shell,
                        global const acc_t* target,
                        global const acc_t* volume,
                        global const int* active,
                        int shell_count,
                        int tt,
                        int loop_count,
                        int iteration,
                        float margin,
                        global float* coef,
                        global acc_t* floor,
                        global int* flagged)
{
    int f = get_global_id(0);
    for (int s = 0; s < shell_count; ++s) {
        size_t fs = (size_t)f * shell_count + s;
        acc_t c[4] = {0, 0, 0, 0};
        acc_t neg = -WVP_HUGE, pos = WVP_HUGE;
        for (int j = shell_ttile[s]; j < shell_ttile[s + 1]; ++j) {
            size_t tile = (size_t)f * tt + j;
            for (int q = 0; q < 4; ++q)
                c[q] += partials[4 * tile + q];
            neg = fmax(neg, bounds[2 * tile]);
            pos = fmin(pos, bounds[2 * tile + 1]);
        }
        for (int l = 0; l < loop_count; ++l)
            if (loop_shell[l] == s)
                for (int q = 0; q < 3; ++q)
                    c[q] += caps[((size_t)f * loop_count + l) * 3 + q];
        if (iteration == 0)
            floor[fs] = (acc_t)FLT_EPSILON * c[3] / ((acc_t)6 * fabs(target[s]));
        float t = 0.0f;
        if (active[fs])
            t = (float)wvp_exact_step(target[s] - volume[fs], c[0] / (acc_t)6, c[1] / (acc_t)6, c[2] / (acc_t)6,
                                      neg, pos, (acc_t)margin);
        coef[fs] = t;
        flagged[fs] = 0;
    }
}
