"""Training that cannot silently learn nothing: a scene without valid depth (all NaN, all 0) or with a
non-finite image is refused by name before anything is built, or trained on its cameras alone when
asked (--camera-only); a damaged checkpoint step is named, kept aside, and the newest intact one used."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest
from PIL import Image
from train_util import trainer

from vggt3_jax.data.scenes import write_scene
from vggt3_jax.data.synthetic import make_scene

FLAGS = ["--config", "tiny", "--views", "4", "--batch", "2", "--long-side", "28", "--aspect", "1:1", "--mesh", "none",
         "--warmup", "1", "--remat", "none", "--trainable", "ttt", "--data-workers", "0"]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """A folder of two scenes: s0 sound, s1 with depth maps that are all NaN."""
    root = tmp_path_factory.mktemp("safety_scenes")
    good = write_scene(str(root / "s0"), make_scene(0, 8, (28, 28)))
    sc = make_scene(1, 8, (28, 28))
    bad = write_scene(str(root / "s1"), dataclasses.replace(sc, depth=np.full_like(sc.depth, np.nan)))
    return str(root), good, bad


def _no_model(monkeypatch):
    """Building the model (the first costly thing train.py does) fails the test: a refusal comes first."""
    import vggt3_jax.train.loop as loop

    def built(*a, **k):
        raise AssertionError("the model was built before the scenes were checked")

    monkeypatch.setattr(loop, "init_model", built)


def _error_line(capsys) -> str:
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


@pytest.mark.parametrize("fill", [np.nan, 0.0])
def test_a_scene_without_valid_depth_is_refused_by_name_before_anything_is_built(fill, scenes, tmp_path,
                                                                                monkeypatch, capsys):
    from vggt3_jax.cli.train import main

    root, _, bad = scenes
    if fill == 0.0:  # all-zero depth: as invalid as NaN
        sc = make_scene(1, 8, (28, 28))
        bad = write_scene(str(tmp_path / "zeros" / "s1"), dataclasses.replace(sc, depth=np.zeros_like(sc.depth)))
        write_scene(str(tmp_path / "zeros" / "s0"), make_scene(0, 8, (28, 28)))
        root = str(tmp_path / "zeros")
    _no_model(monkeypatch)
    wd = tmp_path / "run"
    assert main(["--data", root, "--workdir", str(wd), "--steps", "2", *FLAGS]) == 2
    line = _error_line(capsys)
    assert f"{bad}: none of its 8 depth maps has more than 100 valid pixels" in line and "--camera-only" in line
    assert os.path.join(root, "s0") + ":" not in line  # the sound scene is not blamed
    assert not wd.exists()  # nothing written, nothing compiled


def test_a_scene_with_a_non_finite_image_is_refused_by_name(tmp_path, monkeypatch, capsys):
    """Only float images can hold NaN: their headers are read, and those images whole, before training."""
    from vggt3_jax.cli.train import main

    folder = write_scene(str(tmp_path / "s0"), make_scene(0, 8, (28, 28)))
    gray = np.full((28, 28), 0.5, np.float32)
    gray[3, 4] = np.nan
    Image.fromarray(gray, mode="F").save(os.path.join(folder, "images", "f.tif"))
    meta_path = os.path.join(folder, "scene.json")
    meta = json.load(open(meta_path))
    meta["views"][5]["image"] = "images/f.tif"
    json.dump(meta, open(meta_path, "w"))
    _no_model(monkeypatch)
    for extra in ([], ["--camera-only"]):  # cameras alone do not make NaN pixels trainable
        assert main(["--data", folder, "--workdir", str(tmp_path / "run"), "--steps", "2", *FLAGS, *extra]) == 2
        line = _error_line(capsys)
        assert os.path.join(folder, "images", "f.tif") + ": the image has non-finite pixels" in line, line


def test_camera_only_trains_a_scene_without_valid_depth_on_its_cameras(scenes):
    """Its batches carry no depth and every pixel counts for the camera loss, so that loss is not 0
    (all-invalid depth zeroed it too: a collection counts only if its first view has > 100 valid pixels)."""
    from vggt3_jax.data.images import InputError
    from vggt3_jax.train.data import Batches
    from vggt3_jax.train.losses import total_loss

    _, good, bad = scenes
    with pytest.raises(InputError, match=f"{bad}: none of its 8 depth maps"):
        Batches([good, bad], views=4, batch=1, long_side=28)
    data = Batches([good, bad], views=4, batch=1, long_side=28, camera_only=True)
    assert data.depth == [True, False] and data.camera_only == [bad]  # the sound scene keeps its depth
    solo = Batches([bad], views=4, batch=1, long_side=28, camera_only=True)
    batch = solo(0)
    assert (batch["depth"] == 0).all() and batch["valid"].all()
    b, s, _, h, w = batch["images"].shape  # an untrained model's guess: the identity camera, depth 1
    preds = {"pose_enc_list": [np.tile(np.r_[0, 0, 0, 0, 0, 0, 1, 1, 1].astype(np.float32), (b, s, 1))] * 4,
             "depth": np.ones((b, s, h, w, 1), np.float32), "depth_conf": np.full((b, s, h, w), 2, np.float32)}
    _, terms = total_loss(preds, batch)
    assert np.isfinite(float(terms["total"])) and float(terms["camera"]) > 0 and float(terms["total"]) > 0
    assert all(float(terms[k]) == 0 for k in terms if k.startswith(("depth_", "point_")))


def _saved_run(scenes, wd):
    """A workdir whose checkpoints hold steps 1 and 2 with different parameters (saved without training:
    nothing to compile); -> the parameters of step 1."""
    tr = trainer(scenes, wd, 4, save_every=1)
    kept = []
    for step in (1, 2):
        tr._next_batch()  # the data iterator moves as in training; its state is saved too
        tr.step = step
        tr.train = jax.tree.map(lambda a: a + step, tr.train)
        kept.append(jax.tree.map(np.asarray, tr.train))
        tr.save(force=True)
    tr.close()
    return kept[0]


def _truncate(step_folder):
    """Cut the largest array file of a step's state in half (a disk filled up, a copy cut short)."""
    files = [os.path.join(d, f) for d, _, fs in os.walk(os.path.join(step_folder, "state")) for f in fs]
    path = max(files, key=os.path.getsize)
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)
    return os.path.relpath(path, step_folder)


