"""OpenCL backend (wvp.opencl, kernels_cl/): thesis kernels, wvp kernels and the correction against NumPy float64
oracles, and parity with the Warp path.

Skips (with the reason) when pyopencl or an OpenCL platform is missing. The program is built once per
session (module-scoped fixture; wvp.opencl caches it per device).
"""

from __future__ import annotations

import os
import subprocess
import sys
import types
import warnings

import numpy as np
import pytest

import wvp
from wvp.tolerances import tol

# --------------------------------------------------------------------------- fixtures and scenes


def _skip(reason: str):
    """Skip with the reason, or fail where CI promises an OpenCL runtime (WVP_REQUIRE_OPENCL=1)."""
    if os.environ.get("WVP_REQUIRE_OPENCL") == "1":
        pytest.fail(f"WVP_REQUIRE_OPENCL=1 but {reason}")
    pytest.skip(reason)


def _opencl_or_skip():
    try:
        import pyopencl
    except ImportError:
        _skip('pyopencl is not installed (pip install "wvp[opencl]")')
    try:
        platforms = pyopencl.get_platforms()
    except pyopencl.Error as exc:
        _skip(f"no OpenCL platform: {exc}")
    if not any(p.get_devices() for p in platforms):
        _skip("an OpenCL platform is present but has no device")
    return pyopencl


@pytest.fixture(scope="module")
def backend():
    """The built wvp program on the default OpenCL device (pocl's CPU device in CI)."""
    _opencl_or_skip()
    from wvp import opencl as cl

    return cl.get_backend("opencl")


def cylinder(segments: int, rings: int, *, radius: float = 1.0, length: float = 8.0, caps: bool = True):
    """Capped cylinder along +z: segments x rings points + 2 cap centres, fan caps, CCW from outside.

    Returns (points float64 [V, 3], triangles int32 [T, 3]). Built here so the thesis-kernel tests do not
    depend on wvp.scenes."""
    theta = 2.0 * np.pi * np.arange(segments) / segments
    z = np.linspace(0.0, length, rings)
    pts = np.zeros((rings * segments, 3))
    pts[:, 0] = np.tile(radius * np.cos(theta), rings)
    pts[:, 1] = np.tile(radius * np.sin(theta), rings)
    pts[:, 2] = np.repeat(z, segments)
    i, j = np.arange(segments), np.arange(rings - 1)
    a = (j[:, None] * segments + i[None, :]).ravel()
    b = (j[:, None] * segments + (i[None, :] + 1) % segments).ravel()
    c, d = b + segments, a + segments
    tris = [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
    if caps:
        bottom, top = rings * segments, rings * segments + 1
        pts = np.vstack([pts, [0.0, 0.0, 0.0], [0.0, 0.0, length]])
        last = (rings - 1) * segments
        tris += [
            np.stack([np.full(segments, bottom), (i + 1) % segments, i], 1),
            np.stack([np.full(segments, top), last + i, last + (i + 1) % segments], 1),
        ]
    return pts, np.concatenate(tris).astype(np.int32)


def bend(points: np.ndarray, frames: int, angle: float = np.pi / 2) -> np.ndarray:
    """Two-bone linear blend skinning bend about the y axis (loses volume at the joint): float32 [F, V, 3]."""
    z = points[:, 2]
    zmin, zmax = z.min(), z.max()
    width = 0.25 * (zmax - zmin)
    joint = zmin + 0.5 * (zmax - zmin - width)
    w2 = np.clip((z - joint) / width, 0.0, 1.0)[:, None]
    pivot = np.array([0.0, 0.0, joint + 0.5 * width])
    out = np.empty((frames, len(points), 3), dtype=np.float32)
    for f, th in enumerate(np.linspace(0.0, angle, frames)):
        rot = np.array([[np.cos(th), 0.0, np.sin(th)], [0.0, 1.0, 0.0], [-np.sin(th), 0.0, np.cos(th)]])
        moved = (points - pivot) @ rot.T + pivot
        out[f] = (1.0 - w2) * points + w2 * moved
    return out


def topology(points, triangles):
    """wvp.Topology of a triangle mesh, welded on its points."""
    from wvp import mesh

    return mesh.Topology.from_faces(np.full(len(triangles), 3), triangles.ravel(), weld_points=points)


def two_shell_scene(frames: int = 5):
    """A capped cylinder and an open tube (one boundary loop at each end) side by side, both bent."""
    p1, t1 = cylinder(16, 24)
    p2, t2 = cylinder(12, 20, radius=0.7, length=6.0, caps=False)
    p2 = p2 + np.array([3.0, 0.5, 1.0])
    pts = np.vstack([p1, p2])
    tris = np.vstack([t1, t2 + len(p1)])
    return pts, tris, bend(pts, frames)


# --------------------------------------------------------------------------- NumPy float64 oracles


def oracle_volumes(x, topo, origin, paper):
    """float64 [shells] volume of welded points x (divergence form about origin, or the Eq. 2.1 prism)."""
    tri = topo.triangles
    a, b, c = x[tri[:, 0]], x[tri[:, 1]], x[tri[:, 2]]
    if paper:
        term = (
            (a[:, 2] + b[:, 2] + c[:, 2])
            * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]))
            / 6
        )
    else:
        o = origin[topo.shell_of_triangle]
        term = np.einsum("ij,ij->i", a - o, np.cross(b - o, c - o)) / 6
    vol = np.bincount(topo.shell_of_triangle, weights=term, minlength=topo.shell_count)
    for loop, s in zip(topo.boundary_loops, topo.loop_shell):
        ring = x[loop]
        centre = ring.mean(axis=0)
        nxt = np.roll(ring, -1, axis=0)
        if paper:  # the fan (c, loop[i+1], loop[i]), prism by prism
            vol[s] += (
                np.sum(
                    (centre[2] + nxt[:, 2] + ring[:, 2])
                    * (
                        (nxt[:, 0] - centre[0]) * (ring[:, 1] - centre[1])
                        - (ring[:, 0] - centre[0]) * (nxt[:, 1] - centre[1])
                    )
                )
                / 6
            )
        else:
            area = 0.5 * np.cross(nxt, ring).sum(axis=0)
            vol[s] += np.dot(centre - origin[s], area) / 3
    return vol


