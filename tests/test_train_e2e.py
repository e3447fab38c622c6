"""End-to-end training runs: a killed run resumes on the same loss curve and parameters, and the
training command line (bf16, view ranges, adaptive batch, aspect ratios, export)."""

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
    ref = _trainer(scenes, tmp_path / "ref", steps=steps, save_every=1)
    ref.run(steps, progress=False)
    ref.close()
    data_root = os.path.dirname(scenes[0])
    cmd = [sys.executable, os.path.join(ROOT, "train.py"), "--config", "tiny", "--data", data_root,
           "--workdir", str(tmp_path / "run"), "--steps", str(steps), "--views", "4", "--batch", "2", "--lr", "2e-3",
           "--warmup", "1", "--trainable", "ttt", "--remat", "none", "--save-every", "1",
           "--mesh", "none", "--long-side", "0"]  # the reference's data and device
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
    assert r.returncode == 0, r.stderr[-2000:]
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
def test_cli_trains_bf16_with_view_range_adaptive_batch_and_aspect(scenes, tmp_path):
    from vggt3_jax import load_model
    from vggt3_jax.train.cli import main

    wd, out = tmp_path / "run", tmp_path / "model"
    rc = main(["--config", "tiny", "--data", os.path.dirname(scenes[0]), "--workdir", str(wd), "--steps", "2",
               "--views", "2:4", "--images-per-device", "6", "--long-side", "28", "--aspect", "0.5:2",
               "--dtype", "bfloat16", "--mesh", "none", "--save-every", "0", "--warmup", "1", "--remat", "none",
               "--seed", "18", "--export", str(out)])  # seed 18 draws (b 1, s 4, 14×28) twice: one compile
    assert rc == 0
    lines = [json.loads(x) for x in (wd / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2] and all(np.isfinite(x["total"]) for x in lines)
    assert all(2 <= x["views"] <= 4 and x["images"] == 6 // x["views"] * x["views"] for x in lines)
    assert load_model(str(out)).config.mixer.kind == "ttt"  # the export loads as a saved model
