"""The thesis's OpenCL design (appendix B), kept as the reference the improved path is measured against.

One frame at a time, a host loop: the one-work-group ``VolumeComputation`` kernel read back every iteration,
the correction vector computed on the host, the ``Correction`` kernel adding it (``kernels_cl/volume.cl``,
part 1). Kept for ``wvp bench opencl`` and for regenerating the thesis's Fig. 5.8 / 5.10.
"""

from __future__ import annotations

import time
import types

import numpy as np

from ..core.corrector import CorrectionResult
from ..core.settings import CorrectionSettings
from ..geometry import as_frames
from ..mesh import bounding_diagonal
from ..tolerances import tol
from .runtime import get_backend, pyopencl

__all__ = ["thesis_correct_points"]


def _host_dg_weights(reference: np.ndarray, frame: np.ndarray, topo) -> np.ndarray:
    """Thesis Eq. 3.1-3.3 on the host (float32, like the thesis's C#): 1 - min-max normalised mean ||Q||_F."""
    tri = np.asarray(topo.triangles).reshape(-1, 3)

    def frames_of(p):
        e1, e2 = p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]
        n = np.cross(e1, e2)
        length = np.linalg.norm(n, axis=1)
        e3 = n / np.sqrt(np.where(length > 0, length, 1))[:, None]
        return np.stack([e1, e2, e3], axis=2), length

    v_ref, area2 = frames_of(reference.astype(np.float32))
    v_def, _ = frames_of(frame.astype(np.float32))
    diag = bounding_diagonal(reference) or 1.0
    ok = area2 > tol.degenerate_area * diag * diag
    # V^-1 by rows (e2 x e3, e3 x e1, e1 x e2) / det, no LAPACK (its idle threads slow the OpenCL runtime)
    e1, e2, e3 = v_ref[:, :, 0], v_ref[:, :, 1], v_ref[:, :, 2]
    det = np.einsum("ij,ij->i", e1, np.cross(e2, e3))
    inv = (
        np.stack([np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)], axis=1)
        / np.where(ok, det, 1)[:, None, None]
    )
    q = np.einsum("tik,tkj->tij", v_def, inv)
    q[~ok] = np.eye(3, dtype=np.float32)
    dg = np.sqrt((q * q).sum(axis=(1, 2)))
    count = np.bincount(tri.ravel(), minlength=topo.vertex_count)
    dgv = np.bincount(tri.ravel(), weights=np.repeat(dg, 3), minlength=topo.vertex_count) / np.maximum(
        count, 1
    )
    lo, hi = dgv[count > 0].min(), dgv[count > 0].max()
    x = np.clip((dgv - lo) / (hi - lo), 0.0, 1.0) if hi - lo > tol.deformation_range else np.zeros_like(dgv)
    return (1.0 - x).astype(np.float32)


