"""Outputs at the original image size (Reconstruction.at_original_size, --depth-size original): crop and pad
round trips of synthetic depth maps, no interpolation across depth edges, and every export in the original
pixel frame, in memory and on disk."""

import json

import numpy as np
import pycolmap
import pytest

from tests.util import rel_err
from vggt3_jax.data.images import Frame
from vggt3_jax.data.preprocess import intrinsics_to_original, preprocess_u8
from vggt3_jax.io.sink import write_frames
from vggt3_jax.reconstruction import Reconstruction
from vggt3_jax.reconstruction.blocks import with_cameras
from vggt3_jax.reconstruction.resample import at_original_size


def _plane(x, y):
    return 2.0 + 0.01 * x + 0.004 * y


def _model_view(orig_hw, mode, field=_plane, target=70):
    """(frame, model depth [H, W] sampled from field(original pixel coords), model content mask)."""
    out, off, scale = preprocess_u8(np.zeros((*orig_hw, 3), np.uint8), mode, target)
    frame = Frame("a.png", "<array>", orig_hw, off, scale)
    h, w = out.shape[:2]
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    x, y = (u + 0.5 - off[0]) * scale[0] - 0.5, (v + 0.5 - off[1]) * scale[1] - 0.5
    inside = (x >= -0.5) & (x < orig_hw[1] - 0.5) & (y >= -0.5) & (y < orig_hw[0] - 0.5)
    return frame, np.where(inside, field(x, y), 7.0).astype(np.float32), inside  # 7: padding's junk


def _rec(frames, depth, conf):
    s, (h, w) = len(frames), depth.shape[1:]
    K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]], np.float32)
    ext = np.tile(np.eye(3, 4, dtype=np.float32), (s, 1, 1))
    ext[:, :, 3] = np.arange(s)[:, None] * [0.1, 0, 0]
    preds = {"images": np.full((s, 3, h, w), 0.5, np.float32), "depth": depth[..., None], "depth_conf": conf,
             "world_points": np.zeros((s, h, w, 3), np.float32), "world_points_conf": conf,
             "extrinsic": ext, "intrinsic": np.tile(K, (s, 1, 1))}
    return with_cameras(Reconstruction(preds, frames), ext, preds["intrinsic"])


def test_crop_round_trip_undoes_the_crop_and_marks_removed_rows_invalid():
    frame, depth, _ = _model_view((200, 100), "crop")  # portrait: 140 rows resized, 70 kept
    assert frame.offset_xy[1] < 0
    out = at_original_size(_rec([frame], depth[None], np.ones((1, *depth.shape), np.float32)))
    d, conf = out.depth[0], out.depth_conf[0]
    assert d.shape == (200, 100)
    y, x = np.meshgrid(np.arange(200), np.arange(100), indexing="ij")
    y_in = np.floor((y + 0.5) / frame.scale_xy[1] + frame.offset_xy[1])  # the nearest model row
    kept = (y_in >= 0) & (y_in < 70)
    np.testing.assert_array_equal(np.isfinite(d), kept)  # the crop's rows: NaN, never filled in
    np.testing.assert_array_equal(conf > 0, kept)
    assert 90 < kept[:, 0].sum() < 110
    inner = kept & np.roll(kept, 2, 0) & np.roll(kept, -2, 0) & (x > 1) & (x < 98)
    np.testing.assert_allclose(d[inner], _plane(x, y)[inner], rtol=1e-5)  # bilinear is exact on a plane
    assert np.nanmax(np.abs(d - _plane(x, y)) / _plane(x, y)) < 0.02  # at the edges: the nearest pixel
    pts = np.asarray(out.predictions["world_points_from_depth"])[0]
    K = out.intrinsic[0]
    np.testing.assert_allclose(pts[inner][:, 2], d[inner], rtol=1e-5)  # unprojected at the original size
    np.testing.assert_allclose(K, intrinsics_to_original(_rec([frame], depth[None], depth[None]).intrinsic[0],
                                                         frame), rtol=1e-6)


def test_pad_round_trip_never_samples_the_padding_and_edges_are_not_blended():
    step = lambda x, y: np.where(x < 97, 2.0, 4.0)  # noqa: E731  a depth edge
    frame, depth, inside = _model_view((100, 200), "pad", step)  # landscape: white rows above and below
    assert frame.offset_xy[1] > 0
    conf = np.where(inside, 1.0, 0.25).astype(np.float32)
    out = at_original_size(_rec([frame], depth[None], conf[None]))
    d, c = out.depth[0], out.depth_conf[0]
    assert d.shape == (100, 200) and np.isfinite(d).all()  # padding removed, every original pixel seen
    np.testing.assert_array_equal(c, 1.0)  # the padding's confidences never reach the original frame
    assert set(np.unique(d).tolist()) <= {2.0, 4.0}  # no depth between the two surfaces