def oracle_gradient(x, topo):
    """g_v = 1/6 sum of (b-a)x(c-a) over the triangles of v, float64 [V, 3]."""
    tri = topo.triangles
    nt = np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]])
    g = np.zeros_like(x)
    for k in range(3):
        np.add.at(g, tri[:, k], nt)
    return g / 6


def oracle_dg(ref, x, topo, measure="frobenius"):
    """Per-triangle ||Q||_F (or ||Q^T Q - I||_F), Q = W V^-1 (Eq. 3.1), identity for degenerate references."""
    tri = topo.triangles

    def frame(p):
        e1, e2 = p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]
        n = np.cross(e1, e2)
        ln = np.linalg.norm(n, axis=1)
        e3 = n / np.sqrt(np.where(ln > 0, ln, 1))[:, None]
        return np.stack([e1, e2, e3], axis=2), ln

    vr, lr = frame(ref)
    vd, _ = frame(x)
    diag2 = np.sum((ref.max(0) - ref.min(0)) ** 2)
    ok = lr > tol.degenerate_area * diag2
    q = np.tile(np.eye(3), (len(tri), 1, 1))
    q[ok] = vd[ok] @ np.linalg.inv(vr[ok])
    if measure == "strain":
        e = np.transpose(q, (0, 2, 1)) @ q - np.eye(3)
        return np.sqrt((e**2).sum(axis=(1, 2)))
    return np.sqrt((q**2).sum(axis=(1, 2)))


def oracle_correct(points, topo, *, method, mode, iterations, tolerance, reference="rest", mask=None,
                   measure=None, weighting=None):
    """Paper mode (Eq. 2.3 / 3.4) in float64, a host loop per frame; DG options default per mode. (The wvp
    mode's exact step is checked term by term in tests/test_terms.py and against the Warp core here.)"""
    assert mode == "paper", "the float64 oracle transcribes paper mode"
    from wvp import CorrectionSettings

    defaults = CorrectionSettings(mode=mode, deformation_measure=measure, deformation_weighting=weighting)
    measure, weighting = defaults.deformation_measure, defaults.deformation_weighting
    paper = mode == "paper"
    pts = np.asarray(points, dtype=np.float64)
    welded = topo.weld(pts)
    rest = welded[0]
    sv, tri = topo.shell_of_vertex, topo.triangles
    shells = topo.shell_count
    origin = np.stack([rest[sv == s].mean(axis=0) for s in range(shells)])
    target = oracle_volumes(rest, topo, origin, paper)
    mask_w = np.ones(topo.vertex_count) if mask is None else np.asarray(mask, float)[topo.weld_representative]
    incident = np.bincount(tri.ravel(), minlength=topo.vertex_count)
    frames = len(pts)
    out = pts.copy()
    before, after = np.zeros((frames, shells)), np.zeros((frames, shells))
    iters = np.zeros(frames, dtype=int)
    for f in range(frames):
        x = welded[f].copy()
        if method == "deformation":
            ref = rest if reference == "rest" else (welded[f - 1] if f > 0 else rest)
            dg = oracle_dg(ref, x, topo, measure)
            dgv = np.zeros(topo.vertex_count)
            for k in range(3):
                np.add.at(dgv, tri[:, k], dg)
            dgv /= np.maximum(incident, 1)
            lo, hi = dgv[incident > 0].min(), dgv[incident > 0].max()
            if hi - lo > tol.deformation_range:
                xn = np.clip((dgv - lo) / (hi - lo), 0, 1)
                w = mask_w * ((1 - xn) if weighting == "complement" else xn)
            else:  # a constant field: uniform weights
                w = mask_w.copy()
        else:
            w = mask_w.copy()
        active = np.ones(shells, dtype=bool)
        for k in range(iterations):
            vol = oracle_volumes(x, topo, origin, paper)
            if k == 0:
                before[f] = vol
            dv = target - vol
            err = np.abs(dv) / np.abs(target)
            stop = err <= tolerance
            active &= ~stop
            if not active.any():
                break
            g = oracle_gradient(x, topo)
            gl = np.linalg.norm(g, axis=1)
            n = g / np.where(gl > 0, gl, 1)[:, None]
            ng = np.einsum("ij,ij->i", n, g)
            for s in np.flatnonzero(active):
                vs = sv == s
                if np.sum(w[vs] * gl[vs] ** 2) <= 0:
                    active[s] = False  # nothing can move: the shell is done
                    continue
                x[vs] += (w[vs] * dv[s] * ng[vs] / np.sum(ng[vs] ** 2))[:, None] * n[vs]
            iters[f] += int(active.any())
        after[f] = oracle_volumes(x, topo, origin, paper)
        if iterations == 0:
            before[f] = after[f]
        out[f] = pts[f] + (x - welded[f])[topo.weld_map]
    return types.SimpleNamespace(
        points=out, volume_before=before, volume_after=after, target_volume=target, iterations=iters
    )


