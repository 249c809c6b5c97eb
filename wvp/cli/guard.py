"""Running one command: exit statuses, SIGINT/SIGTERM handling, every failure as one error line."""

from __future__ import annotations

import contextlib
import io
import sys


class CliError(Exception):
    """A user-facing error: printed as ``wvp: error: ...``, exit status 1."""


#: Exit status of a run that wrote its output but left a mesh unconverged (see the module docstring).
EXIT_NOT_CONVERGED = 3


EXIT_INTERRUPTED = 130


EXIT_TERMINATED = 143


class Terminated(BaseException):
    """Raised in the main thread on SIGTERM, like KeyboardInterrupt on SIGINT, so clean-up runs."""


#: The signal received by this run of :func:`main`, if any (see :func:`_install_signal_handlers`).
_SIGNALLED: list = []


def _signal_exception() -> BaseException:
    """KeyboardInterrupt for SIGINT, :class:`Terminated` for SIGTERM (the signal in ``_SIGNALLED``)."""
    import signal

    return KeyboardInterrupt() if _SIGNALLED and _SIGNALLED[0] == signal.SIGINT else Terminated()


def _quiet_unraisable(unraisable) -> None:
    """``sys.unraisablehook`` while a run is guarded: the signal's exception raised inside a finalizer (a
    Warp array's ``__del__``, where Python only prints it) stays silent, since the run raises it again at its
    next progress call or when the command returns; anything else goes to the previous hook."""
    if _SIGNALLED and isinstance(unraisable.exc_value, (KeyboardInterrupt, Terminated)):
        return
    _PREVIOUS_UNRAISABLE[0](unraisable)


#: The ``sys.unraisablehook`` that :func:`_install_signal_handlers` replaced.
_PREVIOUS_UNRAISABLE: list = [sys.unraisablehook]


def _install_signal_handlers() -> dict:
    """SIGINT raises KeyboardInterrupt and SIGTERM raises :class:`Terminated` in the main thread, once:
    a second signal during the clean-up is ignored, so the clean-up finishes and the exit status is
    130 / 143 every time; a signal that lands in a finalizer prints nothing (:func:`_quiet_unraisable`).
    Returns the previous handlers (for :func:`restore_signal_handlers`)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    _SIGNALLED.clear()
    _PREVIOUS_UNRAISABLE[0] = sys.unraisablehook
    sys.unraisablehook = _quiet_unraisable

    def handler(signum, frame):
        if _SIGNALLED:
            return
        _SIGNALLED.append(signum)
        raise _signal_exception()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return previous


def restore_signal_handlers(previous: dict) -> None:
    """Put back what :func:`_install_signal_handlers` replaced (``previous``: its return value)."""
    import signal

    for sig, handler in previous.items():
        signal.signal(sig, handler)
    if previous:
        sys.unraisablehook = _PREVIOUS_UNRAISABLE[0]


def _run_guarded(command, *, verbose: bool, quiet: bool) -> int:
    """Run ``command()`` with the verbosity set; every failure becomes one ``wvp: error:`` line on stderr
    and exit status 1 (an unexpected one names its type; ``-v`` shows its traceback)."""
    from .. import runtime

    runtime.set_verbose(verbose)
    out = contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext()
    try:
        with out:
            status = int(command() or 0)
        if _SIGNALLED:  # interrupted, but something swallowed the exception: the run still says so
            raise _signal_exception()
        return status
    except KeyboardInterrupt:
        print("wvp: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit:
        raise
    except Exception as exc:  # noqa: BLE001 - every failure becomes one line (or the interrupt it hides)
        # The signal's exception raised inside a pxr callback (a layer traversal) comes back as another
        # error: the run was interrupted all the same.
        if _SIGNALLED:
            raise _signal_exception() from None
        return _report_error(exc, verbose=verbose)


def _report_error(exc: Exception, *, verbose: bool) -> int:
    """One ``wvp: error:`` line for ``exc`` (with ``-v``: its traceback instead); exit status 1. An error
    that is not a user error (CliError, ValueError, OSError) names its type: the user gets one line, not a
    traceback."""
    if verbose:
        raise exc
    if isinstance(exc, (CliError, ValueError, OSError)):  # UsdPipelineError is a ValueError
        print(f"wvp: error: {_one_line(exc)}", file=sys.stderr)
    else:
        print(f"wvp: error: {type(exc).__name__}: {_one_line(exc)} (run with -v for the traceback)", file=sys.stderr)
    return 1


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line, pxr internals removed (:func:`wvp.usd.tf_message`)."""
    text = str(exc)
    if "Error in '" in text:
        from ..usd import tf_message

        return tf_message(exc)
    return " ".join(text.split())
