"""Output folders (io/folders.py, io/atomic.py): what a run may replace, where it stages, how it commits."""

import fcntl
import json
import os
import stat

import pytest

from vggt3_jax.data.images import InputError
from vggt3_jax.io import folders
from vggt3_jax.io.atomic import atomic_file, replaced_dir, resumable_dir, staged_dir


def _write_run(path, files=("a.json", "sub/b.npy")):
    with replaced_dir(str(path), overwrite=True) as tmp:
        for f in files:
            os.makedirs(os.path.dirname(os.path.join(tmp, f)) or tmp, exist_ok=True)
            with open(os.path.join(tmp, f), "w") as fh:
                fh.write(f)


def test_a_previous_run_is_replaced_and_nothing_else(tmp_path):
    out = tmp_path / "out"
    _write_run(out)
    assert json.loads((out / folders.OUTPUT_MARK).read_text())["files"] == ["a.json", "sub"]
    _write_run(out, files=("c.txt",))  # a previous run's outputs alone: replaced whole
    assert sorted(os.listdir(out)) == [folders.OUTPUT_MARK, "c.txt"]
    (out / "mine.txt").write_text("the user's")
    with pytest.raises(InputError, match=r"holds files vggt3-jax did not write \(mine.txt\)"):
        _write_run(out)
    assert (out / "mine.txt").exists() and (out / "c.txt").exists()
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "a.jpg").write_bytes(b"x")
    with pytest.raises(InputError, match="holds files vggt3-jax did not write"):
        _write_run(photos)
    with pytest.raises(InputError, match="the output folder contains inputs"):
        folders.check_output(str(tmp_path), True, inputs=[str(photos / "a.jpg")])
    with pytest.raises(InputError, match="the output folder is not empty"):
        folders.check_output(str(out), False)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_an_existing_empty_folder_is_filled_in_place(tmp_path, monkeypatch):
    out = tmp_path / "mount"
    out.mkdir()
    real = os.replace

    def no_rename_of_the_folder(a, b):  # a mount point cannot be renamed (EBUSY)
        if os.fspath(a) == str(out) or os.fspath(b) == str(out):
            raise OSError(16, "Device or resource busy", str(out))
        return real(a, b)

    monkeypatch.setattr(os, "replace", no_rename_of_the_folder)
    ino = out.stat().st_ino
    _write_run(out)
    _write_run(out, files=("d.txt",))
    assert out.stat().st_ino == ino and sorted(os.listdir(out)) == [folders.OUTPUT_MARK, "d.txt"]


def test_a_failed_commit_leaves_the_previous_outputs_whole(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    _write_run(out, files=("old1", "old2"))
    real, calls = os.replace, []

    def fails_on_the_second_new_entry(a, b):
        if os.path.basename(os.path.dirname(os.fspath(a))).startswith(".vggt3-staging"):
            calls.append(a)
            if len(calls) == 2:
                raise OSError(28, "No space left on device", os.fspath(b))
        return real(a, b)

    monkeypatch.setattr(os, "replace", fails_on_the_second_new_entry)
    with pytest.raises(OSError, match="No space"):
        _write_run(out, files=("new1", "new2"))
    monkeypatch.setattr(os, "replace", real)
    assert sorted(os.listdir(out)) == [folders.OUTPUT_MARK, "old1", "old2"]


def test_permissions_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        _write_run(tmp_path / "out")
        with atomic_file(str(tmp_path / "f.json")) as f:
            f.write("{}")
    finally:
        os.umask(old)
    mode = lambda p: stat.S_IMODE(os.stat(p).st_mode)  # noqa: E731
    assert mode(tmp_path / "out") == 0o750 and mode(tmp_path / "out" / folders.OUTPUT_MARK) == 0o640
    assert mode(tmp_path / "out" / "a.json") == 0o640 and mode(tmp_path / "f.json") == 0o640


def _stale(place, name, output, resumable=False):
    path = place / name
    path.mkdir()
    (path / folders.STAGING_MARK).write_text(json.dumps({"output": str(output), "resumable": resumable}))
    (path / "half.npy").write_bytes(b"x" * 10)
    return path


def test_a_killed_runs_staging_is_removed_and_named_unless_alive(tmp_path):
    out = tmp_path / "out"
    dead = _stale(tmp_path, ".out.vggt3-staging-abc", out)
    other = _stale(tmp_path, ".out.vggt3-staging-def", tmp_path / "elsewhere")
    alive = _stale(tmp_path, ".out.vggt3-staging-ghi", out)
    lock = open(alive / folders.STAGING_MARK)
    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        with pytest.warns(UserWarning, match="removed an interrupted run's partial outputs: .*staging-abc"):
            with staged_dir(str(out)) as tmp:
                (open(os.path.join(tmp, "x"), "w")).close()
    finally:
        lock.close()
    assert not dead.exists() and other.exists() and alive.exists() and (out / "x").exists()


def test_resumable_staging_survives_an_interrupt_and_is_refused_to_another_run(tmp_path):
    out, fp = tmp_path / "out", {"run": 1}
    with pytest.raises(KeyboardInterrupt):
        with resumable_dir(str(out), False, fp) as (tmp, journal):
            journal.record("images", 3)
            raise KeyboardInterrupt
    staging = tmp_path / f".out.{folders.RUN_NAME}"
    assert staging.is_dir() and not out.exists()
    with pytest.raises(InputError, match="holds the progress of an interrupted run with other inputs"):
        with resumable_dir(str(out), False, {"run": 2}):
            pass
    with resumable_dir(str(out), False, fp) as (tmp, journal):
        assert tmp == str(staging) and journal.get("images") == 3  # the same run continues
        open(os.path.join(tmp, "done"), "w").close()
    assert sorted(os.listdir(out)) == [folders.OUTPUT_MARK, "done"] and not staging.exists()
    with pytest.raises(ValueError):
        with resumable_dir(str(tmp_path / "bad"), False, fp) as (tmp, journal):
            journal.record("images", 1)
            raise ValueError("a bad input: nothing worth continuing")
    assert not (tmp_path / f".bad.{folders.RUN_NAME}").exists()
    with pytest.raises(KeyboardInterrupt):
        with resumable_dir(str(out), True, fp) as (tmp, journal):
            journal.record("images", 1)
            raise KeyboardInterrupt
    with pytest.warns(UserWarning, match="removed the progress of an interrupted run"):
        with resumable_dir(str(out), True, {"run": 3}, restart=True) as (tmp, journal):
            assert not journal.resumed