def bbox_diagonal(points):
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return float(np.linalg.norm(p.max(0) - p.min(0)))


# --------------------------------------------------------------------------- packaging and errors


def test_kernel_sources_found_through_importlib_resources():
    """Every kernels_cl file is found (installed wheel or source checkout) and holds the kernels wvp.opencl launches."""
    import importlib.resources

    from wvp import opencl as cl

    text = cl.kernel_source()
    folder = importlib.resources.files("wvp.kernels_cl")
    for name in cl.KERNEL_FILES:
        assert folder.joinpath(name).is_file(), name
    for kernel in (
        "VolumeComputation",
        "Correction",
        "volume_partials",
        "cap_volumes",
        "vertex_gradients",
        "triangle_dg",
        "vertex_setup",
        "frame_minmax",
        "vertex_weights",
        "shell_step",
        "apply_correction",
    ):
        assert f"kernel void {kernel}(" in text, kernel


def test_each_kernel_file_names_its_warp_twin():
    """Every .cl file opens with a header comment that names its Warp twin (STYLE: kernels as text files)."""
    from wvp import opencl as cl

    for name in cl.KERNEL_FILES:
        head = cl.kernel_source(name)[:3000]
        assert head.startswith("/*") and "Warp twin" in head, name


def test_import_wvp_does_not_import_pyopencl():
    """`import wvp` and `import wvp.opencl` leave pyopencl unimported (it is a soft dependency)."""
    code = "import sys, wvp, wvp.opencl; assert 'pyopencl' not in sys.modules, 'pyopencl imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_missing_pyopencl_names_the_install_extra(monkeypatch):
    """Without pyopencl, using the backend raises RuntimeError naming pip install "wvp[opencl]"."""
    from wvp import opencl as cl

    monkeypatch.setitem(sys.modules, "pyopencl", None)
    with pytest.raises(RuntimeError, match=r'pip install "wvp\[opencl\]"'):
        cl.devices()


def test_no_platform_names_the_install_extra(monkeypatch):
    """pyopencl present but no OpenCL platform: RuntimeError naming pip install "wvp[opencl]" and pocl."""
    pyopencl = pytest.importorskip("pyopencl", reason='pyopencl is not installed (pip install "wvp[opencl]")')
    from wvp import opencl as cl

    def no_platform():
        raise pyopencl.LogicError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")

    monkeypatch.setattr(pyopencl, "get_platforms", no_platform)
    with pytest.raises(RuntimeError, match=r'pip install "wvp\[opencl\]".*pocl'):
        cl.correct_points(np.zeros((1, 3, 3), dtype=np.float32), None, device="opencl")


def test_a_device_that_cannot_compile_is_left_out_with_one_warning(backend, monkeypatch):
    """A device whose compiler fails on a one-line kernel (a pocl whose LLVM does not know the CPU) is left
    out of the listing with one RuntimeWarning naming it and the error; with none left, the install hint."""
    from wvp.opencl import runtime

    def broken(device):
        return "error: unknown target CPU 'generic'"

    monkeypatch.setattr(runtime, "_probe", broken)
    runtime._compiles.cache_clear()
    try:
        warned = pytest.warns(RuntimeWarning, match=r"cannot compile a kernel \(error: unknown target CPU 'generic'\)")
        with warned as rec, pytest.raises(RuntimeError, match=r"no OpenCL device found.*pocl"):
            runtime.devices()
        with warnings.catch_warnings(record=True) as again:
            warnings.simplefilter("always")
            with pytest.raises(RuntimeError, match="no OpenCL device found"):
                runtime.devices()
        assert not [w for w in again if issubclass(w.category, RuntimeWarning)]  # once per device and process
        probed = runtime._compiles.cache_info().currsize
    finally:
        runtime._compiles.cache_clear()  # the real probe's answers for the tests after this one
    assert len([w for w in rec if issubclass(w.category, RuntimeWarning)]) == probed >= 1


