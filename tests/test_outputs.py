"""infer.py's outputs never delete what is not theirs (issue 23): inputs inside the output, folders of
other files, the umask, a killed run's staging folder, an empty mount point, a full disk."""

import json
import os
import shutil
import stat
import subprocess
import sys

import pytest

from vggt3_jax.cli import infer as cli
from vggt3_jax.io import folders

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "vggt3_jax", "demo", "example")


@pytest.fixture()
def photos(tmp_path):
    d = tmp_path / "photos"
    shutil.copytree(EXAMPLE, d)
    (d / "notes.txt").write_text("the user's notes")
    (d / "raw").mkdir()
    return d


def _listing(folder) -> list:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def test_an_output_holding_the_inputs_or_other_files_is_refused(photos, tmp_path, capsys):
    before = _listing(photos)
    for out in (photos, tmp_path):  # the inputs' folder itself, or one above it
        assert cli.main([str(photos), "--output", str(out), "--overwrite", "-q"]) == 2
        err = capsys.readouterr().err
        assert "the output folder contains inputs" in err and err.count("\n") == 1, err
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.pdf").write_bytes(b"%PDF")
    assert cli.main([str(photos), "--output", str(other), "--overwrite", "-q"]) == 2
    assert "holds files vggt3-jax did not write (thesis.pdf)" in capsys.readouterr().err
    assert _listing(photos) == before and _listing(other) == ["thesis.pdf"]


def test_permissions_follow_the_umask_and_a_stale_staging_folder_is_named(photos, tmp_path):
    out = tmp_path / "out"
    stale = tmp_path / ".out.vggt3-staging-killed"
    stale.mkdir()
    (stale / folders.STAGING_MARK).write_text(json.dumps({"output": str(out), "resumable": False}))
    old = os.umask(0o022)
    try:
        with pytest.warns(UserWarning, match=f"removed an interrupted run's partial outputs: {stale}"):
            assert cli.main([str(photos), "--output", str(out), "--size", "70"]) == 0
    finally:
        os.umask(old)
    assert not stale.exists()
    mode = lambda p: stat.S_IMODE(os.stat(p).st_mode)  # noqa: E731
    assert mode(out) == 0o755 and mode(out / "cameras.json") == 0o644 and mode(out / "predictions.npz") == 0o644
    assert cli.main([str(photos), "--output", str(out), "--size", "70", "--overwrite", "-q"]) == 0  # ours: replaced


def test_sigterm_after_pycolmap_is_still_ours():
    """pycolmap's import installs glog's SIGTERM handler (a stack dump and death by the signal) over the
    command line's; `vggt3_jax.io.colmap` puts the handler back (infer.py died mid-run in CI before)."""
    code = ("import os, signal, sys\n"
            "from vggt3_jax.io.atomic import install_interrupt_handler\n"
            "install_interrupt_handler()\n"
            "import vggt3_jax.reconstruction.core  # imports pycolmap\n"
            "try:\n    os.kill(os.getpid(), signal.SIGTERM)\n    signal.pause()\n"
            "except KeyboardInterrupt:\n    sys.exit(43)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 43 and "SIGTERM" not in r.stderr, (r.returncode, r.stderr[-2000:])


def _unshare_ok() -> bool:
    try:
        return subprocess.run(["unshare", "-rm", "true"], capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


@pytest.mark.slow
@pytest.mark.skipif(not _unshare_ok(), reason="needs `unshare -rm` (a mount namespace) to mount a tmpfs")
@pytest.mark.parametrize("size, expect", [("64m", 0), ("160k", 2)])
def test_an_empty_mount_point_works_and_a_full_disk_is_one_line(tmp_path, size, expect):
    """A tmpfs mounted on the output (the usual container volume: it cannot be renamed), roomy or too
    small; what the mount held at the end is listed from inside the mount namespace."""
    out, listing = tmp_path / "volume", tmp_path / "listing.txt"
    out.mkdir()
    script = (f"mount -t tmpfs -o size={size} tmpfs {out} && {sys.executable} {ROOT}/infer.py {EXAMPLE} "
              f"--output {out} -q; rc=$?; ls -A {out} > {listing}; exit $rc")
    r = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, timeout=600)
    left = listing.read_text().split()
    assert r.returncode == expect, r.stderr
    if expect == 0:
        assert {"predictions.npz", "cameras.json", folders.OUTPUT_MARK} <= set(left) and r.stderr == "", r.stderr
    else:
        assert r.stderr.count("\n") == 1 and "No space left on device" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and left == [], left  # nothing half-written left on the volume
