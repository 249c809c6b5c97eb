"""Device choice for the command line: ``--device`` resolution and Warp's start-up in the background."""

from __future__ import annotations

import sys

from .guard import CliError

# ---- helpers ------------------------------------------------------------------------------------
_warm_up_thread = None


_warp_ready = None  # threading.Event, set once the warm-up thread's wp.init() returned (or failed)


def _warm_up() -> None:
    """Warp's device start-up (CUDA driver and context, ~0.3 s of mostly native calls), run while the main
    thread opens the stage and builds the first mesh's topology."""
    try:
        from ..runtime import init_warp

        init_warp()
    finally:
        _warp_ready.set()


def start_warm_up() -> None:
    """Run :func:`_warm_up` on a background thread (once). Nothing else may start Warp until
    :func:`resolve_device` returned (it waits for the thread's ``wp.init()``). Only Warp: the main thread
    imports SciPy itself, as two threads importing one package can deadlock in importlib."""
    global _warm_up_thread, _warp_ready
    if _warm_up_thread is None:
        import threading

        _warp_ready = threading.Event()
        _warm_up_thread = threading.Thread(target=_warm_up, name="wvp-warm-up", daemon=True)
        _warm_up_thread.start()


def resolve_device(text: str | None) -> str:
    """``auto`` -> ``cuda`` when Warp sees a CUDA device, else ``cpu`` (said once on stderr); an explicit
    ``cuda[:N]`` or ``opencl[:P:D]`` that is absent is an error, before any input is read; ``cpu`` passes
    through."""
    text = (text or "auto").strip()
    if text == "cpu":
        return text
    if text.startswith("opencl"):
        from ..opencl.runtime import device_name

        try:
            device_name(text)
        except (RuntimeError, ValueError) as exc:
            raise CliError(f"--device {text}: {' '.join(str(exc).split())}") from None
        return text
    if text == "auto" or text.startswith("cuda"):
        import warp as wp

        from ..runtime import init_warp

        if _warp_ready is not None:
            _warp_ready.wait()
        init_warp()  # returns at once after the warm-up's; raises here if that one failed
        if text == "auto":
            if wp.is_cuda_available():
                return "cuda"
            print("wvp: no CUDA device found, falling back to --device cpu", file=sys.stderr)
            return "cpu"
        if not wp.is_cuda_available():
            raise CliError(f"--device {text}: no CUDA device is available (use --device cpu or auto)")
        try:
            wp.get_device(text)
        except (RuntimeError, ValueError) as exc:
            raise CliError(f"--device {text}: {exc}") from None
        return text
    raise CliError(f"--device {text!r}: expected auto, cpu, cuda, cuda:N, opencl or opencl:P:D")
