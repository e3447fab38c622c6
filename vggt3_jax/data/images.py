"""Image loading with Pillow (as the official VGGT loader decodes them), video frames with OpenCV.

Every loader error is an `InputError` naming the file and what was expected. Preprocessing keeps,
per image, the map from model-input pixels back to the original image, so exports (intrinsics,
COLMAP) can be given at the original resolution.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import struct
import warnings

import cv2
import numpy as np
from PIL import Image

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".webp", ".tif", ".tiff", ".bmp")
VIDEO_EXTS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")
MAX_SIDE = 16384  # larger images are refused (a 16k×16k photo is already 3 GB as float32 RGB)
# Pillow's own decompression-bomb threshold (2 × its MAX_IMAGE_PIXELS default), made ours: a setting of
# Image.MAX_IMAGE_PIXELS elsewhere in the process neither lifts it nor changes our message
MAX_PIXELS = 178_956_970
# the Pillow decoders a file may reach, by its extension (not every format Pillow knows: a .bmp that is
# really a PSD or an ICNS is refused, not handed to a rarely used decoder)
PIL_FORMATS = {".jpg": ("JPEG", "MPO"), ".jpeg": ("JPEG", "MPO"), ".png": ("PNG",), ".webp": ("WEBP",),
               ".tif": ("TIFF",), ".tiff": ("TIFF",), ".bmp": ("BMP", "DIB")}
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
                        (b"PK\x03\x04", "a zip archive"), (b"RIFF", "a RIFF (WebP/AVI)"), (b"II*\0", "a TIFF"),
                        (b"MM\0*", "a TIFF"), (b"BM", "a BMP")):
        if head.startswith(magic):
            return kind + " file"
    if all(32 <= c < 127 or c in (9, 10, 13) for c in head[:64]):
        return "text"
    return "unrecognised binary data"


def _check_complete(path: str):
    """The file is what its name says (magic bytes), and complete: JPEG and PNG carry an end marker that a
    truncated file lacks (decoders may quietly decode a part)."""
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
        return img.astype(np.float32) / np.float32(255.0)  # ToTensor's ÷ 255 in float32: k/255 exactly
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    return np.clip(img.astype(np.float32), 0.0, 1.0)


def to_u8(img: np.ndarray) -> np.ndarray:
    """uint8 RGB of an 8/16-bit or [0, 1] float image (the official resize works on 8-bit images)."""
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return ((img.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)  # round(v / 257)
    return np.round(np.clip(np.asarray(img, np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)


# EXIF orientation -> the Pillow transpose that shows the image upright (Pillow's own table)
_ORIENT = {2: Image.Transpose.FLIP_LEFT_RIGHT, 3: Image.Transpose.ROTATE_180, 4: Image.Transpose.FLIP_TOP_BOTTOM,
           5: Image.Transpose.TRANSPOSE, 6: Image.Transpose.ROTATE_270, 7: Image.Transpose.TRANSVERSE,
           8: Image.Transpose.ROTATE_90}
_HIGH_DEPTH = ("I;16", "I;16L", "I;16B", "I;16N", "I")  # 16-bit gray: Pillow's convert("RGB") would clip it to 255


def _orientation(im: Image.Image) -> int:
    try:
        return int(im.getexif().get(0x0112, 1))
    except Exception:  # a damaged EXIF block: shown as stored, as viewers do
        return 1


def needs_reorienting(path: str) -> bool:
    """The file's EXIF orientation turns or flips it: its stored pixels are not what the model saw."""
    with _open(path) as im:
        return _orientation(im) in _ORIENT


_DECODE_ERRORS = (OSError, SyntaxError, ValueError, EOFError, struct.error, IndexError, KeyError, TypeError,
                  ZeroDivisionError)


def _too_large(path: str, pixels: str) -> InputError:
    return InputError(f"{path}: {pixels}; expected at most {MAX_SIDE} pixels per side and {MAX_PIXELS:,} in all "
                      "(resize it first)")


