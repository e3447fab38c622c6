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
    assert any("interrupted: the checkpoints saved in" in ln for ln in err.replace("\r", "\n").splitlines()), err
    assert lines == [], lines  # nothing but the bar and that line
    time.sleep(2)
    assert len(workers) >= 2 and not [w for w in workers if os.path.exists(f"/proc/{w}")], "workers outlived it"


def _children(pid: int) -> list[int]:
    """Direct children of pid (the data workers and multiprocessing's resource tracker)."""
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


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


@pytest.mark.slow
def test_cli_evaluates_held_out_scenes_and_writes_tensorboard(scenes, tmp_path):
    """--eval scores the held-out scene with eval.py's protocols every --eval-every steps and at the end,
    into metrics.jsonl beside the training lines and into TensorBoard event files."""
    from vggt3_jax.train.cli import main

    wd = tmp_path / "run"
    rc = main(["--config", "tiny", "--data", scenes[0], "--eval", scenes[1], "--eval-every", "2", "--eval-views", "4",
               "--workdir", str(wd), "--steps", "3", "--views", "4", "--batch", "1", "--long-side", "28",
               "--aspect", "1:1", "--mesh", "none", "--save-every", "0", "--warmup", "1", "--remat", "none",
               "--tensorboard"])
    assert rc == 0
    lines = [json.loads(x) for x in (wd / "metrics.jsonl").read_text().splitlines()]
    train = [x for x in lines if "total" in x]
    evals = [x for x in lines if any(k.startswith("eval/") for k in x)]
    assert [x["step"] for x in train] == [1, 2, 3] and [x["step"] for x in evals] == [2, 3]
    assert all(np.isfinite(x["eval/mean/poses.ate"]) and np.isfinite(x["eval/mean/depth.abs_rel"]) for x in evals)
    events = list((wd / "tensorboard").glob("events.out.tfevents.*"))
    blob = b"".join(p.read_bytes() for p in events)
    assert events and b"train/total" in blob and b"eval/mean/poses.ate" in blob


@pytest.mark.slow
def test_the_shared_dtu_scan_and_rgbd_sequence_train_through_the_pipeline(tmp_path):
    """Real data through the grain pipeline with a worker: the DTU scan (cameras + masks, no depth: the
    camera loss alone) and 8 frames of the posed HoloLens RGB-D clip (depth in mm)."""
    import cv2
    from util import SHARED

    from vggt3_jax.data import converters
    from vggt3_jax.data.scenes import SceneData, write_scene
    from vggt3_jax.train.cli import main

    dtu, holo = os.path.join(SHARED, "data", "dtu_scan65_idr"), os.path.join(SHARED, "data", "dvmvs_hololens_000")
    if not (os.path.isdir(dtu) and os.path.isdir(holo)):
        pytest.skip(f"{dtu} / {holo} not found: the real scenes live in the shared data folder (CI has it)")
    write_scene(str(tmp_path / "data" / "dtu"), converters.from_dtu_idr(dtu))
    sel = [ln.split() for ln in open(os.path.join(holo, "frames_clip_0-29.txt")) if ln.strip()][:8]
    c2w = np.loadtxt(os.path.join(holo, "poses_all.txt")).reshape(-1, 4, 4)[[int(s[1]) for s in sel]]
    images = np.stack([cv2.imread(os.path.join(holo, "images", s[0]))[..., ::-1] / 255.0 for s in sel])
    depth = np.stack([cv2.imread(os.path.join(holo, "depth", s[0]), cv2.IMREAD_UNCHANGED) / 1000.0 for s in sel])
    K = np.tile(np.loadtxt(os.path.join(holo, "K.txt")), (len(sel), 1, 1))
    write_scene(str(tmp_path / "data" / "holo"), SceneData([s[0] for s in sel], images.astype(np.float32),
                                                         depth.astype(np.float32), K, np.linalg.inv(c2w)[:, :3]))
    wd = tmp_path / "run"
    rc = main(["--config", "tiny", "--data", str(tmp_path / "data"), "--workdir", str(wd), "--steps", "3",
               "--views", "4", "--batch", "2", "--long-side", "28", "--aspect", "1:1", "--lr", "2e-3", "--warmup", "1",
               "--trainable", "ttt", "--remat", "none", "--mesh", "none", "--save-every", "3", "--data-workers", "1"])
    assert rc == 0
    losses = [json.loads(ln) for ln in open(wd / "metrics.jsonl")]
    assert [m["step"] for m in losses] == [1, 2, 3] and all(np.isfinite(m["total"]) for m in losses)
    assert (wd / "checkpoints" / "3" / "data" / "process_0-of-1.json").is_file()
