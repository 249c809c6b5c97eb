"""The OpenCL runtime: pyopencl (imported here only, and lazily), the kernel sources, devices and built programs.

Devices are named ``"opencl"`` (the first GPU of any platform, else the first device) or ``"opencl:P:D"``
(device ``D`` of platform ``P``, as listed by :func:`devices`). One program (every ``kernels_cl`` file) is
built per device and cached (:func:`get_backend`). A device whose compiler cannot build a one-line kernel is
left out of every listing, with one warning naming it and the compiler's error (e.g. a pocl whose LLVM does
not know the host CPU: "unknown target CPU 'generic'").
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.resources
import importlib.util
import sys
import warnings
from pathlib import Path

import numpy as np

from ..tolerances import BLOCK_DIM, tol

__all__ = ["Backend", "build_options", "device_name", "devices", "get_backend", "kernel_source", "pyopencl"]

INSTALL_HINT = 'pip install "wvp[opencl]"'

#: Order in which the .cl files are concatenated into one program (common.cl first).
KERNEL_FILES = ("common.cl", "terms.cl", "volume.cl", "normals.cl", "deformation.cl", "correction.cl")

def pyopencl():
    """The pyopencl module; RuntimeError naming the install extra when it is missing."""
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
        root = Path(__file__).resolve().parents[2] / "kernels_cl"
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
    cl = pyopencl()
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
            if _compiles(platform, dev):
                found.append((p, d, platform, dev))
    if not found:
        raise RuntimeError(
            f"no OpenCL device found; install a driver (NVIDIA, AMD, Intel) or pocl: {INSTALL_HINT} and, "
            "for a CPU runtime, pip install pocl-binary-distribution"
        )
    return found


_PROBE = "__kernel void wvp_probe(__global float *a) { a[get_global_id(0)] *= 2.0f; }"


def _probe(device) -> str | None:
    """The compiler's error for the one-line probe kernel on ``device``, or None when it builds (or when no
    context can be made now, a condition that may pass: the device stays listed, as without the probe)."""
    cl = pyopencl()
    try:
        context = cl.Context([device])
    except cl.Error:
        return None
    try:
        cl.Program(context, _PROBE).build()
    except (cl.Error, RuntimeError) as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if "error" in ln.lower() and ln.strip()]
        return lines[-1] if lines else str(exc).strip().splitlines()[0]
    return None


@functools.cache
def _compiles(platform, device) -> bool:
    """False (with one warning: the answer is kept per device and process) when ``device`` cannot build a
    one-line kernel (:func:`_probe`)."""
    failure = _probe(device)
    if failure is not None:
        plat = f"{platform.name.strip()}, {platform.version.split('  ')[0].strip()}"
        warnings.warn(f"OpenCL device {device.name.strip()!r} ({plat}) cannot compile a kernel ({failure}); it is "
                      "left out", RuntimeWarning, stacklevel=4)
    return failure is None


def devices() -> list[dict]:
    """Every OpenCL device: ``[{"device": "opencl:P:D", "platform": ..., "name": ..., "type": "cpu"|"gpu"|...}]``."""
    cl = pyopencl()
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


def select_devices(found: list[dict], spec: str) -> list[dict]:
    """The entries of ``found`` (as :func:`devices` returns them) that ``spec`` names: ``"all"``, or a comma
    list of ``opencl:P:D`` and device types (``cpu``, ``gpu``); a name that matches nothing selects nothing
    (``"none"`` selects no device)."""
    if spec == "all":
        return list(found)
    wanted = {d.strip() for d in spec.split(",")}
    return [d for d in found if d["device"] in wanted or d["type"] in wanted]


def device_name(device="opencl") -> str:
    """The ``"opencl:P:D"`` that ``device`` (``"opencl"`` or ``"opencl:P:D"``) names, checked against the
    devices present. Raises ValueError for a malformed or absent device (listing those present),
    RuntimeError without pyopencl or an OpenCL platform."""
    p, d = _parse_device(device)
    return f"opencl:{p}:{d}"


def _parse_device(device) -> tuple[int, int]:
    found = _all_devices()
    if device in (None, "opencl"):
        cl = pyopencl()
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


def build_options(block: int, fp64: bool) -> list[str]:
    """The compiler options of the kernels_cl sources: the work-group size ``block``, float64 accumulation
    (``fp64``) and the tolerances the kernels read (``tol.normal_resolution``, ``tol.flip_horizon``)."""
    return [f"-DWVP_BLOCK={block}", f"-DWVP_FP64={int(fp64)}", f"-DWVP_NORMAL_RESOLUTION={tol.normal_resolution!r}",
            f"-DWVP_FLIP_HORIZON={float(tol.flip_horizon)!r}"]


@functools.cache
def _backend(p: int, d: int, force_no_fp64: bool) -> Backend:
    cl = pyopencl()
    dev = cl.get_platforms()[p].get_devices()[d]
    fp64 = ("cl_khr_fp64" in dev.extensions) and not force_no_fp64
    block = BLOCK_DIM
    while block > min(dev.max_work_group_size, dev.max_work_item_sizes[0]):
        block //= 2
    context = cl.Context([dev])
    queue = cl.CommandQueue(context)
    program = cl.Program(context, kernel_source()).build(options=build_options(block, fp64))
    kernels = {k.function_name: k for k in program.all_kernels()}
    return Backend(f"opencl:{p}:{d}", context, queue, program, fp64, block, kernels)


def get_backend(device="opencl", *, force_no_fp64: bool = False) -> Backend:
    """The cached :class:`Backend` of ``device`` (the program is built on first use only).

    ``force_no_fp64`` builds the float fallback used on devices without ``cl_khr_fp64`` (for tests).
    """
    p, d = _parse_device(device)
    return _backend(p, d, bool(force_no_fp64))
