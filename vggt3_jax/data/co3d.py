"""CO3Dv2 sequences -> the scene format: PyTorch3D cameras in NDC to OpenCV cameras in pixels.

Layout (as released): CATEGORY/frame_annotations.jgz (gzipped JSON, one record per frame) and
CATEGORY/SEQUENCE/{images,depths,depth_masks,masks}/. A frame's viewpoint holds PyTorch3D's R, T
(row vectors: X_cam = X_world R + T; camera +X left, +Y up, +Z forward), focal_length and
principal_point in NDC ("ndc_isotropic": the shorter image side spans [-1, 1]; "ndc_norm_image_bounds":
each side does) with +X pointing left and +Y up. Depth PNGs store float16 bits in uint16 pixels,
times the frame's depth scale_adjustment; depth_masks mark the depth to trust.
"""

from __future__ import annotations

import gzip
import json
import os

import cv2
import numpy as np

from vggt3_jax.data.images import InputError, read_image
from vggt3_jax.data.scenes import SceneData

FLIP_XY = np.diag([-1.0, -1.0, 1.0])  # PyTorch3D camera axes (x left, y up) -> OpenCV (x right, y down)


def opencv_camera(viewpoint: dict, hw) -> tuple[np.ndarray, np.ndarray]:
    """(K [3, 3] in pixels, cam_from_world [3, 4]) of a CO3D viewpoint for an image of size hw."""
    h, w = hw
    fmt = viewpoint.get("intrinsics_format", "ndc_norm_image_bounds")
    if fmt == "ndc_isotropic":
        rescale = np.full(2, min(h, w) / 2.0)
    elif fmt == "ndc_norm_image_bounds":
        rescale = np.array([w / 2.0, h / 2.0])
    else:
        raise InputError(f"unknown CO3D intrinsics_format {fmt!r}; expected ndc_isotropic or ndc_norm_image_bounds")
    focal = np.asarray(viewpoint["focal_length"], np.float64) * rescale
    centre = np.array([w / 2.0, h / 2.0]) - np.asarray(viewpoint["principal_point"], np.float64) * rescale
    K = np.array([[focal[0], 0, centre[0]], [0, focal[1], centre[1]], [0, 0, 1]])
    R, T = np.asarray(viewpoint["R"], np.float64), np.asarray(viewpoint["T"], np.float64)
    return K, np.concatenate([FLIP_XY @ R.T, (FLIP_XY @ T)[:, None]], axis=1)


def read_depth_png(path: str) -> np.ndarray:
    """CO3D's depth PNG: uint16 pixels that are float16 bit patterns."""
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16:
        raise InputError(f"{path}: expected CO3D's 16-bit depth PNG (float16 bits)")
    return raw.view(np.float16).astype(np.float32)


def _annotations(category_dir: str) -> list[dict]:
    path = os.path.join(category_dir, "frame_annotations.jgz")
    if not os.path.isfile(path):
        raise InputError(f"{category_dir}: no frame_annotations.jgz; expected a CO3Dv2 category folder")
    try:
        with gzip.open(path, "rt") as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not a gzipped JSON list of frame annotations ({e})") from None


def from_co3d(category_dir: str, sequence: str, every: int = 1) -> SceneData:
    """One CO3Dv2 sequence of `category_dir` (every k-th frame): images, depth (masked by depth_masks
    and the object masks when present, in the dataset's world units), K in pixels, OpenCV extrinsics."""
    frames = sorted((a for a in _annotations(category_dir) if a.get("sequence_name") == sequence),
                    key=lambda a: a["frame_number"])[::every]
    if not frames:
        raise InputError(f"{category_dir}: no frames of sequence {sequence!r} in frame_annotations.jgz")
    root = os.path.dirname(os.path.abspath(category_dir))  # annotation paths start with the category
    names, images, depths, Ks, exts, masks = [], [], [], [], [], []
    for a in frames:
        img = read_image(os.path.join(root, a["image"]["path"]))
        if images and img.shape != images[0].shape:
            raise InputError(f"{a['image']['path']}: {img.shape[1]}×{img.shape[0]} differs from the sequence's "
                             "first frame; CO3D sequences keep one size")
        K, ext = opencv_camera(a["viewpoint"], img.shape[:2])
        names.append(os.path.basename(a["image"]["path"]))
        images.append(img), Ks.append(K), exts.append(ext)
        dep = a.get("depth") or {}
        if dep.get("path"):
            d = read_depth_png(os.path.join(root, dep["path"])) * np.float32(dep.get("scale_adjustment", 1.0))
            if d.shape != img.shape[:2]:
                raise InputError(f"{dep['path']}: depth {d.shape[1]}×{d.shape[0]} for a {img.shape[1]}×{img.shape[0]} "
                                 "image; expected the same size")
            if dep.get("mask_path"):
                d = d * (cv2.imread(os.path.join(root, dep["mask_path"]), cv2.IMREAD_GRAYSCALE) > 0)
            depths.append(np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32))
        if (a.get("mask") or {}).get("path"):
            masks.append(cv2.imread(os.path.join(root, a["mask"]["path"]), cv2.IMREAD_GRAYSCALE) > 127)
    depth = np.stack(depths) if len(depths) == len(names) else None
    return SceneData(names, np.stack(images), depth, np.stack(Ks), np.stack(exts), "scene",
                     np.stack(masks) if len(masks) == len(names) else None)
