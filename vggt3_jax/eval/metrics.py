"""Reconstruction metrics as pure numpy functions (the VGG-T³ / VGGT evaluation protocols).

Conventions: extrinsics are camera-from-world [.., 3, 4]; camera centres C = −Rᵀt; angles in degrees.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True):
    """Sim(3) (s, R, t) minimising Σ‖s R src_i + t − dst_i‖² (Umeyama, PAMI 1991). src, dst [n, 3]."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1
    rot = u @ sign @ vt
    var = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(d) @ sign) / var) if with_scale and var > 0 else 1.0
    return s, rot, mu_d - s * rot @ mu_s


def apply_sim3(sim, pts: np.ndarray) -> np.ndarray:
    s, rot, t = sim
    return s * pts @ rot.T + t


def camera_centres(extrinsic: np.ndarray) -> np.ndarray:
    rot, t = extrinsic[..., :3, :3], extrinsic[..., :3, 3]
    return -np.einsum("...ji,...j->...i", rot, t)


def rotation_angle(r: np.ndarray) -> np.ndarray:
    """Angle (deg) of rotation matrices [..., 3, 3]."""
    c = (np.trace(r, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def aligned_centres(pred_ext: np.ndarray, gt_ext: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(predicted camera centres after the Sim(3) Umeyama alignment to the ground truth's, ground-truth
    centres), both [S, 3]: what `ate` scores and eval.py's trajectory plot shows."""
    p, g = camera_centres(pred_ext), camera_centres(gt_ext)
    return apply_sim3(umeyama(p, g), p), g


def ate(pred_ext: np.ndarray, gt_ext: np.ndarray) -> float:
    """Absolute trajectory error: RMSE of camera centres after Sim(3) Umeyama alignment (Sturm et al. 2012)."""
    aligned, g = aligned_centres(pred_ext, gt_ext)
    return float(np.sqrt(np.mean(np.sum((aligned - g) ** 2, -1))))


def _c2w(ext):
    out = np.tile(np.eye(4), (*ext.shape[:-2], 1, 1))
    rot, t = ext[..., :3, :3], ext[..., :3, 3]
    out[..., :3, :3] = np.swapaxes(rot, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", rot, t)
    return out


def rpe(pred_ext: np.ndarray, gt_ext: np.ndarray) -> tuple[float, float]:
    """Relative pose error between consecutive frames (Sturm et al. 2012): (translation RMSE, rotation mean deg).

    The predicted trajectory is first brought to the ground truth's scale by the Sim(3) of `ate`.
    """
    s, _, _ = umeyama(camera_centres(pred_ext), camera_centres(gt_ext))
    p, g = _c2w(pred_ext), _c2w(gt_ext)
    p[:, :3, 3] *= s
    rel_p = np.linalg.inv(p[:-1]) @ p[1:]
    rel_g = np.linalg.inv(g[:-1]) @ g[1:]
    err = np.linalg.inv(rel_g) @ rel_p
    return float(np.sqrt(np.mean(np.sum(err[:, :3, 3] ** 2, -1)))), float(np.mean(rotation_angle(err[:, :3, :3])))


def relative_pose_errors(pred_ext: np.ndarray, gt_ext: np.ndarray):
    """For every pair (i<j): rotation error (deg) and translation-direction error (deg) of the relative pose."""
    i, j = np.triu_indices(len(pred_ext), 1)

    def rel(ext):
        c2w = _c2w(ext)
        return np.linalg.inv(c2w[i]) @ c2w[j]

    rp, rg = rel(pred_ext), rel(gt_ext)
    r_err = rotation_angle(np.swapaxes(rp[:, :3, :3], -1, -2) @ rg[:, :3, :3])
    tp, tg = rp[:, :3, 3], rg[:, :3, 3]
    cos = np.sum(tp * tg, -1) / np.maximum(np.linalg.norm(tp, axis=-1) * np.linalg.norm(tg, axis=-1), 1e-12)
    t_err = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return r_err, t_err


def mean_average_accuracy(pred_ext: np.ndarray, gt_ext: np.ndarray, max_threshold: int = 30) -> float:
    """mAA(τ): the mean over thresholds 1..τ deg of the fraction of pairs with max(rot, trans) error below
    it (the area under the accuracy curve; VGGT / PoseDiffusion protocol, as AUC@30)."""
    r_err, t_err = relative_pose_errors(pred_ext, gt_ext)
    err = np.maximum(r_err, t_err)
    return float(np.mean([(err < th).mean() for th in range(1, max_threshold + 1)]))


def median_scale(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """The one scale that brings predicted depth to the ground truth's (median ratio over valid pixels)."""
    return np.median(gt[valid]) / np.median(pred[valid])


def depth_metrics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict:
    """Abs Rel and δ<1.25 after one median scale for the whole sequence (video-depth protocol)."""
    scale = median_scale(pred, gt, valid)
    p, g = pred[valid] * scale, gt[valid]
    ratio = np.maximum(p / g, g / p)
    return {"abs_rel": float(np.mean(np.abs(p - g) / g)), "delta_1.25": float(np.mean(ratio < 1.25)),
            "scale": float(scale)}


def chamfer(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Accuracy (mean pred->gt nearest distance), completeness (gt->pred) and their mean (overall)."""
    acc = cKDTree(gt).query(pred)[0]
    comp = cKDTree(pred).query(gt)[0]
    return {"accuracy": float(acc.mean()), "completeness": float(comp.mean()),
            "chamfer": float((acc.mean() + comp.mean()) / 2)}


def normal_consistency(pred_pts, pred_normals, gt_pts, gt_normals) -> float:
    """Mean |cos| between each point's normal and its nearest neighbour's in the other cloud, both ways."""
    _, i_pg = cKDTree(gt_pts).query(pred_pts)
    _, i_gp = cKDTree(pred_pts).query(gt_pts)
    a = np.abs(np.sum(pred_normals * gt_normals[i_pg], -1))
    b = np.abs(np.sum(gt_normals * pred_normals[i_gp], -1))
    return float((a.mean() + b.mean()) / 2)


def pointmap_normals(points_hw3: np.ndarray) -> np.ndarray:
    """Unit normals of an organised point map [h, w, 3] from central differences (edges replicated)."""
    dx = np.gradient(points_hw3, axis=1)
    dy = np.gradient(points_hw3, axis=0)
    n = np.cross(dx, dy)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def localization_errors(pred_ext, gt_ext, map_idx, query_idx, units_per_metre: float = 1.0) -> dict:
    """Query-pose errors after the Sim(3) that aligns the mapping cameras' centres to the ground truth.

    Rotation error (deg) and position error (GT units); medians and the fractions within (10 cm, 10°)
    and (20 cm, 20°) (VGG-T³'s visual-localization protocol), cm converted with `units_per_metre`.
    """
    sim = umeyama(camera_centres(pred_ext[map_idx]), camera_centres(gt_ext[map_idx]))
    rot = sim[1]
    pos = apply_sim3(sim, camera_centres(pred_ext[query_idx]))
    t_err = np.linalg.norm(pos - camera_centres(gt_ext[query_idx]), axis=-1)
    # camera-to-world rotations: the aligned prediction is rot · R_pred^T
    r_pred = rot @ np.swapaxes(pred_ext[query_idx][:, :3, :3], -1, -2)
    r_gt = np.swapaxes(gt_ext[query_idx][:, :3, :3], -1, -2)
    r_err = rotation_angle(np.swapaxes(r_pred, -1, -2) @ r_gt)
    return {"median_rotation_deg": float(np.median(r_err)), "median_translation": float(np.median(t_err)),
            "within_10cm_10deg": float(np.mean((t_err < 0.1 * units_per_metre) & (r_err < 10))),
            "within_20cm_20deg": float(np.mean((t_err < 0.2 * units_per_metre) & (r_err < 20))),
            "rotation_deg": r_err.tolist(), "translation": t_err.tolist()}
