/* common.cl -- shared definitions, prepended to every wvp OpenCL program (OpenCL 1.1 C).
 *
 * Warp twin: wvp/tolerances.py (BLOCK_DIM) and the float64 accumulators of the wvp/kernels modules.
 *
 * Build defines (set by wvp/opencl/):
 *   WVP_BLOCK  work-group size of every tiled reduction; each shell's vertex and triangle ranges are
 *              padded to a multiple of it, so one work-group never spans two shells.
 *   WVP_FP64   1 when the device has cl_khr_fp64: partial sums and shell totals are double.
 *              0: float partials, shell totals compensated (Kahan) in float and the reported volumes
 *              re-summed by the host in float64.
 */
#ifndef WVP_BLOCK
#define WVP_BLOCK 256
#endif
#ifndef WVP_FP64
#define WVP_FP64 0
#endif

#if WVP_FP64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double acc_t;
typedef double3 acc3_t;
#define wvp_acc3(v) convert_double3(v)
#else
typedef float acc_t;
typedef float3 acc3_t;
#define wvp_acc3(v) (v)
#endif

/* Plain functions (no `inline`/`static`: OpenCL 1.1 C has no storage classes, C99 inline may not link).
 * Tree reduction of one value per work-item over a work-group of WVP_BLOCK items (dimension 0).
 * Every work-item must call it (it holds barriers). Returns the group sum in work-item 0. */
acc_t wvp_group_sum(local acc_t* scratch, acc_t value)
{
    int lid = get_local_id(0);
    scratch[lid] = value;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int s = WVP_BLOCK / 2; s > 0; s >>= 1) {
        if (lid < s)
            scratch[lid] += scratch[lid + s];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    return scratch[0];
}

/* Compensated (Kahan) accumulation: keeps float totals of many partials to ~1 ulp. */
void wvp_kahan_add(acc_t* sum, acc_t* carry, acc_t value)
{
    acc_t y = value - *carry;
    acc_t t = *sum + y;
    *carry = (t - *sum) - y;
    *sum = t;
}