def test_a_damaged_newest_step_is_named_kept_aside_and_the_previous_one_used(scenes, tmp_path):
    _, good, _ = scenes
    wd = tmp_path / "run"
    first = _saved_run([good], wd)
    ckpts = wd / "checkpoints"
    cut = _truncate(ckpts / "2")
    size = os.path.getsize(ckpts / "2" / cut)
    tr = trainer([good], wd, 4, save_every=1)
    try:
        with pytest.warns(UserWarning) as got:
            assert tr.restore()
        lines = [str(w.message) for w in got]
        assert len(lines) == 1 and "\n" not in lines[0], lines
        assert lines[0].startswith(f"{ckpts / '2' / 'state'}: damaged checkpoint step 2 (")
        assert f"resuming from step 1; the damaged step is kept as {ckpts / '2.damaged'}" in lines[0]
        assert tr.step == 1 and tr.ckpt.all_steps() == [1]
        for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(tr.train)):
            np.testing.assert_array_equal(a, np.asarray(b))  # step 1's parameters, not step 2's
        assert os.path.getsize(ckpts / "2.damaged" / cut) == size  # kept as it was
        tr.step = 2
        tr.save(force=True)  # the next save of step 2 is a new folder beside the damaged one
        tr.ckpt.wait_until_finished()
        assert tr.ckpt.all_steps() == [1, 2] and (ckpts / "2.damaged").is_dir()
    finally:
        tr.close()


def test_no_intact_step_is_one_error_line_and_exit_2(scenes, tmp_path, capsys):
    from vggt3_jax.cli.train import main

    _, good, _ = scenes
    wd = tmp_path / "run"
    _saved_run([good], wd)
    for step in ("1", "2"):
        _truncate(wd / "checkpoints" / step)
    before = sorted(os.listdir(wd / "checkpoints"))
    assert main(["--data", good, "--workdir", str(wd), "--steps", "4", *FLAGS]) == 2
    line = _error_line(capsys)
    assert line.startswith(f"error: {wd / 'checkpoints'}: no checkpoint step could be restored: ")
    assert "damaged checkpoint step 2 (" in line and "damaged checkpoint step 1 (" in line
    assert sorted(os.listdir(wd / "checkpoints")) == before  # nothing moved, nothing deleted


@pytest.mark.slow
def test_camera_only_run_trains_and_resumes_past_a_damaged_step(scenes, tmp_path, capsys):
    """train.py end to end: --camera-only trains the NaN-depth scene beside the sound one (finite, non-zero
    losses); its newest checkpoint step truncated, the same command resumes from the previous step, names
    the damaged one and saves the new step beside it."""
    from vggt3_jax.cli.train import main

    root, _, bad = scenes
    wd = tmp_path / "run"
    cmd = ["--data", root, "--workdir", str(wd), "--save-every", "1", "--camera-only", *FLAGS]
    assert main([*cmd, "--steps", "2"]) == 0
    out = capsys.readouterr().out
    assert f"{bad}: its depth maps hold no valid depth (--camera-only): it trains the camera loss only" in out
    losses = [json.loads(x)["total"] for x in (wd / "metrics.jsonl").read_text().splitlines()]
    assert len(losses) == 2 and all(np.isfinite(v) and v > 0 for v in losses)
    _truncate(wd / "checkpoints" / "2")
    with pytest.warns(UserWarning, match="damaged checkpoint step 2 .*resuming from step 1"):
        assert main([*cmd, "--steps", "3"]) == 0
    assert "resuming from step 1" in capsys.readouterr().out
    steps = [json.loads(x)["step"] for x in (wd / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]
    assert {"1", "2", "3", "2.damaged"} <= set(os.listdir(wd / "checkpoints"))


def test_a_run_recorded_before_camera_only_existed_resumes_unasked():
    """WORKDIR/run_config.json from before --camera-only was recorded stands for its default (off)."""
    from vggt3_jax.train import run_config
    from vggt3_jax.train.step import TrainConfig

    def rec(args):
        return run_config.record(args, {}, TrainConfig(steps=2), ["s0"])

    old = rec({"steps": 2})
    assert run_config.reconcile(old, rec({"steps": 2, "camera_only": False})) == (None, [])
    with pytest.raises(run_config.ConfigChanged, match="--camera-only false -> true"):
        run_config.reconcile(old, rec({"steps": 2, "camera_only": True}))
