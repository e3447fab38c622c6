"""Preemption-safe out-of-core runs (issue 23): killed in any phase, the same command again continues
where it stopped and writes what an uninterrupted run writes, bit for bit."""

import filecmp
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import vggt3_jax
from vggt3_jax.data.images import InputError
from vggt3_jax.io import folders, journal
from vggt3_jax.runtime import streaming

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "vggt3_jax", "demo", "example")


def _same_tree(a, b) -> list:
    """Paths whose bytes differ (or exist on one side only) between two folders."""
    cmp, bad = filecmp.dircmp(a, b), []
    bad += [os.path.join(a, f) for f in cmp.left_only + cmp.right_only + cmp.funny_files]
    _, mismatch, errors = filecmp.cmpfiles(a, b, cmp.common_files, shallow=False)
    bad += [os.path.join(a, f) for f in mismatch + errors]
    for d in cmp.common_dirs:
        bad += _same_tree(os.path.join(a, d), os.path.join(b, d))
    return bad


@pytest.fixture(scope="module")
def model():
    return vggt3_jax.load_model("demo")


@pytest.fixture(scope="module")
def views():
    return np.random.default_rng(0).uniform(size=(6, 3, 70, 70)).astype(np.float32)


@pytest.fixture(scope="module")
def reference(model, views, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "out"
    vggt3_jax.reconstruct(model, views, output_dir=str(out), stream_chunk=2)
    return out


@pytest.mark.parametrize("at", ["spill:4", "passes:3", "dense:2", "heads:2"])
def test_an_interrupted_run_continues_to_the_same_bytes(model, views, reference, tmp_path, monkeypatch, at):
    """Interrupted mid-pass, right after a recorded pass, mid-heads and after a heads minibatch."""
    name, k = at.split(":")
    seen = {}

    def interrupt(event):
        seen[event] = seen.get(event, 0) + 1
        if event == name and seen[event] == int(k):
            raise KeyboardInterrupt

    monkeypatch.setattr(streaming, "fault", interrupt)
    monkeypatch.setattr(journal, "fault", interrupt)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        vggt3_jax.reconstruct(model, views, output_dir=str(out), stream_chunk=2)
    assert not out.exists() and (tmp_path / f".out.{folders.RUN_NAME}" / journal.PROGRESS).is_file()
    monkeypatch.setattr(streaming, "fault", lambda e: None)
    monkeypatch.setattr(journal, "fault", lambda e: None)
    rec = vggt3_jax.reconstruct(model, views, output_dir=str(out), stream_chunk=2)
    assert rec.folder == str(out / "predictions") and len(rec.frames) == 6
    assert _same_tree(reference, out) == [] and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_another_run_is_refused_and_restart_discards(model, views, reference, tmp_path, monkeypatch):
    def interrupt(event):
        if event == "passes":
            raise KeyboardInterrupt

    monkeypatch.setattr(journal, "fault", interrupt)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        vggt3_jax.reconstruct(model, views, output_dir=str(out), stream_chunk=2)
    monkeypatch.setattr(journal, "fault", lambda e: None)
    with pytest.raises(InputError, match="holds the progress of an interrupted run with other inputs"):
        vggt3_jax.reconstruct(model, views[:5], output_dir=str(out), stream_chunk=2)
    with pytest.warns(UserWarning, match="removed the progress of an interrupted run"):
        vggt3_jax.reconstruct(model, views, output_dir=str(out), stream_chunk=2, restart=True)
    assert _same_tree(reference, out) == []


def _export_order(folder) -> list:
    """The files of an output in the order the export moves them into place (sorted walk)."""
    order = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        rel = os.path.relpath(root, folder)
        order += [os.path.normpath(os.path.join(rel, f)) for f in sorted(files) if f != folders.OUTPUT_MARK]
    return order


def _infer(out, *extra, kill=None):
    env = dict(os.environ, VGGT3_KILL_AT=kill or "")
    return subprocess.run([sys.executable, os.path.join(ROOT, "infer.py"), EXAMPLE, "--out-of-core", "--stream-chunk",
                           "2", "--output", str(out), "-q", *extra], capture_output=True,
                          text=True, env=env, timeout=600)


@pytest.mark.slow
def test_sigkill_in_each_phase_then_the_same_command(tmp_path):
    """SIGKILL (what a lost preemptible machine amounts to) in a pass, in the heads and mid-export; the
    command run again finishes with exit 0 and the uninterrupted run's bytes."""
    ref = tmp_path / "ref"
    assert _infer(ref).returncode == 0
    for at in ("spill:7", "dense:2", "export:4"):
        out = tmp_path / at.replace(":", "_")
        killed = _infer(out, kill=at)
        assert killed.returncode == -9, (at, killed.stderr)
        assert not out.exists()
        again = _infer(out)
        assert again.returncode == 0, (at, again.stderr)
        assert _same_tree(ref, out) == [], at
    # exports that transform predictions/ (--poses: the views' given poses, here the run's own at twice
    # the scale), killed while moving into place, start again from the run's own arrays
    views = json.loads((ref / "cameras.json").read_text())["views"]
    poses = {v["name"]: (np.asarray(v["cam_from_world"]) * [1, 1, 1, 2]).tolist() for v in views[:5]}
    (tmp_path / "poses.json").write_text(json.dumps(poses))
    given = ("--poses", str(tmp_path / "poses.json"))
    assert _infer(tmp_path / "ref_poses", *given).returncode == 0
    out, moved = tmp_path / "poses_killed", _export_order(tmp_path / "ref_poses")
    third = 1 + moved.index(next(m for m in moved if m.startswith("predictions/"))) + 2
    assert _infer(out, *given, kill=f"export:{third}").returncode == -9  # 3 predictions files moved
    again = _infer(out, *given)
    assert again.returncode == 0, again.stderr
    assert _same_tree(tmp_path / "ref_poses", out) == []
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
