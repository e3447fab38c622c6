"""Atomic writes, the one helper every writer uses: a file or folder is complete or absent, never half.

Each writes to a temporary name in the destination's own folder (same file system, so the final
`os.replace` is atomic) and removes the temporary on any failure, Ctrl-C included.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import sys
import tempfile
import threading

from vggt3_jax.data.images import InputError
from vggt3_jax.io import folders, journal

# out of disk space or quota, a file too large, a read-only file system: the user can fix it and rerun
DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS)

# Set by the command lines' SIGINT handler. A KeyboardInterrupt that lands inside a gc callback or a
# library's `except BaseException` is swallowed by Python; checking the flag before every commit keeps
# the promise anyway: an interrupted run writes nothing.
INTERRUPTED = threading.Event()


def raise_if_interrupted():
    if INTERRUPTED.is_set():
        raise KeyboardInterrupt


_STDERR: list = []  # the real stderr's file descriptor once quiet_stderr has pointed fd 2 at /dev/null


def quiet_stderr():
    """Point fd 2 at /dev/null, keeping the real one for `interrupted_line`."""
    if not _STDERR:
        try:
            sys.stderr.flush()
            _STDERR.append(os.dup(2))
            os.dup2(os.open(os.devnull, os.O_WRONLY), 2)
        except OSError:
            pass


def interrupted_line(text: str):
    """The one line an interrupted command prints, on the real stderr, on a line of its own: a progress
    bar may have been drawing (tqdm leaves the cursor at its end), so a terminal's line is cleared first
    and elsewhere (a log file) the line starts anew once tqdm has been in use."""
    sys.stdout.flush()
    fd = _STDERR[0] if _STDERR else 2
    if os.isatty(fd):
        text = "\r\x1b[K" + text
    elif "tqdm" in sys.modules:
        text = "\n" + text
    if _STDERR:
        os.write(_STDERR[0], (text + "\n").encode())
    else:
        print(text, file=sys.stderr, flush=True)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # Ctrl-C, and what schedulers and preemption send
RECEIVED: list = []  # the stop signal that set INTERRUPTED


def exit_code() -> int:
    """128 + the stop signal's number, as a shell reports a process that signal ended (130, 143)."""
    return 128 + int(RECEIVED[0] if RECEIVED else signal.SIGINT)


def install_interrupt_handler():
    """SIGINT and SIGTERM set INTERRUPTED and raise KeyboardInterrupt (so staged outputs are removed on
    the way up); a KeyboardInterrupt Python could only report as "ignored" (raised in a gc callback)
    stays silent: the flag ends the run with the one line the CLIs print. -> the previous handlers."""
    def handler(signum, frame):
        RECEIVED[:] = [signum]
        INTERRUPTED.set()
        quiet_stderr()  # library threads unwinding from here (orbax's asyncio loop) print tracebacks
        raise KeyboardInterrupt

    default_hook = sys.unraisablehook

    def unraisable(info):
        if not issubclass(info.exc_type, KeyboardInterrupt):
            default_hook(info)

    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    for s in STOP_SIGNALS:
        signal.signal(s, handler)
    sys.unraisablehook = unraisable
    return previous


@contextlib.contextmanager
def atomic_file(path: str, mode: str = "w"):
    """Yield an open file; on success it replaces `path` in one rename."""
    path = os.path.abspath(os.fspath(path))
    folder = os.path.dirname(path)
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        raise_if_interrupted()
        folders.follow_umask(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: str, obj, indent: int = 1):
    """JSON that every parser reads: NaN/Inf are refused (a ValueError) instead of written as bare tokens."""
    with atomic_file(path) as f:
        json.dump(obj, f, indent=indent, allow_nan=False)


@contextlib.contextmanager
def staged_dir(out_dir: str):
    """Yield a staging folder for `out_dir`; on success move its files into `out_dir` (merged: files of
    the same name are replaced, nothing else is touched)."""
    out_dir = os.path.abspath(out_dir)
    folders.clear_stale(out_dir, keep_resumable=True)
    staging = folders.new_staging(out_dir)
    try:
        yield staging.path
        raise_if_interrupted()
        os.makedirs(out_dir, exist_ok=True)
        for root, dirs, files in os.walk(staging.path):
            rel = os.path.relpath(root, staging.path)
            dirs.sort()  # a fixed order: the kill tests' fault points land where they aim
            for d in dirs:
                os.makedirs(os.path.join(out_dir, rel, d), exist_ok=True)
            for f in sorted(files):
                if not (rel == "." and f == folders.STAGING_MARK):
                    os.replace(os.path.join(root, f), os.path.join(out_dir, rel, f))
                    journal.fault("export")
    finally:
        staging.remove()


@contextlib.contextmanager
def replaced_dir(path: str, overwrite: bool = False):
    """Yield a staging folder that becomes `path` on success. An existing non-empty `path` is refused
    unless overwrite, and replaced then only if it holds a previous run's outputs alone
    (`io.folders.check_output`); an existing empty one (a mount point) is filled in place."""
    path = os.path.abspath(os.fspath(path))
    folders.check_output(path, overwrite)
    folders.clear_stale(path, keep_resumable=True)
    staging = folders.new_staging(path)
    try:
        yield staging.path
        raise_if_interrupted()
        folders.commit(staging, overwrite)
    finally:
        staging.remove()


@contextlib.contextmanager
def resumable_dir(path: str, overwrite: bool, fingerprint: dict, inputs=(), restart: bool = False):
    """Yield (staging folder, `Journal`) for a long run whose outputs become `path`, as `replaced_dir`,
    except that the staging folder has a fixed name and survives an interrupt (Ctrl-C, SIGTERM, a full
    disk, a kill): the same run started again (same fingerprint) finds it and continues from its
    journal. Another run's progress is refused by name unless `restart`, which discards it."""
    path = os.path.abspath(os.fspath(path))
    folders.check_output(path, overwrite, inputs)
    kept = folders.clear_stale(path, keep_resumable=not restart)
    for old in kept:
        if journal.Journal.fingerprint_of(old) not in (None, fingerprint):
            raise InputError(f"{old}: holds the progress of an interrupted run with other inputs, model or options; "
                             "run that command again to continue it, or pass --restart (restart=True) to discard it")
    staging = folders.Staging(kept[0], path, True, created=False) if kept else folders.new_staging(path, True)
    record = journal.Journal(staging.path, fingerprint)
    try:
        yield staging.path, record
        raise_if_interrupted()
        with contextlib.suppress(FileNotFoundError):  # the record goes first: killed before the commit,
            os.remove(record.path)  # the run starts over
        folders.commit(staging, overwrite)
    except BaseException as e:
        if isinstance(e, KeyboardInterrupt) or (isinstance(e, OSError) and e.errno in DISK_ERRNOS):
            staging.release()  # interrupted, or out of disk: the progress stays for the next run
        else:
            staging.remove()  # a bad input or model: nothing worth continuing
        raise