def test_exports_at_the_original_size_in_memory_and_on_disk(tmp_path):
    f0, d0, _ = _model_view((200, 100), "crop")
    f1, d1, _ = _model_view((180, 90), "crop")  # a smaller image: the arrays take the larger size
    f0, f1 = Frame("a.png", "<array>", f0.orig_hw, f0.offset_xy, f0.scale_xy), \
        Frame("b.png", "<array>", f1.orig_hw, f1.offset_xy, f1.scale_xy)
    rec = _rec([f0, f1], np.stack([d0, d1]), np.ones((2, *d0.shape), np.float32))
    out = rec.at_original_size()
    assert out.depth.shape == (2, 200, 100)
    assert np.isnan(out.depth[1, 180:]).all() and np.isnan(out.depth[1][:, 90:]).all()
    assert out.model_input[1] == (70, 70) and out.frames[1].orig_hw == (180, 90)
    out.save(str(tmp_path / "mem"))
    model = pycolmap.Reconstruction(str(tmp_path / "mem" / "sparse" / "0"))
    for im in model.images.values():  # every COLMAP point projects onto the original pixel it came from
        assert model.cameras[im.camera_id].width == (100 if im.name == "a.png" else 90)
        for p in im.points2D[:200]:
            xy = im.project_point(model.points3D[p.point3D_id].xyz)
            assert np.abs(xy - p.xy).max() < 1e-2
    cams = json.load(open(tmp_path / "mem" / "cameras.json"))
    assert "original image size" in cams["convention"] and cams["views"][0]["depth_size_hw"] == [200, 100]
    np.testing.assert_allclose(cams["views"][0]["intrinsic_model"], rec.intrinsic[0], rtol=1e-5)

    pred = tmp_path / "disk" / "predictions"
    pred.mkdir(parents=True)
    for k, v in rec.predictions.items():
        np.save(pred / f"{k}.npy", np.asarray(v))
    write_frames(str(pred), rec.frames)
    lazy = Reconstruction.open(str(tmp_path / "disk")).at_original_size()
    assert type(lazy.predictions["depth"]).__name__ == "DiskArray"
    lazy.save(str(tmp_path / "disk"))
    again = Reconstruction.open(str(tmp_path / "disk"))
    assert again.model_input[1] == (70, 70) and again.model_input[0][0].offset_xy == f0.offset_xy
    for k in ("depth", "depth_conf", "world_points_from_depth", "images"):
        np.testing.assert_array_equal(np.asarray(again.predictions[k]), np.asarray(out.predictions[k]), err_msg=k)
    assert again.at_original_size() is again  # already there
    pts, _ = again.points(0)
    assert rel_err(np.sort(pts[:, 2]), np.sort(out.points(0)[0][:, 2])) == 0


@pytest.mark.parametrize("mode", ["crop", "pad", "square"])
def test_every_original_pixel_maps_back_inside_the_model_input(mode):
    frame, depth, _ = _model_view((90, 160), mode)
    out = at_original_size(_rec([frame], depth[None], np.ones((1, *depth.shape), np.float32)))
    assert np.isfinite(out.depth[0]).mean() > 0.95  # nothing cropped: (almost) every pixel valid
    y, x = np.meshgrid(np.arange(90), np.arange(160), indexing="ij")
    assert np.nanmax(np.abs(out.depth[0] - _plane(x, y)) / _plane(x, y)) < 0.02


def test_view_blocks_give_the_same_arrays(monkeypatch):
    from vggt3_jax.reconstruction import blocks

    f0, d0, _ = _model_view((200, 100), "crop")
    f1, d1, _ = _model_view((180, 90), "pad")
    rec = _rec([f0, f1, f0], np.stack([d0, d1, d0 * 2]), np.ones((3, *d0.shape), np.float32))
    whole = rec.at_original_size().in_frame({0: rec.extrinsic[0], 2: np.eye(3, 4) * [1, 1, 1, 0] + [0, 0, 0, 3]})
    monkeypatch.setattr(blocks, "BLOCK_BYTES", 1)  # one view at a time
    one = rec.at_original_size().in_frame({0: rec.extrinsic[0], 2: np.eye(3, 4) * [1, 1, 1, 0] + [0, 0, 0, 3]})
    for k, v in whole.predictions.items():
        np.testing.assert_array_equal(np.asarray(one.predictions[k]), np.asarray(v), err_msg=k)