def test_bad_device_strings_are_rejected(backend):
    """A malformed device string and an absent platform/device are ValueErrors that say what is present."""
    from wvp import opencl as cl

    with pytest.raises(ValueError, match="opencl:P:D"):
        cl.get_backend("opencl:x")
    with pytest.raises(ValueError, match="absent"):
        cl.get_backend("opencl:99:0")


@pytest.mark.parametrize("fp64", [0, 1])
def test_program_is_opencl_1_1_c(backend, fp64):
    """The whole program (thesis and wvp kernels, both precisions) builds as OpenCL 1.1 C, the thesis's
    target (-cl-std=CL1.1)."""
    import pyopencl as cl

    from wvp import opencl as wcl

    if fp64 and not backend.fp64:
        pytest.skip("the device has no cl_khr_fp64")
    options = ["-cl-std=CL1.1", *wcl.build_options(backend.block, bool(fp64))]
    program = cl.Program(backend.context, wcl.kernel_source()).build(options=options)
    assert {k.function_name for k in program.all_kernels()} >= {
        "VolumeComputation",
        "Correction",
        "shell_step",
    }


# --------------------------------------------------------------------------- thesis kernels (appendix B)


def transcribe_volume_computation(ver, ind, local_size):
    """NumPy float32 transcription of appendix B's VolumeComputation: strided per-work-item sums, tree."""
    ver = ver.astype(np.float32)
    v0, v1, v2 = ver[ind[:, 0]], ver[ind[:, 1]], ver[ind[:, 2]]
    tmp1 = v0[:, 2] + v1[:, 2] + v2[:, 2]
    terms = np.float32(1.0 / 6.0) * (
        ((v1[:, 0] - v0[:, 0]) * (v2[:, 1] - v0[:, 1]) - (v2[:, 0] - v0[:, 0]) * (v1[:, 1] - v0[:, 1])) * tmp1
    )
    temp = np.zeros(local_size, dtype=np.float32)
    for tid in range(local_size):
        for value in terms[tid::local_size]:
            temp[tid] = np.float32(temp[tid] + value)
    s = local_size // 2
    while s > 0:
        temp[:s] = temp[:s] + temp[s : 2 * s]
        s //= 2
    return float(temp[0])


@pytest.mark.parametrize("local_size", [64, 256])
def test_thesis_volume_kernel_reproduces_appendix_b(backend, local_size):
    """VolumeComputation (one work-group) equals the NumPy transcription of appendix B and, to float32
    accuracy, the float64 prism volume of a bent capped cylinder."""
    import pyopencl as cl

    pts, tris = cylinder(32, 100)
    frame = bend(pts, 3)[2]
    ver = np.zeros((len(frame), 4), dtype=np.float32)
    ver[:, :3] = frame
    ctx, queue = backend.context, backend.queue
    mf = cl.mem_flags
    b_ver = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=ver)
    b_ind = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=tris.ravel())
    b_c = cl.Buffer(ctx, mf.WRITE_ONLY, size=4)
    backend.kernels["VolumeComputation"](
        queue,
        (local_size,),
        (local_size,),
        b_ver,
        b_ind,
        cl.LocalMemory(4 * local_size),
        np.int64(len(tris)),
        b_c,
    )
    c = np.empty(1, dtype=np.float32)
    cl.enqueue_copy(queue, c, b_c)
    expected32 = transcribe_volume_computation(frame, tris, local_size)
    np.testing.assert_allclose(c[0], expected32, rtol=2e-7)
    f64 = frame.astype(np.float64)
    a, b, cc = f64[tris[:, 0]], f64[tris[:, 1]], f64[tris[:, 2]]
    exact = (
        np.sum(
            (a[:, 2] + b[:, 2] + cc[:, 2])
            * ((b[:, 0] - a[:, 0]) * (cc[:, 1] - a[:, 1]) - (cc[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]))
        )
        / 6
    )
    np.testing.assert_allclose(c[0], exact, rtol=2e-6)


