"""``wvp bench registers``: the registers and local memory a thread of every CUDA kernel takes, with no GPU.

Each kernel module of :mod:`wvp.kernels` is compiled ahead of time for one CUDA architecture by the NVRTC
that Warp's builds with CUDA carry (``wp.compile_aot_module``: no driver and no GPU needed), and each kernel's
figures are read from its cubin's ``.nv.info`` attributes: ``EIATTR_REGCOUNT`` (registers a thread) and
``EIATTR_FRAME_SIZE`` (bytes of local memory a thread: spilled registers and local arrays). From the registers
follows how many blocks of 256 threads one multiprocessor can hold at once (65,536 registers an SM, given to a
warp in units of 256, i.e. a thread's count rounded up to 8; at most 64 warps an SM on sm_80 and sm_90, 48 on
sm_86/89/120). That is arithmetic, not a measurement: whether more blocks make a kernel faster is measured
by ``wvp bench kernels`` / ``wvp bench local`` on a GPU (docs/performance.md). It is the figure
:func:`wvp.kernels.occupancy_kernel` sets a floor for.

    wvp bench registers [--arch 90] [--modules vertex_major,cluster_blocks] [--json OUT]
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import re
import struct
import tempfile
from pathlib import Path

#: Warps a multiprocessor holds at most, per compute capability (the default for those not listed: 64).
MAX_WARPS = {75: 32, 86: 48, 87: 48, 89: 48, 120: 48}
REGISTERS_PER_SM = 65536
_REGCOUNT, _FRAME_SIZE = 0x2F, 0x11  # EIATTR codes in .nv.info (format EIFMT_SVAL: symbol index, value)


def blocks_per_sm(registers: int, *, threads: int = 256, arch: int = 90) -> int:
    """Blocks of ``threads`` threads one multiprocessor of ``arch`` can hold with ``registers`` registers a
    thread (the register file's limit, and the warp limit; shared memory not counted)."""
    warp_registers = -(-max(registers, 1) // 8) * 8 * 32
    warps = min(REGISTERS_PER_SM // warp_registers, MAX_WARPS.get(arch, 64))
    return min(warps // -(-threads // 32), 32)


def _sections(data: bytes) -> list[tuple[str, int, int, int, int]]:
    """An ELF64 file's sections: ``(name, type, offset, size, link)``."""
    shoff, = struct.unpack_from("<Q", data, 0x28)
    entsize, count, names = struct.unpack_from("<HHH", data, 0x3A)
    raw = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * entsize) for i in range(count)]
    base = raw[names][4]
    name = lambda o: data[base + o:data.index(b"\0", base + o)].decode()
    return [(name(s[0]), s[1], s[4], s[5], s[6]) for s in raw]


def kernel_resources(cubin: bytes) -> dict[str, tuple[int, int]]:
    """``{kernel symbol: (registers, local bytes)}`` of a cubin, from its ``.nv.info`` section."""
    secs = _sections(cubin)
    symtab = next(s for s in secs if s[1] == 2)  # SHT_SYMTAB
    strings = secs[symtab[4]][2]
    symbol = {}
    for i in range(symtab[3] // 24):
        name_offset, = struct.unpack_from("<I", cubin, symtab[2] + 24 * i)
        symbol[i] = cubin[strings + name_offset:cubin.index(b"\0", strings + name_offset)].decode()
    found: dict[str, list[int]] = {}
    for name, _, offset, size, _ in secs:
        if name != ".nv.info":
            continue
        pos = offset
        while pos < offset + size:
            form, attribute = cubin[pos], cubin[pos + 1]
            if form != 0x04:  # EIFMT_NVAL / BVAL / HVAL: four bytes
                pos += 4
                continue
            length, = struct.unpack_from("<H", cubin, pos + 2)
            if attribute in (_REGCOUNT, _FRAME_SIZE):
                index, value = struct.unpack_from("<II", cubin, pos + 4)
                found.setdefault(symbol.get(index, str(index)), [0, 0])[attribute == _FRAME_SIZE] = value
            pos += 4 + length
    return {k: (v[0], v[1]) for k, v in found.items()}


def _kernel_modules() -> list[str]:
    from .. import kernels

    return sorted(m.name for m in pkgutil.iter_modules(kernels.__path__))


def bench_registers(*, modules=None, arch: int = 90) -> list[dict]:
    """One row per CUDA kernel (forward) of ``modules`` (names in :mod:`wvp.kernels`; default all):
    ``module, kernel, registers, local_bytes, blocks_per_sm`` (of 256 threads), compiled for ``arch``.
    Raises RuntimeError for a name that is not such a module, and where this Warp cannot compile CUDA."""
    import warp as wp

    known = _kernel_modules()
    unknown = sorted(set(modules or ()) - set(known))
    if unknown:
        raise RuntimeError(f"wvp bench registers: no module {', '.join(unknown)} in wvp.kernels "
                           f"(its modules: {', '.join(known)})")
    wp.init()
    rows = []
    with tempfile.TemporaryDirectory(prefix="wvp-registers-") as tmp:
        for name in modules or known:
            module = importlib.import_module(f"wvp.kernels.{name}")
            if not any(isinstance(v, wp.Kernel) for v in vars(module).values()):
                continue  # device functions only (terms, …)
            try:
                paths = wp.compile_aot_module(module, arch=arch, module_dir=Path(tmp) / name, use_ptx=False)
            except Exception as exc:  # a Warp built without CUDA, or no NVRTC for this architecture
                raise RuntimeError(f"wvp bench registers: cannot compile wvp.kernels.{name} for sm_{arch} "
                                   f"with this Warp ({wp.__version__}): {exc}") from exc
            for path in paths:
                if not str(path).endswith(".cubin"):
                    continue
                for symbol, (registers, local) in kernel_resources(Path(path).read_bytes()).items():
                    match = re.fullmatch(r"(\w+?)_[0-9a-f]{8}_cuda_kernel_forward", symbol)
                    if match:
                        rows.append({"module": name, "kernel": match.group(1), "arch": arch,
                                     "registers": registers, "local_bytes": local,
                                     "blocks_per_sm": blocks_per_sm(registers, arch=arch)})
    return sorted(rows, key=lambda r: (r["module"], r["kernel"]))


def main(argv=None) -> int:
    """``wvp bench registers`` (module docstring); prints a Markdown table."""
    parser = argparse.ArgumentParser(prog="wvp bench registers", description=__doc__.splitlines()[0])
    parser.add_argument("--arch", type=int, default=90, help="CUDA compute capability, e.g. 80, 90 (default 90)")
    parser.add_argument("--modules", default=None,
                        help="comma-separated modules of wvp.kernels (default: all), e.g. vertex_major,cluster")
    parser.add_argument("--json", default=None, help="also write the rows as JSON")
    args = parser.parse_args(argv)
    try:
        rows = bench_registers(modules=args.modules.split(",") if args.modules else None, arch=args.arch)
    except RuntimeError as exc:
        print(exc)
        return 2
    print(f"| module | kernel | registers a thread | local bytes a thread | blocks of 256 an SM (sm_{args.arch}) |")
    print("|---|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['module']} | {r['kernel']} | {r['registers']} | {r['local_bytes']} | {r['blocks_per_sm']} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0
