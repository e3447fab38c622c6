"""Per-view outputs in the original image's pixel frame (`Reconstruction.at_original_size`,
`--depth-size original`): the crop / pad / resize of preprocessing undone.

Original pixel (X, Y) has its centre at model-input pixel coordinates x = (X + ½)/scale_x + offset_x − ½
(centres at integers; `Frame`: x_orig = (x_in − offset)·scale). It is valid when its nearest model pixel
exists and shows the original image (not padding) with a finite depth; pixels the crop removed are
invalid: NaN depth and points, zero confidence, never filled in. Depth and points are bilinear where the
four neighbouring model pixels are valid and their depths agree within DISCONTINUITY (relative), else
the nearest pixel's (no interpolation across depth edges, which would float points between surfaces);
confidences are the nearest pixel's. Points from depth are unprojected again with the original-size
intrinsics. Views of different original sizes share arrays of the largest size, each view in its top-left
[0:h, 0:w] corner (frames.json's orig_hw), the rest invalid. Colours come from the original image files;
where one cannot be read (arrays, video frames, a moved file) from the model input, bilinear.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from vggt3_jax.data.images import IMAGE_EXTS, InputError, read_image
from vggt3_jax.data.preprocess import intrinsics_to_original
from vggt3_jax.ops.geometry import extri_intri_to_pose_encoding
from vggt3_jax.reconstruction.blocks import map_views, unproject

DISCONTINUITY = 0.05


def content(frame, hw) -> np.ndarray:
    """[H, W] model pixels whose centre lies inside the original image (not padding)."""
    v, u = np.meshgrid(np.arange(hw[0]), np.arange(hw[1]), indexing="ij")
    x = (u + 0.5 - frame.offset_xy[0]) * frame.scale_xy[0]
    y = (v + 0.5 - frame.offset_xy[1]) * frame.scale_xy[1]
    return (x >= 0) & (x < frame.orig_hw[1]) & (y >= 0) & (y < frame.orig_hw[0])


def sampling(frame, hw, depth):
    """(index arrays and weights of the 4 neighbours, nearest (y, x), valid, bilinear ok) over the original
    image [h, w] for a model view of size hw with this depth [H, W]."""
    h, w = frame.orig_hw
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    x = (xx + 0.5) / frame.scale_xy[0] + frame.offset_xy[0] - 0.5
    y = (yy + 0.5) / frame.scale_xy[1] + frame.offset_xy[1] - 0.5
    ok = content(frame, hw) & np.isfinite(depth)
    nx, ny = np.floor(x + 0.5).astype(np.int64), np.floor(y + 0.5).astype(np.int64)
    inside = (nx >= 0) & (nx < hw[1]) & (ny >= 0) & (ny < hw[0])
    nx, ny = np.clip(nx, 0, hw[1] - 1), np.clip(ny, 0, hw[0] - 1)
    valid = inside & ok[ny, nx]
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    xs = [np.clip(x0, 0, hw[1] - 1), np.clip(x0 + 1, 0, hw[1] - 1)]
    ys = [np.clip(y0, 0, hw[0] - 1), np.clip(y0 + 1, 0, hw[0] - 1)]
    corners = [(ys[j], xs[i], (fx if i else 1 - fx) * (fy if j else 1 - fy)) for j in (0, 1) for i in (0, 1)]
    d = np.stack([np.where(ok[cy, cx], depth[cy, cx], np.nan) for cy, cx, _ in corners])
    with np.errstate(invalid="ignore", divide="ignore"):
        agree = np.all(np.isfinite(d), 0) & (np.nanmin(d, 0) > 0) & (np.nanmax(d, 0) <= (1 + DISCONTINUITY)
                                                                     * np.nanmin(d, 0))
    return corners, (ny, nx), valid, valid & agree


def _resampled(a, corners, nearest, valid, bilinear, fill):
    """[h, w, ...] of a model-size [H, W, ...] field: bilinear where `bilinear`, else nearest; fill where invalid."""
    near = a[nearest]
    if bilinear is not None:
        bil = sum(a[cy, cx] * (wt[..., None] if a.ndim == 3 else wt) for cy, cx, wt in corners)
        mask = bilinear[..., None] if a.ndim == 3 else bilinear
        near = np.where(mask, bil, near)
    return np.where(valid[..., None] if a.ndim == 3 else valid, near, fill).astype(np.float32)


def _colours(frame, model_image, corners) -> np.ndarray:
    """[3, h, w] RGB in [0, 1]: the original file where it can be read at its size, else the model input."""
    src = frame.source
    if src != "<array>" and os.path.isfile(src) and src.lower().endswith(IMAGE_EXTS):
        try:
            img = read_image(src)
        except InputError:
            img = None
        if img is not None and img.shape[:2] == tuple(frame.orig_hw):
            return np.moveaxis(img, -1, 0).astype(np.float32)
    hwc = np.moveaxis(np.asarray(model_image, np.float32), 0, -1)
    return np.moveaxis(sum(hwc[cy, cx] * wt[..., None] for cy, cx, wt in corners), -1, 0).astype(np.float32)


def _view(frame, hw, out_hw, got: dict, i: int) -> dict:
    """One view's fields at its original size, placed in the top-left corner of out_hw."""
    depth = got["depth"][i, ..., 0]
    corners, nearest, valid, bilinear = sampling(frame, hw, depth)
    h, w = frame.orig_hw
    out = {}
    fields = {"depth": (depth, True, np.nan), "depth_conf": (got.get("depth_conf"), False, 0.0),
              "world_points": (got.get("world_points"), True, np.nan),
              "world_points_conf": (got.get("world_points_conf"), False, 0.0)}
    for k, (a, smooth, fill) in fields.items():
        if a is None:
            continue
        a = a if k == "depth" else a[i]
        r = _resampled(a, corners, nearest, valid, bilinear if smooth else None, fill)
        full = np.full((*out_hw, *r.shape[2:]), fill, np.float32)
        full[:h, :w] = r
        out[k] = full[..., None] if k == "depth" else full
    img = np.ones((3, *out_hw), np.float32)
    img[:, :h, :w] = _colours(frame, got["images"][i], corners)
    out["images"] = img
    return out


