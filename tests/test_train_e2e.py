"""End-to-end training runs as separate processes: a killed run resumes on the same loss curve and
parameters; Ctrl-C ends a run in one line (the command line's options: test_train_cli.py)."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from train_util import make_scenes
from train_util import trainer as _trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    return make_scenes(tmp_path_factory.mktemp("train_scenes"))


def _losses(path):
    return {x["step"]: x["total"] for x in map(json.loads, open(path).read().splitlines())}


@pytest.mark.slow
def test_killed_run_resumes_on_the_same_loss_curve(scenes, tmp_path):
    steps = 10
    ref = _trainer(scenes, tmp_path / "ref", steps=steps, save_every=0)
    ref.run(steps, progress=False)
    ref.close()
    data_root = os.path.dirname(scenes[0])
    cmd = [sys.executable, os.path.join(ROOT, "train.py"), "--config", "tiny", "--data", data_root,
           "--workdir", str(tmp_path / "run"), "--steps", str(steps), "--views", "4", "--batch", "2", "--lr", "2e-3",
           "--warmup", "1", "--trainable", "ttt", "--remat", "none", "--save-every", "1",
           "--mesh", "none", "--long-side", "0", "--data-workers", "1"]  # the reference's data and device
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpts = tmp_path / "run" / "checkpoints"
    deadline = time.time() + 900  # a cold compile on a busy 2-core machine can take minutes

    def saved_3():
        return ckpts.is_dir() and any(p.name.isdigit() and int(p.name) >= 3 for p in ckpts.iterdir())

    while time.time() < deadline and proc.poll() is None and not saved_3():
        time.sleep(0.2)
    assert saved_3(), "the first run wrote no checkpoint past step 3 in time"
    assert proc.poll() is None, "the first run finished before it could be killed: nothing would be resumed"
    proc.send_signal(signal.SIGKILL)  # killed mid-run, wherever it is
    proc.wait()
    done = _losses(tmp_path / "run" / "metrics.jsonl")
    assert max(done) < steps, "the killed run had already logged every step"
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[:3000] + "\n...\n" + r.stderr[-2000:]
    resumed = int(re.search(r"resuming from step (\d+)", r.stdout).group(1))
    assert 3 <= resumed < steps, resumed  # really mid-run
    got, want = _losses(tmp_path / "run" / "metrics.jsonl"), _losses(tmp_path / "ref" / "metrics.jsonl")
    assert sorted(got) == list(range(1, steps + 1))
    np.testing.assert_allclose([got[k] for k in sorted(got)], [want[k] for k in sorted(want)], rtol=1e-5)
    # and the parameters it ends with are the uninterrupted run's
    final = _trainer(scenes, tmp_path / "run", steps=steps, save_every=1)
    assert final.restore() and final.step == steps
    for a, b in zip(jax.tree.leaves(ref.train), jax.tree.leaves(final.train)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-7)
    final.close()


@pytest.mark.slow
def test_ctrl_c_ends_training_in_one_line_with_its_workers(scenes, tmp_path):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) mid-run: exit 130, one line, the
    data workers gone, the checkpoints kept and resumable. Orbax once swallowed the interrupt and
    training went on; each worker printed its own traceback."""
    wd = tmp_path / "run"
    cmd = [sys.executable, os.path.join(ROOT, "train.py"), "--config", "tiny", "--data", os.path.dirname(scenes[0]),
           "--workdir", str(wd), "--steps", "200", "--views", "4", "--batch", "2", "--lr", "2e-3", "--warmup", "1",
           "--trainable", "ttt", "--remat", "none", "--save-every", "1", "--mesh", "none", "--long-side", "0",
           "--data-workers", "2"]  # the killed run's program: compiled already, from the cache
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 900
    while time.time() < deadline and proc.poll() is None and not (wd / "checkpoints" / "2").is_dir():
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    workers = _children(proc.pid)
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and not ln.startswith("training")]
    assert proc.returncode == 130 and "Traceback" not in err, err[-3000:]
    said = [ln for ln in lines if ln.startswith("interrupted: the checkpoints saved in")]  # a line of its own
    assert len(said) == 1 and lines == said, lines  # nothing but the bar and that line
    time.sleep(2)
    assert len(workers) >= 2 and not [w for w in workers if os.path.exists(f"/proc/{w}")], "workers outlived it"


def _children(pid: int) -> list[int]:
    """Direct children of pid (the data workers and multiprocessing's resource tracker)."""
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]
