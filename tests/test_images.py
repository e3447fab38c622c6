"""Image and video loading and the official preprocessing, on files the tests write."""

import os
import warnings

import cv2
import numpy as np
import pytest

from vggt3_jax.data import InputError, intrinsics_to_original, list_inputs, load_images, read_image
from vggt3_jax.data.preprocess import preprocess_one

RNG = np.random.default_rng(0)


def _rgb(h, w):
    return (RNG.uniform(size=(h, w, 3)) * 255).astype(np.uint8)


@pytest.mark.parametrize("ext", [".jpg", ".png", ".webp", ".tiff", ".bmp"])
def test_formats_read_as_rgb_in_unit_range(tmp_path, ext):
    img = _rgb(20, 30)
    path = str(tmp_path / f"a{ext}")
    cv2.imwrite(path, img[..., ::-1])
    out = read_image(path)
    assert out.shape == (20, 30, 3) and out.dtype == np.float32 and 0 <= out.min() and out.max() <= 1
    if ext != ".jpg" and ext != ".webp":  # lossless formats round-trip exactly
        np.testing.assert_allclose(out, img / 255.0, atol=1e-6)


def test_16bit_grayscale_and_alpha(tmp_path):
    g16 = (RNG.uniform(size=(10, 12)) * 65535).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "g.png"), g16)
    out = read_image(str(tmp_path / "g.png"))
    np.testing.assert_allclose(out[..., 0], g16 / 65535.0, atol=1e-6)
    np.testing.assert_array_equal(out[..., 0], out[..., 2])  # gray -> RGB
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., 2] = 255  # red (BGRA)
    rgba[:2, :, 3] = 255  # top half opaque, bottom half transparent
    cv2.imwrite(str(tmp_path / "a.png"), rgba)
    out = read_image(str(tmp_path / "a.png"))
    np.testing.assert_allclose(out[0, 0], [1, 0, 0])
    np.testing.assert_allclose(out[3, 0], [1, 1, 1])  # composited on white


def test_exif_orientation_is_applied(tmp_path):
    from PIL import Image

    img = _rgb(20, 40)
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90° clockwise to display
    Image.fromarray(img).save(tmp_path / "r.jpg", exif=exif, quality=100)
    assert read_image(str(tmp_path / "r.jpg")).shape == (40, 20, 3)


def test_folder_listing_is_sorted_and_skips_non_images(tmp_path):
    for n in ("b.png", "a.jpg", "c.txt"):
        (tmp_path / n).write_bytes(b"x")
    with pytest.warns(UserWarning, match="c.txt"):
        files, skipped = list_inputs(str(tmp_path))
    assert [f.split("/")[-1] for f in files] == ["a.jpg", "b.png"] and skipped[0].endswith("c.txt")


def _folder(d, files=()):
    d.mkdir()
    for f in files:
        (d / f).write_text("x")
    return str(d)


@pytest.mark.parametrize("make,match", [
    (lambda d: str(d / "missing"), "no such file or folder"),
    (lambda d: _folder(d / "e"), "folder is empty"),
    (lambda d: _folder(d / "t", ["x.txt"]), "no images found"),
])
def test_listing_errors(tmp_path, make, match):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the no-images case also warns about the skipped x.txt
        with pytest.raises(InputError, match=match):
            list_inputs(make(tmp_path))


def test_truncated_and_fake_images(tmp_path):
    ok, buf = cv2.imencode(".jpg", _rgb(50, 50))
    (tmp_path / "t.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])
    with pytest.raises(InputError, match="t.jpg: truncated JPEG"):
        read_image(str(tmp_path / "t.jpg"))
    (tmp_path / "fake.png").write_bytes(b"not a png at all" * 4 + b"IEND")
    with pytest.raises(InputError, match=r"fake.png: not a PNG file \(it holds text\); expected a PNG image"):
        read_image(str(tmp_path / "fake.png"))
    (tmp_path / "zip.jpg").write_bytes(b"PK\x03\x04" + bytes(60))
    with pytest.raises(InputError, match=r"zip.jpg: not a JPEG file \(it holds a zip archive file\)"):
        read_image(str(tmp_path / "zip.jpg"))
    cv2.imwrite(str(tmp_path / "huge.png"), np.zeros((2, 20000), np.uint8))
    with pytest.raises(InputError, match="at most 16384 pixels per side"):
        read_image(str(tmp_path / "huge.png"))


def test_official_crop_and_pad_sizes():
    img = np.zeros((480, 640, 3), np.float32)
    out, off, scale = preprocess_one(img, "crop")
    assert out.shape == (392, 518, 3) and off == (0.0, 0.0)  # 640×480 -> 518×392 (official example)
    out, off, scale = preprocess_one(np.zeros((1080, 1920, 3), np.float32), "crop")
    assert out.shape == (294, 518, 3)  # 1920×1080 -> 518×294
    out, off, _ = preprocess_one(np.zeros((1000, 500, 3), np.float32), "crop")  # portrait: cropped to 518
    assert out.shape == (518, 518, 3) and off == (0.0, -259.0)
    out, off, _ = preprocess_one(np.zeros((480, 640, 3), np.float32), "pad")
    assert out.shape == (518, 518, 3) and off == (0.0, 63.0) and out[0, 0, 0] == 1.0  # white padding
    # banker's rounding, as Python's round in the official loader: 27.5 -> 28, 26.5 -> 26
    assert preprocess_one(np.zeros((385, 518, 3), np.float32), "crop")[0].shape[0] == 28 * 14
    assert preprocess_one(np.zeros((371, 518, 3), np.float32), "crop")[0].shape[0] == 26 * 14


def test_mixed_sizes_pad_white_and_intrinsics_map_back(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), _rgb(300, 400))
    cv2.imwrite(str(tmp_path / "b.png"), _rgb(400, 300))
    images, frames = load_images(str(tmp_path), mode="crop", size=70)
    assert images.shape == (2, 3, 70, 70) and [f.orig_hw for f in frames] == [(300, 400), (400, 300)]
    assert images[0, :, 0, 0].tolist() == [1.0, 1.0, 1.0]  # landscape padded to 70 rows with white
    K = np.array([[50.0, 0, 35], [0, 50.0, 35], [0, 0, 1]])
    k0 = intrinsics_to_original(K, frames[0])
    np.testing.assert_allclose(k0[:2, 2], [200, 150])  # principal point back at the original centre
    np.testing.assert_allclose(k0[0, 0], 50 * 400 / 70)