def thesis_correct_points(
    points, topo, *, method: str = "global", iterations: int = 8, tolerance: float = 1e-7, device="opencl"
):
    """The thesis's OpenCL design (appendix B), paper mode: one frame at a time, a host loop.

    Per frame: upload the welded points; per iteration launch ``VolumeComputation`` (one work-group, Eq.
    2.1 prism volume of the whole mesh, float) and read the volume back; stop when ``|dV| / V0 <=
    tolerance``; compute the gradient, normals and ``u_v = w_v dV <n_v, g_v> n_v / sum <n_w, g_w>^2`` on
    the host (NumPy, float32 like the thesis's C#; ``w`` = 1, or for ``method="deformation"`` the Eq. 3.3
    weights against the first frame, computed on the host once per frame) and launch ``Correction``;
    read the points back at the end. The mesh is one volume (no shells, no caps): meant for the closed
    benchmark cylinders. A negative ``tolerance`` never stops early (the benchmark's fixed work per frame).

    Returns the same result object as :func:`correct_points` (volumes as one column); ``timings`` also
    splits ``iterate`` into ``iterate.volume`` / ``iterate.readback`` / ``iterate.host`` (gradient and
    ``u`` on the host) / ``iterate.correction`` (upload of ``u`` + ``Correction``), as in Fig. 5.10.
    """
    if method not in ("global", "deformation"):
        raise ValueError(f"method must be 'global' or 'deformation', got {method!r}")
    cl = pyopencl()
    be = get_backend(device)
    t_start = time.perf_counter()
    pts = as_frames(points, topo.point_count)
    frames, nv = len(pts), int(topo.vertex_count)
    tri = np.ascontiguousarray(np.asarray(topo.triangles, dtype=np.int32).reshape(-1, 3))
    ctx, queue, prg = be.context, be.queue, types.SimpleNamespace(**be.kernels)
    mf = cl.mem_flags
    local = be.block
    b_ind = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=tri.ravel())
    b_ver = cl.Buffer(ctx, mf.READ_WRITE, size=nv * 16)
    b_u = cl.Buffer(ctx, mf.READ_WRITE, size=nv * 16)
    b_c = cl.Buffer(ctx, mf.READ_WRITE, size=4)
    temp = cl.LocalMemory(4 * local)
    size, n64 = np.int64(len(tri)), np.int64(nv)
    c_host = np.zeros(1, dtype=np.float32)
    welded = pts[:, np.asarray(topo.weld_representative)]

    stages = {"volume": 0.0, "readback": 0.0, "host": 0.0, "correction": 0.0}  # Fig. 5.10's split

    def volume():
        t0 = time.perf_counter()
        prg.VolumeComputation(queue, (local,), (local,), b_ver, b_ind, temp, size, b_c)
        queue.finish()
        t1 = time.perf_counter()
        cl.enqueue_copy(queue, c_host, b_c)  # the thesis's per-iteration read-back
        stages["volume"] += t1 - t0
        stages["readback"] += time.perf_counter() - t1
        return float(c_host[0])

    host = np.zeros((nv, 4), dtype=np.float32)
    host[:, :3] = welded[0]
    cl.enqueue_copy(queue, b_ver, host)
    target = volume()
    timings = {"upload": 0.0, "setup": 0.0, "iterate": 0.0, "download": 0.0}
    out = np.empty_like(pts)
    before, after = np.empty((frames, 1)), np.empty((frames, 1))
    iters = np.zeros(frames, dtype=np.int32)
    u = np.zeros((nv, 4), dtype=np.float32)
    ia, ib, ic = tri[:, 0], tri[:, 1], tri[:, 2]
    from scipy.sparse import csr_matrix  # vertex x triangle incidence: sum of face normals per vertex

    incidence = csr_matrix(
        (np.ones(tri.size, dtype=np.float32), (tri.ravel(), np.repeat(np.arange(len(tri)), 3))),
        shape=(nv, len(tri)),
    )
    for f in range(frames):
        t0 = time.perf_counter()
        host[:, :3] = welded[f]
        hp = np.ascontiguousarray(welded[f], dtype=np.float32)  # the host's own copy (the thesis's C# side)
        cl.enqueue_copy(queue, b_ver, host)
        t1 = time.perf_counter()
        timings["upload"] += t1 - t0
        vol = volume()
        before[f, 0] = vol
        w = _host_dg_weights(welded[0], welded[f], topo) if method == "deformation" else np.float32(1.0)
        for _ in range(int(iterations)):
            dv = target - vol
            if abs(dv) <= tolerance * abs(target):
                break
            t_host = time.perf_counter()
            p = hp
            nt = np.cross(p[ib] - p[ia], p[ic] - p[ia])
            nsum = np.asarray(incidence @ nt, dtype=np.float32)
            g = nsum / np.float32(6.0)
            length = np.linalg.norm(nsum, axis=1)
            n = np.where(length[:, None] > 0, nsum / np.where(length > 0, length, 1)[:, None], 0).astype(
                np.float32
            )
            ng = np.einsum("ij,ij->i", n, g)
            denom = float(np.dot(ng.astype(np.float64), ng))
            pv = (w * dv * ng / denom) if denom > 0 else np.zeros(nv)
            u[:, :3] = pv[:, None] * n
            hp += u[:, :3]
            t_corr = time.perf_counter()
            stages["host"] += t_corr - t_host
            cl.enqueue_copy(queue, b_u, u)
            prg.Correction(queue, (nv,), None, n64, b_ver, b_u)
            queue.finish()
            stages["correction"] += time.perf_counter() - t_corr
            iters[f] += 1
            vol = volume()
        after[f, 0] = vol
        t2 = time.perf_counter()
        timings["iterate"] += t2 - t1
        cl.enqueue_copy(queue, host, b_ver)
        out[f] = pts[f] + (host[:, :3] - welded[f])[np.asarray(topo.weld_map)]
        timings["download"] += time.perf_counter() - t2
    timings.update({f"iterate.{k}": v for k, v in stages.items()})
    timings["total"] = time.perf_counter() - t_start
    settings = CorrectionSettings(method=method, mode="paper", iterations=iterations, tolerance=max(tolerance, 0.0))
    return CorrectionResult(
        points=out, volume_before=before, volume_after=after, target_volume=np.array([target]), iterations=iters,
        open_shells=[int(s) for s in np.flatnonzero(~np.asarray(topo.shell_closed))], degenerate_triangles=0,
        timings=timings, settings=settings, device=be.device_name)
