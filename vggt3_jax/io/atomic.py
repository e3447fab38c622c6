"""Atomic writes, the one helper every writer uses: a file or folder is complete or absent, never half.

Each writes to a temporary name in the destination's own folder (same file system, so the final
`os.replace` is atomic) and removes the temporary on any failure, Ctrl-C included.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sys
import tempfile
import threading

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


def install_interrupt_handler():
    """SIGINT sets INTERRUPTED and raises; a KeyboardInterrupt Python could only report as "ignored"
    (raised in a gc callback) stays silent: the flag ends the run with the one line the CLIs print."""
    def handler(signum, frame):
        INTERRUPTED.set()
        quiet_stderr()  # library threads unwinding from here (orbax's asyncio loop) print tracebacks
        raise KeyboardInterrupt

    default_hook = sys.unraisablehook

    def unraisable(info):
        if not issubclass(info.exc_type, KeyboardInterrupt):
            default_hook(info)

    signal.signal(signal.SIGINT, handler)
    sys.unraisablehook = unraisable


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
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: str, obj, indent: int = 1):
    """JSON that every parser reads: NaN/Inf are refused (a ValueError) instead of written as bare tokens."""
    with atomic_file(path) as f:
        json.dump(obj, f, indent=indent, allow_nan=False)


def _temp_dir_beside(path: str, prefix: str) -> str:
    """A new temporary folder in `path`'s parent (created if needed): same file system, atomic renames."""
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    return tempfile.mkdtemp(prefix=prefix, dir=parent)


@contextlib.contextmanager
def staged_dir(out_dir: str):
    """Yield a temporary folder next to `out_dir`; on success move its files into `out_dir` (merged)."""
    out_dir = os.path.abspath(out_dir)
    tmp = _temp_dir_beside(out_dir, f".{os.path.basename(out_dir)}.partial-")
    try:
        yield tmp
        raise_if_interrupted()
        os.makedirs(out_dir, exist_ok=True)
        for root, _, files in os.walk(tmp):
            rel = os.path.relpath(root, tmp)
            os.makedirs(os.path.join(out_dir, rel), exist_ok=True)
            for f in files:
                os.replace(os.path.join(root, f), os.path.join(out_dir, rel, f))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def replaced_dir(path: str, overwrite: bool = False):
    """Yield a temporary folder that becomes `path` on success (an existing one is replaced if overwrite)."""
    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} already exists (pass overwrite=True to replace it)")
    tmp = _temp_dir_beside(path, f".tmp-{os.path.basename(path)}-")
    try:
        yield tmp
        raise_if_interrupted()
        if not os.path.exists(path):
            os.replace(tmp, path)
            return
        # the old folder steps aside first and goes only once the new one is in place: a failure at
        # any point leaves one complete folder at `path`
        old = _temp_dir_beside(path, f".old-{os.path.basename(path)}-")
        os.replace(path, os.path.join(old, "previous"))
        try:
            os.replace(tmp, path)
        except BaseException:
            os.replace(os.path.join(old, "previous"), path)
            raise
        finally:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
