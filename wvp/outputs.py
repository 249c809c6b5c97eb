"""The files one run writes: a lock per output, temporary names, stale clean-up, replacing files together.

No ``pxr`` here: :mod:`wvp.usd` writes the layers under the temporary names this module hands out, and
:func:`replace_together` moves them into place. The contract, for an output ``DIR/shot.usda``:

- One writer at a time: :class:`OutputLock` holds an OS-level lock (``flock``) on ``DIR/.shot.wvp.lock``
  for the whole run; a second run fails at once with an :class:`OutputError` naming the holder (pid, host,
  start time, command line). The lock key is the stem, so ``shot.usda``, ``shot.usdc`` and their shared
  layer ``shot.wvp.usdc`` are one output.
- Temporary files are ``shot[.wvp[.qc]].wvp-tmp-<pid>-<hex>[.bak].<ext>`` beside the final ones (and, while
  OpenUSD saves one, its own sibling ``….wvp-tmp-<pid>-<hex>.<6 characters>``). Whoever holds the lock removes
  any left by a killed run (:func:`remove_stale`): no other writer of that output exists.
- :func:`replace_together` renames a set of temporary files onto their final names so that either all
  of them are replaced or, on any error, every final file is as it was; a SIGINT or SIGTERM meanwhile is
  delivered once it is done.
"""

from __future__ import annotations

import contextlib
import datetime
import os
import re
import shutil
import signal
import socket
import sys
import threading
import uuid
from pathlib import Path

__all__ = ["SOURCE_PATH_MODES", "OutputError", "OutputLock", "remove_stale", "replace_together", "temporary_token"]

#: How OUT.usda names the input in its sublayers (``--source-path``): ``as-given`` (default: an absolute
#: path or an Ar identifier as typed; a relative path rewritten relative to OUT's folder, lexically, so a
#: linked folder stays the link), ``relative`` (always relative to OUT's folder) or ``absolute``.
SOURCE_PATH_MODES = ("as-given", "relative", "absolute")


class OutputError(ValueError):
    """An output cannot be written (held by another run, a directory in the way); names the file."""


def temporary_token() -> str:
    """``.wvp-tmp-<pid>-<hex8>``: inserted before a final file's extension to name its temporary file."""
    return f".wvp-tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def _stem(out_path: Path) -> str:
    return out_path.name[: -len(out_path.suffix)] if out_path.suffix else out_path.name


def _stale_pattern(out_path: Path) -> re.Pattern:
    """Our temporary names for ``out_path``, and OpenUSD's sibling temporaries of them: a layer saved as
    ``X.wvp-tmp-<pid>-<hex>.usdc`` is first written to ``X.wvp-tmp-<pid>-<hex>.<6 random characters>``
    (``TfSafeOutputFile``), which a run killed while saving leaves behind."""
    stem = re.escape(_stem(out_path))
    return re.compile(rf"^{stem}(?:\.wvp(?:\.qc)?)?\.wvp-tmp-\d+-[0-9a-f]{{8}}(?:\.bak)?"
                      rf"\.(?:usda|usdc|usd|json|[A-Za-z0-9]{{6}})$")


def remove_stale(out_path) -> list[Path]:
    """Delete the temporary files a killed run left for ``out_path``; call only while holding its
    :class:`OutputLock`. Returns the files removed."""
    out_path = Path(out_path)
    pattern = _stale_pattern(out_path)
    removed = []
    try:
        names = os.listdir(out_path.parent or ".")
    except OSError:
        return removed
    for name in names:
        if pattern.match(name):
            path = out_path.parent / name
            try:
                path.unlink()
                removed.append(path)
            except OSError:
                pass
    return removed


