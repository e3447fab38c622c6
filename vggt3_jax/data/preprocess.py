"""The official VGGT preprocessing (vggt/utils/load_fn.py), bit for bit: Pillow's bicubic resize of the
8-bit image, then crop or white padding.

crop:   width `size`, height round(h·size/w / 14)·14 (Python's banker's rounding), centre-crop rows beyond size.
pad:    long side `size`, the other round(·/14)·14, padded to size×size with white.
square: padded to a square with black (centred), then resized to size×size (`load_and_preprocess_images_square`).
Mixed sizes are padded to the largest H and W with white, centred, as the official loader does.
"""

from __future__ import annotations

import dataclasses
import os
import shutil

import numpy as np
from PIL import Image
from tqdm import tqdm

from vggt3_jax.data.images import TARGET, VIDEO_EXTS, Frame, decode_image, list_inputs, to_u8, video_frames
from vggt3_jax.io.store import DiskArray

PATCH = 14
MODES = ("crop", "pad", "square")
WHITE = 255


def resize(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """Pillow's bicubic resize of a uint8 RGB image to w×h (the official filter: it widens its kernel
    when downscaling, and works on 8-bit values, so every output is k/255)."""
    return np.asarray(Image.fromarray(to_u8(img)).resize((w, h), Image.Resampling.BICUBIC))


def check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")


def resized_size(h: int, w: int, mode: str = "crop", target: int = TARGET) -> tuple[int, int]:
    """(width, height) the official loader resizes an h×w image to (before its crop or padding)."""
    check_mode(mode)
    if mode == "square":
        return target, target
    if mode == "crop" or w >= h:
        nw, nh = target, round(h * (target / w) / PATCH) * PATCH
    else:  # pad, portrait
        nw, nh = round(w * (target / h) / PATCH) * PATCH, target
    return max(nw, PATCH), max(nh, PATCH)  # a sliver of an image still gets one patch (the official code fails)


def preprocess_one(img: np.ndarray, mode: str = "crop", target: int = TARGET):
    """-> (model-input image [H', W', 3] float32 in [0, 1], offset_xy, scale_xy) for one RGB image."""
    out, offset, scale = preprocess_u8(img, mode, target)
    return out.astype(np.float32) / np.float32(255.0), offset, scale


def preprocess_u8(img: np.ndarray, mode: str = "crop", target: int = TARGET):
    """-> (model-input image [H', W', 3] uint8, offset_xy, scale_xy) for one RGB image (uint8; uint16 and
    [0, 1] float images are rounded to uint8 first: the official resize works on 8-bit images)."""
    img = to_u8(img)
    h, w = img.shape[:2]
    check_mode(mode)
    if mode == "square":
        return _square(img, target)
    nw, nh = resized_size(h, w, mode, target)
    out, offset = resize(img, nw, nh), (0.0, 0.0)
    if mode == "crop" and nh > target:
        start = (nh - target) // 2
        out, offset = out[start:start + target], (0.0, -float(start))
    if mode == "pad":
        top, left = (target - nh) // 2, (target - nw) // 2
        out, offset = pad_white(out, target, target, top, left), (float(left), float(top))
    return out, offset, (w / nw, h / nh)


def _square(img: np.ndarray, target: int):
    """Black padding to the long side's square, centred, then one resize to target×target: the input
    pixel x holds the original x / s + offset, s = long side / target, offset = padding / s."""
    h, w = img.shape[:2]
    side = max(h, w)
    top, left = (side - h) // 2, (side - w) // 2
    sq = np.zeros((side, side, 3), np.uint8)
    sq[top:top + h, left:left + w] = img
    s = side / target
    return resize(sq, target, target), (left / s, top / s), (s, s)


def pad_white(img: np.ndarray, H: int, W: int, top: int, left: int) -> np.ndarray:
    out = np.full((H, W, 3), WHITE, np.uint8)
    out[top:top + img.shape[0], left:left + img.shape[1]] = img
    return out


def to_model_input(img_u8: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 -> [3, H, W] float32 in [0, 1], as the official ToTensor (÷ 255 in float32)."""
    return img_u8.transpose(2, 0, 1).astype(np.float32) / np.float32(255.0)


def padded_to(out: np.ndarray, frame: Frame, H: int, W: int) -> tuple[np.ndarray, Frame]:
    """A model input padded with white to H×W, centred (mixed sizes in one batch), and its frame."""
    top, left = (H - out.shape[0]) // 2, (W - out.shape[1]) // 2
    ox, oy = frame.offset_xy
    return pad_white(out, H, W, top, left), dataclasses.replace(frame, offset_xy=(ox + left, oy + top))


def stack(images: list[np.ndarray], names: list[str], sources: list[str], mode: str = "crop",
          target: int = TARGET):
    """Preprocess decoded images and stack -> (images [S, 3, H, W] float32 in [0, 1], frames), as `load_images`."""
    outs, frames = [], []
    for img, name, src in zip(images, names, sources):
        out, off, scale = preprocess_u8(img, mode, target)
        outs.append(out)
        frames.append(Frame(name, src, img.shape[:2], off, scale))
    H, W = max(o.shape[0] for o in outs), max(o.shape[1] for o in outs)
    padded = [padded_to(o, f, H, W) for o, f in zip(outs, frames)]
    return np.stack([to_model_input(o) for o, _ in padded]), [f for _, f in padded]


def intrinsics_to_original(K: np.ndarray, frame: Frame) -> np.ndarray:
    """Model-input intrinsics [3, 3] -> intrinsics of the original image (x_orig = (x − off)·scale)."""
    sx, sy = frame.scale_xy
    ox, oy = frame.offset_xy
    out = np.array(K, np.float64).copy()
    out[0, 0], out[0, 2] = K[0, 0] * sx, (K[0, 2] - ox) * sx
    out[1, 1], out[1, 2] = K[1, 1] * sy, (K[1, 2] - oy) * sy
    return out


def intrinsics_to_model(K: np.ndarray, frame: Frame) -> np.ndarray:
    """The inverse of `intrinsics_to_original`: original-size intrinsics (known ones) -> model-input ones."""
    sx, sy = frame.scale_xy
    ox, oy = frame.offset_xy
    out = np.array(K, np.float64).copy()
    out[0, 0], out[0, 2] = K[0, 0] / sx, K[0, 2] / sx + ox
    out[1, 1], out[1, 2] = K[1, 1] / sy, K[1, 2] / sy + oy
    return out


def load_images(paths, mode: str = "crop", size: int = TARGET, *, fps: float = 1.0, progress: bool = False):
    """Files, folders or videos -> (images [S, 3, H, W] float32 in [0, 1], frames) in a deterministic order,
    preprocessed as the official `load_and_preprocess_images` (mode crop|pad) or
    `load_and_preprocess_images_square` (mode square) at width / long side `size`, bit for bit.

    Folders are read sorted by file name; videos are sampled at `fps`; non-image files in folders are
    skipped with a warning; any unreadable image is an InputError naming it. frames[i] maps model-input
    pixels back to the original image (`Frame`). Host memory holds one original image at a time.
    """
    outs, frames = zip(*_preprocessed(paths, mode, size, fps, progress))
    H, W = max(o.shape[0] for o in outs), max(o.shape[1] for o in outs)
    images, padded = np.empty((len(outs), 3, H, W), np.float32), []
    for i, (o, f) in enumerate(zip(outs, frames)):
        o, f = padded_to(o, f, H, W)
        images[i] = to_model_input(o)
        padded.append(f)
    return images, _uniquely_named(padded)


def load_images_to(paths, path: str, mode: str = "crop", size: int = TARGET, *, fps: float = 1.0,
                   progress: bool = False):
    """`load_images` for any number of images: -> (a DiskArray [S, 3, H, W] at `path`, frames).

    Each image is preprocessed as it is decoded and parked in a scratch file beside `path`; a second
    pass pads mixed sizes as `load_images` does. Host memory holds one image at a time.
    """
    prepared = _preprocessed(paths, mode, size, fps, progress)  # lists the inputs before the scratch folder exists
    scratch = path + ".parts"
    os.makedirs(scratch, exist_ok=True)
    try:
        parts, sizes = [], []
        for i, (out, frame) in enumerate(prepared):
            np.save(os.path.join(scratch, f"{i}.npy"), out)
            parts.append(frame), sizes.append(out.shape[:2])
        H, W = max(h for h, _ in sizes), max(w for _, w in sizes)
        disk = DiskArray.create(path, (len(parts), 3, H, W), np.float32)
        frames = []
        for i, frame in enumerate(parts):
            out, frame = padded_to(np.load(os.path.join(scratch, f"{i}.npy")), frame, H, W)
            disk.write(i, to_model_input(out)[None])
            frames.append(frame)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return disk, _uniquely_named(frames)


def _preprocessed(paths, mode: str, size: int, fps: float, progress: bool):
    """Yields (model input [H, W, 3] uint8, frame) of every input as it is decoded (names not yet unique).
    The arguments are checked, and the inputs listed, before the first image is decoded."""
    check_mode(mode)
    if not isinstance(size, (int, np.integer)) or size < PATCH:
        raise ValueError(f"size must be a whole number of pixels ≥ {PATCH}, got {size!r}")
    decoded = _decoded(paths, fps, progress)

    def items():
        for img, name, src in decoded:
            out, off, scale = preprocess_u8(img, mode, int(size))
            yield out, Frame(name, src, img.shape[:2], off, scale)

    return items()


def _uniquely_named(frames) -> list[Frame]:
    unique = unique_names([f.name for f in frames], [f.source for f in frames])
    return [dataclasses.replace(f, name=n) for f, n in zip(frames, unique)]


def _decoded(paths, fps: float, progress: bool):
    """(RGB image as decoded, name, source) of every input image and sampled video frame, in order (the
    inputs are listed now, before anything is written beside them)."""
    files, _ = list_inputs(paths)

    def frames():
        for f in tqdm(files, desc="loading", unit="file", disable=not progress, leave=False):
            if f.lower().endswith(VIDEO_EXTS):
                for name, img in video_frames(f, fps):
                    yield img, name, f
            else:
                yield decode_image(f), os.path.basename(f), f

    return frames()


def unique_names(names: list[str], sources: list[str]) -> list[str]:
    """Output names that never collide: a name shared by several inputs (two folders holding img0.jpg)
    is prefixed by as many of its source's parent folders as tell them apart (fern_images_img0.jpg);
    the same file given twice gets _2, _3, ...; unique names stay as they are."""
    out = list(names)
    groups: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        groups.setdefault(n, []).append(i)
    for name, idx in groups.items():
        if len(idx) == 1:
            continue
        parts = [os.path.normpath(os.path.abspath(sources[i])).split(os.sep)[:-1] for i in idx]
        cand = [name] * len(idx)  # no folder tells them apart: numbered below
        for k in range(1, max(map(len, parts))):
            if len({tuple(p[-k:]) for p in parts}) == len(parts):
                cand = ["_".join([*p[-k:], name]) for p in parts]
                break
        for j, i in enumerate(idx):
            out[i] = cand[j]
    taken: set[str] = set()
    for i, n in enumerate(out):  # what no folder tells apart: the same file twice
        stem, ext = os.path.splitext(n)
        k, cand = 1, n
        while cand in taken:
            k += 1
            cand = f"{stem}_{k}{ext}"
        taken.add(cand)
        out[i] = cand
    return out
