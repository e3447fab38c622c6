"""Evaluation protocols: run a model on a posed scene and score poses, depth, point maps, localization.

* Poses: ATE (Sim(3)-aligned camera centres), RPE (consecutive frames), mAA(30) over all pairs.
* Video depth: Abs Rel and δ<1.25 with one median scale per sequence.
* Point maps (the paper's keyframe protocol): 10 equally spaced keyframes are scored, every other view is
  support (it is in the model's input, not scored). Predicted points (depth unprojected with the predicted
  cameras) are aligned to the ground truth by the Sim(3) fitted on corresponding valid pixels, then
  Chamfer accuracy / completeness / overall and normal consistency.
* Localization (TTT models): every 5th view is a query against a scene mapped on the others; errors after
  the Sim(3) fitted on the mapping cameras.
"""

from __future__ import annotations

import numpy as np

import vggt3_jax
from vggt3_jax.config.options import ExecOptions
from vggt3_jax.data.scenes import SceneData
from vggt3_jax.eval import metrics

PATCH = 14
UNITS_PER_METRE = {"m": 1.0, "mm": 1000.0, "cm": 100.0}  # localization thresholds are 10 / 20 cm


def fit_to_patches(scene: SceneData) -> SceneData:
    """Centre-crop images (and depth, masks, principal points) to multiples of the patch size."""
    h, w = scene.images.shape[1:3]
    nh, nw = h // PATCH * PATCH, w // PATCH * PATCH
    if (nh, nw) == (h, w):
        return scene
    top, left = (h - nh) // 2, (w - nw) // 2
    crop = (slice(None), slice(top, top + nh), slice(left, left + nw))
    K = scene.K.copy()
    K[:, 0, 2] -= left
    K[:, 1, 2] -= top
    return SceneData(scene.names, scene.images[crop], None if scene.depth is None else scene.depth[crop], K,
                     scene.extrinsic, scene.depth_unit, None if scene.masks is None else scene.masks[crop])


def unproject(depth, K, extrinsic):
    """World points [S, h, w, 3] of z-depth [S, h, w] (pixel centres at integer coordinates, as VGGT)."""
    s, h, w = depth.shape
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    x = (u[None] - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None] * depth
    y = (v[None] - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None] * depth
    cam = np.stack([x, y, depth], -1)
    rot, t = extrinsic[:, :3, :3], extrinsic[:, :3, 3]
    return np.einsum("sji,shwj->shwi", rot, cam - t[:, None, None])


def keyframes(n: int, k: int = 10) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(k, n)).round().astype(int))


def pose_scores(pred_ext, gt_ext) -> dict:
    rpe_t, rpe_r = metrics.rpe(pred_ext, gt_ext)
    return {"ate": metrics.ate(pred_ext, gt_ext), "rpe_trans": rpe_t, "rpe_rot_deg": rpe_r,
            "mAA30": metrics.mean_average_accuracy(pred_ext, gt_ext, 30)}


def pointmap_scores(pred_pts, gt_pts, valid, key_idx, max_points: int = 20_000, seed: int = 0) -> dict:
    p, g, m = pred_pts[key_idx], gt_pts[key_idx], valid[key_idx]
    sim = metrics.umeyama(p[m], g[m])
    aligned = metrics.apply_sim3(sim, p.reshape(-1, 3)).reshape(p.shape)
    pn = np.stack([metrics.pointmap_normals(a) for a in aligned])
    gn = np.stack([metrics.pointmap_normals(a) for a in g])
    rng = np.random.default_rng(seed)
    idx = np.flatnonzero(m.ravel())
    idx = rng.choice(idx, min(max_points, len(idx)), replace=False)
    pa, ga = aligned.reshape(-1, 3)[idx], g.reshape(-1, 3)[idx]
    out = metrics.chamfer(pa, ga)
    out["normal_consistency"] = metrics.normal_consistency(pa, pn.reshape(-1, 3)[idx], ga, gn.reshape(-1, 3)[idx])
    return out


def evaluate(model, scene: SceneData, options: ExecOptions | None = None, *, num_views: int | None = None,
             localization: bool = True, return_predictions: bool = False, **exec_kw):
    """Every protocol the scene's ground truth supports, for `model` on the first `num_views` views,
    run as `options` / exec_kw say (`vggt3_jax.ExecOptions`) -> the scores.

    return_predictions: -> (scores, shown) with what the pictures (`eval.plots`) show: the scene as
    scored ("scene", cropped to the patch grid), the predicted "extrinsic" [S, 3, 4] and "depth" [S, h, w]."""
    opts = ExecOptions.build(options, **exec_kw)
    scene = fit_to_patches(scene if num_views is None else scene.subset(range(min(num_views, len(scene.names)))))
    images = np.moveaxis(scene.images, -1, 1)[None].astype(np.float32)
    preds = vggt3_jax.gather(vggt3_jax.with_geometry(dict(
        model(images, opts))))
    pred_ext, depth = np.asarray(preds["extrinsic"])[0], np.asarray(preds["depth"])[0, ..., 0]
    out = {"views": len(scene.names), "poses": pose_scores(pred_ext, scene.extrinsic)}
    if scene.depth is not None:
        valid = scene.valid
        out["depth"] = metrics.depth_metrics(depth, scene.depth, valid)
        gt_pts = unproject(scene.depth, scene.K, scene.extrinsic)
        pred_pts = np.asarray(preds["world_points_from_depth"])[0]
        out["pointmap"] = pointmap_scores(pred_pts, gt_pts, valid, keyframes(len(scene.names)))
    if localization and model.config.is_ttt and len(scene.names) >= 6:
        out["localization"] = localization_scores(model, scene, opts)
    if return_predictions:
        return out, {"scene": scene, "extrinsic": pred_ext, "depth": depth}
    return out


def localization_scores(model, scene: SceneData, opts: ExecOptions | None = None) -> dict:
    n = len(scene.names)
    query_idx = np.arange(4, n, 5)
    map_idx = np.setdiff1d(np.arange(n), query_idx)
    images = np.moveaxis(scene.images, -1, 1)[None].astype(np.float32)
    fitted, m = model.map(images[:, map_idx], opts, return_predictions=True)
    q = vggt3_jax.gather(vggt3_jax.with_geometry(dict(model.query(fitted, images[:, query_idx], opts))))
    m = vggt3_jax.gather(vggt3_jax.with_geometry(dict(m)))
    pred = np.zeros((n, 3, 4))
    pred[map_idx], pred[query_idx] = np.asarray(m["extrinsic"])[0], np.asarray(q["extrinsic"])[0]
    res = metrics.localization_errors(pred, scene.extrinsic, map_idx, query_idx,
                                      units_per_metre=UNITS_PER_METRE.get(scene.depth_unit, 1.0))
    return {k: v for k, v in res.items() if not isinstance(v, list)}
