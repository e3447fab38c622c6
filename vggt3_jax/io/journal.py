"""The progress record of a resumable run: what is done, written only once the files it vouches for are.

A long out-of-core run records each step as it completes (the images loaded, each pass over the
views, each minibatch of the heads, the exports) in `progress.json` of its staging folder. A record
is written after the files it vouches for are flushed to disk (fsync), by an atomic rename followed
by an fsync of the folder, so after a kill, or a machine lost to preemption, the record never claims
more than the disk holds. The run's fingerprint (its inputs, model and options) is stored with it: a
rerun continues only the same run.

`fault(name)` is the fault-injection point the kill tests use: with VGGT3_KILL_AT=name:k in the
environment, the k-th event of that name kills the process with SIGKILL (as a scheduler would).
"""

from __future__ import annotations

import collections
import json
import os
import signal

PROGRESS = "progress.json"
_EVENTS: collections.Counter = collections.Counter()


def fault(name: str) -> None:
    """Count an event; SIGKILL this process at the one VGGT3_KILL_AT names (tests only)."""
    at = os.environ.get("VGGT3_KILL_AT")
    if not at:
        return
    _EVENTS[name] += 1
    if at == f"{name}:{_EVENTS[name]}":
        os.kill(os.getpid(), signal.SIGKILL)


def fsync_path(path: str) -> None:
    """Flush a file's (or folder's) data to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Journal:
    """progress.json of `folder`: {"fingerprint": ..., "done": {event: value}}."""

    def __init__(self, folder: str, fingerprint: dict):
        self.folder, self.fingerprint = folder, fingerprint
        self.path = os.path.join(folder, PROGRESS)
        self.done: dict = {}
        if os.path.exists(self.path):
            with open(self.path, encoding="utf-8") as f:
                saved = json.load(f)
            self.done = dict(saved.get("done", {})) if saved.get("fingerprint") == fingerprint else {}

    @staticmethod
    def fingerprint_of(folder: str):
        """The fingerprint a folder's record was made with (None: no readable record)."""
        try:
            with open(os.path.join(folder, PROGRESS), encoding="utf-8") as f:
                return json.load(f).get("fingerprint")
        except (OSError, ValueError, AttributeError):
            return None

    def get(self, key: str, default=None):
        return self.done.get(key, default)

    @property
    def resumed(self) -> bool:
        return bool(self.done)

    def record(self, key: str, value=True, files=()) -> None:
        """`key` done (with a small JSON value), once `files` are on disk."""
        for path in files:
            fsync_path(path)
        self.done[key] = value
        tmp = self.path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump({"fingerprint": self.fingerprint, "done": self.done}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        fsync_path(self.folder)
        fault(key)