class OutputLock:
    """Exclusive, non-blocking OS lock on an output (see the module docstring); a context manager.

    Raises:
        OutputError: another process holds it (the message names that process), or the lock file
            cannot be created (the output directory is missing or not writable).
    """

    def __init__(self, out_path):
        self.out_path = Path(out_path)
        self.path = self.out_path.parent / f".{_stem(self.out_path)}.wvp.lock"
        self._fd: int | None = None
        self._created: list[Path] = []

    def acquire(self) -> OutputLock:
        """Take the lock, creating the output folder when missing (removed again on release when the run
        left it empty)."""
        folder = self.path.parent.absolute()
        missing = []
        while not folder.exists():
            missing.append(folder)
            folder = folder.parent
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{self.out_path}: cannot create the output folder ({exc.strerror})") from None
        self._created = list(reversed(missing))
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise OutputError(f"{self.out_path}: cannot lock the output ({exc.strerror}: {self.path})") from None
            try:
                _lock(fd)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise OutputError(
                    f"{self.out_path}: another wvp run is writing this output ({holder}); wait for it "
                    f"or choose another -o (lock file {self.path})"
                ) from None
            # The holder unlinks the file on release: make sure ours is still the one at the path.
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        text = (
            f"pid {os.getpid()} on {socket.gethostname()} since "
            f"{datetime.datetime.now().isoformat(timespec='seconds')}: {' '.join(sys.argv) or 'python'}"
        )
        os.ftruncate(fd, 0)
        os.write(fd, text.encode("utf-8", "replace"))
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink()
        except OSError:
            pass
        os.close(self._fd)  # closing drops the flock
        self._fd = None
        for folder in reversed(self._created):
            try:
                folder.rmdir()
            except OSError:  # not empty: the run wrote its output there
                break
        self._created = []

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _lock(fd: int) -> None:
    """Take an exclusive lock on ``fd`` without waiting; BlockingIOError when someone holds it."""
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt

        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            raise BlockingIOError from None
        return
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)


def _read_holder(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 4096).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return text or "holder unknown"


def check_not_directory(paths) -> None:
    """Raise OutputError when one of the final output ``paths`` is a directory (nothing written yet)."""
    for path in paths:
        if Path(path).is_dir():
            raise OutputError(f"{path}: is a directory; choose another -o (nothing was written)")


@contextlib.contextmanager
def signals_held():
    """Hold SIGINT and SIGTERM while the block runs, then deliver them (``signal.raise_signal``) to the
    handlers that were in place, so a Ctrl-C cannot land between two steps that must happen together.
    Only the main thread is ever interrupted by a Python signal handler; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    wanted = [signal.SIGINT, signal.SIGTERM]
    previous = {sig: signal.signal(sig, lambda signum, frame: caught.append(signum)) for sig in wanted}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)
        for sig in dict.fromkeys(caught):
            signal.raise_signal(sig)


def replace_together(moves) -> None:
    """Rename every ``(temporary, final)`` pair of ``moves``: all finals are replaced, or none.

    Existing finals are kept as ``.bak`` hard links (copies where links are not supported) until every
    rename succeeded; on an error the finals already replaced are restored (or removed when they did
    not exist before) and the error propagates. The temporary files are consumed on success. SIGINT and
    SIGTERM are held meanwhile (:func:`signals_held`) and delivered once the finals are all replaced (or
    all restored): a signal cannot split the set."""
    with signals_held():
        _replace_together(moves)


def _replace_together(moves) -> None:
    moves = [(Path(t), Path(f)) for t, f in moves]
    check_not_directory(f for _, f in moves)
    done: list[tuple[Path, Path | None]] = []
    backups: list[Path] = []
    try:
        for tmp, final in moves:
            backup = None
            if final.exists():
                backup = final.with_name(_stem(final) + temporary_token() + ".bak" + final.suffix)
                try:
                    os.link(final, backup)
                except OSError:
                    shutil.copy2(final, backup)
                backups.append(backup)
            os.replace(tmp, final)
            done.append((final, backup))
    except BaseException:
        for final, backup in reversed(done):
            try:
                if backup is not None:
                    os.replace(backup, final)
                else:
                    final.unlink()
            except OSError:
                pass
        raise
    finally:
        for backup in backups:
            try:
                backup.unlink()
            except FileNotFoundError:
                pass
