"""Correspondences for bundle adjustment: SIFT on the original images, matched across the view pairs
to compare, verified by a RANSAC epipolar geometry and by the predicted geometry, joined into tracks.

Pixel convention, as every export (COLMAP, cameras.json, transforms.json): continuous coordinates with
pixel centres at +½ (an image's centre is (W/2, H/2)); original and model-input pixels relate by
x_orig = (x_model − offset)·scale. OpenCV keypoints (centres at integers) get their +½ here.
"""

from __future__ import annotations

import cv2
import numpy as np
from tqdm import tqdm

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


def features(grays: list, max_features: int):
    """SIFT keypoints [n, 2] (x, y; OpenCV pixel centres) and descriptors of each image."""
    sift = cv2.SIFT_create(nfeatures=max_features)
    out = []
    for gray in grays:
        kps, desc = sift.detectAndCompute(gray, None)
        xy = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
        out.append((xy, desc if desc is not None else np.zeros((0, 128), np.float32)))
    return out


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
                      exhaustive_up_to: int = 24):
    """View pairs (i < j) to match: all of them for up to `exhaustive_up_to` views; beyond, each view's
    `max_pairs` best partners by predicted overlap (the share of i's pixels, a sample, that the predicted
    depth puts inside j, in front of it) plus its two neighbours in input order (videos, captures)."""
    s, h, w = depth.shape
    if s <= exhaustive_up_to:
        return [(i, j) for i in range(s) for j in range(i + 1, s)]
    rng = np.random.default_rng(0)
    score = np.zeros((s, s))
    for i in range(s):
        vv, uu = np.nonzero(masks[i])
        pick = rng.choice(len(vv), min(samples, len(vv)), replace=False)
        pts = lift(depth[i], K[i], ext[i], np.stack([uu[pick], vv[pick]], -1).astype(np.float64))
        for j in range(s):
            if j != i:
                xy, z = project(K[j], ext[j], pts)
                score[i, j] = np.mean((z > 0) & (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h))
    score = np.minimum(score, score.T)
    pairs = {(i, i + d) for i in range(s) for d in (1, 2) if i + d < s}
    for i in range(s):
        for j in np.argsort(-score[i])[:max_pairs]:
            if score[i, j] >= min_overlap:
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def match(desc_a, desc_b, ratio: float = 0.8) -> np.ndarray:
    """Mutual nearest neighbours passing Lowe's ratio test -> [m, 2] keypoint indices."""
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), int)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    ab = [m for m, n in bf.knnMatch(desc_a, desc_b, k=2) if m.distance < ratio * n.distance]
    ba = {m.queryIdx: m.trainIdx for m, n in bf.knnMatch(desc_b, desc_a, k=2) if m.distance < ratio * n.distance}
    return np.array([(m.queryIdx, m.trainIdx) for m in ab if ba.get(m.trainIdx) == m.queryIdx], int).reshape(-1, 2)


def consistent(depth, K, ext, i, j, xy_i, xy_j, thresh_px: float) -> np.ndarray:
    """Matches the predicted geometry agrees with, both ways: i's depth carries xy_i onto xy_j and back."""
    fwd, zf = project(K[j], ext[j], lift(depth[i], K[i], ext[i], xy_i))
    bwd, zb = project(K[i], ext[i], lift(depth[j], K[j], ext[j], xy_j))
    ok = (zf > 0) & (zb > 0)
    ok &= np.linalg.norm(fwd - xy_j, axis=-1) < thresh_px
    ok &= np.linalg.norm(bwd - xy_i, axis=-1) < thresh_px
    return ok


def epipolar_inliers(xy_a, xy_b, thresh_px: float) -> np.ndarray:
    """Matches a RANSAC fundamental matrix keeps (original pixels): the fine check, which needs no
    prediction; the predicted geometry then only rejects gross mismatches."""
    if len(xy_a) < 8:
        return np.zeros(len(xy_a), bool)
    try:
        _, inl = cv2.findFundamentalMat(xy_a, xy_b, cv2.FM_RANSAC, thresh_px, 0.999)
    except cv2.error:  # a degenerate configuration: no geometry to verify against
        return np.zeros(len(xy_a), bool)
    return np.zeros(len(xy_a), bool) if inl is None else inl.ravel().astype(bool)


