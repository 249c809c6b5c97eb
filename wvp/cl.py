"""OpenCL backend: wvp's volume correction with the kernels of ``kernels_cl/`` through pyopencl.

This is the only module that imports :mod:`pyopencl`, and it does so lazily: ``import wvp`` works without
it. Devices are named ``"opencl"`` (the first GPU of any platform, else the first device) or
``"opencl:P:D"`` (device ``D`` of platform ``P``, as listed by :func:`devices`).

Two drivers share one program (built once per device and cached):

- :func:`correct_points` -- the improved path: every frame of a chunk in one launch (2D NDRange
  over padded vertices x frames), data kept on the device across iterations, per-work-group partial sums
  added in double by a tiny per-frame kernel that also runs the stop test, so the host reads back one int
  per iteration.
- :func:`thesis_correct_points` -- the design of the thesis (appendix B): one frame at a time, the
  one-work-group ``VolumeComputation`` kernel read back every iteration, the correction vector computed
  on the host, the ``Correction`` kernel adding it. Kept for the benchmark and for regenerating Fig. 5.8.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.resources
import importlib.util
import sys
import time
import types
from pathlib import Path

import numpy as np

from .tolerances import BLOCK_DIM, tol

__all__ = ["correct_points", "devices", "get_backend", "kernel_source", "thesis_correct_points"]

INSTALL_HINT = 'pip install "wvp[opencl]"'

#: Order in which the .cl files are concatenated into one program (common.cl first).
KERNEL_FILES = ("common.cl", "volume.cl", "normals.cl", "deformation.cl", "correction.cl")

#: Bytes of device memory one chunk may use (points, gradients, weights, ... of all its frames).
CHUNK_BYTES = 256 << 20


def _pyopencl():
    try:
        import pyopencl
    except ImportError as exc:  # pragma: no cover - exercised only without pyopencl
        raise RuntimeError(f"the OpenCL backend needs pyopencl: {INSTALL_HINT}") from exc
    return pyopencl


# --------------------------------------------------------------------------- kernel sources


def _kernels_dir():
    """The ``wvp.kernels_cl`` resources: the installed package data, else the checkout's kernels_cl/."""
    try:
        return importlib.resources.files("wvp.kernels_cl")
    except ModuleNotFoundError:
        # Source checkout on PYTHONPATH: pyproject maps wvp.kernels_cl -> kernels_cl/, which only an
        # install (wheel or editable) makes importable; register the same package from the folder.
        root = Path(__file__).resolve().parent.parent / "kernels_cl"
        spec = importlib.util.spec_from_file_location(
            "wvp.kernels_cl", root / "__init__.py", submodule_search_locations=[str(root)]
        )
        if spec is None or not (root / "__init__.py").is_file():
            raise RuntimeError(
                f"wvp's OpenCL kernels are missing (looked for the wvp.kernels_cl package and {root})"
            )
        module = importlib.util.module_from_spec(spec)
        sys.modules["wvp.kernels_cl"] = module
        spec.loader.exec_module(module)
        return importlib.resources.files("wvp.kernels_cl")


def kernel_source(name: str | None = None) -> str:
    """The OpenCL C text of one ``kernels_cl`` file, or (``name=None``) the whole program in build order."""
    folder = _kernels_dir()
    names = KERNEL_FILES if name is None else (name,)
    return "\n".join(folder.joinpath(n).read_text(encoding="utf-8") for n in names)


# --------------------------------------------------------------------------- devices


def _all_devices():
    cl = _pyopencl()
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        raise RuntimeError(
            f"no OpenCL platform found ({exc}); install a driver (NVIDIA, AMD, Intel) or pocl: "
            f"{INSTALL_HINT} and, for a CPU runtime, pip install pocl-binary-distribution"
        ) from exc
    found = []
    for p, platform in enumerate(platforms):
        try:
            devs = platform.get_devices()
        except cl.Error:
            devs = []
        for d, dev in enumerate(devs):
            found.append((p, d, platform, dev))
    if not found:
        raise RuntimeError(
            f"no OpenCL device found; install a driver (NVIDIA, AMD, Intel) or pocl: {INSTALL_HINT} and, "
            "for a CPU runtime, pip install pocl-binary-distribution"
        )
    return found


