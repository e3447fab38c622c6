"""Pictures: eval.py run's trajectory and depth grid per scene, train.py's loss curve and TensorBoard depth
images (read back from the event file), and one warning, no pictures, without matplotlib."""

import io
import json
import struct
import sys
import warnings

import numpy as np
import pytest
from PIL import Image
from util import assemble_weights

from vggt3_jax.cli import evaluate as cli
from vggt3_jax.eval import metrics, plots
from vggt3_jax.train.monitor import LOSS_CURVE, HeldOut, Monitor


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn")
    assert cli.main(["synthetic", str(out), "--scenes", "1", "--views", "8", "--size", "28"]) == 0
    return str(out / "scene_0000")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return assemble_weights("vggt3_tiny", str(tmp_path_factory.mktemp("w") / "w.safetensors"))


def _picture(data) -> np.ndarray:
    """A PNG (bytes or path) as an RGB array, checked to be a picture and not one flat colour."""
    img = Image.open(io.BytesIO(data) if isinstance(data, bytes) else data)
    assert img.format == "PNG"
    rgb = np.asarray(img.convert("RGB"))
    assert rgb.std() > 5 and len(np.unique(rgb.reshape(-1, 3), axis=0)) > 50, "a blank picture"
    return rgb


def test_eval_run_writes_a_trajectory_and_a_depth_grid_per_scene(scene, checkpoint, tmp_path):
    out = tmp_path / "res"
    assert cli.main(["run", scene, "--checkpoint", checkpoint, "--output", str(out)]) == 0
    traj = _picture(out / "scene_0000_trajectory.png")
    depth = _picture(out / "scene_0000_depth.png")
    assert traj.shape == (500, 1100, 3)  # 11 × 5 in at 100 dpi
    assert depth.shape[1] == 950 and depth.shape[0] == round(100 * (2.4 * 4 + 0.7))  # 4 rows of views
    assert not list(out.glob(".*")) and not list(tmp_path.glob(".*partial*"))  # staged: nothing half-written


def test_the_trajectory_is_the_one_ate_scores():
    rng = np.random.default_rng(0)
    gt = np.tile(np.eye(4)[:3], (6, 1, 1))
    gt[:, :, 3] = rng.normal(size=(6, 3))
    pred = gt.copy()
    pred[:, :, 3] = 2.0 * gt[:, :, 3] + 0.5 + 0.01 * rng.normal(size=(6, 3))  # scaled, shifted, noisy
    aligned, g = metrics.aligned_centres(pred, gt)
    assert np.allclose(g, metrics.camera_centres(gt))
    assert np.isclose(np.sqrt(np.mean(np.sum((aligned - g) ** 2, -1))), metrics.ate(pred, gt))
    _picture(plots.trajectory_png(pred, gt, "m", "toy"))


def _records(steps: int = 30) -> list[dict]:
    rng = np.random.default_rng(0)
    out = [{"step": s, "total": 3.0 / s + 0.1 * rng.random(), "camera": 1.0 / s, "depth_reg": 0.5 / s,
            "depth_conf": -0.2 + 0.1 / s, "lr": 1e-4} for s in range(1, steps + 1)]
    out += [{"step": s, "eval/mean/poses.ate": 1.0 / s, "eval/mean/depth.abs_rel": 0.5 / s} for s in (10, 20, 30)]
    return out


def test_loss_curve_from_metrics_jsonl(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in _records()))
    assert plots.write_loss_curve(str(path), str(tmp_path / "curve.png"))
    assert _picture(tmp_path / "curve.png").shape == (420, 1650, 3)  # three panels: total, terms, held-out
    path.write_text("".join(json.dumps(r) + "\n" for r in _records()[:30]))
    assert _picture(plots.loss_curve_png(plots.read_metrics(str(path)))).shape == (420, 1100, 3)  # no eval lines
    assert plots.loss_curve_png([{"step": 1, "eval/mean/poses.ate": 1.0}]) is None  # no training lines
    monitor = Monitor(str(tmp_path))  # what Trainer.run calls at the end of a run
    monitor.write(1, {"total": 1.0})
    monitor.write(2, {"total": 0.5})
    monitor.close()
    monitor.plot_losses()
    _picture(tmp_path / LOSS_CURVE)


def _events(folder) -> list:
    """Every Event in tensorboardX's TFRecord files (length, crc, data, crc)."""
    from tensorboardX.proto.event_pb2 import Event

    out = []
    for f in sorted(folder.glob("events.out.tfevents.*")):
        data, pos = f.read_bytes(), 0
        while pos < len(data):
            (n,) = struct.unpack("<Q", data[pos:pos + 8])
            out.append(Event.FromString(data[pos + 12:pos + 12 + n]))
            pos += 12 + n + 4
    return out


def test_held_out_depth_images_reach_tensorboard_not_the_jsonl(scene, checkpoint, tmp_path):
    import vggt3_jax

    result = HeldOut([scene], views=8)(vggt3_jax.load_model(checkpoint))
    strip = result["depth/scene_0000"]
    assert strip.dtype == np.uint8 and strip.shape == (4 * 28, 3 * 28, 3)  # 4 views × (image, gt, predicted)
    assert np.isfinite(result["mean/poses.ate"])
    monitor = Monitor(str(tmp_path), tensorboard=True)
    monitor.write_eval(3, result)
    monitor.close()
    (line,) = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert line["step"] == 3 and "eval/mean/poses.ate" in line and not any("depth/scene" in k for k in line)
    images = {v.tag: v.image for e in _events(tmp_path / "tensorboard") for v in e.summary.value
              if v.HasField("image")}
    img = images["eval/depth/scene_0000"]
    got = np.asarray(Image.open(io.BytesIO(img.encoded_image_string)).convert("RGB"))
    assert (img.height, img.width) == strip.shape[:2] and np.array_equal(got, strip)


def test_depth_strip_colours():
    assert np.array_equal(plots.colourise(np.array([[1.0, 3.0]]), 1.0, 3.0)[0], plots._VIRIDIS[[0, -1]])
    gt = np.full((5, 4, 6), 2.0)
    strip = plots.depth_strips(np.zeros((5, 4, 6, 3)), 2.0 * gt, gt, gt > 0)
    assert strip.shape == (4 * 4, 3 * 6, 3)  # 4 of the 5 views
    assert np.array_equal(strip[:, 6:12], strip[:, 12:])  # predicted × the median scale = the ground truth
    assert plots.depth_strips(np.zeros((2, 4, 6, 3)), gt[:2]).shape == (2 * 4, 2 * 6, 3)  # no ground truth


def test_without_matplotlib_one_warning_and_no_pictures(monkeypatch):
    for mod in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, mod, None)  # import raises ImportError
    monkeypatch.setattr(plots, "_WARNED", [])
    gt = np.tile(np.eye(4)[:3], (3, 1, 1))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert plots.trajectory_png(gt, gt) is None and plots.loss_curve_png(_records()) is None
    assert len(caught) == 1 and "matplotlib is not installed" in str(caught[0].message)
