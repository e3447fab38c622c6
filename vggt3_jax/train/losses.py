"""Training losses of the official VGGT code (training/loss.py), as pure functions on padded batches.

Shapes: b batch, s views, h, w pixels. `valid` masks are booleans; every mean is over valid entries so
padded views and invalid pixels add nothing. Ground truth is normalised first (`normalize_gt`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vggt3_jax.ops.geometry import extri_intri_to_pose_encoding

# A collection's camera loss counts only if its first view has more valid depth pixels than this (the
# official rule); a scene none of whose views has that many trains no camera loss from its depth.
MIN_ANCHOR_PIXELS = 100


def normalize_gt(extrinsic, depth, intrinsic, valid):
    """Cameras to the first camera's frame and scene scale to a mean point distance of 1.

    extrinsic [b,s,3,4] camera-from-world; depth [b,s,h,w]; intrinsic [b,s,3,3]; valid [b,s,h,w].
    Returns (extrinsic, depth, world points [b,s,h,w,3] in camera 0's frame).
    """
    def to44(e):
        bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], e.dtype), (*e.shape[:-2], 1, 4))
        return jnp.concatenate([e, bottom], axis=-2)

    e44 = to44(extrinsic)
    e44 = e44 @ jnp.linalg.inv(e44[:, :1])  # E_i · E_0⁻¹: camera 0 becomes the identity
    h, w = depth.shape[-2:]
    v, u = jnp.meshgrid(jnp.arange(h, dtype=depth.dtype), jnp.arange(w, dtype=depth.dtype), indexing="ij")
    fx, fy = intrinsic[..., 0, 0, None, None], intrinsic[..., 1, 1, None, None]
    cx, cy = intrinsic[..., 0, 2, None, None], intrinsic[..., 1, 2, None, None]
    cam = jnp.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], -1)
    rot, t = e44[..., :3, :3], e44[..., :3, 3]
    world = jnp.einsum("bsji,bshwj->bshwi", rot, cam - t[:, :, None, None])  # camera 0 frame
    m = valid.astype(depth.dtype)
    dist = jnp.sum(jnp.linalg.norm(world, axis=-1) * m, axis=(1, 2, 3)) / (jnp.sum(m, axis=(1, 2, 3)) + 1e-3)
    scale = jnp.clip(dist, 1e-6, 1e6)
    e44 = e44.at[..., :3, 3].divide(scale[:, None, None])
    return e44[..., :3, :], depth / scale[:, None, None, None], world / scale[:, None, None, None, None]


def safe_norm(x, axis=-1):
    """‖x‖ whose gradient is 0 (not NaN) at x = 0, as torch.norm's: NaN cotangents of masked-out
    entries would otherwise poison the whole gradient through jnp.where."""
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _masked_mean(x, m):
    m = m.astype(x.dtype)
    return jnp.sum(jnp.where(m > 0, x, 0.0)) / jnp.maximum(jnp.sum(m), 1.0)


def camera_loss(pose_enc_list, extrinsic, intrinsic, image_hw, view_valid, gamma: float = 0.6,
                w_trans: float = 1.0, w_rot: float = 1.0, w_focal: float = 0.5):
    """L1 on [t, quaternion, FoV] of every refinement stage, stage k of n weighted gamma^(n−1−k), / n."""
    gt = extri_intri_to_pose_encoding(extrinsic, intrinsic, image_hw)
    n = len(pose_enc_list)
    terms = {"trans": 0.0, "rot": 0.0, "focal": 0.0}
    for k, pred in enumerate(pose_enc_list):
        d = jnp.abs(jnp.nan_to_num(pred - gt, nan=0.0, posinf=100.0, neginf=-100.0))
        wk = gamma ** (n - 1 - k) / n
        terms["trans"] += wk * _masked_mean(jnp.minimum(d[..., :3], 100.0).mean(-1), view_valid)
        terms["rot"] += wk * _masked_mean(d[..., 3:7].mean(-1), view_valid)
        terms["focal"] += wk * _masked_mean(d[..., 7:].mean(-1), view_valid)
    total = w_trans * terms["trans"] + w_rot * terms["rot"] + w_focal * terms["focal"]
    return total, terms


def quantile_filtered_mean(x, m, q: float = 0.98, min_count: int = 1000):
    """The official outlier filter: with more than `min_count` values, clamp at 100, drop values above
    their q-quantile (if more than `min_count` remain), then average."""
    m = m & jnp.isfinite(x)
    x = jnp.where(m, x, 0.0)
    count = jnp.sum(m)
    xc = jnp.minimum(x, 100.0)
    thr = jax.lax.stop_gradient(jnp.nanquantile(jnp.where(m, xc, jnp.nan), q, method="nearest"))
    keep = m & (xc < thr)
    use_filter = (count > min_count) & (jnp.sum(keep) > min_count)
    plain = _masked_mean(x, m)
    filtered = _masked_mean(xc, keep)
    return jnp.where(count > min_count, jnp.where(use_filter, filtered, _masked_mean(xc, m)), plain)


def gradient_loss(pred, gt, m, scales: int = 4):
    """Multi-scale gradient-matching loss (strides 1, 2, 4, 8) on [b,s,h,w,c] maps, averaged over scales."""
    total = 0.0
    for k in range(scales):
        st = 2**k
        p, g, mm = pred[:, :, ::st, ::st], gt[:, :, ::st, ::st], m[:, :, ::st, ::st].astype(pred.dtype)
        diff = (p - g) * mm[..., None]
        mx = mm[:, :, :, 1:] * mm[:, :, :, :-1]
        my = mm[:, :, 1:] * mm[:, :, :-1]
        gx = jnp.minimum(jnp.abs(diff[:, :, :, 1:] - diff[:, :, :, :-1]).sum(-1) * mx, 100.0)
        gy = jnp.minimum(jnp.abs(diff[:, :, 1:] - diff[:, :, :-1]).sum(-1) * my, 100.0)
        total += (gx.sum() + gy.sum()) / jnp.maximum(mm.sum(), 1.0)
    return total / scales


def _normals(pts, m):
    """Normals from the 4 neighbour cross products of an organised point map [b,s,h,w,3]."""
    c = pts[:, :, 1:-1, 1:-1]
    dirs = [pts[:, :, :-2, 1:-1] - c, pts[:, :, 1:-1, :-2] - c, pts[:, :, 2:, 1:-1] - c, pts[:, :, 1:-1, 2:] - c]
    n = sum(jnp.cross(dirs[i], dirs[(i + 1) % 4]) for i in range(4))
    valid = m[:, :, 1:-1, 1:-1] & m[:, :, :-2, 1:-1] & m[:, :, 2:, 1:-1] & m[:, :, 1:-1, :-2] & m[:, :, 1:-1, 2:]
    return n / jnp.maximum(safe_norm(n)[..., None], 1e-12), valid


def normal_loss(pred, gt, m, scales: int = 3):
    """1 − cos between predicted and ground-truth normals (dot clamped to ±(1−1e−8)), over 3 scales."""
    total = 0.0
    for k in range(scales):
        st = 2**k
        pn, v1 = _normals(pred[:, :, ::st, ::st], m[:, :, ::st, ::st])
        gn, _ = _normals(gt[:, :, ::st, ::st], m[:, :, ::st, ::st])
        cos = jnp.clip(jnp.sum(pn * gn, -1), -1 + 1e-8, 1 - 1e-8)
        total += _masked_mean(1 - cos, v1)
    return total / scales


def regression_loss(pred, conf, gt, m, grad: str, gamma: float = 1.0, alpha: float = 0.2):
    """conf-weighted L2 (γ‖Δ‖·conf − α·log conf), plain ‖Δ‖ and a gradient term ("grad" or "normal")."""
    gt = jnp.clip(jnp.nan_to_num(gt), -100.0, 100.0)
    err = safe_norm(gt - pred)
    loss_conf = quantile_filtered_mean(gamma * err * conf - alpha * jnp.log(conf), m)
    loss_reg = quantile_filtered_mean(err, m)
    loss_grad = gradient_loss(pred, gt, m) if grad == "grad" else normal_loss(pred, gt, m)
    return {"conf": loss_conf, "reg": loss_reg, "grad": loss_grad}


def total_loss(preds: dict, batch: dict, weights=(5.0, 1.0, 1.0)):
    """The multitask objective: 5·camera + depth(conf+reg+grad) + points(conf+reg+normal)."""
    hw = batch["images"].shape[-2:]
    ext, depth, world = normalize_gt(batch["extrinsic"], batch["depth"], batch["intrinsic"], batch["valid"])
    valid = batch["valid"] & (depth > 0)
    anchored = jnp.sum(batch["valid"][:, :1], axis=(1, 2, 3)) > MIN_ANCHOR_PIXELS
    view_valid = (batch["view_mask"] > 0) & anchored[:, None]
    terms = {}
    cam, parts = camera_loss(preds["pose_enc_list"], ext, batch["intrinsic"], hw, view_valid)
    terms.update({"camera": cam, **{f"camera_{k}": v for k, v in parts.items()}})
    d = regression_loss(preds["depth"], preds["depth_conf"], depth[..., None], valid, "grad")
    terms.update({f"depth_{k}": v for k, v in d.items()})
    total = weights[0] * cam + weights[1] * sum(d.values())
    if "world_points" in preds:
        p = regression_loss(preds["world_points"], preds["world_points_conf"], world, valid, "normal")
        terms.update({f"point_{k}": v for k, v in p.items()})
        total = total + weights[2] * sum(p.values())
    terms["total"] = total
    return total, jax.tree.map(jnp.asarray, terms)