def _open(path: str) -> Image.Image:
    """Pillow's lazy open: the header only, so the size is checked against our limits before any decoding
    (a 1 MB PNG can inflate to gigabytes); one-line errors."""
    formats = PIL_FORMATS.get(os.path.splitext(path)[1].lower())
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # MAX_PIXELS is our limit
            im = Image.open(path, formats=formats)
    except Image.DecompressionBombError as e:  # Pillow's own limit, where this process lowered it below ours
        count = re.search(r"\((\d+) pixels\)", str(e))
        n = int(count[1]) if count else 0
        if n > MAX_PIXELS:
            raise _too_large(path, f"{n:,} pixels") from None
        raise InputError(f"{path}: {n:,} pixels, more than this process's Pillow decodes (PIL.Image.MAX_IMAGE_PIXELS "
                         f"= {Image.MAX_IMAGE_PIXELS}); expected a smaller image (resize it first)") from None
    except _DECODE_ERRORS:
        with open(path, "rb") as f:
            head = f.read(16)
        kind = "/".join(formats[:1]) if formats else "supported"
        raise InputError(f"{path}: not a readable {kind} image (it holds {_what(head)}); expected one of "
                         f"{', '.join(IMAGE_EXTS)}") from None
    w, h = im.size
    if max(h, w) > MAX_SIDE or w * h > MAX_PIXELS:
        im.close()
        raise _too_large(path, f"{w}×{h} pixels")
    return im


def _rgb(im: Image.Image) -> np.ndarray:
    """[H, W, 3] of a decoded image as the official loader makes it: alpha composited on white, then
    RGB (uint8); 16-bit gray stays 16-bit (uint16) and float images float."""
    if im.mode in _HIGH_DEPTH or im.mode == "F":
        g = np.asarray(im)
        g = np.clip(g, 0, 65535).astype(np.uint16) if im.mode != "F" else np.clip(g, 0.0, 1.0).astype(np.float32)
        return np.repeat(g[..., None], 3, axis=-1)
    if im.mode in ("LA", "La", "PA", "RGBa") or (im.mode == "P" and "transparency" in im.info):
        im = im.convert("RGBA")  # every kind of alpha is composited, not only RGBA's
    if im.mode == "RGBA":
        im = Image.alpha_composite(Image.new("RGBA", im.size, (255, 255, 255, 255)), im)
    return np.asarray(im.convert("RGB"))


def decode_image(path: str) -> np.ndarray:
    """RGB [H, W, 3] as Pillow decodes it (uint8; uint16 / float32 for 16-bit gray / float files): EXIF
    orientation applied, gray -> RGB, alpha on white. The official loader's decoding, bit for bit,
    except that it ignores EXIF orientation (a phone's portrait photo would reach the model sideways)."""
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file; expected an image")
    _check_complete(path)
    with _open(path) as im:
        try:
            im.load()
            orient = _orientation(im)
            out = _rgb(im.transpose(_ORIENT[orient]) if orient in _ORIENT else im)
        except _DECODE_ERRORS as e:  # what Pillow's decoders raise on damaged data
            raise InputError(f"{path}: not a readable image (decoding failed: {e}); expected a complete, "
                             "undamaged image file") from None
    return np.ascontiguousarray(out)


def read_image(path: str) -> np.ndarray:
    """RGB float32 [H, W, 3] in [0, 1] of `decode_image` (uint8 values: k/255 exactly)."""
    return _to_unit(decode_image(path))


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
    """Frames sampled at `fps` frames per second of video time: [(name, RGB float32)] (`video_frames`).

    Every frame at once, full size, in float32 (a convenience for short clips; nothing in the package
    calls it): iterate `video_frames` to hold one, as the loaders do."""
    return [(name, _to_unit(rgb)) for name, rgb in video_frames(path, fps)]


def video_frames(path: str, fps: float = 1.0):
    """Yields (name, RGB uint8 [H, W, 3]) of the frames sampled at `fps` frames per second of video time.

    By timestamp: the first frame of every 1/fps interval, so a 5 fps video gives 2 frames per second
    for fps=2 (not every 2nd or 3rd frame), and every frame when fps ≥ the video's rate. One frame is
    held at a time."""
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number of frames per second, got {fps!r}")
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise InputError(f"{path}: not a readable video; expected a video OpenCV can decode")
    video_fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    i, last = 0, -1
    stem = os.path.splitext(os.path.basename(path))[0]
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            bucket = math.floor(i / video_fps * fps + 1e-9)  # the 1/fps interval frame i's timestamp falls in
            if bucket > last:
                yield f"{stem}_{i:06d}.png", np.ascontiguousarray(bgr[..., ::-1])
                last = bucket
            i += 1
    finally:
        cap.release()
    if last < 0:
        raise InputError(f"{path}: no frames could be decoded; expected a non-empty video")
