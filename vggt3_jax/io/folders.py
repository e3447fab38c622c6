"""Output folders that never hurt the user's files: what a run may replace, where it stages, how it commits.

A finished output folder holds `OUTPUT_MARK`, listing what the run wrote there. A folder is replaced
only when it holds such a listing and nothing else (so `--output photos --overwrite` cannot delete
the photos), and never when an input lies inside it. A run writes into a staging folder that holds
`STAGING_MARK` (which output it is for, locked while its run is alive): beside the output when the
output does not exist yet (the final rename is then atomic), inside it when it does (an empty mount
point, the usual container volume, cannot be renamed; the few top-level renames of the commit stay
on one file system). Staging folders of killed runs are found by the next run for the same output
and removed (a resumable run's is continued instead: `io.journal`). Folders and files are made with
the user's umask, not mkdtemp's 0700.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import tempfile
import warnings

from vggt3_jax.data.images import InputError

OUTPUT_MARK = ".vggt3-output.json"
STAGING_MARK = ".vggt3-staging.json"
RUN_NAME = "vggt3-run"  # a resumable run's staging folder: the same name every time, so a rerun finds it


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def follow_umask(path: str) -> None:
    """The permissions a plain mkdir/open would have given (mkdtemp/mkstemp make 0700/0600)."""
    os.chmod(path, (0o777 if os.path.isdir(path) else 0o666) & ~_umask())


def _read_json(path: str):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _is_staging(path: str) -> bool:
    return os.path.isdir(path) and isinstance(_read_json(os.path.join(path, STAGING_MARK)), dict)


def foreign_entries(folder: str) -> list[str]:
    """The entries of `folder` no vggt3-jax run wrote (all of them when it has no OUTPUT_MARK)."""
    mark = _read_json(os.path.join(folder, OUTPUT_MARK))
    ours = set(mark.get("files", [])) if isinstance(mark, dict) else set()
    return sorted(e for e in os.listdir(folder)
                  if e != OUTPUT_MARK and e not in ours and not _is_staging(os.path.join(folder, e)))


def _inside(path: str, folder: str) -> bool:
    path, folder = os.path.realpath(path), os.path.realpath(folder)
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def _listing(names: list[str], most: int = 4) -> str:
    shown = ", ".join(names[:most])
    return shown + (f" and {len(names) - most} more" if len(names) > most else "")


def check_output(out_dir: str, overwrite: bool | None = False, inputs=()) -> None:
    """Fail before any work if `out_dir` cannot become (overwrite False/True) or receive (None) the outputs.

    overwrite=False: an existing non-empty folder is refused; True: it is replaced, but only if it holds
    a previous run's outputs and nothing else; None: files are added to it. An output folder that
    contains one of `inputs` is refused either way (replacing or adding to it could destroy them).
    """
    out_dir = os.path.abspath(out_dir)
    if os.path.isfile(out_dir):
        raise InputError(f"{out_dir}: is an existing file; expected a folder for the outputs")
    probe = out_dir
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise InputError(f"{out_dir}: {probe} is a file, so no output folder can be made there")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"{out_dir}: output folder is not writable; expected a folder you can write to")
    inside = [os.fspath(p) for p in inputs if _inside(p, out_dir)]
    if inside and overwrite is not None:
        raise InputError(f"{out_dir}: the output folder contains inputs ({_listing(inside)}); name an output "
                         "folder outside the inputs")
    if overwrite is None or probe != out_dir:
        return
    entries = [e for e in os.listdir(out_dir) if not _is_staging(os.path.join(out_dir, e))]
    if entries and not overwrite:
        raise InputError(f"{out_dir}: the output folder is not empty ({len(entries)} entries); pass "
                         "--overwrite (overwrite=True) to replace a previous run's outputs, or name a new folder")
    foreign = foreign_entries(out_dir) if entries else []
    if foreign:
        raise InputError(f"{out_dir}: holds files vggt3-jax did not write ({_listing(foreign)}); --overwrite only "
                         "replaces a previous run's outputs: name a new or empty folder")


def _write_mark(path: str, obj: dict) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f)
    follow_umask(path)


class Staging:
    """A staging folder for `output`, locked while this process runs (so no other run removes it)."""

    def __init__(self, path: str, output: str, resumable: bool, created: bool):
        self.path, self.output, self.resumable = path, output, resumable
        mark = os.path.join(path, STAGING_MARK)
        if created:
            _write_mark(mark, {"output": output, "resumable": resumable, "pid": os.getpid()})
        self._lock = open(mark)  # noqa: SIM115  (held for the run's life)
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock.close()
            raise InputError(f"{output}: another run is writing this output right now (its staging folder "
                             f"{path} is in use); wait for it or name another folder") from None

    def release(self) -> None:
        self._lock.close()

    def remove(self) -> None:
        self.release()
        shutil.rmtree(self.path, ignore_errors=True)


def _places(out_dir: str) -> list[str]:
    """Where staging folders for `out_dir` live: its parent (for a new output) and the output itself."""
    places = [os.path.dirname(out_dir)]
    return places + [out_dir] if os.path.isdir(out_dir) else places


def _stagings(out_dir: str) -> list[tuple[str, dict]]:
    found = []
    for place in _places(out_dir):
        prefix = f".{os.path.basename(out_dir)}." if place != out_dir else "."
        with contextlib.suppress(OSError):
            for e in sorted(os.listdir(place)):
                path = os.path.join(place, e)
                mark = _read_json(os.path.join(path, STAGING_MARK)) if e.startswith(prefix) else None
                if isinstance(mark, dict) and mark.get("output") == out_dir and os.path.isdir(path):
                    found.append((path, mark))
    return found


def _try_lock(path: str) -> bool:
    try:
        with open(os.path.join(path, STAGING_MARK)) as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False


def clear_stale(out_dir: str, keep_resumable: bool) -> list[str]:
    """Remove (and name, as a warning) the staging folders killed runs left for `out_dir`; a resumable
    run's is kept when `keep_resumable` -> the kept ones' paths."""
    kept = []
    for path, mark in _stagings(os.path.abspath(out_dir)):
        if not _try_lock(path):
            continue  # a live run's
        if keep_resumable and mark.get("resumable"):
            kept.append(path)
            continue
        shutil.rmtree(path, ignore_errors=True)
        what = "the progress of an interrupted run" if mark.get("resumable") else "an interrupted run's partial outputs"
        warnings.warn(f"removed {what}: {path}", stacklevel=2)
    return kept


def new_staging(out_dir: str, resumable: bool = False) -> Staging:
    """A staging folder for `out_dir`: a resumable run's is found again by name (`RUN_NAME`)."""
    out_dir = os.path.abspath(out_dir)
    inside = os.path.isdir(out_dir)
    place = out_dir if inside else os.path.dirname(out_dir)
    os.makedirs(place, exist_ok=True)
    stem = "." if inside else f".{os.path.basename(out_dir)}."
    if resumable:
        path = os.path.join(place, stem + RUN_NAME)
        created = not os.path.isdir(path)
        os.makedirs(path, exist_ok=True)
    else:
        path, created = tempfile.mkdtemp(prefix=stem + "vggt3-staging-", dir=place), True
    follow_umask(path)
    return Staging(path, out_dir, resumable, created)


