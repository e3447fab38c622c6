"""The posed-scene format (evaluation and training data), its loader and writer.

A scene is a folder:

    scene.json          {"format": "vggt3-scene", "version": 1, "depth_unit": "m" | "scene",
                         "image_size": [H, W] (optional: read from view 0's image when absent),
                         "views": [{"image": "images/000.png", "depth": "depth/000.npy" | null,
                                    "mask": "masks/000.png" | null, "K": 3×3, "cam_from_world": 3×4}, ...]}
    images/             RGB images (any format read_image reads)
    depth/              z-depth per pixel: float32 .npy in depth_unit, or 16-bit .png with "depth_scale"
                        (depth = value × depth_scale) in the view entry; 0 / non-finite = invalid
    masks/              optional 8-bit PNG, non-zero = valid pixel

Intrinsics K are for the stored image size; extrinsics are camera-from-world [R|t], OpenCV axes
(x right, y down, z forward). The loader checks every file and value and names what is wrong.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings

import cv2
import numpy as np
from PIL import Image

from vggt3_jax.data.images import InputError, read_image
from vggt3_jax.io.atomic import staged_dir, write_json
from vggt3_jax.io.npy import load_npy

FORMAT, VERSION = "vggt3-scene", 1


@dataclasses.dataclass
class SceneData:
    names: list
    images: np.ndarray  # [S, H, W, 3] float32 in [0, 1]
    depth: np.ndarray | None  # [S, H, W] float32, 0 where invalid
    K: np.ndarray  # [S, 3, 3]
    extrinsic: np.ndarray  # [S, 3, 4] camera-from-world
    depth_unit: str = "m"
    masks: np.ndarray | None = None  # [S, H, W] bool

    @property
    def valid(self) -> np.ndarray:
        """Pixels with ground-truth depth (and inside the mask)."""
        if self.depth is None:
            v = np.ones(self.images.shape[:3], bool)
        else:
            v = np.isfinite(self.depth) & (self.depth > 0)
        return v & self.masks if self.masks is not None else v

    def subset(self, idx) -> SceneData:
        idx = list(idx)
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        return SceneData([self.names[i] for i in idx], self.images[idx], pick(self.depth), self.K[idx],
                         self.extrinsic[idx], self.depth_unit, pick(self.masks))


def _matrix(v, shape, where):
    a = np.asarray(v, np.float64)
    if a.shape != shape or not np.isfinite(a).all():
        raise InputError(f"{where}: expected a finite {shape[0]}×{shape[1]} matrix, got {np.shape(v)}")
    return a


def _read_depth(path: str, entry: dict, hw, where: str) -> np.ndarray:
    if not os.path.isfile(path):
        raise InputError(f"{path}: depth file missing ({where})")
    if path.endswith(".npy"):
        d = load_npy(path).astype(np.float32)
    else:
        raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
            raise InputError(f"{path}: expected a single-channel 16-bit PNG depth map")
        if "depth_scale" not in entry:
            raise InputError(f"{where}: a 16-bit PNG depth needs 'depth_scale' (depth = value × depth_scale)")
        d = raw.astype(np.float32) * float(entry["depth_scale"])
    if d.shape != tuple(hw):
        raise InputError(f"{path}: depth is {d.shape[1]}×{d.shape[0]}, the image is {hw[1]}×{hw[0]}")
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def load_scene(folder: str) -> SceneData:
    """Every view of a scene folder in memory (checked file by file; see the module docstring)."""
    return open_scene(folder).load()


class SceneIndex:
    """A scene folder opened without reading its images: names, cameras and what each view has are
    checked at once; `view(i)` reads one view's image, depth and mask (training reads only the views
    it draws, so a process decodes only its share of a batch)."""

    def __init__(self, folder: str):
        meta_path = os.path.join(folder, "scene.json")
        if not os.path.isfile(meta_path):
            raise InputError(f"{folder}: no scene.json; expected a scene folder (see vggt3_jax/data/scenes.py)")
        try:
            with open(meta_path) as f:
                meta = json.load(f)
        except json.JSONDecodeError as e:
            raise InputError(f"{meta_path}: not valid JSON ({e})") from None
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise InputError(f"{meta_path}: expected format {FORMAT!r} version {VERSION}")
        self.folder, self.meta_path, self.entries = folder, meta_path, meta.get("views") or []
        if not self.entries:
            raise InputError(f"{meta_path}: no views")
        where = [f"{meta_path} view {i}" for i in range(len(self.entries))]
        self.names = [os.path.basename(v["image"]) for v in self.entries]
        self.K = np.stack([_matrix(v.get("K"), (3, 3), f"{w} K") for v, w in zip(self.entries, where)])
        self.extrinsic = np.stack([_matrix(v.get("cam_from_world"), (3, 4), f"{w} cam_from_world")
                                   for v, w in zip(self.entries, where)])
        self.depth_unit = meta.get("depth_unit", "m")
        for what in ("depth", "mask"):
            n = sum(bool(v.get(what)) for v in self.entries)
            if n and n != len(self.entries):
                raise InputError(f"{meta_path}: {n} of {len(self.entries)} views have a {what}; give all or none")
        self.has_depth, self.has_mask = bool(self.entries[0].get("depth")), bool(self.entries[0].get("mask"))
        hw = meta.get("image_size")
        if hw is not None and (len(hw) != 2 or not all(isinstance(x, int) and x > 0 for x in hw)):
            raise InputError(f"{meta_path}: image_size must be [height, width] in pixels, got {hw}")
        # the size from scene.json (opening a scene reads no image), else from view 0
        self.hw = tuple(hw) if hw is not None else read_image(os.path.join(folder, self.entries[0]["image"])).shape[:2]

    def __len__(self) -> int:
        return len(self.entries)

    def view(self, i: int, depth: bool = True):
        """(image [H, W, 3] float32, depth [H, W] or None, mask [H, W] bool or None) of view i (depth
        None without depth maps, or when not asked for: a scene trained on its cameras alone)."""
        v, where = self.entries[i], f"{self.meta_path} view {i}"
        path = os.path.join(self.folder, v["image"])
        img = read_image(path)
        if img.shape[:2] != tuple(self.hw):
            raise InputError(f"{where}: image {img.shape[1]}×{img.shape[0]} differs from view 0's size")
        if not np.isfinite(img).all():  # a float image (TIFF 'F') can hold NaN: every loss would be NaN
            raise InputError(f"{path}: the image has non-finite pixels (NaN or inf); expected finite values ({where})")
        depth = self.depth(i) if depth and self.has_depth else None
        mask = None
        if self.has_mask:
            m = cv2.imread(os.path.join(self.folder, v["mask"]), cv2.IMREAD_GRAYSCALE)
            if m is None or m.shape != tuple(self.hw):
                raise InputError(f"{where}: mask {v['mask']} missing or not the image's size")
            mask = m > 0
        return img, depth, mask

    def depth(self, i: int) -> np.ndarray:
        """View i's depth map [H, W] float32, 0 where invalid (the scene must have depth maps)."""
        v = self.entries[i]
        return _read_depth(os.path.join(self.folder, v["depth"]), v, self.hw, f"{self.meta_path} view {i}")

    def first_with_depth(self, min_pixels: int = 0) -> int | None:
        """The first view whose depth map has more than `min_pixels` valid pixels (None: no such view).
        Depth maps are read one at a time until one has: a sound scene costs one file."""
        if not self.has_depth:
            return None
        return next((i for i in range(len(self)) if np.count_nonzero(self.depth(i)) > min_pixels), None)

    def float_images(self) -> list[int]:
        """Views whose image file stores floats (Pillow mode F), the only kind that can hold NaN or inf:
        found from the files' headers (nothing is decoded)."""
        out = []
        for i, v in enumerate(self.entries):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                    with Image.open(os.path.join(self.folder, v["image"])) as im:
                        out += [i] if im.mode == "F" else []
            except (OSError, SyntaxError, ValueError, Image.DecompressionBombError):
                continue  # unreadable: read_image names it when the view is read
        return out

    def load(self, depth: bool = True) -> SceneData:
        views = [self.view(i, depth) for i in range(len(self))]
        stack = lambda j: np.stack([v[j] for v in views]) if views[0][j] is not None else None  # noqa: E731
        return SceneData(self.names, stack(0), stack(1), self.K, self.extrinsic, self.depth_unit, stack(2))