def test_thesis_correction_kernel_adds_u_below_n_only(backend):
    """Correction adds u to the first n points and leaves the rest of a larger launch untouched."""
    import pyopencl as cl

    rng = np.random.default_rng(3)
    ver = rng.normal(size=(300, 4)).astype(np.float32)
    u = rng.normal(size=(300, 4)).astype(np.float32)
    ctx, queue = backend.context, backend.queue
    mf = cl.mem_flags
    b_ver = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=ver)
    b_u = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=u)
    backend.kernels["Correction"](queue, (300,), None, np.int64(250), b_ver, b_u)
    out = np.empty_like(ver)
    cl.enqueue_copy(queue, out, b_ver)
    np.testing.assert_array_equal(out[:250], ver[:250] + u[:250])
    np.testing.assert_array_equal(out[250:], ver[250:])


# --------------------------------------------------------------------------- wvp kernels


def _slots(backend, topo, welded):
    from wvp.opencl.layout import cl_layout, to_slots

    layout = cl_layout(topo, backend.block)
    return layout, to_slots(np.asarray(welded, dtype=np.float32), layout)


def test_vertex_gradient_kernel_matches_numpy(backend):
    """vertex_gradients: g_v = 1/6 sum n_t per vertex, <n_v, g_v> = |g_v|, and the tile sums of w|g|^2
    (wvp) and <n,g>^2 (paper) add up to the float64 oracle's, on a two-shell mesh."""
    import pyopencl as cl

    pts, tris, frames = two_shell_scene(3)
    topo = topology(pts, tris)
    welded = topo.weld(frames)
    layout, slots = _slots(backend, topo, welded)
    n, vp = len(slots), layout.vp
    rng = np.random.default_rng(0)
    weight = rng.uniform(0.2, 1.0, size=(n, vp)).astype(np.float32)
    ctx, queue = backend.context, backend.queue
    mf = cl.mem_flags

    def buf(a):
        return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a))

    b_grad = cl.Buffer(ctx, mf.READ_WRITE, size=n * vp * 16)
    vt = vp // backend.block
    b_part = cl.Buffer(ctx, mf.READ_WRITE, size=n * vt * np.dtype(backend.acc_dtype).itemsize)
    real = layout.vertex_of_slot >= 0
    for paper in (0, 1):
        backend.kernels["vertex_gradients"](
            queue,
            (vp, n),
            (backend.block, 1),
            buf(slots),
            buf(layout.tri),
            buf(layout.vt_offsets),
            buf(layout.vt_triangles),
            buf(layout.vertex_shell),
            buf(weight),
            np.int32(vp),
            np.int32(paper),
            b_grad,
            b_part,
        )
        grad = np.empty((n, vp, 4), dtype=np.float32)
        part = np.empty((n, vt), dtype=backend.acc_dtype)
        cl.enqueue_copy(queue, grad, b_grad)
        cl.enqueue_copy(queue, part, b_part)
        for f in range(n):
            g = oracle_gradient(welded[f].astype(np.float64), topo)[layout.vertex_of_slot[real]]
            scale = np.abs(g).max()
            np.testing.assert_allclose(grad[f, real, :3], g, atol=1e-5 * scale)
            np.testing.assert_allclose(grad[f, real, 3], np.linalg.norm(g, axis=1), atol=1e-5 * scale)
            w = weight[f, real].astype(np.float64)
            term = np.sum(g**2, axis=1) * (1.0 if paper else w)
            for s in range(topo.shell_count):
                in_s = layout.vertex_shell[real] == s
                got = part[f, layout.shell_vtile[s] : layout.shell_vtile[s + 1]].sum()
                np.testing.assert_allclose(got, term[in_s].sum(), rtol=1e-5)


@pytest.mark.parametrize("measure", ["frobenius", "strain"])
def test_triangle_dg_kernel_matches_numpy(backend, measure):
    """triangle_dg: ||Q||_F and ||Q^T Q - I||_F of Q = W V^-1 (Eq. 3.1-3.2) match float64, and a rigid
    rotation of the rest pose gives sqrt(3) and 0."""
    import pyopencl as cl

    pts, tris = cylinder(16, 24)
    topo = topology(pts, tris)
    frames = bend(pts, 3)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    frames = np.concatenate([frames, (pts @ rot.T + 2.0)[None].astype(np.float32)])
    welded = topo.weld(frames)
    layout, slots = _slots(backend, topo, welded)
    _, ref = _slots(backend, topo, topo.weld(pts)[None])
    n, vp, tp = len(slots), layout.vp, layout.tp
    ctx, queue = backend.context, backend.queue
    mf = cl.mem_flags

    def buf(a):
        return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a))

    b_dg = cl.Buffer(ctx, mf.READ_WRITE, size=n * tp * 4)
    diag2 = bbox_diagonal(pts) ** 2
    backend.kernels["triangle_dg"](
        queue,
        (tp, n),
        None,
        buf(ref),
        np.int32(0),
        buf(slots),
        buf(layout.tri),
        buf(layout.tri_shell),
        np.int32(vp),
        np.int32(tp),
        np.float32(tol.degenerate_area * diag2),
        np.int32(measure == "strain"),
        b_dg,
    )
    dg = np.empty((n, tp), dtype=np.float32)
    cl.enqueue_copy(queue, dg, b_dg)
    real = layout.tri_shell >= 0
    # slot order of triangles: the rows of topo.triangles in slot order (one shell -> identity order)
    for f in range(n):
        expected = oracle_dg(topo.weld(pts).astype(np.float64), welded[f].astype(np.float64), topo, measure)
        np.testing.assert_allclose(dg[f, real], expected, rtol=1e-4, atol=1e-4)
    rigid = np.sqrt(3.0) if measure == "frobenius" else 0.0
    np.testing.assert_allclose(dg[-1, real], rigid, atol=1e-4)