def triangulate(K_orig, ext, obs_xy: list, views: list):
    """DLT triangulation of one track from its observations (original pixels) -> (xyz, max reprojection
    error px); inf error when the point lands behind a camera."""
    rows = []
    for (x, y), v in zip(obs_xy, views):
        P = K_orig[v] @ ext[v]
        rows += [x * P[2] - P[0], y * P[2] - P[1]]
    X = np.linalg.svd(np.asarray(rows))[2][-1]
    if abs(X[3]) < 1e-12:
        return X[:3], np.inf
    X = X[:3] / X[3]
    err = 0.0
    for xy, v in zip(obs_xy, views):
        p, z = project(K_orig[v], ext[v], X[None])
        err = np.inf if z[0] <= 0 else max(err, float(np.linalg.norm(p[0] - xy)))
    return X, err


def build_tracks(matches: dict) -> list:
    """Connected components of pairwise matches {(i, j): [m, 2]} -> tracks [(view, keypoint), ...] that
    see each view at most once (a component with two keypoints in one view is ambiguous: dropped)."""
    parent: dict = {}

    def find(a):
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for (i, j), m in matches.items():
        for a, b in m:
            ra, rb = find((i, int(a))), find((j, int(b)))
            if ra != rb:
                parent[ra] = rb
    groups: dict = {}
    for node in list(parent):
        groups.setdefault(find(node), []).append(node)
    tracks = []
    for nodes in groups.values():
        views = [v for v, _ in nodes]
        if len(nodes) >= 2 and len(set(views)) == len(views):
            tracks.append(sorted(nodes))
    return tracks


def correspondences(rec, max_features: int, max_pairs: int, thresh_px: float, epipolar_px: float,
                    progress: bool = False):
    """Keypoints per view (original pixels) and tracks [(view, keypoint), ...]: matches that a RANSAC
    epipolar geometry keeps (`epipolar_px`) and the predicted geometry confirms (`thresh_px` model pixels)."""
    depth, K, ext = rec.depth.astype(np.float64), rec.intrinsic.astype(np.float64), rec.extrinsic.astype(np.float64)
    images = rec.predictions["images"]
    feats = features([original_gray(f, im) for f, im in zip(rec.frames, images)], max_features)
    feats = [(xy + 0.5, desc) for xy, desc in feats]  # OpenCV pixel centres -> the exports' convention
    model_xy = [to_model(xy, f) for (xy, _), f in zip(feats, rec.frames)]
    matches = {}
    pairs = overlapping_pairs(depth, K, ext, rec._inside_original(), max_pairs)
    for i, j in tqdm(pairs, desc="matching", unit="pair", disable=not progress, leave=False):
        m = match(feats[i][1], feats[j][1])
        if len(m):
            m = m[epipolar_inliers(feats[i][0][m[:, 0]], feats[j][0][m[:, 1]], epipolar_px)]
        if len(m):
            m = m[consistent(depth, K, ext, i, j, model_xy[i][m[:, 0]], model_xy[j][m[:, 1]], thresh_px)]
        if len(m):
            matches[(i, j)] = m
    return [xy for xy, _ in feats], model_xy, build_tracks(matches)


def largest_component(tracks: list, views: list, min_shared: int = 10) -> list:
    """The views of the largest group linked by view pairs that share at least `min_shared` tracks:
    bundle adjustment cannot place two unlinked groups relative to each other (nor, reliably, groups
    joined by a few points), so views outside it keep their predicted cameras."""
    allowed = set(views)
    shared: dict = {}
    for t in tracks:
        vs = sorted({v for v, _ in t if v in allowed})
        for a in range(len(vs)):
            for b in range(a + 1, len(vs)):
                shared[(vs[a], vs[b])] = shared.get((vs[a], vs[b]), 0) + 1
    parent = {v: v for v in views}

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for (a, b), n in shared.items():
        if n >= min_shared:
            parent[find(a)] = find(b)
    groups: dict = {}
    for v in views:
        groups.setdefault(find(v), []).append(v)
    best = sorted(max(groups.values(), key=len)) if groups else []
    return best if len(best) >= 2 else []
