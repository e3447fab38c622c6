"""The official VGGT preprocessing (`load_and_preprocess_images`), with OpenCV instead of PIL.

crop: width 518, height round(h·518/w / 14)·14 (Python's banker's rounding), centre-crop rows beyond 518.
pad:  long side 518, the other round(·/14)·14, padded to 518×518 with white.
Mixed sizes are padded to the largest H and W with white, centred, as the official loader does.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from vggt3_jax.data.images import TARGET, VIDEO_EXTS, Frame, list_inputs, read_image, read_video
from vggt3_jax.io.store import DiskArray

PATCH = 14


def resize(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """The official PIL-bicubic resize, approximated with OpenCV.

    PIL's bicubic widens its kernel when downscaling (antialiasing); OpenCV's INTER_CUBIC does not and
    aliases. INTER_AREA is the closest OpenCV filter for downscaling (mean |Δ| 0.5–1.1/255 against PIL
    on the shared test photos, against 1.6–3.0/255 for INTER_CUBIC); upscaling uses INTER_CUBIC.
    """
    ih, iw = img.shape[:2]
    interp = cv2.INTER_AREA if (w < iw or h < ih) else cv2.INTER_CUBIC
    return np.clip(cv2.resize(img, (w, h), interpolation=interp), 0.0, 1.0)


def preprocess_one(img: np.ndarray, mode: str = "crop", target: int = TARGET):
    """-> (model-input image [H', W', 3], offset_xy, scale_xy) for one RGB float image."""
    h, w = img.shape[:2]
    if mode == "crop":
        nw, nh = target, round(h * (target / w) / PATCH) * PATCH
    elif mode == "pad":
        if w >= h:
            nw, nh = target, round(h * (target / w) / PATCH) * PATCH
        else:
            nw, nh = round(w * (target / h) / PATCH) * PATCH, target
    else:
        raise ValueError(f"mode must be 'crop' or 'pad', got {mode!r}")
    nw, nh = max(nw, PATCH), max(nh, PATCH)
    out = resize(img, nw, nh)
    scale = (w / nw, h / nh)
    offset = [0.0, 0.0]
    if mode == "crop" and nh > target:
        start = (nh - target) // 2
        out, offset[1] = out[start:start + target], -float(start)
    if mode == "pad":
        top, left = (target - nh) // 2, (target - nw) // 2
        out = _pad_white(out, target, target, top, left)
        offset = [float(left), float(top)]
    return out, tuple(offset), scale


def _pad_white(img, H, W, top, left):
    out = np.ones((H, W, 3), np.float32)
    out[top:top + img.shape[0], left:left + img.shape[1]] = img
    return out


def stack(images: list[np.ndarray], names: list[str], sources: list[str], mode: str = "crop",
          target: int = TARGET):
    """Preprocess and stack -> (images [S, 3, H, W] float32 in [0, 1], frames)."""
    outs, frames = [], []
    for img, name, src in zip(images, names, sources):
        out, off, scale = preprocess_one(img, mode, target)
        outs.append(out)
        frames.append(Frame(name, src, img.shape[:2], off, scale))
    H, W = max(o.shape[0] for o in outs), max(o.shape[1] for o in outs)
    if any(o.shape[:2] != (H, W) for o in outs):
        for i, o in enumerate(outs):  # mixed sizes: pad to the largest with white, centred
            top, left = (H - o.shape[0]) // 2, (W - o.shape[1]) // 2
            outs[i] = _pad_white(o, H, W, top, left)
            f = frames[i]
            frames[i] = Frame(f.name, f.source, f.orig_hw, (f.offset_xy[0] + left, f.offset_xy[1] + top), f.scale_xy)
    return np.stack([o.transpose(2, 0, 1) for o in outs]).astype(np.float32), frames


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


def load_images(paths, mode: str = "crop", fps: float = 1.0, target: int = TARGET, progress: bool = False):
    """Files, folders or videos -> (images [S, 3, H, W] float32 in [0, 1], frames) in a deterministic order.

    Folders are read sorted by file name; videos are sampled at `fps`; non-image files in folders are
    skipped with a warning; any unreadable image is an InputError naming it.
    """
    images, names, sources = [], [], []
    for img, name, src in _decoded(paths, fps, progress):
        images.append(img), names.append(name), sources.append(src)
    return stack(images, unique_names(names, sources), sources, mode, target)


def load_images_to(paths, path: str, mode: str = "crop", fps: float = 1.0, target: int = TARGET,
                   progress: bool = False):
    """`load_images` for any number of images: -> (a DiskArray [S, 3, H, W] at `path`, frames).

    Each image is preprocessed as it is decoded and parked in a scratch file beside `path`; a second
    pass pads mixed sizes as `stack` does. Host memory holds one image at a time.
    """

    decoded = _decoded(paths, fps, progress)
    scratch = path + ".parts"
    os.makedirs(scratch, exist_ok=True)
    try:
        frames, names, sources = [], [], []
        for i, (img, name, src) in enumerate(decoded):
            out, off, scale = preprocess_one(img, mode, target)
            np.save(os.path.join(scratch, f"{i}.npy"), out)
            frames.append(Frame(name, src, img.shape[:2], off, scale)), names.append(name), sources.append(src)
        hw = [np.load(os.path.join(scratch, f"{i}.npy"), mmap_mode="r").shape[:2] for i in range(len(frames))]
        H, W = max(h for h, _ in hw), max(w for _, w in hw)
        disk = DiskArray.create(path, (len(frames), 3, H, W), np.float32)
        for i, (f, (h, w), name) in enumerate(zip(frames, hw, unique_names(names, sources))):
            top, left = (H - h) // 2, (W - w) // 2
            img = _pad_white(np.load(os.path.join(scratch, f"{i}.npy")), H, W, top, left)
            disk.write(i, img.transpose(2, 0, 1)[None])
            frames[i] = Frame(name, f.source, f.orig_hw, (f.offset_xy[0] + left, f.offset_xy[1] + top), f.scale_xy)
    finally:
        import shutil

        shutil.rmtree(scratch, ignore_errors=True)
    return disk, frames


def _decoded(paths, fps: float, progress: bool):
    """(RGB float image, name, source) of every input image and sampled video frame, in order (the
    inputs are listed now, before anything is written beside them)."""
    from tqdm import tqdm

    files, _ = list_inputs(paths)

    def frames():
        for f in tqdm(files, desc="loading", unit="file", disable=not progress, leave=False):
            if f.lower().endswith(VIDEO_EXTS):
                for name, img in read_video(f, fps):
                    yield img, name, f
            else:
                yield read_image(f), os.path.basename(f), f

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