def devices() -> list[dict]:
    """Every OpenCL device: ``[{"device": "opencl:P:D", "platform": ..., "name": ..., "type": "cpu"|"gpu"|...}]``."""
    cl = _pyopencl()
    out = []
    for p, d, platform, dev in _all_devices():
        kind = "gpu" if dev.type & cl.device_type.GPU else "cpu" if dev.type & cl.device_type.CPU else "other"
        out.append(
            {
                "device": f"opencl:{p}:{d}",
                "platform": platform.name.strip(),
                "name": dev.name.strip(),
                "type": kind,
            }
        )
    return out


def _parse_device(device) -> tuple[int, int]:
    found = _all_devices()
    if device in (None, "opencl"):
        cl = _pyopencl()
        for p, d, _, dev in found:
            if dev.type & cl.device_type.GPU:
                return p, d
        return found[0][0], found[0][1]
    parts = str(device).split(":")
    if len(parts) != 3 or parts[0] != "opencl" or not (parts[1].isdigit() and parts[2].isdigit()):
        raise ValueError(f"OpenCL device must be 'opencl' or 'opencl:P:D', got {device!r}")
    p, d = int(parts[1]), int(parts[2])
    if (p, d) not in {(a, b) for a, b, _, _ in found}:
        listing = ", ".join(f"opencl:{a}:{b} ({dev.name.strip()})" for a, b, _, dev in found)
        raise ValueError(f"OpenCL device {device!r} is absent; present: {listing}")
    return p, d


@dataclasses.dataclass(frozen=True, eq=False)
class Backend:
    """A built program on one device: context, in-order queue, kernels, precision and block size."""

    device_name: str
    context: object
    queue: object
    program: object
    fp64: bool
    block: int
    kernels: dict  # name -> pyopencl.Kernel, retrieved once (a retrieval per launch is costly)

    @property
    def acc_dtype(self):
        return np.float64 if self.fp64 else np.float32


@functools.cache
def _backend(p: int, d: int, force_no_fp64: bool) -> Backend:
    cl = _pyopencl()
    dev = cl.get_platforms()[p].get_devices()[d]
    fp64 = ("cl_khr_fp64" in dev.extensions) and not force_no_fp64
    block = BLOCK_DIM
    while block > min(dev.max_work_group_size, dev.max_work_item_sizes[0]):
        block //= 2
    context = cl.Context([dev])
    queue = cl.CommandQueue(context)
    options = [f"-DWVP_BLOCK={block}", f"-DWVP_FP64={int(fp64)}"]
    program = cl.Program(context, kernel_source()).build(options=options)
    kernels = {k.function_name: k for k in program.all_kernels()}
    return Backend(f"opencl:{p}:{d}", context, queue, program, fp64, block, kernels)


def get_backend(device="opencl", *, force_no_fp64: bool = False) -> Backend:
    """The cached :class:`Backend` of ``device`` (the program is built on first use only).

    ``force_no_fp64`` builds the float fallback used on devices without ``cl_khr_fp64`` (for tests).
    """
    p, d = _parse_device(device)
    return _backend(p, d, bool(force_no_fp64))


# --------------------------------------------------------------------------- result


def _result_class():
    try:
        from .correction import CorrectionResult

        return CorrectionResult
    except ImportError:
        return _CorrectionResult


def _make_result(**values):
    """A CorrectionResult with the fields the class has (method/mode/device are extras of the core's)."""
    cls = _result_class()
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in values.items() if k in names})


@dataclasses.dataclass
class _CorrectionResult:
    """Stand-in with the fields of ``wvp.correction.CorrectionResult`` (used only while that is absent)."""

    points: np.ndarray
    volume_before: np.ndarray
    volume_after: np.ndarray
    target_volume: np.ndarray
    iterations: np.ndarray
    open_shells: list
    degenerate_triangles: int
    timings: dict


# --------------------------------------------------------------------------- layout (host, once per topology)