# --------------------------------------------------------------------------- correct_points


CASES = [("global", "wvp"), ("global", "paper"), ("deformation", "wvp"), ("deformation", "paper")]


@pytest.fixture(scope="module")
def scene():
    """Two shells (closed cylinder + open tube), 5 bent frames, and its topology."""
    pts, tris, frames = two_shell_scene(5)
    return topology(pts, tris), frames


@pytest.mark.parametrize("method,mode", CASES)
def test_correct_points_matches_float64_oracle(backend, scene, method, mode):
    """correct_points on OpenCL follows the method: before/after volumes to 1e-6 relative and points to 1e-5
    of the bounding-box diagonal of a float64 host oracle (paper mode) or of the Warp core (wvp mode's exact
    step), on a closed and an open shell."""
    from wvp import opencl as cl

    topo, frames = scene
    res = cl.correct_points(frames, topo, method=method, mode=mode, iterations=3, tolerance=1e-9)
    if mode == "paper":
        ref = oracle_correct(frames, topo, method=method, mode=mode, iterations=3, tolerance=1e-9)
    else:  # the exact step: parity with the Warp core (its terms are checked against float64 in test_terms)
        ref = wvp.correct_points(frames, topo, method=method, mode=mode, iterations=3, tolerance=1e-9,
                                 device="cpu")
    np.testing.assert_allclose(res.target_volume, ref.target_volume, rtol=1e-7)
    np.testing.assert_allclose(res.volume_before, ref.volume_before, rtol=1e-6)
    np.testing.assert_allclose(res.volume_after, ref.volume_after, rtol=1e-6)
    np.testing.assert_allclose(res.points, ref.points, atol=1e-5 * bbox_diagonal(frames))
    assert np.all(np.abs(res.iterations[1:] - ref.iterations[1:]) <= 1), (res.iterations, ref.iterations)
    assert res.open_shells == [1]
    assert res.points.dtype == np.float32 and res.volume_after.dtype == np.float64


def test_correction_restores_volume_to_tolerance(backend, scene):
    """The default wvp global correction brings every frame's shells to <= 1e-6 relative volume error
    while the LBS input had lost more than 1e-4."""
    from wvp import opencl as cl

    topo, frames = scene
    res = cl.correct_points(frames, topo)
    before = np.abs(res.volume_before / res.target_volume - 1)
    after = np.abs(res.volume_after / res.target_volume - 1)
    assert before[1:].max() > 1e-4, before
    assert after.max() <= tol.volume, after


def test_previous_reference_and_mask(backend, scene):
    """reference="previous" (frame 0 against the rest pose) and a mask: matches the Warp core, and masked-out
    points do not move."""
    from wvp import opencl as cl

    topo, frames = scene
    mask = (frames[0, :, 0] < 2.0).astype(np.float32)  # the tube is masked out
    res = cl.correct_points(
        frames, topo, method="deformation", reference="previous", mask=mask, iterations=3, tolerance=1e-9
    )
    ref = wvp.correct_points(frames, topo, method="deformation", reference="previous", mask=mask, iterations=3,
                             tolerance=1e-9, device="cpu")
    np.testing.assert_allclose(res.points, ref.points, atol=1e-5 * bbox_diagonal(frames))
    np.testing.assert_array_equal(res.points[:, mask == 0], frames[:, mask == 0])


def test_chunks_and_fp64_fallback_agree(backend, scene):
    """One frame per launch, and the float fallback of devices without cl_khr_fp64 (float partials, host
    float64 totals), give the same result as one launch for all frames."""
    from wvp import opencl as cl

    topo, frames = scene
    full = cl.correct_points(frames, topo, method="deformation", iterations=3, tolerance=1e-9)
    single = cl.correct_points(
        frames, topo, method="deformation", iterations=3, tolerance=1e-9, chunk_frames=1
    )
    np.testing.assert_array_equal(single.points, full.points)
    np.testing.assert_array_equal(single.volume_after, full.volume_after)
    no64 = cl.correct_points(
        frames, topo, method="deformation", iterations=3, tolerance=1e-9, force_no_fp64=True
    )
    np.testing.assert_allclose(no64.points, full.points, atol=1e-5 * bbox_diagonal(frames))
    np.testing.assert_allclose(no64.volume_after, full.volume_after, rtol=1e-6)
    np.testing.assert_allclose(no64.volume_before, full.volume_before, rtol=1e-6)


