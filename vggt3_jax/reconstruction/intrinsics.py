"""Known intrinsics from a file or a focal length: K [S, 3, 3] at each image's original size.

Formats (`--intrinsics FILE`):
  JSON   a 3×3 list or {"K": 3×3} shared by all images; {"<image name>": 3×3, ...} per image; or a list
         of S 3×3 lists in input order.
  COLMAP cameras.txt: one camera (shared) or one per image in input order; PINHOLE, SIMPLE_PINHOLE,
         SIMPLE_RADIAL, RADIAL and OPENCV (their distortion is ignored, and said so).
Pixel convention: COLMAP's, as every export writes it (pixel centres at +½: the image centre is
(W/2, H/2)); an OpenCV-calibrated K (centres at integers) needs ½ added to cx and cy.
"""

from __future__ import annotations

import json
import os
import warnings

import numpy as np

from vggt3_jax.data.images import InputError

_FOCAL_CENTRE = {"SIMPLE_PINHOLE": (0, 0, 1, 2), "SIMPLE_RADIAL": (0, 0, 1, 2), "RADIAL": (0, 0, 1, 2),
                 "PINHOLE": (0, 1, 2, 3), "OPENCV": (0, 1, 2, 3)}  # indices of fx, fy, cx, cy in the params


def _matrix(k, where: str) -> np.ndarray:
    K = np.asarray(k, np.float64) if not isinstance(k, dict) else None
    if K is None or K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{where}: expected a 3×3 intrinsic matrix with positive focal lengths, got {k!r}")
    return K


def _from_json(path: str, names: list[str]):
    try:
        with open(path) as f:
            d = json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None
    if isinstance(d, dict) and "K" in d:
        d = d["K"]
    if isinstance(d, dict):
        missing = [n for n in names if n not in d]
        if missing:
            raise InputError(f"{path}: no intrinsics for {', '.join(missing[:5])}; expected one 3×3 per image name "
                             f"(or a shared 3×3)")
        return np.stack([_matrix(d[n], f"{path} [{n!r}]") for n in names])
    arr = np.asarray(d, dtype=object)
    if arr.shape == (3, 3):
        return np.stack([_matrix(d, path)] * len(names))
    if isinstance(d, list) and len(d) == len(names):
        return np.stack([_matrix(k, f"{path} [{i}]") for i, k in enumerate(d)])
    raise InputError(f"{path}: expected a 3×3 matrix, {{'K': 3×3}}, {{image name: 3×3}} or {len(names)} matrices")


def _from_colmap(path: str, n: int):
    cams = []
    for ln in open(path).read().splitlines():
        f = ln.split()
        if not f or f[0].startswith("#"):
            continue
        model, params = f[1], [float(x) for x in f[4:]]
        if model not in _FOCAL_CENTRE:
            raise InputError(f"{path}: camera model {model} is not supported; expected one of "
                             f"{', '.join(_FOCAL_CENTRE)}")
        if model not in ("PINHOLE", "SIMPLE_PINHOLE"):
            warnings.warn(f"{path}: {model} distortion parameters are ignored (pinhole intrinsics used)",
                          stacklevel=2)
        i = _FOCAL_CENTRE[model]
        cams.append(np.array([[params[i[0]], 0, params[i[2]]], [0, params[i[1]], params[i[3]]], [0, 0, 1.0]]))
    if len(cams) == 1:
        cams = cams * n
    if len(cams) != n:
        raise InputError(f"{path}: {len(cams)} cameras for {n} images; expected one shared camera or one per image")
    return np.stack(cams)


def read_intrinsics(path: str, frames) -> np.ndarray:
    """K [S, 3, 3] for `frames` (original image sizes) from a JSON file or a COLMAP cameras.txt."""
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file; expected intrinsics as JSON or a COLMAP cameras.txt")
    names = [f.name for f in frames]
    return _from_colmap(path, len(names)) if path.endswith(".txt") else _from_json(path, names)


def from_focal(focal_px: float, frames) -> np.ndarray:
    """K with focal `focal_px` (original pixels) and the principal point at each image's centre."""
    if not focal_px > 0:
        raise InputError(f"--focal-px {focal_px}: expected a positive focal length in pixels")
    return np.stack([np.array([[focal_px, 0, w / 2], [0, focal_px, h / 2], [0, 0, 1]])
                     for h, w in (f.orig_hw for f in frames)])


def check_intrinsics(K_orig, n: int) -> np.ndarray:
    """[n, 3, 3] float64 from a shared [3, 3] or per-view [n, 3, 3]; finite, positive focal lengths."""
    K_orig = np.asarray(K_orig, np.float64)
    if K_orig.shape == (3, 3):
        K_orig = np.broadcast_to(K_orig, (n, 3, 3))
    if K_orig.shape != (n, 3, 3) or not np.isfinite(K_orig).all() or (K_orig[:, [0, 1], [0, 1]] <= 0).any():
        raise ValueError(f"intrinsics must be finite [3, 3] or [{n}, 3, 3] with positive focal lengths; got shape "
                         f"{K_orig.shape}")
    return K_orig


def shared_intrinsics(K_orig, frames) -> np.ndarray:
    """One camera for every view: the element-wise median of the views' K [S, 3, 3] (original size),
    repeated; every original image must have the same size."""
    sizes = sorted({tuple(f.orig_hw) for f in frames})
    if len(sizes) > 1:
        raise InputError(f"--shared-camera: the images have {len(sizes)} different sizes "
                         f"({', '.join(f'{w}×{h}' for h, w in sizes[:4])}); one camera needs images of one size")
    K = np.median(np.asarray(K_orig, np.float64), axis=0)
    K[[0, 1, 2, 2, 1], [1, 0, 0, 1, 0]] = 0.0
    K[2, 2] = 1.0
    return np.broadcast_to(K, (len(frames), 3, 3)).copy()