@dataclasses.dataclass(frozen=True, eq=False)
class _Layout:
    """Shell-sorted, block-padded internal vertex/triangle order of a topology (see kernels_cl headers)."""

    block: int
    vp: int
    tp: int
    slot_of_vertex: np.ndarray  # int64 [vertex_count], -1 for a vertex no triangle uses
    vertex_of_slot: np.ndarray  # int64 [vp], -1 padding
    vertex_shell: np.ndarray  # int32 [vp]
    tri: np.ndarray  # int32 [tp * 3]
    tri_shell: np.ndarray  # int32 [tp]
    vt_offsets: np.ndarray  # int32 [vp + 1]
    vt_triangles: np.ndarray  # int32 [nnz]
    shell_vtile: np.ndarray  # int32 [shell_count + 1]
    shell_ttile: np.ndarray
    loop_offsets: np.ndarray  # int32 [loop_count + 1]
    loop_vertices: np.ndarray  # int32 [sum of loop lengths], slots
    loop_shell: np.ndarray  # int32 [loop_count]


def _padded_order(group: np.ndarray, group_count: int, block: int):
    """Slots of items sorted by group, each group's run padded to a multiple of ``block`` (>= 1 block)."""
    sizes = np.bincount(group, minlength=group_count)
    padded = np.maximum((sizes + block - 1) // block, 1) * block
    starts = np.concatenate([[0], np.cumsum(padded)])
    order = np.argsort(group, kind="stable")
    rank = np.arange(len(group)) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    slot = np.empty(len(group), dtype=np.int64)
    slot[order] = starts[group[order]] + rank
    group_of_slot = np.repeat(np.arange(group_count), padded)
    return slot, int(starts[-1]), starts // block, group_of_slot


def _layout(topo, block: int) -> _Layout:
    shells = int(topo.shell_count)
    shell_of_vertex = np.asarray(topo.shell_of_vertex, dtype=np.int64)
    used = np.flatnonzero(shell_of_vertex >= 0)
    vslot, vp, shell_vtile, _ = _padded_order(shell_of_vertex[used], shells, block)
    slot_of_vertex = np.full(int(topo.vertex_count), -1, dtype=np.int64)
    slot_of_vertex[used] = vslot
    vertex_of_slot = np.full(vp, -1, dtype=np.int64)
    vertex_of_slot[vslot] = used
    vertex_shell = np.full(vp, -1, dtype=np.int32)
    vertex_shell[vslot] = shell_of_vertex[used]

    triangles = np.asarray(topo.triangles, dtype=np.int64).reshape(-1, 3)
    tslot, tp, shell_ttile, _ = _padded_order(
        np.asarray(topo.shell_of_triangle, dtype=np.int64), shells, block
    )
    tri = np.zeros((tp, 3), dtype=np.int32)
    tri[tslot] = slot_of_vertex[triangles]
    tri_shell = np.full(tp, -1, dtype=np.int32)
    tri_shell[tslot] = np.asarray(topo.shell_of_triangle)

    corner_vertex = tri[tslot].ravel()  # vertex slot of every corner of every real triangle
    corner_tri = np.repeat(tslot, 3)
    order = np.argsort(corner_vertex, kind="stable")
    counts = np.bincount(corner_vertex, minlength=vp)
    vt_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    vt_triangles = corner_tri[order].astype(np.int32)

    loops = [np.asarray(loop, dtype=np.int64) for loop in topo.boundary_loops]
    loop_offsets = np.concatenate([[0], np.cumsum([len(loop) for loop in loops])]).astype(np.int32)
    loop_vertices = (
        np.concatenate([slot_of_vertex[loop] for loop in loops]) if loops else np.zeros(0)
    ).astype(np.int32)
    return _Layout(
        block=block,
        vp=vp,
        tp=tp,
        slot_of_vertex=slot_of_vertex,
        vertex_of_slot=vertex_of_slot,
        vertex_shell=vertex_shell,
        tri=tri.ravel(),
        tri_shell=tri_shell,
        vt_offsets=vt_offsets,
        vt_triangles=vt_triangles,
        shell_vtile=shell_vtile.astype(np.int32),
        shell_ttile=shell_ttile.astype(np.int32),
        loop_offsets=loop_offsets,
        loop_vertices=loop_vertices,
        loop_shell=np.asarray(topo.loop_shell, dtype=np.int32).reshape(-1),
    )


_LAYOUTS: dict = {}


def _cached_layout(topo, block: int) -> _Layout:
    key = (id(topo), block)
    hit = _LAYOUTS.get(key)
    if hit is not None and hit[0] is topo:
        return hit[1]
    layout = _layout(topo, block)
    if len(_LAYOUTS) > 16:
        _LAYOUTS.clear()
    _LAYOUTS[key] = (topo, layout)
    return layout


# --------------------------------------------------------------------------- host helpers (float64)


def _host_volumes(welded: np.ndarray, topo, origin: np.ndarray, paper: bool) -> np.ndarray:
    """float64 [shells] volume of one welded pose, the same formula as the kernels (used for targets)."""
    p = welded.astype(np.float64)
    tri = np.asarray(topo.triangles).reshape(-1, 3)
    shell_t = np.asarray(topo.shell_of_triangle)
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    if paper:
        term = (
            (a[:, 2] + b[:, 2] + c[:, 2])
            * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]))
            / 6.0
        )
    else:
        o = origin[shell_t]
        term = np.einsum("ij,ij->i", a - o, np.cross(b - o, c - o)) / 6.0
    vol = np.bincount(shell_t, weights=term, minlength=topo.shell_count)
    for loop, s in zip(topo.boundary_loops, np.asarray(topo.loop_shell).reshape(-1)):
        ring = p[np.asarray(loop)]
        centre = ring.mean(axis=0)
        nxt = np.roll(ring, -1, axis=0)
        if paper:  # Eq. 2.1 prism of each fan triangle (c, loop[i+1], loop[i])
            vol[s] += (
                np.sum(
                    (centre[2] + nxt[:, 2] + ring[:, 2])
                    * (
                        (nxt[:, 0] - centre[0]) * (ring[:, 1] - centre[1])
                        - (ring[:, 0] - centre[0]) * (nxt[:, 1] - centre[1])
                    )
                )
                / 6.0
            )
        else:
            area = 0.5 * np.cross(nxt - origin[s], ring - origin[s]).sum(axis=0)
            vol[s] += np.dot(centre - origin[s], area) / 3.0
    return vol


