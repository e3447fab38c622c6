"""Training-view geometry augmentation: a random aspect ratio per step, a random crop per view.

Shapes are multiples of the patch size with a fixed long side, so the set of shapes a run compiles
for is small (≤ 2·long/patch) and every one of them is jit-cache friendly. Pixel centres sit at
integer coordinates (as VGGT's unprojection), so a crop at x0 scaled by s maps x to (x − x0 + ½)s − ½.
"""

from __future__ import annotations

import cv2
import numpy as np


def check_shape_args(long_side: int, aspect_range: tuple[float, float], patch: int):
    lo, hi = aspect_range
    if not 0 < lo <= hi:
        raise ValueError(f"aspect range must satisfy 0 < low <= high, got {aspect_range}")
    if long_side % patch:
        raise ValueError(f"the long side {long_side} must be a multiple of the patch size {patch}")


def sample_shape(rng, long_side: int, aspect_range: tuple[float, float], patch: int) -> tuple[int, int]:
    """(h, w): a width/height ratio drawn log-uniformly from aspect_range, long side `long_side`."""
    check_shape_args(long_side, aspect_range, patch)
    lo, hi = aspect_range
    aspect = float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if hi > lo else lo
    short = int(max(patch, round(long_side * min(aspect, 1 / aspect) / patch) * patch))
    return (short, long_side) if aspect >= 1 else (long_side, short)


def crop_box(hw_in: tuple[int, int], hw_out: tuple[int, int], rng, scale: float = 1.0):
    """(y0, x0, ch, cw): the largest window of hw_out's aspect inside hw_in, times `scale`, at random."""
    h, w = hw_in
    a = hw_out[1] / hw_out[0]
    cw = min(w, h * a) * scale
    ch = min(h, cw / a)  # cw / a can round past h
    y0, x0 = rng.uniform(0, max(h - ch, 0.0)), rng.uniform(0, max(w - cw, 0.0))
    return y0, x0, ch, cw


def crop_resize(image, depth, valid, K, hw_out: tuple[int, int], box):
    """Crop [y0, y0+ch)×[x0, x0+cw) and resize to hw_out: image (area/linear), depth & valid (nearest)."""
    y0, x0, ch, cw = box
    h, w = hw_out
    sy, sx = h / ch, w / cw
    # one affine warp per array: sub-pixel crops stay exact and the intrinsics follow the same map
    m = np.array([[sx, 0, (0.5 - x0) * sx - 0.5], [0, sy, (0.5 - y0) * sy - 0.5]])
    if sx < 1 or sy < 1:  # warpAffine does not anti-alias: area-average down first, then warp
        img = _area_then_warp(image, m, (w, h))
    else:
        img = _warp(image, m, (w, h), cv2.INTER_LINEAR)
    dep = _warp(depth, m, (w, h), cv2.INTER_NEAREST)
    val = _warp(valid.astype(np.uint8), m, (w, h), cv2.INTER_NEAREST).astype(bool)
    # valid is not cut to dep > 0: a camera-only scene's pixels stay valid (zero depth; the losses skip
    # depth ≤ 0) so its views still count for the camera loss and the scale normalisation
    return img, dep, val, np.vstack([m, [0, 0, 1]]) @ np.asarray(K, np.float64)


def _warp(a, m, size, interp):
    return cv2.warpAffine(np.ascontiguousarray(a), m, size, flags=interp, borderMode=cv2.BORDER_CONSTANT)


def _area_then_warp(image, m, size):
    """Area-average down to the target scale first (anti-aliasing), then warp the remaining shift."""
    h, w = image.shape[:2]
    sx, sy = min(m[0, 0], 1.0), min(m[1, 1], 1.0)
    small = cv2.resize(image, (max(1, round(w * sx)), max(1, round(h * sy))), interpolation=cv2.INTER_AREA)
    fx, fy = small.shape[1] / w, small.shape[0] / h
    return _warp(small, _compose(m, fx, fy), size, cv2.INTER_LINEAR)


def _compose(m, fx, fy):
    """The affine map small → output, where image → small is x ↦ (x + ½)f − ½ and image → output is m."""
    out = m.astype(np.float64).copy()
    for r, f in ((0, fx), (1, fy)):
        # image x = (x_s + ½)/f − ½  ⇒  out = s·x + t = (s/f)·x_s + s(½/f − ½) + t
        s, t = m[r, r], m[r, 2]
        out[r, r] = s / f
        out[r, 2] = s * (0.5 / f - 0.5) + t
    return out
