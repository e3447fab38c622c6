"""Pixels and cameras for refinement: the original <-> model pixel grids, lifting pixels with depth,
projecting points, the original images as pycolmap reads them, and which view pairs to match.

Pixel convention, as every export (COLMAP, cameras.json, transforms.json) and as COLMAP's keypoints:
continuous coordinates with pixel centres at +½ (an image's centre is (W/2, H/2)); original and
model-input pixels relate by x_orig = (x_model − offset)·scale.
"""

from __future__ import annotations

import cv2
import numpy as np

from vggt3_jax.data.images import InputError, read_image


def original_gray(frame, model_img_3hw) -> np.ndarray:
    """The original image of a view as uint8 gray: re-read from its file, or (video frames, arrays) the
    model input warped back to the original size."""
    h, w = frame.orig_hw
    try:
        img = read_image(frame.source)
        if img.shape[:2] != (h, w):
            raise InputError("size changed")
    except (InputError, OSError):
        (sx, sy), (ox, oy) = frame.scale_xy, frame.offset_xy
        fwd = np.array([[sx, 0, (0.5 - ox) * sx - 0.5], [0, sy, (0.5 - oy) * sy - 0.5]])  # model -> original
        img = cv2.warpAffine(np.moveaxis(model_img_3hw, 0, -1).astype(np.float32), fwd, (w, h),
                             flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return cv2.cvtColor((np.clip(img, 0, 1) * 255).round().astype(np.uint8), cv2.COLOR_RGB2GRAY)


def to_model(xy_orig, frame):
    """Original-image coordinates -> model-input ones (the inverse of x_orig = (x_model − offset)·scale)."""
    (sx, sy), (ox, oy) = frame.scale_xy, frame.offset_xy
    return np.stack([xy_orig[:, 0] / sx + ox, xy_orig[:, 1] / sy + oy], -1)


def to_original(xy_model, frame):
    """Model-input coordinates -> original-image ones: x_orig = (x_model − offset)·scale."""
    (sx, sy), (ox, oy) = frame.scale_xy, frame.offset_xy
    return np.stack([(xy_model[:, 0] - ox) * sx, (xy_model[:, 1] - oy) * sy], -1)


def lift(depth_hw, K, extrinsic, xy):
    """World points of points `xy` [n, 2] from the depth of the pixel they fall in, intrinsics and pose."""
    h, w = depth_hw.shape
    u = np.clip(np.floor(xy[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.floor(xy[:, 1]).astype(int), 0, h - 1)
    d = depth_hw[v, u]
    cam = np.stack([(xy[:, 0] - K[0, 2]) / K[0, 0] * d, (xy[:, 1] - K[1, 2]) / K[1, 1] * d, d], -1)
    rot, t = extrinsic[:, :3], extrinsic[:, 3]
    return (cam - t) @ rot  # R^T (x_cam - t)


def project(K, extrinsic, xyz):
    """Pixels [n, 2] and depths [n] of world points in a view."""
    cam = xyz @ extrinsic[:, :3].T + extrinsic[:, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = np.stack([K[0, 0] * cam[:, 0] / z + K[0, 2], K[1, 1] * cam[:, 1] / z + K[1, 2]], -1)
    return xy, z


def overlapping_pairs(depth, K, ext, masks, max_pairs: int, min_overlap: float = 0.1, samples: int = 400,
                      exhaustive_up_to: int = 64):
    """View pairs (i < j) to match: all of them for up to `exhaustive_up_to` views; beyond, each view's
    `max_pairs` best partners by predicted overlap (the share of i's pixels, a sample, that the predicted
    depth puts inside j, in front of it) plus its three neighbours on each side in input order (videos,
    captures: the pairs a poor prediction still gets right)."""
    s, h, w = depth.shape
    if s <= exhaustive_up_to:
        return [(i, j) for i in range(s) for j in range(i + 1, s)]
    rng = np.random.default_rng(0)
    score = np.zeros((s, s))
    for i in range(s):
        vv, uu = np.nonzero(masks[i])
        pick = rng.choice(len(vv), min(samples, len(vv)), replace=False)
        pts = lift(depth[i], K[i], ext[i], np.stack([uu[pick], vv[pick]], -1).astype(np.float64) + 0.5)
        for j in range(s):
            if j != i:
                xy, z = project(K[j], ext[j], pts)
                score[i, j] = np.mean((z > 0) & (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h))
    score = np.minimum(score, score.T)
    pairs = {(i, i + d) for i in range(s) for d in (1, 2, 3) if i + d < s}
    for i in range(s):
        for j in np.argsort(-score[i])[:max_pairs]:
            if score[i, j] >= min_overlap and j != i:
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def epipolar_angle(K_i, K_j, ext_i, ext_j, xy_i, xy_j, side: float) -> np.ndarray:
    """How far matches (original pixels) are from the epipolar geometry of two cameras: the Sampson
    distance (px) as an angle (deg) at a focal length of `side` (the image's larger side), so that a
    camera's own focal length cannot shrink it. Cameras at one centre: the rotation's transfer error."""
    rot = ext_j[:, :3] @ ext_i[:, :3].T
    t = ext_j[:, 3] - rot @ ext_i[:, 3]
    h_i, h_j = np.c_[xy_i, np.ones(len(xy_i))], np.c_[xy_j, np.ones(len(xy_j))]
    scale = max(np.linalg.norm(ext_i[:, 3]), np.linalg.norm(ext_j[:, 3]), 1e-12)
    if np.linalg.norm(t) < 1e-9 * scale:  # a pure rotation: map i's pixels into j
        p = h_i @ (K_j @ rot @ np.linalg.inv(K_i)).T
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm(p[:, :2] / p[:, 2:] - xy_j, axis=-1)
    else:
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        F = np.linalg.inv(K_j).T @ tx @ rot @ np.linalg.inv(K_i)
        fx, ftx = h_i @ F.T, h_j @ F
        num = np.sum(h_j * fx, -1) ** 2
        err = np.sqrt(num / np.maximum(fx[:, 0] ** 2 + fx[:, 1] ** 2 + ftx[:, 0] ** 2 + ftx[:, 1] ** 2, 1e-300))
    return np.degrees(np.arctan(np.nan_to_num(err, nan=np.inf) / side))
