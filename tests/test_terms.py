"""The correction's terms (wvp/kernels/terms.py and their twins in kernels_cl/terms.cl) against NumPy float64.

One test per term: random inputs, the Warp term on every available device, the OpenCL term on the first
OpenCL device (skipped, with the reason, when there is none), both compared with the float64 transcription.
"""

import numpy as np
import pytest
import warp as wp

from wvp.kernels import terms as tk

RNG_SEED = 7
N = 64
#: float32 arithmetic on O(1) inputs, compared with float64 (relative, plus an absolute floor)
RTOL, ATOL = 2e-5, 2e-6


def _vec(rng, n=N, scale=1.0):
    return (rng.standard_normal((n, 3)) * scale).astype(np.float32)


# -- NumPy float64 oracles ------------------------------------------------------------------------------


def np_prism(a, b, c):
    return (a[:, 2] + b[:, 2] + c[:, 2]) * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                                            - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / 6.0


def np_cone(a, b, c, o):
    return np.einsum("ij,ij->i", a - o, np.cross(b - o, c - o)) / 6.0


def np_frame(a, b, c):
    e1, e2 = b - a, c - a
    n = np.cross(e1, e2)
    e3 = n / np.sqrt(np.linalg.norm(n, axis=1))[:, None]
    return np.stack([e1, e2, e3], axis=2)


def np_measure(q, measure):
    if measure == 1:
        e = np.einsum("tki,tkj->tij", q, q) - np.eye(3)
        return np.sqrt((e * e).sum(axis=(1, 2)))
    return np.sqrt((q * q).sum(axis=(1, 2)))


def np_weight(value, lo, hi, complement, min_range):
    spread = hi - lo
    x = np.clip((value - lo) / np.where(spread > min_range, spread, 1.0), 0.0, 1.0)
    w = 1.0 - x if complement else x
    return np.where(spread > min_range, w, 1.0)


# -- Warp harness ---------------------------------------------------------------------------------------


@wp.kernel
def _volume_terms(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3), c: wp.array(dtype=wp.vec3),
                  o: wp.array(dtype=wp.vec3), out: wp.array2d(dtype=wp.float64)):
    i = wp.tid()
    out[i, 0] = tk.prism_volume(wp.vec3d(a[i]), wp.vec3d(b[i]), wp.vec3d(c[i]))
    out[i, 1] = tk.cone_volume(wp.vec3d(a[i]), wp.vec3d(b[i]), wp.vec3d(c[i]), wp.vec3d(o[i]))
    out[i, 2] = tk.cone_volume(wp.vec3d(a[i]), wp.vec3d(b[i]), wp.vec3d(c[i]), wp.vec3d(o[i]))
    n, vol = tk.fan_triangle(wp.vec3(), wp.float64(0.0), b[i] - a[i], c[i] - a[i], a[i] - o[i])
    out[i, 3] = vol / wp.float64(6.0)
    out[i, 4] = tk.cap_volume(wp.vec3d(a[i]), wp.vec3d(b[i]), wp.float64(3.0))
    out[i, 5] = wp.float64(n[2])


@wp.kernel
def _step_terms(g: wp.array(dtype=wp.vec3), u: wp.array(dtype=wp.vec3), s: wp.array2d(dtype=wp.float32),
                out: wp.array2d(dtype=wp.vec3), scalars: wp.array2d(dtype=wp.float32)):
    i = wp.tid()
    c, w, ndg = s[i, 0], s[i, 1], s[i, 3]
    out[i, 0] = tk.gradient(g[i])
    out[i, 1] = tk.paper_step(c, w, ndg, u[i])
    scalars[i, 0] = tk.denominator_term(w, g[i])
    scalars[i, 1] = tk.deformation_weight(s[i, 4], s[i, 5], s[i, 6], 1, 1e-4)
    scalars[i, 2] = tk.deformation_weight(s[i, 4], s[i, 5], s[i, 6], 0, 1e-4)


@wp.kernel
def _deformation_terms(ra: wp.array(dtype=wp.vec3), rb: wp.array(dtype=wp.vec3), rc: wp.array(dtype=wp.vec3),
                       pa: wp.array(dtype=wp.vec3), pb: wp.array(dtype=wp.vec3), pc: wp.array(dtype=wp.vec3),
                       q_out: wp.array(dtype=wp.mat33), measures: wp.array2d(dtype=wp.float32)):
    i = wp.tid()
    q_out[i] = tk.triangle_frame(pa[i], pb[i], pc[i]) * wp.inverse(tk.triangle_frame(ra[i], rb[i], rc[i]))
    metric = tk.reference_metric(ra[i], rb[i], rc[i], 1.0e-6)
    measures[i, 0] = tk.metric_deformation(pa[i], pb[i], pc[i], metric, tk.MEASURE_FROBENIUS)
    measures[i, 1] = tk.metric_deformation(pa[i], pb[i], pc[i], metric, tk.MEASURE_STRAIN)


