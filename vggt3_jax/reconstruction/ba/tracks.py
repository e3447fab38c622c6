"""Correspondences for refinement from a model's track head (VGGT-1B has one; VGG-T³ does not).

A few query views (evenly spaced, view 0 first) get corner keypoints on their model-input image; the
track head follows each through every view. The official head tracks points of view 0 only, so each
query view is put first and the model runs again on that order (one forward per query view). An
observation is kept where the head calls it visible (`vis ≥ vis_thresh`, the official demo's 0.2)
and it lies in the original image; it becomes a keypoint of its view matched to the query's keypoint.
pycolmap then verifies these matches as it does SIFT's (`database.verify`) and builds the tracks.
Unmeasured on real photos: VGGT-1B's weights cannot be had here (the synthetic tests use a perfect head).

Pixels: the track head, like OpenCV, puts pixel centres at integers (its sampler aligns corners); the
returned keypoints use the exports' convention, centres at +½ (see `geometry`).
"""

from __future__ import annotations

import cv2
import numpy as np
from tqdm import tqdm

from vggt3_jax.reconstruction.ba.geometry import to_original


def query_views(num_views: int, count: int) -> list[int]:
    """`count` evenly spaced views, view 0 first (at most every view)."""
    return [int(v) for v in np.unique(np.linspace(0, num_views - 1, max(1, min(count, num_views))).round())]


def corners(image_3hw, mask_hw, max_points: int) -> np.ndarray:
    """Shi–Tomasi corners [n, 2] (x, y; OpenCV pixel centres) of a model-input image, inside `mask_hw`."""
    rgb = (np.clip(np.moveaxis(np.asarray(image_3hw, np.float32), 0, -1), 0, 1) * 255).round().astype(np.uint8)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    spacing = max(2.0, 0.5 * np.sqrt(mask_hw.sum() / max(max_points, 1)))  # spread over the image
    xy = cv2.goodFeaturesToTrack(gray, max_points, 0.01, spacing, mask=mask_hw.astype(np.uint8))
    return np.zeros((0, 2), np.float64) if xy is None else xy.reshape(-1, 2).astype(np.float64)


def model_tracker(model, images_s3hw, ttt_steps=None):
    """tracker(q, xy [n, 2]) -> (track [S, n, 2], vis [S, n]) in input view order: the model run with view
    q first and `xy` (model pixels in view q) as its query points."""
    images = np.asarray(images_s3hw)
    kw = {} if ttt_steps is None else {"ttt_steps": ttt_steps}

    def tracker(q: int, xy):
        order = np.array([q] + [v for v in range(len(images)) if v != q])
        n = len(xy)  # padded to a power of two by repeating a point: a few shapes, a few compiles
        padded = np.concatenate([xy, np.repeat(xy[:1], max(8, 1 << (n - 1).bit_length()) - n, 0)])
        preds = model(images[order], query_points=padded.astype(np.float32), **kw)
        back = np.argsort(order)
        return np.asarray(preds["track"])[0][back, :n], np.asarray(preds["vis"])[0][back, :n]

    return tracker


def correspondences(rec, tracker, *, queries: int, max_points: int, vis_thresh: float = 0.2,
                    progress: bool = False):
    """Keypoints per view ([n, 2], original pixels) and raw matches {(i, j): [m, 2] keypoint indices}, i < j."""
    images, inside = rec.predictions["images"], rec._inside_original()
    s, h, w = inside.shape
    kps: list = [[] for _ in rec.frames]
    matches: dict = {}
    for q in tqdm(query_views(s, queries), desc="tracking", unit="query view", disable=not progress, leave=False):
        qxy = corners(images[q], inside[q], max_points)
        if not len(qxy):
            continue
        track, vis = tracker(q, qxy)
        xy = np.asarray(track, np.float64) + 0.5  # -> centres at +½
        xy[q] = qxy + 0.5
        q_idx = _add(kps[q], to_original(xy[q], rec.frames[q]))
        for v in range(s):
            u, r = np.floor(xy[v, :, 0]).astype(int), np.floor(xy[v, :, 1]).astype(int)
            ok = (np.asarray(vis[v]) >= vis_thresh) & (u >= 0) & (u < w) & (r >= 0) & (r < h)
            ok[ok] &= inside[v][r[ok], u[ok]]
            if v == q or not ok.any():
                continue
            v_idx = _add(kps[v], to_original(xy[v, ok], rec.frames[v]))
            pair = np.stack([q_idx[ok], v_idx], -1) if q < v else np.stack([v_idx, q_idx[ok]], -1)
            key = (min(q, v), max(q, v))
            matches[key] = np.concatenate([matches[key], pair]) if key in matches else pair
    return [np.concatenate(k).reshape(-1, 2) if k else np.zeros((0, 2)) for k in kps], matches


def _add(points: list, xy) -> np.ndarray:
    """Append keypoints [n, 2] to a view's list -> their indices."""
    start = sum(len(p) for p in points)
    points.append(np.asarray(xy, np.float64).reshape(-1, 2))
    return np.arange(start, start + len(points[-1]))
