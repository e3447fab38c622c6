"""The training command line in process: bf16, view ranges, adaptive batch, aspect ratios, export;
evaluation on held-out scenes with TensorBoard; the shared real scenes through the input pipeline."""

import json
import os

import numpy as np
import pytest
from train_util import make_scenes


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    return make_scenes(tmp_path_factory.mktemp("train_scenes"))


@pytest.mark.slow
def test_cli_trains_bf16_with_view_range_adaptive_batch_and_aspect(scenes, tmp_path):
    from vggt3_jax import load_model
    from vggt3_jax.cli.train import main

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
    from vggt3_jax.cli.train import main

    wd = tmp_path / "run"
    rc = main(["--config", "tiny", "--data", scenes[0], "--eval", scenes[1], "--eval-every", "2", "--eval-views", "4",
               "--workdir", str(wd), "--steps", "3", "--views", "4", "--batch", "2", "--long-side", "28",
               "--aspect", "1:1", "--mesh", "none", "--save-every", "0", "--warmup", "1", "--remat", "none",
               "--trainable", "ttt", "--tensorboard"])  # the other runs' step program: from the cache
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

    from vggt3_jax.cli.train import main
    from vggt3_jax.data import converters
    from vggt3_jax.data.scenes import SceneData, write_scene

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
