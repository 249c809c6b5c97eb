"""Warp start-up without noise: wvp's verbosity and the one quiet ``wp.init()``.

wvp prints nothing on import or first use unless asked. :func:`init_warp` (called by
:func:`wvp.geometry.resolve_device`, the entry of every API call, and by the command line) starts Warp
with its banner and module-load lines off (``wp.config.quiet``, ``wp.config.log_level``) and drops the
native "Warp CUDA warning" that its CUDA probe writes straight to file descriptor 2 on a machine without
a GPU. Ask for them with ``wvp.set_verbose(True)``, ``WVP_VERBOSE=1`` or ``wvp -v``.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading

__all__ = ["init_warp", "is_verbose", "set_verbose"]

#: Lines of native start-up output that are dropped unless verbose (the CUDA probe on a CPU-only host).
NATIVE_NOISE = ("Warp CUDA warning",)

_verbose = os.environ.get("WVP_VERBOSE", "") not in ("", "0")
_started = False
_lock = threading.Lock()


def set_verbose(verbose: bool) -> None:
    """Show (True) or hide (False, the default) Warp's banner, module-load lines and CUDA probe messages.
    Takes effect for module loads at once and for the start-up if Warp has not started yet."""
    global _verbose
    _verbose = bool(verbose)
    _configure()


def is_verbose() -> bool:
    return _verbose


def _configure() -> None:
    import warp as wp

    wp.config.quiet = not _verbose
    wp.config.log_level = wp.LOG_INFO if _verbose else wp.LOG_WARNING


def init_warp() -> None:
    """``wp.init()`` once, quiet unless verbose (thread-safe; later calls return at once)."""
    global _started
    if _started:
        return
    with _lock:
        if _started:
            return
        import warp as wp

        _configure()
        with contextlib.nullcontext() if _verbose else _native_stderr_without(NATIVE_NOISE):
            wp.init()
        _started = True


@contextlib.contextmanager
def _native_stderr_without(prefixes: tuple[str, ...]):
    """Send file descriptor 2 to a temporary file while the block runs, then write back every line that
    does not start with one of ``prefixes``: output of other threads meanwhile is delayed, not lost."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no usable descriptor 2
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            with contextlib.suppress(OSError, ValueError, AttributeError):
                sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", errors="replace")
            kept = "".join(line for line in text.splitlines(keepends=True) if not line.startswith(prefixes))
            if kept:
                os.write(2, kept.encode("utf-8"))
