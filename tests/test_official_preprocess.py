"""The model inputs are the official ones bit for bit (vggt/utils/load_fn.py @ 44b3afb), and the frames map
model-input pixels back to the original images.

The golden outputs are SHA-256 digests of the official arrays (fixtures/official_preprocess/golden.json,
made from shared/fixtures/official_preprocess: 13.7 MB of arrays that only matter where the photos
are); where that shared folder is present, a failure also counts the differing values against it.
"""

import hashlib
import json
import os
import warnings

import cv2
import numpy as np
import pytest
from PIL import Image
from util import SHARED, fixture_path

import vggt3_jax
from vggt3_jax.cli import infer as cli
from vggt3_jax.data.images import decode_image, needs_reorienting
from vggt3_jax.data.preprocess import intrinsics_to_original, load_images, load_images_to

GOLDEN = json.load(open(fixture_path("official_preprocess", "golden.json")))
SHARED_ARRAYS = os.path.join(SHARED, "fixtures", "official_preprocess")


def _photos(entry) -> list[str]:
    paths = [os.path.join(SHARED, f) for f in entry["files"]]
    missing = [p for p in paths if not os.path.isfile(p)]
    if missing:
        pytest.skip(f"{missing[0]} not found: the photos live in the shared data folder (CI has it), not in the repo")
    for f, p in zip(entry["files"], paths):
        with open(p, "rb") as fh:
            assert hashlib.sha256(fh.read()).hexdigest() == GOLDEN["photos_sha256"][f], \
                f"{p} is not the photo the golden outputs were made from"
    return paths


def _differences(key: str, u8: np.ndarray) -> str:
    """How far `u8` is from the official array, where the shared copy of that array is present."""
    path = os.path.join(SHARED_ARRAYS, f"{key}.npz")
    if not os.path.isfile(path):
        return "(the official arrays are not here to count the differing values)"
    ref = np.load(path)["images_u8"].astype(int)
    if ref.shape != u8.shape:
        return f"shape {u8.shape}, official {ref.shape}"
    d = np.abs(u8.astype(int) - ref)
    return f"{int((d > 0).sum())} of {d.size} values differ, by up to {int(d.max())}/255"