def commit(staging: Staging, overwrite: bool = True) -> None:
    """The staged files become `staging.output`: a rename of the folder when the output does not exist,
    else the previous run's entries step aside, the new ones move in, the old ones go."""
    out, src = staging.output, staging.path
    names = sorted(e for e in os.listdir(src) if e != STAGING_MARK)
    _write_mark(os.path.join(src, OUTPUT_MARK), {"writer": "vggt3-jax", "files": names})
    if not os.path.isdir(out):
        staging.release()
        os.remove(os.path.join(src, STAGING_MARK))
        os.replace(src, out)
        return
    check_output(out, overwrite)  # nothing foreign arrived meanwhile
    old, moved, placed = new_staging(out), [], []
    skip = {os.path.basename(src), os.path.basename(old.path)}
    try:
        for e in os.listdir(out):
            if e not in skip and not _is_staging(os.path.join(out, e)):
                os.replace(os.path.join(out, e), os.path.join(old.path, e))
                moved.append(e)
        for e in [*names, OUTPUT_MARK]:
            os.replace(os.path.join(src, e), os.path.join(out, e))
            placed.append(e)
    except BaseException:  # a failure between the renames: the previous outputs come back whole
        for e in placed:
            os.replace(os.path.join(out, e), os.path.join(src, e))
        for e in moved:
            os.replace(os.path.join(old.path, e), os.path.join(out, e))
        old.remove()
        raise
    old.remove()
    staging.remove()
