"""Image and video loading with OpenCV, and the official VGGT preprocessing (crop / pad to 518).

Every loader error is an `InputError` naming the file and what was expected. Preprocessing keeps,
per image, the map from model-input pixels back to the original image, so exports (intrinsics,
COLMAP) can be given at the original resolution.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings

import cv2
import numpy as np

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".webp", ".tif", ".tiff", ".bmp")
VIDEO_EXTS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")
MAX_SIDE = 16384  # larger images are refused (a 16k×16k photo is already 3 GB as float32 RGB)
TARGET = 518


class InputError(ValueError):
    """Bad user input: the message names the culprit and what was expected."""


@dataclasses.dataclass(frozen=True)
class Frame:
    """Where one model-input image came from: x_orig = (x_in − offset_x)·scale_x (same for y)."""

    name: str  # file name (video frames: <video>_<frame index>.png)
    source: str  # path of the file it came from
    orig_hw: tuple[int, int]
    offset_xy: tuple[float, float]  # padding (>0) or crop (<0) offset in model-input pixels
    scale_xy: tuple[float, float]  # original pixels per model-input pixel


_MAGIC = {".jpg": (b"\xff\xd8\xff", "JPEG"), ".jpeg": (b"\xff\xd8\xff", "JPEG"), ".png": (b"\x89PNG\r\n\x1a\n", "PNG")}


def _what(head: bytes) -> str:
    """A few words on what a file that is not the image its name says actually holds."""
    if not head:
        return "an empty file"
    for magic, kind in ((b"\xff\xd8\xff", "a JPEG"), (b"\x89PNG", "a PNG"), (b"GIF8", "a GIF"), (b"%PDF", "a PDF"),
                        (b"PK\x03\x04", "a zip archive"), (b"RIFF", "a RIFF (WebP/AVI) file")):
        if head.startswith(magic):
            return kind + " file"
    if all(32 <= c < 127 or c in (9, 10, 13) for c in head[:64]):
        return "text"
    return "unrecognised binary data"


def _check_complete(path: str):
    """The file is what its name says (magic bytes), and complete: JPEG and PNG carry an end marker that a
    truncated file lacks (OpenCV would decode a part)."""
    ext = os.path.splitext(path)[1].lower()
    with open(path, "rb") as f:
        head = f.read(16)
        magic, kind = _MAGIC.get(ext, (None, None))
        if magic is not None and not head.startswith(magic):
            raise InputError(f"{path}: not a {kind} file (it holds {_what(head)}); expected a {kind} image")
        f.seek(0, 2)
        size = f.tell()
        f.seek(max(0, size - 32))
        tail = f.read()
    if ext in (".jpg", ".jpeg") and b"\xff\xd9" not in tail:
        raise InputError(f"{path}: truncated JPEG (no end-of-image marker); expected a complete image file")
    if ext == ".png" and b"IEND" not in tail:
        raise InputError(f"{path}: truncated PNG (no IEND chunk); expected a complete image file")


def _to_unit(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    return np.clip(img.astype(np.float32), 0.0, 1.0)


def _oriented_like(raw: np.ndarray, oriented_hw: tuple, reference: np.ndarray) -> np.ndarray:
    """Apply to `raw` the EXIF transform OpenCV applied to `reference` (one of the 8 flips/rotations)."""
    for k in range(4):
        for flip in (False, True):
            cand = np.rot90(raw[:, ::-1] if flip else raw, k)
            if cand.shape[:2] == oriented_hw and np.array_equal(cand[..., :3], reference):
                return np.ascontiguousarray(cand)
    return raw


def read_image(path: str) -> np.ndarray:
    """RGB float32 [H, W, 3] in [0, 1]: EXIF orientation applied, 8/16-bit, gray -> RGB, alpha on white."""
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file; expected an image")
    _check_complete(path)
    color = cv2.imread(path, cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)  # applies the EXIF orientation
    if color is None:
        raise InputError(f"{path}: not a readable image; expected one of {', '.join(IMAGE_EXTS)}")
    h, w = color.shape[:2]
    if max(h, w) > MAX_SIDE:
        raise InputError(f"{path}: {w}×{h} pixels; expected at most {MAX_SIDE} pixels per side (resize it first)")
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    rgb = _to_unit(color[..., ::-1])
    if raw is not None and raw.ndim == 3 and raw.shape[2] == 4:
        raw = _oriented_like(raw, (h, w), color)
        if raw.shape[:2] == (h, w):
            alpha = _to_unit(raw[..., 3:4])
            rgb = rgb * alpha + (1.0 - alpha)  # composite on white, as the official loader
    return np.ascontiguousarray(rgb)


def list_inputs(paths) -> tuple[list[str], list[str]]:
    """Image/video files from files and folders (folders: sorted by name, not recursive) and skipped files."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    files, skipped = [], []
    for p in map(os.fspath, paths):
        if os.path.isdir(p):
            entries = sorted(e for e in os.listdir(p) if not e.startswith("."))
            if not entries:
                raise InputError(f"{p}: the folder is empty; expected images ({', '.join(IMAGE_EXTS)}) or a video")
            for e in entries:
                full = os.path.join(p, e)
                if os.path.isfile(full) and e.lower().endswith(IMAGE_EXTS + VIDEO_EXTS):
                    files.append(full)
                else:  # other files, and subfolders (folders are not read recursively)
                    skipped.append(full + (os.sep if os.path.isdir(full) else ""))
        elif os.path.isfile(p):
            if not p.lower().endswith(IMAGE_EXTS + VIDEO_EXTS):
                raise InputError(f"{p}: not an image or video file; expected one of "
                                 f"{', '.join(IMAGE_EXTS + VIDEO_EXTS)}")
            files.append(p)
        else:
            raise InputError(f"{p}: no such file or folder; expected images, a folder of images or a video")
    if not files:
        where = ", ".join(map(os.fspath, paths))
        raise InputError(f"{where}: no images found; expected files ending in {', '.join(IMAGE_EXTS)} "
                         f"or a video ({', '.join(VIDEO_EXTS)})")
    if skipped:
        subdirs = [x for x in skipped if x.endswith(os.sep)]
        others = [x for x in skipped if not x.endswith(os.sep)]
        if others:
            warnings.warn(f"skipping {len(others)} file(s) that are not images: {', '.join(others)}", stacklevel=2)
        if subdirs:
            warnings.warn(f"skipping {len(subdirs)} subfolder(s) (folders are not read recursively; name them "
                          f"as inputs to include them): {', '.join(subdirs)}", stacklevel=2)
    return files, skipped


def read_video(path: str, fps: float = 1.0) -> list[tuple[str, np.ndarray]]:
    """Frames sampled at `fps` frames per second of video time: [(name, RGB float32)].

    By timestamp: the first frame of every 1/fps interval, so a 5 fps video gives 2 frames per second
    for fps=2 (not every 2nd or 3rd frame), and every frame when fps ≥ the video's rate."""
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number of frames per second, got {fps!r}")
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise InputError(f"{path}: not a readable video; expected a video OpenCV can decode")
    video_fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    frames, i, last = [], 0, -1
    stem = os.path.splitext(os.path.basename(path))[0]
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        bucket = math.floor(i / video_fps * fps + 1e-9)  # the 1/fps interval frame i's timestamp falls in
        if bucket > last:
            frames.append((f"{stem}_{i:06d}.png", _to_unit(bgr[..., ::-1].copy())))
            last = bucket
        i += 1
    cap.release()
    if not frames:
        raise InputError(f"{path}: no frames could be decoded; expected a non-empty video")
    return frames