def _video(path, fps: float, frames: int) -> str:
    """An MJPG video of `frames` flat frames of rising brightness."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (32, 24))
    for i in range(frames):
        writer.write(np.full((24, 32, 3), i * 200 // frames, np.uint8))
    writer.release()
    return str(path)


def test_video_frames_are_sampled(tmp_path):
    path = _video(tmp_path / "v.avi", fps=10.0, frames=30)
    images, frames = load_images(path, fps=2.0, size=28)
    assert len(frames) == 6 and frames[1].name == "v_000005.png"  # every 5th frame of a 10 fps video
    (tmp_path / "bad.mp4").write_bytes(b"\0" * 100)
    with pytest.raises(InputError, match="bad.mp4: not a readable video"):
        load_images(str(tmp_path / "bad.mp4"))


def test_original_images_are_exported_for_trainers(tmp_path):
    """images/ beside sparse/0: video frames decoded again at their full size, files linked or copied."""
    from vggt3_jax.io.export import write_original_images

    path = _video(tmp_path / "v.avi", fps=10.0, frames=30)
    cv2.imwrite(str(tmp_path / "photo.png"), np.full((20, 30, 3), 77, np.uint8))
    images, frames = load_images([path, str(tmp_path / "photo.png")], fps=2.0, size=28)
    write_original_images(str(tmp_path / "images"), frames, images)
    for f in frames[:-1]:
        frame = cv2.imread(str(tmp_path / "images" / f.name))
        index = int(f.name[-10:-4])
        assert frame.shape == (24, 32, 3) and abs(float(frame.mean()) - index * 200 // 30) < 3, f.name
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "images" / "photo.png")),
                                  cv2.imread(str(tmp_path / "photo.png")))


def test_video_is_sampled_by_timestamp(tmp_path):
    """fps=2 of a 5 fps video is 2 frames per second (the first of every half second), not every 2nd
    frame (2.5 per second); fps must be positive."""
    path = _video(tmp_path / "v.avi", fps=5.0, frames=10)
    _, frames = load_images(path, fps=2.0, size=28)
    assert [f.name for f in frames] == [f"v_{i:06d}.png" for i in (0, 3, 5, 8)]
    assert len(load_images(path, fps=30.0, size=28)[1]) == 10  # faster than the video: every frame
    for bad in (0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="fps must be a positive number"):
            load_images(path, fps=bad, size=28)


def test_same_file_names_from_two_folders_stay_apart(tmp_path):
    for scene in ("llff_fern", "llff_flower"):
        (tmp_path / scene / "images").mkdir(parents=True)
        for i in range(2):
            cv2.imwrite(str(tmp_path / scene / "images" / f"img{i}.jpg"), _rgb(30, 40))
    cv2.imwrite(str(tmp_path / "solo.jpg"), _rgb(30, 40))
    paths = [str(tmp_path / s / "images") for s in ("llff_fern", "llff_flower")] + [str(tmp_path / "solo.jpg")] * 2
    _, frames = load_images(paths, size=28)
    assert [f.name for f in frames] == ["llff_fern_images_img0.jpg", "llff_fern_images_img1.jpg",
                                        "llff_flower_images_img0.jpg", "llff_flower_images_img1.jpg",
                                        "solo.jpg", "solo_2.jpg"]


def test_subfolders_are_named_when_skipped(tmp_path):
    cv2.imwrite(str(tmp_path / "a.jpg"), _rgb(30, 40))
    (tmp_path / "more").mkdir()
    with pytest.warns(UserWarning, match=r"skipping 1 subfolder\(s\) \(folders are not read recursively"):
        files, _ = list_inputs(str(tmp_path))
    assert [os.path.basename(f) for f in files] == ["a.jpg"]