def _shell_origins(welded_rest: np.ndarray, topo) -> np.ndarray:
    """float64 [shells, 3]: each shell's rest-pose centroid (mean of its vertices)."""
    sv = np.asarray(topo.shell_of_vertex)
    used = sv >= 0
    sums = np.zeros((topo.shell_count, 3))
    np.add.at(sums, sv[used], welded_rest[used].astype(np.float64))
    counts = np.maximum(np.bincount(sv[used], minlength=topo.shell_count), 1)
    return sums / counts[:, None]


def _check_finite(pts: np.ndarray, what: str):
    bad = ~np.isfinite(pts).reshape(len(pts), -1).all(axis=1)
    if bad.any():
        raise ValueError(f"{what} contain NaN or Inf at frame {int(np.flatnonzero(bad)[0])}")


def _as_frames(points, topo, name: str = "points") -> np.ndarray:
    if hasattr(points, "numpy") and not isinstance(points, np.ndarray):  # a Warp array
        points = points.numpy()
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim == 2:
        pts = pts[None]
    if pts.ndim != 3 or pts.shape[1:] != (topo.point_count, 3):
        raise ValueError(
            f"points must be [frames, {topo.point_count}, 3] or [{topo.point_count}, 3], got {pts.shape}"
        )
    _check_finite(pts, "points")
    return np.ascontiguousarray(pts)


def _to_slots(welded: np.ndarray, layout: _Layout) -> np.ndarray:
    """[F, vertex_count, 3] -> float32 [F, vp, 4] in slot order (padding slots zero)."""
    out = np.zeros((welded.shape[0], layout.vp, 4), dtype=np.float32)
    real = layout.vertex_of_slot >= 0
    out[:, real, :3] = welded[:, layout.vertex_of_slot[real]]
    return out


def _degenerate_count(reference_welded: np.ndarray, topo) -> int:
    """Reference triangles whose doubled area is below tol.degenerate_area * L^2 (L = bbox diagonal)."""
    ref = reference_welded.astype(np.float64).reshape(-1, topo.vertex_count, 3)
    tri = np.asarray(topo.triangles).reshape(-1, 3)
    count = 0
    for pose in ref:
        diag2 = float(np.sum((pose.max(axis=0) - pose.min(axis=0)) ** 2))
        doubled = np.linalg.norm(
            np.cross(pose[tri[:, 1]] - pose[tri[:, 0]], pose[tri[:, 2]] - pose[tri[:, 0]]), axis=1
        )
        count += int(np.sum(doubled <= tol.degenerate_area * diag2))
    return count


