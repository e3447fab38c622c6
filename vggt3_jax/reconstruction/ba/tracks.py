"""Correspondences for bundle adjustment from a model's track head (VGGT-1B has one; VGG-T³ does not).

A few query views (evenly spaced, view 0 first) get corner keypoints on their model-input image; the
track head follows each through every view. The official head tracks points of view 0 only, so each
query view is put first and the model runs again on that order (one forward per query view). An
observation is kept where the head calls it visible (`vis ≥ vis_thresh`, the official demo's 0.2),
it lies in the original image, the predicted geometry agrees (`matching.consistent`) and a RANSAC
epipolar geometry with the query view keeps it. Each tracked keypoint is one track; the query view's
observation is the keypoint itself.

Pixels: the track head, like OpenCV, puts pixel centres at integers (its sampler aligns corners); the
returned keypoints use the exports' convention, centres at +½ (see `matching`).
"""

from __future__ import annotations

import cv2
import numpy as np
from tqdm import tqdm

from vggt3_jax.reconstruction.ba.matching import consistent, epipolar_inliers, to_original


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


def correspondences(rec, tracker, *, queries: int, max_points: int, thresh_px: float, epipolar_px: float,
                    vis_thresh: float = 0.2, progress: bool = False):
    """Keypoints per view (original pixels), the same in model pixels, and tracks [(view, keypoint), ...]."""
    depth, K, ext = rec.depth.astype(np.float64), rec.intrinsic.astype(np.float64), rec.extrinsic.astype(np.float64)
    images, inside = rec.predictions["images"], rec._inside_original()
    kps_m: list = [[] for _ in rec.frames]
    tracks = []
    for q in tqdm(query_views(len(rec.frames), queries), desc="tracking", unit="query view", disable=not progress,
                  leave=False):
        qxy = corners(images[q], inside[q], max_points)
        if not len(qxy):
            continue
        track, vis = tracker(q, qxy)
        xy = np.asarray(track, np.float64) + 0.5  # -> centres at +½
        xy[q] = qxy + 0.5
        ok = _kept(rec, depth, K, ext, inside, q, xy, np.asarray(vis) >= vis_thresh, thresh_px, epipolar_px)
        for n in np.nonzero(ok.sum(0) >= 2)[0]:
            tracks.append([(v, _add(kps_m[v], xy[v, n])) for v in np.nonzero(ok[:, n])[0]])
    kps_m = [np.asarray(k, np.float64).reshape(-1, 2) for k in kps_m]
    return [to_original(k, f) for k, f in zip(kps_m, rec.frames)], kps_m, tracks


def _kept(rec, depth, K, ext, inside, q, xy, visible, thresh_px, epipolar_px) -> np.ndarray:
    """[S, n]: the observations of query view q's tracks that pass every check (q's own always do)."""
    s, h, w = inside.shape
    ok = np.zeros(xy.shape[:2], bool)
    ok[q] = True
    for v in range(s):
        if v == q:
            continue
        u, r = np.floor(xy[v, :, 0]).astype(int), np.floor(xy[v, :, 1]).astype(int)
        m = visible[v] & (u >= 0) & (u < w) & (r >= 0) & (r < h)
        m[m] &= inside[v][r[m], u[m]]
        m[m] &= consistent(depth, K, ext, q, v, xy[q, m], xy[v, m], thresh_px)
        idx = np.nonzero(m)[0]
        if len(idx):
            a, b = to_original(xy[q, idx], rec.frames[q]), to_original(xy[v, idx], rec.frames[v])
            m[idx[~epipolar_inliers(a, b, epipolar_px)]] = False
        ok[v] = m
    return ok


def _add(points: list, xy) -> int:
    points.append(xy)
    return len(points) - 1
