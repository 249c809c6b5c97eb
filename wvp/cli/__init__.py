"""The ``wvp`` command line: ``correct``, ``cluster``, ``inspect``, ``check``, ``demo``, ``plot``, ``preview``, ``scenes``
and ``bench``.

One module per command group: :mod:`.correct` (correct, cluster, merge, batch), :mod:`.inspection` (inspect,
check), :mod:`.scenes` (demo, scenes, plot, preview), :mod:`.bench`; :mod:`.parser` builds the parser,
:mod:`.guard` runs a command (signals, one-line errors), :mod:`.device` resolves ``--device``.

``main(argv=None) -> int`` parses kebab-case flags with argparse, prints errors to stderr as one line
(``wvp: error: ...``, no traceback unless ``-v``) and returns the exit status. Every command takes ``-v``
(Warp's start-up and module-load messages, tracebacks of unexpected errors) and ``-q`` (nothing on stdout;
warnings and errors still go to stderr). Exit statuses:

- 0: done; skipped meshes are warnings (``--strict`` makes them failures).
- 1: an error (one line on stderr: file, prim, time code); nothing was written, inputs untouched.
- 2: bad usage (argparse).
- 3: ``wvp correct`` wrote its output but a mesh did not converge (its worst volume error is above the
  tolerance and the float32 floor; a warning line names it, the report says ``"converged": false``).
  ``--strict`` turns it into 1.
- 130: interrupted (SIGINT), 143: terminated (SIGTERM); temporary files are removed, nothing replaced.
"""

from __future__ import annotations

import os
import sys

from .bench import _cmd_bench
from .correct import _cmd_batch, _cmd_cluster, _cmd_correct, _cmd_merge
from .device import resolve_device, start_warm_up
from .guard import (
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    Terminated,
    _install_signal_handlers,
    _run_guarded,
    restore_signal_handlers,
)
from .inspection import _cmd_check, _cmd_inspect
from .parser import build_parser
from .scenes import _cmd_demo, _cmd_picture, _cmd_scenes, demo_scene_path

__all__ = ["build_parser", "demo_scene_path", "main", "resolve_device"]


VERBOSITY_FLAGS = {"-v": "verbose", "--verbose": "verbose", "-q": "quiet", "--quiet": "quiet"}


def main(argv=None) -> int:
    """Run the ``wvp`` command line; returns the exit status (see the module docstring)."""
    previous = _install_signal_handlers()
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("wvp: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Terminated:
        print("wvp: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    finally:
        restore_signal_handlers(previous)


def _main(argv) -> int:
    # usdc inputs are read with pread instead of mmap: a long cache streamed once would otherwise stay
    # resident as mapped pages (RSS grows by the whole file). Takes effect when pxr is loaded by this
    # process (a Python caller that already opened usdc files keeps its setting).
    os.environ.setdefault("USDC_USE_PREAD", "1")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bench":
        # bench's own parser is kept as it is (its flags are stable); -v/-q are taken off here
        flags = {VERBOSITY_FLAGS[a] for a in argv[1:] if a in VERBOSITY_FLAGS}
        rest = [a for a in argv[1:] if a not in VERBOSITY_FLAGS]
        return _run_guarded(lambda: _cmd_bench(None, rest), verbose="verbose" in flags, quiet="quiet" in flags)
    parser = build_parser()
    args = parser.parse_args(argv)
    qc = args.command == "correct" and (args.qc or args.display)
    if args.command == "correct" and args.layer_only and (args.flatten or qc or args.prefix):
        parser.error("--layer-only writes one chunk layer: it cannot be combined with --flatten, --qc, --display "
                     "or --prefix")
    if args.command == "correct" and args.flatten and (qc or args.prefix):
        parser.error("--flatten writes one standalone file: it cannot be combined with --qc, --display or --prefix")
    if args.command == "correct" and args.display in ("cluster", "weight") and args.method != "local":
        parser.error(f"--display {args.display} shows the {args.display}s of --method local")
    return _run_guarded(lambda: _dispatch(parser, args), verbose=args.verbose, quiet=args.quiet)


def _dispatch(parser, args) -> int:
    # The device starts up while the stage opens and the topology is built. Only after pxr is imported:
    # its libraries' static initialisers take the GIL while the dynamic loader's lock is held, so another
    # thread loading an extension module (which holds the GIL while it waits for that lock) at the same
    # time deadlocks the process.
    from .. import usd  # noqa: F401  (pxr first, see above)

    if args.command == "correct" and not (args.device == "cpu" or args.device.startswith("opencl")):
        start_warm_up()
    if args.command == "correct":
        return _cmd_correct(args)
    if args.command == "merge":
        return _cmd_merge(args)
    if args.command == "cluster":
        return _cmd_cluster(args)
    if args.command == "batch":
        return _cmd_batch(args)
    if args.command == "inspect":
        return _cmd_inspect(args)
    if args.command == "check":
        return _cmd_check(args)
    if args.command == "demo":
        return _cmd_demo(args)
    if args.command in ("plot", "preview"):
        return _cmd_picture(args)
    if args.command == "scenes":
        return _cmd_scenes(args)
    parser.error(f"unknown command {args.command}")
    return 2

