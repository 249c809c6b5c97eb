/* correction.cl -- the stop test, the Lagrange coefficient and the weighted correction
 * (docs/method.md §4-5; thesis Eq. 2.2-2.3, 3.4).
 *
 * Warp twins: wvp/kernels/correction.py step_control (shell_step), stepped_point / apply_step
 * (wvp-mode update with the clamp) and paper_update (paper mode).
 *
 * shell_step: NDRange [frames]; one work-item per frame walks its shells (few), so the per-frame
 *   iteration count needs no atomics and the host reads back only one int (any_active) per iteration.
 *   Vol_s = sum of the shell's volume tiles + its caps (compensated sum), dV = V0_s - Vol_s,
 *   err = |dV| / |V0_s|. The shell stops for good when err <= tolerance or, wvp mode, when err >= the
 *   previous measurement's err, or when S_s <= 0 (every weight 0). Active shells get coef_s = dV / S_s.
 *   Buffers: vol_partials acc_t [F, tt]; caps acc_t [F, loop_count]; s_partials acc_t [F, vt];
 *   shell_ttile / shell_vtile int [shell_count + 1] (tile ranges of each shell); loop_shell int [L];
 *   target acc_t [shell_count]; volume acc_t [F, shell_count] (written: this measurement);
 *   volume_first acc_t [F, shell_count] (written when iteration == 0); prev_err acc_t, active int,
 *   coef float [F, shell_count]; iterations int [F]; any_active int [1] (set to 1, never cleared here).
 *   iteration < 0 means "final measurement": volumes only, no stop test, no step.
 *
 * apply_correction: 2D NDRange (vp, frames).
 *   wvp mode:   u_v = coef_s w_v g_v, scaled down to length radius_v when longer.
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
        if (on && (err <= tolerance || (!paper && iteration > 0 && err >= prev_err[fs])))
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
                             global const float* radius,
                             global const int* vertex_shell,
                             global const float* coef,
                             global const int* active,
                             int shell_count,
                             int vp,
                             int paper,
                             int clamp)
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
        u = clamp ? wvp_step(coef[fs], weight[fv], g.xyz, radius[fv]) : (coef[fs] * weight[fv]) * g.xyz;
    }
    points[fv] += (float4)(u, 0.0f);
}