def _inputs():
    rng = np.random.default_rng(RNG_SEED)
    a, b, c, o = (_vec(rng) for _ in range(4))
    g, u = _vec(rng), _vec(rng)
    s = np.stack([rng.uniform(-2, 2, N), rng.uniform(0, 1, N), rng.uniform(0.1, 2, N), rng.uniform(-1, 1, N),
                  rng.uniform(0, 3, N), np.full(N, 0.5), np.where(np.arange(N) % 8 == 0, 0.5, 2.5)],
                 axis=1).astype(np.float32)
    return a, b, c, o, g, u, s


def _oracle_steps(g, u, s):
    c, w, ndg = (s[:, k].astype(np.float64) for k in (0, 1, 3))
    g64, u64 = g.astype(np.float64), u.astype(np.float64)
    vectors = [g64 / 6.0, (c * w * ndg)[:, None] * u64]
    scalars = [w * np.sum(g64 * g64, axis=1), np_weight(s[:, 4], s[:, 5], s[:, 6], True, 1e-4),
               np_weight(s[:, 4], s[:, 5], s[:, 6], False, 1e-4)]
    return vectors, scalars


def _oracle_deformation(a, b, c, p):
    q = np.einsum("tij,tjk->tik", np_frame(*(x.astype(np.float64) for x in p)),
                  np.linalg.inv(np_frame(a.astype(np.float64), b.astype(np.float64), c.astype(np.float64))))
    return q, np_measure(q, 0), np_measure(q, 1)


#: the deformation tests' rows: random reference triangles jittered, then RIGID rows moved rigidly (strain 0), the
#: last SLIVERS of them slivers (height 1e-3 of their base), then DEGENERATE rows with a zero-area reference (Q is
#: the identity: ‖Q‖_F = √3, strain 0)
RIGID, SLIVERS, DEGENERATE = slice(N - 16, N - 4), slice(N - 8, N - 4), slice(N - 4, N)


def _deformed(a, b, c):
    """The reference triangles (a, b, c), made degenerate in the DEGENERATE rows, and their deformed copies."""
    rng = np.random.default_rng(RNG_SEED + 1)
    jitter = lambda x: (x + 0.2 * rng.standard_normal(x.shape)).astype(np.float32)
    a, b, c = a.copy(), b.copy(), c.copy()
    base = (b[SLIVERS] - a[SLIVERS]).astype(np.float64)
    across = np.cross(base, rng.standard_normal(base.shape))
    across *= 1e-3 * np.linalg.norm(base, axis=1, keepdims=True) / np.linalg.norm(across, axis=1, keepdims=True)
    c[SLIVERS] = (a[SLIVERS] + 0.4 * base + across).astype(np.float32)
    b[DEGENERATE] = a[DEGENERATE]
    c[DEGENERATE] = a[DEGENERATE]
    p = [jitter(a), jitter(b), jitter(c)]
    angle = 0.9
    rot = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    for k, x in enumerate((a, b, c)):
        p[k][RIGID] = (x[RIGID].astype(np.float64) @ rot.T + [0.5, -1.0, 2.0]).astype(np.float32)
    return (a, b, c), tuple(p)


def _check_deformation(q_got, frobenius, strain, reference, p):
    """Q (unless None) of the regular rows and both measures of every row against the float64 oracle."""
    regular = np.arange(N) < DEGENERATE.start
    q, frob, strn = _oracle_deformation(*(x[regular] for x in reference), [x[regular] for x in p])
    if q_got is not None:
        np.testing.assert_allclose(q_got[regular], q, rtol=1e-3, atol=1e-3 * np.abs(q).max())
    np.testing.assert_allclose(frobenius[regular], frob, rtol=1e-3)
    np.testing.assert_allclose(strain[regular], strn, rtol=1e-3, atol=1e-3 * strn.max())
    assert np.all(strain[RIGID][: SLIVERS.start - RIGID.start] < 1e-5), strain[RIGID]
    # a sliver's strain carries the float32 rounding of its points times cond(R) ~ 1e3, not cond(R)² ~ 1e6
    assert np.all(strain[SLIVERS] < 2e-3), strain[SLIVERS]
    np.testing.assert_allclose(frobenius[DEGENERATE], np.sqrt(3.0), rtol=1e-6)
    np.testing.assert_array_equal(strain[DEGENERATE], 0.0)