def test_welded_copies_get_the_same_displacement(backend):
    """A seam-split cylinder (one ring duplicated) is welded: both copies move by the same displacement
    and the corrected shape equals that of the unsplit mesh."""
    from wvp import opencl as cl

    pts, tris = cylinder(16, 24)
    frames = bend(pts, 4)
    dup = np.arange(16 * 12, 16 * 13)  # ring 12
    split_pts = np.vstack([pts, pts[dup]])
    remap = np.arange(len(pts))
    remap[dup] = len(pts) + np.arange(16)
    split_tris = tris.copy()
    upper = (tris >= 16 * 12).all(axis=1) & (tris < 16 * 24).all(axis=1)  # side triangles above ring 12
    split_tris[upper] = remap[tris[upper]]
    split_frames = np.concatenate([frames, frames[:, dup]], axis=1)
    topo_split = topology(split_pts, split_tris)
    assert topo_split.welded_point_count == 16
    res_split = cl.correct_points(split_frames, topo_split)
    res = cl.correct_points(frames, topology(pts, tris))
    moved = res_split.points - split_frames
    np.testing.assert_array_equal(moved[:, len(pts) :], moved[:, dup])
    np.testing.assert_allclose(res_split.points[:, : len(pts)], res.points, atol=1e-6 * bbox_diagonal(frames))


def test_rigid_frame_deformation_weights_are_uniform(backend):
    """A rigidly moved, uniformly shrunk frame has a constant DG field (range <= tol.deformation_range):
    the deformation method then moves every vertex like the global method instead of amplifying float32
    noise into [0, 1] weights."""
    from wvp import opencl as cl

    pts, tris = cylinder(16, 24)
    topo = topology(pts, tris)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    frames = np.stack([pts, 0.98 * pts @ rot.T + 1.5]).astype(np.float32)
    dg = cl.correct_points(frames, topo, method="deformation", iterations=2, tolerance=1e-9)
    gl = cl.correct_points(frames, topo, method="global", iterations=2, tolerance=1e-9)
    np.testing.assert_allclose(dg.points, gl.points, atol=1e-6 * bbox_diagonal(frames))
    assert np.abs(dg.volume_after[1] / dg.target_volume - 1).max() < 1e-6


def test_nan_frame_is_named(backend, scene):
    """A NaN in the input points raises ValueError naming the frame index."""
    from wvp import opencl as cl

    topo, frames = scene
    bad = frames.copy()
    bad[3, 7, 1] = np.nan
    with pytest.raises(ValueError, match="frame 3"):
        cl.correct_points(bad, topo)


@pytest.mark.parametrize("method", ["global", "deformation"])
def test_thesis_design_matches_improved_paper_path(backend, method):
    """thesis_correct_points (per-frame host loop, appendix-B kernels, host-side gradient and DG weights)
    lands on the improved path's paper-mode result for a closed cylinder, and the global one restores the
    volume."""
    from wvp import opencl as cl

    pts, tris = cylinder(32, 100)
    frames = bend(pts, 4)
    topo = topology(pts, tris)
    thesis = cl.thesis_correct_points(frames, topo, method=method, iterations=4, tolerance=1e-6)
    improved = cl.correct_points(frames, topo, method=method, mode="paper", iterations=4, tolerance=1e-6)
    if method == "global":
        err = np.abs(thesis.volume_after[:, 0] / thesis.target_volume[0] - 1)
        assert err.max() < 5e-6, err
    np.testing.assert_allclose(thesis.points, improved.points, atol=1e-5 * bbox_diagonal(frames))


# --------------------------------------------------------------------------- parity with Warp


def _warp_correct():
    import wvp

    return wvp.correct_points


PARITY = [
    ("global", "wvp", "rest"),
    ("global", "paper", "rest"),
    ("deformation", "wvp", "rest"),
    ("deformation", "paper", "rest"),
    ("deformation", "wvp", "previous"),
]