def _welded_mask(mask, topo) -> np.ndarray:
    if mask is None:
        return np.ones(topo.vertex_count, dtype=np.float32)
    m = np.asarray(mask, dtype=np.float32).reshape(-1)
    if m.shape != (topo.point_count,) or not np.all(np.isfinite(m)) or m.min() < 0 or m.max() > 1:
        raise ValueError(f"mask must be {topo.point_count} values in [0, 1]")
    return m[np.asarray(topo.weld_representative)]


# --------------------------------------------------------------------------- improved path


def correct_points(
    points,
    topo,
    *,
    method: str = "global",
    reference="rest",
    rest_points=None,
    mode: str = "wvp",
    iterations: int = 8,
    tolerance: float = 1e-7,
    mask=None,
    device="opencl",
    deformation_measure: str | None = None,
    deformation_weighting: str | None = None,
    chunk_frames: int | None = None,
    progress=None,
    force_no_fp64: bool = False,
):
    """Restore the shell volumes of every frame on an OpenCL device (the contract's wvp/paper algorithm).

    Args:
        points: float32 [F, point_count, 3] (or [point_count, 3]) in input point order.
        topo: a :class:`wvp.Topology`.
        method: ``"global"`` (weights = mask) or ``"deformation"`` (mask * (1 - normalised mean ||Q||_F)).
        reference: deformation-gradient reference: ``"rest"``, ``"previous"`` (the previous input frame;
            frame 0 uses the rest pose) or a frame index.
        rest_points: [point_count, 3] rest pose (volume target and "rest" reference); default frame 0.
        mode: ``"wvp"`` (weighted Lagrange step, clamp, stall stop) or ``"paper"`` (thesis, literally).
        iterations: maximum correction steps per frame. tolerance: relative volume error to stop at.
        mask: per-point weight in [0, 1], [point_count].
        device: ``"opencl"`` or ``"opencl:P:D"``.
        deformation_measure: ``"frobenius"`` (||Q||_F, Eq. 3.2) or ``"strain"`` (||Q^T Q - I||_F).
        deformation_weighting: ``"complement"`` (1 - x of the normalised measure, the thesis) or ``"direct"``.
        chunk_frames: frames per launch (default: as many as fit in ``CHUNK_BYTES``).
        progress: optional callable ``progress(frames_done, frames_total)`` after each chunk.
        force_no_fp64: run the float fallback of devices without ``cl_khr_fp64`` (tests).

    Returns:
        ``wvp.correction.CorrectionResult`` (points float32 [F, point_count, 3], volume_before/after
        float64 [F, shells], target_volume float64 [shells], iterations int32 [F], open_shells,
        degenerate_triangles, timings {"upload", "setup", "iterate", "download"} in seconds).
    """
    from .correction import _check_options, resolve_deformation_options

    deformation_measure, deformation_weighting = resolve_deformation_options(
        mode, deformation_measure, deformation_weighting)
    _check_options(method, mode, reference, iterations, tolerance, deformation_measure, deformation_weighting)
    if int(iterations) < 0 or not float(tolerance) >= 0.0:
        raise ValueError(f"iterations and tolerance must be >= 0, got {iterations}, {tolerance}")
    cl = _pyopencl()
    be = get_backend(device, force_no_fp64=force_no_fp64)
    t_start = time.perf_counter()
    pts = _as_frames(points, topo)
    frames = len(pts)
    rest = pts[0] if rest_points is None else _as_frames(rest_points, topo, "rest_points")[0]
    layout = _cached_layout(topo, be.block)
    paper = mode == "paper"
    deformation = method == "deformation"
    welded = pts[:, np.asarray(topo.weld_representative)]
    welded_rest = rest[np.asarray(topo.weld_representative)]
    origin = _shell_origins(welded_rest, topo)
    target = _host_volumes(welded_rest, topo, origin, paper)
    if np.any(target == 0.0):
        raise ValueError(
            f"shell {int(np.flatnonzero(target == 0.0)[0])} has zero rest volume: nothing to preserve"
        )

    if deformation:
        if isinstance(reference, str) and reference == "rest":
            ref_welded = welded_rest[None]
        elif isinstance(reference, str) and reference == "previous":
            ref_welded = np.concatenate([welded_rest[None], welded[:-1]])
        elif isinstance(reference, (int, np.integer)) and -frames <= int(reference) < frames:
            ref_welded = welded[int(reference)][None]
        else:
            raise ValueError(
                f"reference must be 'rest', 'previous' or a frame index < {frames}, got {reference!r}"
            )
        degenerate = _degenerate_count(ref_welded, topo)
        diag2 = float(np.sum((welded_rest.max(axis=0) - welded_rest.min(axis=0)).astype(np.float64) ** 2))
        degenerate_area = np.float32(tol.degenerate_area * diag2)
    else:
        ref_welded, degenerate, degenerate_area = None, 0, np.float32(0)

    vp, tp, block = layout.vp, layout.tp, be.block
    vt, tt = vp // block, tp // block
    shells, loops = int(topo.shell_count), len(layout.loop_shell)
    acc = be.acc_dtype
    if chunk_frames is None:
        per_frame = vp * 48 + tp * 8 + 64
        chunk_frames = max(1, min(frames, CHUNK_BYTES // per_frame))
    chunk_frames = int(max(1, min(frames, chunk_frames)))

    ctx, queue, prg = be.context, be.queue, types.SimpleNamespace(**be.kernels)
    mf = cl.mem_flags

    def const(arr):
        arr = np.ascontiguousarray(arr)
        if arr.size == 0:
            arr = np.zeros(1, dtype=arr.dtype)
        return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=arr)

    def scratch(count, dtype):
        return cl.Buffer(ctx, mf.READ_WRITE, size=max(1, int(count)) * np.dtype(dtype).itemsize)

    timings = {"upload": 0.0, "setup": 0.0, "iterate": 0.0, "download": 0.0}
    b_tri, b_tri_shell, b_vshell = const(layout.tri), const(layout.tri_shell), const(layout.vertex_shell)
    b_vt_off, b_vt_tri = const(layout.vt_offsets), const(layout.vt_triangles)
    b_svt, b_stt = const(layout.shell_vtile), const(layout.shell_ttile)
    b_loop_off, b_loop_v, b_loop_s = (
        const(layout.loop_offsets),
        const(layout.loop_vertices),
        const(layout.loop_shell),
    )
    origin4 = np.zeros((shells, 4), dtype=np.float32)
    origin4[:, :3] = origin
    b_origin, b_target = const(origin4), const(target.astype(acc))
    mask_slots = np.zeros(vp, dtype=np.float32)
    real = layout.vertex_of_slot >= 0
    mask_slots[real] = _welded_mask(mask, topo)[layout.vertex_of_slot[real]]
    b_mask = const(mask_slots)
    b_ref_shared = const(_to_slots(ref_welded, layout)) if deformation and len(ref_welded) == 1 else None

    fc = chunk_frames
    b_points = scratch(fc * vp * 4, np.float32)
    b_ref = scratch(fc * vp * 4, np.float32) if deformation and b_ref_shared is None else None
    b_grad = scratch(fc * vp * 4, np.float32)
    b_weight, b_radius, b_dgv = (
        scratch(fc * vp, np.float32),
        scratch(fc * vp, np.float32),
        scratch(fc * vp, np.float32),
    )
    b_dg = scratch(fc * tp, np.float32) if deformation else scratch(1, np.float32)
    b_mm_part, b_mm = scratch(fc * vt * 2, np.float32), scratch(fc * 2, np.float32)
    b_vol_part, b_s_part = scratch(fc * tt, acc), scratch(fc * vt, acc)
    b_caps = scratch(fc * max(loops, 1), acc)
    b_vol_part0, b_caps0 = (
        (scratch(fc * tt, acc), scratch(fc * max(loops, 1), acc)) if not be.fp64 else (None, None)
    )
    b_volume, b_volume0 = scratch(fc * shells, acc), scratch(fc * shells, acc)
    b_prev, b_active, b_coef = (
        scratch(fc * shells, acc),
        scratch(fc * shells, np.int32),
        scratch(fc * shells, np.float32),
    )
    b_iters, b_any = scratch(fc, np.int32), scratch(1, np.int32)

    out_points = np.empty_like(pts)
    volume_before = np.empty((frames, shells))
    volume_after = np.empty((frames, shells))
    iteration_count = np.zeros(frames, dtype=np.int32)
    slot_of_point = layout.slot_of_vertex[np.asarray(topo.weld_map)]
    moved_points = np.flatnonzero(slot_of_point >= 0)
    rep_of_point = np.asarray(topo.weld_representative)[np.asarray(topo.weld_map)]
    i32, f32 = np.int32, np.float32
    k_vol, k_caps, k_grad = prg.volume_partials, prg.cap_volumes, prg.vertex_gradients
    k_step, k_apply = prg.shell_step, prg.apply_correction
    zero_int = np.zeros(1, dtype=np.int32)
    any_host = np.zeros(1, dtype=np.int32)
    local2 = (block, 1)  # dimension 0 = vertices/triangles: coalesced, and legal where dim 1 is 1 wide

    def measure(n):
        k_vol(
            queue,
            (tp, n),
            local2,
            b_points,
            b_tri,
            b_tri_shell,
            b_origin,
            i32(vp),
            i32(tp),
            i32(paper),
            b_vol_part,
        )
        if loops:
            k_caps(
                queue,
                (loops, n),
                None,
                b_points,
                b_loop_off,
                b_loop_v,
                b_loop_s,
                b_origin,
                i32(vp),
                i32(loops),
                i32(paper),
                b_caps,
            )

    def step(n, k):
        k_step(
            queue,
            (n,),
            None,
            b_vol_part,
            b_caps,
            b_s_part,
            b_stt,
            b_svt,
            b_loop_s,
            b_target,
            i32(shells),
            i32(tt),
            i32(vt),
            i32(loops),
            i32(k),
            i32(paper),
            f32(tolerance),
            b_volume,
            b_volume0,
            b_prev,
            b_active,
            b_coef,
            b_iters,
            b_any,
        )

    def host_volumes(vol_part, caps_part, n):
        """Fallback without fp64: the float partials re-summed in float64 on the host."""
        vp_h = np.empty((n, tt), dtype=np.float32)
        cl.enqueue_copy(queue, vp_h, vol_part)
        out = np.zeros((n, shells))
        for s in range(shells):
            out[:, s] = (
                vp_h[:, layout.shell_ttile[s] : layout.shell_ttile[s + 1]].astype(np.float64).sum(axis=1)
            )
        if loops:
            caps_h = np.empty((n, loops), dtype=np.float32)
            cl.enqueue_copy(queue, caps_h, caps_part)
            for li, s in enumerate(layout.loop_shell):
                out[:, s] += caps_h[:, li]
        return out

    done = 0
    for start in range(0, frames, fc):
        n = min(fc, frames - start)
        t0 = time.perf_counter()
        host_slots = _to_slots(welded[start : start + n], layout)
        cl.enqueue_copy(queue, b_points, host_slots)
        if b_ref is not None:
            cl.enqueue_copy(queue, b_ref, _to_slots(ref_welded[start : start + n], layout))
        cl.enqueue_copy(queue, b_active, np.ones(n * shells, dtype=np.int32))
        cl.enqueue_copy(queue, b_iters, np.zeros(n, dtype=np.int32))
        cl.enqueue_copy(queue, b_prev, np.zeros(n * shells, dtype=acc))
        queue.finish()
        t1 = time.perf_counter()
        timings["upload"] += t1 - t0

        if deformation:
            ref_buf, ref_stride = (b_ref_shared, 0) if b_ref_shared is not None else (b_ref, 1)
            prg.triangle_dg(
                queue,
                (tp, n),
                None,
                ref_buf,
                i32(ref_stride),
                b_points,
                b_tri,
                b_tri_shell,
                i32(vp),
                i32(tp),
                degenerate_area,
                i32(deformation_measure == "strain"),
                b_dg,
            )
        prg.vertex_setup(
            queue,
            (vp, n),
            local2,
            b_points,
            b_tri,
            b_vt_off,
            b_vt_tri,
            b_vshell,
            b_dg,
            i32(vp),
            i32(tp),
            i32(deformation),
            f32(tol.max_step_fraction),
            b_radius,
            b_dgv,
            b_mm_part,
        )
        if deformation:
            prg.frame_minmax(queue, (n,), None, b_mm_part, i32(vt), b_mm)
        prg.vertex_weights(
            queue,
            (vp, n),
            None,
            b_dgv,
            b_mm,
            b_mask,
            b_vshell,
            i32(vp),
            i32(deformation),
            i32(deformation_weighting == "complement"),
            f32(tol.deformation_range),
            b_weight,
        )
        queue.finish()
        t2 = time.perf_counter()
        timings["setup"] += t2 - t1

        for k in range(int(iterations)):
            measure(n)
            if k == 0 and b_vol_part0 is not None:
                cl.enqueue_copy(queue, b_vol_part0, b_vol_part, byte_count=n * tt * 4)
                if loops:
                    cl.enqueue_copy(queue, b_caps0, b_caps, byte_count=n * loops * 4)
            k_grad(
                queue,
                (vp, n),
                local2,
                b_points,
                b_tri,
                b_vt_off,
                b_vt_tri,
                b_vshell,
                b_weight,
                i32(vp),
                i32(paper),
                b_grad,
                b_s_part,
            )
            cl.enqueue_copy(queue, b_any, zero_int, is_blocking=False)
            step(n, k)
            k_apply(
                queue,
                (vp, n),
                None,
                b_points,
                b_grad,
                b_weight,
                b_radius,
                b_vshell,
                b_coef,
                b_active,
                i32(shells),
                i32(vp),
                i32(paper),
                i32(not paper),
            )
            cl.enqueue_copy(queue, any_host, b_any)  # the stop test's only read-back: one int
            if not any_host[0]:
                break
        measure(n)
        step(n, -1)
        queue.finish()
        t3 = time.perf_counter()
        timings["iterate"] += t3 - t2

        cl.enqueue_copy(queue, host_slots, b_points)
        vol_after = np.empty((n, shells), dtype=acc)
        vol_first = np.empty((n, shells), dtype=acc)
        iters = np.empty(n, dtype=np.int32)
        cl.enqueue_copy(queue, vol_after, b_volume)
        cl.enqueue_copy(queue, vol_first, b_volume0)
        cl.enqueue_copy(queue, iters, b_iters)
        if not be.fp64:
            vol_after = host_volumes(b_vol_part, b_caps, n)
            vol_first = host_volumes(b_vol_part0, b_caps0, n) if iterations > 0 else vol_after
        elif iterations <= 0:
            vol_first = vol_after
        # every input point moves by its welded vertex's displacement (unused points stay)
        chunk_out = out_points[start : start + n]
        chunk_out[:] = pts[start : start + n]
        chunk_out[:, moved_points] += (
            host_slots[:, slot_of_point[moved_points], :3]
            - pts[start : start + n][:, rep_of_point[moved_points]]
        )
        volume_before[start : start + n] = vol_first
        volume_after[start : start + n] = vol_after
        iteration_count[start : start + n] = iters
        timings["download"] += time.perf_counter() - t3
        done += n
        if progress is not None:
            progress(done, frames)

    timings["total"] = time.perf_counter() - t_start
    return _make_result(
        points=out_points,
        volume_before=volume_before,
        volume_after=volume_after,
        target_volume=target,
        iterations=iteration_count,
        open_shells=[int(s) for s in np.flatnonzero(~np.asarray(topo.shell_closed))],
        degenerate_triangles=int(degenerate),
        timings=timings,
        method=method,
        mode=mode,
        device=be.device_name,
    )


# --------------------------------------------------------------------------- thesis design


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
    diag = float(np.linalg.norm(reference.max(axis=0) - reference.min(axis=0))) or 1.0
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
    cl = _pyopencl()
    be = get_backend(device)
    t_start = time.perf_counter()
    pts = _as_frames(points, topo)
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
    return _make_result(
        points=out,
        volume_before=before,
        volume_after=after,
        target_volume=np.array([target]),
        iterations=iters,
        open_shells=[int(s) for s in np.flatnonzero(~np.asarray(topo.shell_closed))],
        degenerate_triangles=0,
        timings=timings,
        method=method,
        mode="paper",
        device=be.device_name,
    )