def at_original_size(rec):
    """`rec` with its per-view outputs at each image's original size (see the module docstring)."""
    if rec.model_input is not None:
        return rec
    p, frames = rec.predictions, rec.frames
    hw = tuple(p["images"].shape[-2:])
    out_hw = (max(f.orig_hw[0] for f in frames), max(f.orig_hw[1] for f in frames))
    K = np.stack([intrinsics_to_original(k, f) for k, f in zip(p["intrinsic"], frames)]).astype(np.float32)
    ext = np.asarray(p["extrinsic"], np.float32)
    keys = [k for k in ("depth", "depth_conf", "world_points", "world_points_conf") if k in p]
    specs = {"images": ((3, *out_hw), np.float32), "depth": ((*out_hw, 1), np.float32),
             "world_points_from_depth": ((*out_hw, 3), np.float32)}
    specs.update({k: ((*out_hw, 3) if k == "world_points" else out_hw, np.float32) for k in keys if k != "depth"})

    def block(a, got):
        views = [_view(frames[a + i], hw, out_hw, got, i) for i in range(len(got["images"]))]
        out = {k: np.stack([v[k] for v in views]) for k in views[0]}
        out["world_points_from_depth"] = unproject(out["depth"], ext[a:a + len(views)], K[a:a + len(views)])
        return out

    new = dict(p)
    new.update(map_views(rec, block, specs, ("images", *keys)))
    new["intrinsic"] = K
    new["pose_enc"] = np.asarray(extri_intri_to_pose_encoding(ext, K, out_hw), np.float32)
    before = rec.cameras_before_ba
    if before is not None:
        before = (before[0], np.stack([intrinsics_to_original(k, f) for k, f in zip(before[1], frames)]))
    orig = [dataclasses.replace(f, offset_xy=(0.0, 0.0), scale_xy=(1.0, 1.0)) for f in frames]
    return dataclasses.replace(rec, predictions=new, frames=orig, model_input=(list(frames), hw),
                               cameras_before_ba=before)