@pytest.mark.parametrize("key", sorted(GOLDEN["sets"]))
def test_inputs_equal_the_official_ones(key):
    entry = GOLDEN["sets"][key]
    mode = key.rsplit("_", 1)[1].replace("square518", "square")
    images, frames = vggt3_jax.load_images(_photos(entry), mode=mode, size=518)
    assert images.dtype == np.float32 and list(images.shape) == entry["shape"]
    u8 = np.round(images * 255).astype(np.uint8)
    # bit for bit: every value is the official k/255 in float32 (ToTensor's ÷ 255), not only close to it
    assert np.array_equal(images, u8.astype(np.float32) / np.float32(255)), "values that are not k/255"
    digests = [hashlib.sha256(np.ascontiguousarray(im).tobytes()).hexdigest() for im in u8]
    bad = [i for i, (a, b) in enumerate(zip(digests, entry["sha256"])) if a != b]
    assert not bad, f"{key}: images {bad} differ from the official ones: {_differences(key, u8)}"
    if "original_coords" in entry:  # the official square loader's [x1, y1, x2, y2, w, h] from our frames
        for f, want in zip(frames, entry["original_coords"]):
            (sx, sy), (ox, oy), (h, w) = f.scale_xy, f.offset_xy, f.orig_hw
            np.testing.assert_allclose([ox, oy, ox + w / sx, oy + h / sy, w, h], want, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("mode", ["crop", "pad", "square"])
def test_on_disk_loading_equals_in_memory(tmp_path, mode):
    rng = np.random.default_rng(0)
    for i, (h, w) in enumerate([(90, 120), (150, 100)]):
        cv2.imwrite(str(tmp_path / f"{i}.jpg"), rng.integers(0, 256, (h, w, 3), np.uint8))
    ref, ref_frames = load_images(str(tmp_path), mode=mode, size=56)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its scratch folder beside the output is not an input
        disk, frames = load_images_to(str(tmp_path), str(tmp_path / "images.npy"), mode=mode, size=56)
    assert np.array_equal(np.asarray(disk), ref) and frames == ref_frames


def _blob(h: int, w: int, x0: float, y0: float, sigma: float) -> np.ndarray:
    """A gray image with a bright Gaussian spot centred at (x0, y0) (pixel centres at +½)."""
    v, u = np.mgrid[0:h, 0:w] + 0.5
    spot = np.exp(-((u - x0) ** 2 + (v - y0) ** 2) / (2 * sigma ** 2))
    return np.repeat((96 + 150 * spot).round().astype(np.uint8)[..., None], 3, -1)


def _centroid(img_3hw: np.ndarray, x: float, y: float, r: float) -> tuple[float, float]:
    """The spot's centre in model-input pixels, from the pixels within r of its expected place."""
    g = img_3hw[0].astype(np.float64) * 255 - 96
    v, u = np.mgrid[0:g.shape[0], 0:g.shape[1]] + 0.5
    wgt = np.where((u - x) ** 2 + (v - y) ** 2 < r * r, np.clip(g, 0, None), 0)
    return float((wgt * u).sum() / wgt.sum()), float((wgt * v).sum() / wgt.sum())


# (h, w) of the originals: landscape, portrait (cropped rows in crop mode), and both in one batch
@pytest.mark.parametrize("mode", ["crop", "pad", "square"])
@pytest.mark.parametrize("sizes", [[(300, 400)], [(640, 360)], [(300, 400), (640, 360)]], ids=["wide", "tall", "mixed"])
def test_frames_map_a_pixel_back_to_the_original(tmp_path, mode, sizes):
    spots = []
    for i, (h, w) in enumerate(sizes):
        x0, y0 = 0.43 * w + 0.17, 0.55 * h - 0.31  # off the pixel grid, away from crop and padding
        cv2.imwrite(str(tmp_path / f"{i}.png"), _blob(h, w, x0, y0, sigma=0.03 * max(h, w)))
        spots.append((x0, y0))
    images, frames = load_images(str(tmp_path), mode=mode, size=140)
    K = np.array([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]])
    for img, f, (x0, y0) in zip(images, frames, spots):
        (sx, sy), (ox, oy) = f.scale_xy, f.offset_xy
        xm, ym = x0 / sx + ox, y0 / sy + oy  # where the frame says the spot is in the model input
        cx, cy = _centroid(img, xm, ym, r=0.1 * 140)
        assert abs(cx - xm) < 0.05 and abs(cy - ym) < 0.05, (mode, f, (cx, cy), (xm, ym))
        K[0, 2], K[1, 2] = cx, cy  # a principal point at the spot maps back onto it in the original
        k = intrinsics_to_original(K, f)
        assert abs(k[0, 2] - x0) < 0.05 * sx and abs(k[1, 2] - y0) < 0.05 * sy


def test_square_mode_reaches_the_command_line():
    args = cli.build_parser().parse_args(["reconstruct", "x.png", "--mode", "square"])
    assert args.mode == "square"
    with pytest.raises(ValueError, match="mode must be one of crop, pad, square"):
        load_images("x.png", mode="letterbox")


def test_alpha_and_orientation_decode_as_pillow_does(tmp_path):
    rng = np.random.default_rng(1)
    rgba = rng.integers(0, 256, (20, 30, 4), np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    white = Image.new("RGBA", (30, 20), (255, 255, 255, 255))  # the official compositing, in Pillow's integers
    want = np.asarray(Image.alpha_composite(white, Image.open(tmp_path / "a.png")).convert("RGB"))
    assert np.array_equal(decode_image(str(tmp_path / "a.png")), want)
    exif = Image.Exif()
    exif[0x0112] = 3  # turned 180°: the same size, so only the tag tells export to re-encode it
    Image.fromarray(rgba[..., :3]).save(tmp_path / "r.png", exif=exif)
    raw = np.asarray(Image.open(tmp_path / "r.png").convert("RGB"))
    assert np.array_equal(decode_image(str(tmp_path / "r.png")), raw[::-1, ::-1])
    assert needs_reorienting(str(tmp_path / "r.png")) and not needs_reorienting(str(tmp_path / "a.png"))