def test_volume_terms_match_float64(device):
    """prism (Eq. 2.1), cone and fan_triangle (the tetrahedron 1/6 (a-o)·(b-a)×(c-a)),
    cap_volume and the fan's normal sum, on random triangles."""
    a, b, c, o = _inputs()[:4]
    out = wp.zeros((N, 6), dtype=wp.float64, device=device)
    arrays = [wp.array(x, dtype=wp.vec3, device=device) for x in (a, b, c, o)]
    wp.launch(_volume_terms, dim=N, inputs=arrays, outputs=[out], device=device)
    got = out.numpy()
    a64, b64, c64, o64 = (x.astype(np.float64) for x in (a, b, c, o))
    cone = np_cone(a64, b64, c64, o64)
    np.testing.assert_allclose(got[:, 0], np_prism(a64, b64, c64), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got[:, 1], cone, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got[:, 2], cone, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(got[:, 3], cone, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(got[:, 4], np.einsum("ij,ij->i", a64 / 3.0, b64) / 6.0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got[:, 5], np.cross(b64 - a64, c64 - a64)[:, 2], rtol=RTOL, atol=ATOL)


def test_step_terms_match_float64(device):
    """gradient, paper_step (Eq. 2.3), denominator_term and deformation_weight (both weightings, a constant
    field gives 1)."""
    _, _, _, _, g, u, s = _inputs()
    out = wp.zeros((N, 2), dtype=wp.vec3, device=device)
    scalars = wp.zeros((N, 3), dtype=wp.float32, device=device)
    wp.launch(_step_terms, dim=N, inputs=[wp.array(g, dtype=wp.vec3, device=device),
                                          wp.array(u, dtype=wp.vec3, device=device),
                                          wp.array(s, dtype=wp.float32, device=device)],
              outputs=[out, scalars], device=device)
    vectors, expected = _oracle_steps(g, u, s)
    for k, want in enumerate(vectors):
        np.testing.assert_allclose(out.numpy()[:, k], want, rtol=RTOL, atol=ATOL, err_msg=f"vector term {k}")
    for k, want in enumerate(expected):
        np.testing.assert_allclose(scalars.numpy()[:, k], want, rtol=RTOL, atol=ATOL, err_msg=f"scalar term {k}")


def test_deformation_terms_match_float64(device):
    """triangle_frame / Q = Ṽ V⁻¹ (Eq. 3.1), and reference_metric / metric_deformation (‖Q‖_F, ‖QᵀQ − I‖_F
    from the Gram matrices) against ‖·‖ of the float64 Q: random, rigidly moved and degenerate triangles."""
    reference, p = _deformed(*_inputs()[:3])
    q_out = wp.zeros(N, dtype=wp.mat33, device=device)
    measures = wp.zeros((N, 2), dtype=wp.float32, device=device)
    arrays = [wp.array(x, dtype=wp.vec3, device=device) for x in (*reference, *p)]
    wp.launch(_deformation_terms, dim=N, inputs=arrays, outputs=[q_out, measures], device=device)
    _check_deformation(q_out.numpy(), measures.numpy()[:, 0], measures.numpy()[:, 1], reference, p)


# -- OpenCL twins (kernels_cl/terms.cl) -----------------------------------------------------------------

_CL_TESTS = r"""
kernel void volume_terms(global const float4* a, global const float4* b, global const float4* c,
                         global const float4* o, global acc_t* out)
{
    int i = get_global_id(0);
    acc3_t a3 = wvp_acc3(a[i].xyz), b3 = wvp_acc3(b[i].xyz), c3 = wvp_acc3(c[i].xyz), o3 = wvp_acc3(o[i].xyz);
    out[3 * i] = wvp_prism_volume(a3, b3, c3);
    out[3 * i + 1] = wvp_cone_volume(a3, b3, c3, o3);
    out[3 * i + 2] = wvp_cap_volume(a3, b3, (acc_t)3);
}

kernel void step_terms(global const float4* g, global const float4* u, global const float* s,
                       global float4* out, global float* scalars)
{
    int i = get_global_id(0);
    global const float* si = s + 7 * i;
    out[2 * i] = (float4)(wvp_gradient(g[i].xyz), 0.0f);
    out[2 * i + 1] = (float4)(wvp_paper_step(si[0], si[1], si[3], u[i].xyz), 0.0f);
    scalars[3 * i] = (float)wvp_denominator_term(si[1], g[i].xyz);
    scalars[3 * i + 1] = wvp_deformation_weight(si[4], si[5], si[6], 1, 1e-4f);
    scalars[3 * i + 2] = wvp_deformation_weight(si[4], si[5], si[6], 0, 1e-4f);
}

kernel void deformation_terms(global const float4* r, global const float4* p, global float* measures)
{
    int i = get_global_id(0);
    float4 metric = wvp_reference_metric(r[3 * i].xyz, r[3 * i + 1].xyz, r[3 * i + 2].xyz, 1e-6f);
    measures[2 * i] = wvp_metric_deformation(p[3 * i].xyz, p[3 * i + 1].xyz, p[3 * i + 2].xyz, metric, 0);
    measures[2 * i + 1] = wvp_metric_deformation(p[3 * i].xyz, p[3 * i + 1].xyz, p[3 * i + 2].xyz, metric, 1);
}
"""


@pytest.fixture(scope="module")
def cl_terms():
    """The terms.cl program with the test kernels above, on the first OpenCL device (fp64 when present)."""
    pyopencl = pytest.importorskip("pyopencl", reason='pyopencl is not installed (pip install "wvp[opencl]")')
    from wvp import opencl

    try:
        backend = opencl.get_backend("opencl")
    except RuntimeError as exc:
        pytest.skip(f"no OpenCL device: {exc}")
    source = opencl.kernel_source("common.cl") + opencl.kernel_source("terms.cl") + _CL_TESTS
    program = pyopencl.Program(backend.context, source).build(options=opencl.build_options(backend.block, backend.fp64))
    return pyopencl, backend, program


def _cl_run(cl_terms, name, inputs, outputs):
    cl, backend, program = cl_terms
    mf = cl.mem_flags
    bufs = [cl.Buffer(backend.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(x))
            for x in inputs]
    outs = [cl.Buffer(backend.context, mf.WRITE_ONLY, size=x.nbytes) for x in outputs]
    getattr(program, name)(backend.queue, (N,), None, *bufs, *outs)
    for host, buf in zip(outputs, outs):
        cl.enqueue_copy(backend.queue, host, buf)
    backend.queue.finish()


def _f4(x):
    return np.concatenate([x, np.zeros((len(x), 1), dtype=np.float32)], axis=1)


def test_cl_volume_terms_match_float64(cl_terms):
    """wvp_prism_volume, wvp_cone_volume, wvp_cap_volume (kernels_cl/terms.cl) against float64."""
    a, b, c, o = _inputs()[:4]
    acc = np.float64 if cl_terms[1].fp64 else np.float32
    out = np.zeros(3 * N, dtype=acc)
    _cl_run(cl_terms, "volume_terms", [_f4(x) for x in (a, b, c, o)], [out])
    out = out.reshape(N, 3)
    a64, b64, c64, o64 = (x.astype(np.float64) for x in (a, b, c, o))
    rtol = 1e-12 if acc is np.float64 else RTOL
    np.testing.assert_allclose(out[:, 0], np_prism(a64, b64, c64), rtol=rtol, atol=rtol)
    np.testing.assert_allclose(out[:, 1], np_cone(a64, b64, c64, o64), rtol=rtol, atol=rtol)
    np.testing.assert_allclose(out[:, 2], np.einsum("ij,ij->i", a64 / 3.0, b64) / 6.0, rtol=rtol, atol=rtol)


def test_cl_step_terms_match_float64(cl_terms):
    """wvp_gradient, wvp_paper_step, wvp_denominator_term and wvp_deformation_weight against float64 (the
    same oracle as the Warp terms)."""
    _, _, _, _, g, u, s = _inputs()
    out = np.zeros((N * 2, 4), dtype=np.float32)
    scalars = np.zeros(N * 3, dtype=np.float32)
    _cl_run(cl_terms, "step_terms", [_f4(g), _f4(u), s.ravel()], [out, scalars])
    vectors, expected = _oracle_steps(g, u, s)
    out, scalars = out.reshape(N, 2, 4)[:, :, :3], scalars.reshape(N, 3)
    for k, want in enumerate(vectors):
        np.testing.assert_allclose(out[:, k], want, rtol=RTOL, atol=ATOL, err_msg=f"vector term {k}")
    for k, want in enumerate(expected):
        np.testing.assert_allclose(scalars[:, k], want, rtol=RTOL, atol=ATOL, err_msg=f"scalar term {k}")


def test_cl_deformation_terms_match_float64(cl_terms):
    """wvp_reference_metric and wvp_metric_deformation (‖Q‖_F, ‖QᵀQ − I‖_F, Eq. 3.1–3.2) against float64."""
    reference, p = _deformed(*_inputs()[:3])
    r4 = _f4(np.stack(reference, axis=1).reshape(-1, 3))
    p4 = _f4(np.stack(p, axis=1).reshape(-1, 3))
    measures = np.zeros(2 * N, dtype=np.float32)
    _cl_run(cl_terms, "deformation_terms", [r4, p4], [measures])
    _check_deformation(None, measures[0::2], measures[1::2], reference, p)


# -- the exact step (method §4) -------------------------------------------------------------------------


def np_det_poly(a, b, c, da, db, dc):
    """6 × the volume term's cubic ``det(a + t da, b + t db, c + t dc)`` by interpolation at four ``t``
    (an oracle independent of the expanded formula): float64 [N, 4] coefficients ``c0 … c3``."""
    ts = np.array([0.0, 1.0, -1.0, 2.0])
    values = np.stack([np.einsum("ij,ij->i", a + t * da, np.cross(b + t * db, c + t * dc)) for t in ts], axis=1)
    return np.linalg.solve(np.vander(ts, 4, increasing=True), values.T).T


def np_flip_roots(ra, rb, rc, a, b, c, da, db, dc):
    """(t⁻, t⁺) of ``r · n(t)`` by interpolation at three ``t`` and numpy.roots (±1e300 where none)."""
    r = np.cross(rb - ra, rc - ra)
    ts = np.array([0.0, 1.0, -1.0])
    q = np.stack([np.einsum("ij,ij->i", r, np.cross((b + t * db) - (a + t * da), (c + t * dc) - (a + t * da)))
                  for t in ts], axis=1)
    coeff = np.linalg.solve(np.vander(ts, 3, increasing=True), q.T).T
    out = np.tile([-1e300, 1e300], (len(a), 1))
    for i, (q0, q1, q2) in enumerate(coeff):
        if not q0 > 0:
            continue
        roots = [x.real for x in np.atleast_1d(np.roots([q2, q1, q0] if abs(q2) > 1e-300 else [q1, q0]))
                 if abs(x.imag) <= 1e-9 * max(1.0, abs(x.real))]
        pos, neg = [x for x in roots if x > 0], [x for x in roots if x < 0]
        out[i] = (max(neg) if neg else -1e300, min(pos) if pos else 1e300)
    return out


def np_exact_step(dv, a1, a2, a3, t_neg, t_pos, margin):
    """The first root of ``a₁t + a₂t² + a₃t³ = ΔV`` along the sign of ``ΔV`` before the first critical point
    and within ``margin ×`` the bound, else that end (numpy.roots)."""
    sign = 1.0 if dv > 0 else -1.0
    limit = margin * (t_pos if dv > 0 else -t_neg)
    c1, c2, c3, target = a1, sign * a2, a3, abs(dv)
    crit = [x.real for x in np.atleast_1d(np.roots([3 * c3, 2 * c2, c1])) if abs(x.imag) < 1e-12 and x.real > 0]
    end = min([limit, *crit])
    roots = [x.real for x in np.roots([c3, c2, c1, -target]) if abs(x.imag) < 1e-9 and 0 < x.real <= end]
    return sign * (min(roots) if roots else end)


@wp.kernel
def _exact_terms(a: wp.array(dtype=wp.vec3d), b: wp.array(dtype=wp.vec3d), c: wp.array(dtype=wp.vec3d),
                 da: wp.array(dtype=wp.vec3d), db: wp.array(dtype=wp.vec3d), dc: wp.array(dtype=wp.vec3d),
                 cubic: wp.array(dtype=wp.vec4d), bounds: wp.array(dtype=wp.vec2d), cap: wp.array(dtype=wp.vec3d)):
    i = wp.tid()
    cubic[i] = tk.cubic_triangle(a[i], b[i], c[i], da[i], db[i], dc[i])
    bounds[i] = tk.flip_bounds(a[i], b[i], c[i], a[i], b[i], c[i], da[i], db[i], dc[i])
    cap[i] = tk.cubic_cap(a[i], da[i], b[i], c[i], db[i])


@wp.kernel
def _solve_terms(coeff: wp.array2d(dtype=wp.float64), out: wp.array2d(dtype=wp.float64)):
    i = wp.tid()
    out[i, 0] = tk.exact_step(coeff[i, 0], coeff[i, 1], coeff[i, 2], coeff[i, 3], coeff[i, 4], coeff[i, 5],
                              wp.float64(0.5))
    reach = float(tk.NO_REACH)  # the bound on the step's side, as a float32 reach
    if coeff[i, 6] > wp.float64(0.0) and coeff[i, 5] < wp.float64(1.0e300):
        reach = float(coeff[i, 5])
    elif coeff[i, 6] < wp.float64(0.0) and coeff[i, 4] > wp.float64(-1.0e300):
        reach = float(-coeff[i, 4])
    out[i, 1] = wp.float64(tk.reach_factor(reach, coeff[i, 6], 0.5))


def _exact_inputs():
    rng = np.random.default_rng(RNG_SEED + 2)
    a, b, c = (rng.standard_normal((N, 3)) for _ in range(3))
    da, db, dc = (0.4 * rng.standard_normal((N, 3)) for _ in range(3))
    coeff = np.stack([rng.uniform(-1, 1, N), rng.uniform(0.5, 2, N), rng.uniform(-1, 1, N), rng.uniform(-1, 1, N),
                      -rng.uniform(0.2, 3, N), rng.uniform(0.2, 3, N), rng.uniform(-2, 2, N)], axis=1)
    coeff[::7, 4:6] = (-1e300, 1e300)  # no bound
    return (a, b, c, da, db, dc), coeff


def test_exact_step_terms_match_float64(device):
    """cubic_triangle against an interpolated float64 det(a + t da, …), cubic_cap against its expansion,
    flip_bounds against numpy.roots of the interpolated r·n(t), exact_step against numpy.roots of the cubic,
    and reach_factor against its formula, on random inputs."""
    (a, b, c, da, db, dc), coeff = _exact_inputs()
    arrays = [wp.array(x, dtype=wp.vec3d, device=device) for x in (a, b, c, da, db, dc)]
    cubic = wp.zeros(N, dtype=wp.vec4d, device=device)
    bounds = wp.zeros(N, dtype=wp.vec2d, device=device)
    cap = wp.zeros(N, dtype=wp.vec3d, device=device)
    wp.launch(_exact_terms, dim=N, inputs=arrays, outputs=[cubic, bounds, cap], device=device)
    np.testing.assert_allclose(cubic.numpy(), np_det_poly(a, b, c, da, db, dc), rtol=1e-9, atol=1e-9)
    expected_cap = np.stack([np.einsum("ij,ij->i", a, c) + np.einsum("ij,ij->i", da, b),
                             np.einsum("ij,ij->i", a, db) + np.einsum("ij,ij->i", da, c),
                             np.einsum("ij,ij->i", da, db)], axis=1)
    np.testing.assert_allclose(cap.numpy(), expected_cap, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(bounds.numpy(), np_flip_roots(a, b, c, a, b, c, da, db, dc), rtol=1e-7)
    out = wp.zeros((N, 2), dtype=wp.float64, device=device)
    wp.launch(_solve_terms, dim=N, inputs=[wp.array(coeff, dtype=wp.float64, device=device)], outputs=[out],
              device=device)
    step = np.array([np_exact_step(*row[:6], 0.5) for row in coeff])
    np.testing.assert_allclose(out.numpy()[:, 0], step, rtol=1e-9, atol=1e-12)
    bound = np.where(coeff[:, 6] < 0, -coeff[:, 4], coeff[:, 5])
    factor = np.clip(0.5 * bound / np.abs(coeff[:, 6]), 0, 1)
    np.testing.assert_allclose(out.numpy()[:, 1], factor, rtol=1e-6)


@wp.kernel
def _side_bounds(q: wp.array2d(dtype=wp.float32), out: wp.array(dtype=wp.vec2d)):
    i = wp.tid()
    out[i] = tk.side_bound(q[i, 0], q[i, 1], q[i, 2], q[i, 3], q[i, 4])


def test_side_bound_float32_root_matches_float64_at_every_scale(device):
    """side_bound's float32 root against the float64 roots of the same float32 quadratics, on quadratics of
    every scale a mesh gives (coefficients 1e-24 … 1e12: slivers to large triangles) and every sign pattern,
    with the step on either side: the same side, the same bound or none, within 8 float32 ulps."""
    rng = np.random.default_rng(RNG_SEED + 5)
    n = 4096
    scale = 10.0 ** rng.uniform(-24, 12, n)
    t_scale = 10.0 ** rng.uniform(-4, 4, n)  # where the roots lie, in step units
    q = _random_quadratics(rng, n, scale, t_scale, horizon=np.zeros(n))
    out = wp.zeros(n, dtype=wp.vec2d, device=device)
    wp.launch(_side_bounds, dim=n, inputs=[wp.array(q, dtype=wp.float32, device=device)], outputs=[out],
              device=device)
    got = out.numpy()
    for i in range(n):
        expected = np.array([-1e300, 1e300])
        root = _first_root(q[i])
        if root is not None:
            expected[0 if q[i, 3] < 0 else 1] = q[i, 3] * root
        np.testing.assert_allclose(got[i], expected, rtol=8 * np.finfo(np.float32).eps, err_msg=str(q[i]))


def _random_quadratics(rng, n, scale, t_scale, *, horizon):
    """float32 rows ``(q0, q1, q2, side, horizon)``: every sign pattern, linear ones, no linear term, folded."""
    q = np.stack([scale * rng.uniform(0.1, 1, n), scale / t_scale * rng.uniform(-2, 2, n),
                  scale / t_scale**2 * rng.uniform(-2, 2, n), rng.choice([-1.0, 1.0], n), horizon], axis=1)
    q[::11, 2] = 0.0  # linear
    q[5::13, 1] = 0.0  # no linear term
    q[7::17, 0] *= -1  # already folded: no bound
    return q.astype(np.float32)


def _first_root(row):
    """The float64 first root ``τ > 0`` of ``q0 + side·q1 τ + q2 τ²`` for ``q0 > 0`` (None where there is none)."""
    q0, q1, q2, side = (float(v) for v in row[:4])
    if not q0 > 0:
        return None
    roots = np.roots([q2, side * q1, q0]) if q2 != 0 else (np.roots([side * q1, q0]) if q1 != 0 else np.array([]))
    real = roots[np.abs(roots.imag) <= 1e-9 * np.abs(roots)].real
    real = real[real > 0]
    return real.min() if len(real) else None


def test_side_bound_horizon_is_never_past_the_root(device):
    """With a horizon ``h``, side_bound gives ``h`` where the cheap proof holds and the root otherwise: the
    bound is never farther than the float64 root (the no-flip guarantee), it is the root itself (8 float32 ulps)
    wherever the root lies within ``h / 4``, and most far roots are spared (the horizon is returned)."""
    q = _horizon_quadratics()
    n = len(q)
    out = wp.zeros(n, dtype=wp.vec2d, device=device)
    wp.launch(_side_bounds, dim=n, inputs=[wp.array(q, dtype=wp.float32, device=device)], outputs=[out],
              device=device)
    got = out.numpy()
    side = q[:, 3].astype(np.float64)
    other = np.where(side < 0, got[:, 1], got[:, 0]) * side
    assert (other == -1e300).all()  # nothing on the other side
    reach = np.where(side < 0, got[:, 0], got[:, 1]) * side
    _check_reaches(q, np.where(reach >= 1e300, np.inf, reach))


def _horizon_quadratics():
    rng = np.random.default_rng(RNG_SEED + 6)
    n = 4096
    scale = 10.0 ** rng.uniform(-24, 12, n)
    t_scale = 10.0 ** rng.uniform(-4, 4, n)
    return _random_quadratics(rng, n, scale, t_scale, horizon=t_scale * 10.0 ** rng.uniform(-2, 2, n))


def _check_reaches(q, reach):
    """The horizon test's contract for the reaches ``reach`` [n] (inf: none) of the rows ``q`` (Warp and OpenCL
    alike): never past the float64 root, the root itself (8 float32 ulps) within ``h / 4``, the horizon for
    most far roots, and with no root none or the horizon."""
    eps = 8 * np.finfo(np.float32).eps
    spared = far = 0
    for i in range(len(q)):
        h, root, bound = float(q[i, 4]), _first_root(q[i]), float(reach[i])
        if root is None:
            assert bound in (np.inf, np.float32(h)), q[i]  # no root: none, or the horizon (still safe)
            continue
        assert bound <= root * (1 + eps), q[i]  # never past the root
        if root <= h / 4:
            np.testing.assert_allclose(bound, root, rtol=eps, err_msg=str(q[i]))
        if root > 4 * h:
            far += 1
            spared += bound == np.float32(h)
    assert far > 500 and spared > 0.5 * far, (far, spared)


_CL_EXACT = r"""
kernel void exact_terms(global const double* v, global double* out)
{
    int i = get_global_id(0);
    global const double* x = v + 18 * i;
    double3 a = (double3)(x[0], x[1], x[2]), b = (double3)(x[3], x[4], x[5]), c = (double3)(x[6], x[7], x[8]);
    double3 da = (double3)(x[9], x[10], x[11]), db = (double3)(x[12], x[13], x[14]);
    double3 dc = (double3)(x[15], x[16], x[17]);
    double cubic[4], cap[3];
    wvp_cubic_triangle(a, b, c, da, db, dc, cubic);
    wvp_cubic_cap(a, da, b, c, db, cap);
    global double* o = out + 8 * i;
    for (int q = 0; q < 4; ++q)
        o[q] = cubic[q];
    for (int q = 0; q < 3; ++q)
        o[4 + q] = cap[q];
    o[7] = wvp_triangle_reach(a, b, c, a, b, c, da, db, dc, 1e-3);  /* a linear step of 1e-3 */
}

kernel void solve_terms(global const double* coeff, global double* out)
{
    int i = get_global_id(0);
    global const double* k = coeff + 7 * i;
    out[2 * i] = wvp_exact_step(k[0], k[1], k[2], k[3], k[4], k[5], 0.5);
    float reach = WVP_NO_REACH;  /* the bound on the step's side, as a float reach */
    if (k[6] > 0.0 && k[5] < WVP_HUGE)
        reach = (float)k[5];
    else if (k[6] < 0.0 && k[4] > -WVP_HUGE)
        reach = (float)-k[4];
    out[2 * i + 1] = wvp_reach_factor(reach, k[6], 0.5f);
}

kernel void side_reaches(global const float* q, global float* out)
{
    int i = get_global_id(0);
    global const float* r = q + 5 * i;
    out[i] = wvp_side_reach(r[0], r[1], r[2], r[3], r[4]);
}
"""


def _cl_exact_program(cl_terms):
    cl, backend, _ = cl_terms
    if not backend.fp64:
        pytest.skip("the OpenCL device has no cl_khr_fp64")
    from wvp import opencl

    source = opencl.kernel_source("common.cl") + opencl.kernel_source("terms.cl") + _CL_EXACT
    return cl.Program(backend.context, source).build(options=opencl.build_options(backend.block, True))


def _cl_exact_terms(cl_terms, program, rows):
    """``exact_terms`` on the triangles ``rows`` = (a, b, c, da, db, dc) [n, 3] each: [n, 8]."""
    cl, backend, _ = cl_terms
    mf = cl.mem_flags
    v = np.ascontiguousarray(np.concatenate(rows, axis=1), dtype=np.float64)
    out = np.zeros(8 * len(v))
    vbuf = cl.Buffer(backend.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=v)
    obuf = cl.Buffer(backend.context, mf.WRITE_ONLY, size=out.nbytes)
    program.exact_terms(backend.queue, (len(v),), None, vbuf, obuf)
    cl.enqueue_copy(backend.queue, out, obuf)
    return out.reshape(len(v), 8)


def test_cl_exact_step_terms_match_float64(cl_terms):
    """The exact step's OpenCL twins (wvp_cubic_triangle, wvp_cubic_cap, wvp_exact_step, wvp_reach_factor)
    against the same float64 oracles as the Warp terms, and wvp_side_reach against the horizon test's contract
    on the same quadratics, on a device with cl_khr_fp64."""
    cl, backend, _ = cl_terms
    program = _cl_exact_program(cl_terms)
    (a, b, c, da, db, dc), coeff = _exact_inputs()
    out = _cl_exact_terms(cl_terms, program, (a, b, c, da, db, dc))
    np.testing.assert_allclose(out[:, :4], np_det_poly(a, b, c, da, db, dc), rtol=1e-9, atol=1e-9)
    expected_cap = np.stack([np.einsum("ij,ij->i", a, c) + np.einsum("ij,ij->i", da, b),
                             np.einsum("ij,ij->i", a, db) + np.einsum("ij,ij->i", da, c),
                             np.einsum("ij,ij->i", da, db)], axis=1)
    np.testing.assert_allclose(out[:, 4:7], expected_cap, rtol=1e-12, atol=1e-12)
    coeff = np.where(np.abs(coeff) >= 1e300, np.sign(coeff) * 1e30, coeff)  # OpenCL's "no bound" is 1e30
    mf = cl.mem_flags
    solved = np.zeros(2 * N)
    cbuf = cl.Buffer(backend.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(coeff.ravel()))
    sbuf = cl.Buffer(backend.context, mf.WRITE_ONLY, size=solved.nbytes)
    program.solve_terms(backend.queue, (N,), None, cbuf, sbuf)
    cl.enqueue_copy(backend.queue, solved, sbuf)
    solved = solved.reshape(N, 2)
    step = np.array([np_exact_step(*row[:6], 0.5) for row in coeff])
    np.testing.assert_allclose(solved[:, 0], step, rtol=1e-9, atol=1e-12)
    bound = np.where(coeff[:, 6] < 0, -coeff[:, 4], coeff[:, 5])
    factor = np.clip(0.5 * bound / np.abs(coeff[:, 6]), 0, 1)
    np.testing.assert_allclose(solved[:, 1], factor, rtol=1e-6)
    q = _horizon_quadratics()
    reach = np.zeros(len(q), dtype=np.float32)
    qbuf = cl.Buffer(backend.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(q.ravel()))
    rbuf = cl.Buffer(backend.context, mf.WRITE_ONLY, size=reach.nbytes)
    program.side_reaches(backend.queue, (len(q),), None, qbuf, rbuf)
    cl.enqueue_copy(backend.queue, reach, rbuf)
    _check_reaches(q, np.where(reach >= np.float32(3e38), np.inf, reach.astype(np.float64)))


def _collapsed_and_thin():
    """Two input triangles whose third corner moves down through the first edge (``dc = (0, -1, 0)``): one
    collapsed to float32 rounding (``c`` 1 ulp off ``b``), one thin but resolved (``c`` 1e-4 off): its normal
    turns 90° at ``t = 1e-4``."""
    a, b = np.array([1.0, 1.0, 0.0]), np.array([1.2, 1.0, 0.0])
    c = np.stack([b + [0.0, float(np.spacing(np.float32(1.0))), 0.0], b + [0.0, 1e-4, 0.0]])
    rows = lambda x: np.repeat(np.asarray(x, dtype=np.float64)[None], 2, axis=0)
    return rows(a), rows(b), c, rows([0.0, 0.0, 0.0]), rows([0.0, 0.0, 0.0]), rows([0.0, -1.0, 0.0])


@wp.kernel
def _resolved32(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3), c: wp.array(dtype=wp.vec3),
                out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = wp.where(tk.normal_resolved(wp.cross(b[i] - a[i], c[i] - a[i]), a[i], b[i], c[i]), 1, 0)


def test_a_collapsed_input_triangle_sets_no_bound(device):
    """``normal_resolved``: an input triangle whose normal is float32 rounding (``tol.normal_resolution``) has
    none, so the no-flip bound (``flip_bounds``, its OpenCL twin) sets it no bound and a bound against a
    random direction cannot hold its corners back; a thin triangle that float32 resolves keeps its bound.
    Its float32 overload (the global method's and the CUDA local bounds') the same way."""
    a, b, c, da, db, dc = _collapsed_and_thin()
    arr = lambda x, t: wp.array(x.astype(np.float64 if t is wp.vec3d else np.float32), dtype=t, device=device)
    cubic = wp.zeros(2, dtype=wp.vec4d, device=device)
    bounds, cap = wp.zeros(2, dtype=wp.vec2d, device=device), wp.zeros(2, dtype=wp.vec3d, device=device)
    wp.launch(_exact_terms, dim=2, inputs=[arr(x, wp.vec3d) for x in (a, b, c, da, db, dc)],
              outputs=[cubic, bounds, cap], device=device)
    got = bounds.numpy()
    np.testing.assert_array_equal(got[0], [-1e300, 1e300])
    np.testing.assert_allclose(got[1, 1], 1e-4, rtol=1e-6)
    out = wp.zeros(2, dtype=wp.int32, device=device)
    wp.launch(_resolved32, dim=2, inputs=[arr(x, wp.vec3) for x in (a, b, c)], outputs=[out], device=device)
    np.testing.assert_array_equal(out.numpy(), [0, 1])


def test_cl_a_collapsed_input_triangle_sets_no_bound(cl_terms):
    """The OpenCL twin (``wvp_normal_resolved`` in ``wvp_triangle_reach``, the reach of the cubic pass) on the
    same two triangles, with a linear step of 1e-3 (a horizon of ``16e-3``, past the thin one's root)."""
    program = _cl_exact_program(cl_terms)
    res = _cl_exact_terms(cl_terms, program, _collapsed_and_thin())
    assert res[0, 7] == np.float32(3e38)  # WVP_NO_REACH
    np.testing.assert_allclose(res[1, 7], 1e-4, rtol=1e-5)