@pytest.mark.parametrize("method,mode,reference", PARITY)
@pytest.mark.parametrize("shape", ["cylinder", "two_shells"])
def test_parity_with_warp_cpu(backend, scene, method, mode, reference, shape):
    """The same inputs through Warp ("cpu") and OpenCL agree (issue 3): a capped cylinder bent by two-bone
    LBS (wvp.scenes) and the closed + open two-shell mesh; volumes to 1e-6 relative, corrected points to
    1e-5 of the bounding-box diagonal, the same iteration counts within one."""
    from wvp import opencl as cl

    correct = _warp_correct()
    if shape == "cylinder":
        scenes = pytest.importorskip("wvp.scenes")
        pts, counts, indices = scenes.capped_cylinder(32, 48)
        frames = scenes.lbs_bend(pts, frames=6)
        mesh = pytest.importorskip("wvp.mesh")
        topo = mesh.Topology.from_faces(counts, indices, weld_points=pts)
    else:
        topo, frames = scene
    kw = {"method": method, "mode": mode, "reference": reference}
    warp = correct(frames, topo, device="cpu", **kw)
    ocl = cl.correct_points(frames, topo, **kw)
    np.testing.assert_allclose(ocl.target_volume, warp.target_volume, rtol=1e-6)
    np.testing.assert_allclose(ocl.volume_before, warp.volume_before, rtol=1e-6)
    np.testing.assert_allclose(ocl.volume_after, warp.volume_after, rtol=1e-6)
    np.testing.assert_allclose(ocl.points, warp.points, atol=1e-5 * bbox_diagonal(frames))
    assert np.all(np.abs(ocl.iterations - warp.iterations) <= 1), (ocl.iterations, warp.iterations)
    assert ocl.open_shells == warp.open_shells and ocl.degenerate_triangles == warp.degenerate_triangles


def test_parity_with_warp_rest_points_and_mask(backend, scene):
    """Separate rest points (the volume target and DG reference), a mask and a Warp array as input give
    the same result through Warp ("cpu") and OpenCL."""
    import warp as wp

    from wvp import opencl as cl

    correct = _warp_correct()
    topo, frames = scene
    rest = frames[0] * np.float32(1.01)
    mask = np.linspace(0.0, 1.0, topo.point_count).astype(np.float32)
    kw = {"method": "deformation", "rest_points": rest, "mask": mask}
    warp = correct(frames, topo, device="cpu", **kw)
    ocl = cl.correct_points(wp.array(frames, dtype=wp.vec3, device="cpu"), topo, **kw)
    np.testing.assert_allclose(ocl.target_volume, warp.target_volume, rtol=1e-6)
    np.testing.assert_allclose(ocl.volume_after, warp.volume_after, rtol=1e-6)
    np.testing.assert_allclose(ocl.points, warp.points, atol=1e-5 * bbox_diagonal(frames))
    assert np.abs(ocl.volume_after[:, 0] / ocl.target_volume[0] - 1).max() < 1e-6


def test_core_dispatches_opencl_device(backend, scene):
    """wvp.correct_points(..., device="opencl:0:0") runs this backend (same result as wvp.opencl.correct_points)."""
    from wvp import opencl as cl

    correct = _warp_correct()
    topo, frames = scene
    seen = []
    via_core = correct(
        frames,
        topo,
        device="opencl:0:0",
        method="deformation",
        deformation_measure="strain",
        deformation_weighting="direct",
        progress=lambda done, total: seen.append((done, total)),
    )
    direct = cl.correct_points(
        frames,
        topo,
        device="opencl:0:0",
        method="deformation",
        deformation_measure="strain",
        deformation_weighting="direct",
    )
    np.testing.assert_array_equal(via_core.points, direct.points)
    assert seen[-1] == (len(frames), len(frames))


def test_bench_opencl_runs_every_path(backend, tmp_path, capsys):
    """`wvp bench opencl` (wvp.bench.opencl.run) on a tiny cylinder times the thesis design, the improved path and
    Warp on the CPU, writes JSON records with frames/s, and reports the improved/thesis speed-up."""
    import json

    pytest.importorskip("wvp.scenes")
    from wvp.bench import opencl as bench_cl

    out = tmp_path / "bench.json"
    argv = ["opencl", "--sizes", "16x8", "--frames", "3", "--iterations", "2", "--warp-devices", "cpu"]
    assert bench_cl.run([*argv, "--json", str(out)]) == 0
    records = json.loads(out.read_text())["records"]
    assert {r["path"] for r in records} == {"thesis", "improved", "warp"}
    assert all("error" not in r and r["fps"] > 0 and r["max_rel_error"] < 1e-5 for r in records), records
    assert "improved/thesis" in capsys.readouterr().out


def test_select_devices_by_id_type_all_and_none():
    """`--opencl-devices`: 'all' keeps every device, a comma list keeps those named by id or type, 'none'
    (or a name that matches nothing) keeps none."""
    from wvp.opencl import select_devices

    found = [{"device": "opencl:0:0", "type": "cpu"}, {"device": "opencl:1:0", "type": "gpu"},
             {"device": "opencl:1:1", "type": "gpu"}]
    assert select_devices(found, "all") == found
    assert select_devices(found, "gpu") == found[1:]
    assert select_devices(found, "opencl:0:0, opencl:1:1") == [found[0], found[2]]
    assert select_devices(found, "cpu,opencl:1:0") == found[:2]
    assert select_devices(found, "none") == []