def open_scene(folder: str) -> SceneIndex:
    return SceneIndex(folder)


def write_scene(folder: str, scene: SceneData) -> str:
    """Write `scene` in the format (images as PNG, depth as float32 .npy); atomic per scene folder."""
    with staged_dir(folder) as tmp:
        os.makedirs(os.path.join(tmp, "images"))
        views = []
        for i, name in enumerate(scene.names):
            stem = os.path.splitext(name)[0]
            img = (np.clip(scene.images[i], 0, 1) * 255).round().astype(np.uint8)
            cv2.imwrite(os.path.join(tmp, "images", f"{stem}.png"), img[..., ::-1])
            v = {"image": f"images/{stem}.png", "K": scene.K[i].tolist(), "cam_from_world": scene.extrinsic[i].tolist(),
                 "depth": None, "mask": None}
            if scene.depth is not None:
                os.makedirs(os.path.join(tmp, "depth"), exist_ok=True)
                np.save(os.path.join(tmp, "depth", f"{stem}.npy"), scene.depth[i].astype(np.float32))
                v["depth"] = f"depth/{stem}.npy"
            if scene.masks is not None:
                os.makedirs(os.path.join(tmp, "masks"), exist_ok=True)
                cv2.imwrite(os.path.join(tmp, "masks", f"{stem}.png"), scene.masks[i].astype(np.uint8) * 255)
                v["mask"] = f"masks/{stem}.png"
            views.append(v)
        write_json(os.path.join(tmp, "scene.json"),
                   {"format": FORMAT, "version": VERSION, "depth_unit": scene.depth_unit,
                    "image_size": list(scene.images.shape[1:3]), "views": views})
    return folder
