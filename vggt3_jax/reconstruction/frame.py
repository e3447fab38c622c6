"""A reconstruction in the frame and scale of known camera poses (`Reconstruction.in_frame`, `--poses`).

A robust Sim(3) (x' = s·R·x + t) maps the predicted camera centres of the views with given poses onto the
given centres: pycolmap's LO-RANSAC (inliers: centres within INLIER_FRACTION of the given cameras' RMS
spread about their mean), refitted by least squares (Umeyama) on the inliers. Where the centres cannot fix
a rotation (two views, or centres on a line, e.g. a video walking straight), R is the robust mean of the
per-view rotations that take each predicted camera's orientation to the given one, and s, t are those of
the pair of views most others agree with (same inlier rule), refitted on its inliers. Every camera is
mapped by the Sim(3), the views with given poses then take them exactly, depth is multiplied by s, the
point head's points are mapped by the Sim(3) and the points from depth are unprojected again: all exports
follow. On-disk reconstructions are transformed a block of views at a time (`blocks.with_cameras`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from vggt3_jax.data.images import InputError
from vggt3_jax.io.colmap import pycolmap
from vggt3_jax.reconstruction.blocks import with_cameras
from vggt3_jax.reconstruction.poses import read_poses

INLIER_FRACTION = 0.1
COLLINEAR = 0.05  # second / first singular value of the centred centres below which they count as a line
POOR_FIT = 0.25  # a residual above this fraction of the given cameras' spread is warned about


@dataclasses.dataclass(frozen=True)
class Sim3:
    scale: float
    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3]

    def points(self, x) -> np.ndarray:
        """x' = s·R·x + t for points [..., 3]."""
        x = np.asarray(x, np.float64)
        return self.scale * x @ self.rotation.T + self.translation

    def cameras(self, ext) -> np.ndarray:
        """Camera-from-world [..., 3, 4] of the same cameras in the new frame: R_c·Rᵀ, s·t_c − R_c·Rᵀ·t."""
        ext = np.asarray(ext, np.float64)
        rot = ext[..., :3] @ self.rotation.T
        return np.concatenate([rot, (self.scale * ext[..., 3] - rot @ self.translation)[..., None]], -1)


@dataclasses.dataclass
class PoseAlignment:
    """How a reconstruction was put into the frame of given poses (saved as pose_alignment.json)."""

    source: str
    given: list  # names of the views with given poses (they take them exactly)
    outliers: list  # given views whose predicted centre disagrees (left out of the fit)
    scale: float
    rotation: list
    translation: list
    method: str  # "ransac" (centres) or "orientations" (two views or collinear centres)
    residual_rms: float  # predicted centres vs given ones after the Sim(3), RMS over the inliers (given units)
    residual_rms_all: float  # the same over every given view
    spread_rms: float  # the given centres' RMS distance from their mean (the scale of the residuals)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def lines(self) -> list[str]:
        n_in = len(self.given) - len(self.outliers)
        out = [f"poses: {len(self.given)} views posed from {self.source}, the others by a Sim(3) ({self.method}, "
               f"scale {self.scale:.6g}): camera-centre residual {self.residual_rms:.4g} RMS over {n_in} inliers "
               f"({100 * self.residual_rms / max(self.spread_rms, 1e-300):.2f} % of the given cameras' spread "
               f"{self.spread_rms:.4g}, in the poses' units)"]
        if self.residual_rms > POOR_FIT * self.spread_rms:
            out.append(f"  warning: the predicted cameras disagree with the given ones (residual "
                       f"{100 * self.residual_rms / self.spread_rms:.0f} % of their spread): the views without given "
                       "poses, and the depth scale, are unreliable")
        if self.outliers:
            out.append(f"  predicted centres far from the given ones (left out of the fit, poses still given): "
                       f"{', '.join(self.outliers)}")
        return out


def centres(ext) -> np.ndarray:
    ext = np.asarray(ext, np.float64)
    return -np.einsum("...ji,...j->...i", ext[..., :3], ext[..., 3])


def _sim3d(result) -> Sim3:
    return Sim3(float(result.scale), np.asarray(result.rotation.matrix(), np.float64),
                np.asarray(result.translation, np.float64))


def _least_squares(src, dst, rotation=None) -> Sim3:
    """Umeyama (pycolmap.estimate_sim3d), or s and t alone for a known rotation."""
    if rotation is None:
        est = pycolmap.estimate_sim3d(src, dst)
        if est is not None:
            return _sim3d(est)
        rotation = np.eye(3)
    a, b = src - src.mean(0), dst - dst.mean(0)
    s = float(np.sum(b * (a @ rotation.T)) / np.sum(a * a))
    return Sim3(s, rotation, dst.mean(0) - s * rotation @ src.mean(0))


def _mean_rotation(rots) -> np.ndarray:
    """Robust mean: the chordal mean, again over those within 3× the median angle (at least 5°) of it."""
    r = Rotation.from_matrix(rots)
    ang = (r.mean().inv() * r).magnitude()
    keep = ang <= max(3 * np.median(ang), np.radians(5))
    return r[keep].mean().as_matrix()


def fit(pred_ext, given_ext, names: list[str], seed: int = 0):
    """(Sim3, method, inlier mask) from predicted to given cameras [n, 3, 4] (see the module docstring)."""
    src, dst = centres(pred_ext), centres(given_ext)
    spread = np.sqrt(np.mean(np.sum((dst - dst.mean(0)) ** 2, -1)))
    if len(src) < 2 or spread == 0 or np.ptp(src, 0).max() == 0:
        what = "fewer than 2 views have given poses" if len(src) < 2 else "the camera centres coincide"
        raise InputError(f"--poses: {what} ({', '.join(names)}); a Sim(3) needs at least 2 given poses with "
                         "distinct centres to fix the scale")
    sv = [np.linalg.svd(c - c.mean(0), compute_uv=False) for c in (src, dst)]
    if len(src) >= 3 and min(v[1] / v[0] for v in sv) > COLLINEAR:
        opts = pycolmap.RANSACOptions()
        opts.max_error, opts.random_seed = INLIER_FRACTION * spread, seed
        est = pycolmap.estimate_sim3d_robust(src, dst, opts)
        sim = _sim3d(est["tgt_from_src"]) if est is not None else _least_squares(src, dst)
        inl = np.linalg.norm(sim.points(src) - dst, axis=-1) <= INLIER_FRACTION * spread
        if inl.sum() < 3:  # no three views agree: every given view counts
            inl = np.ones(len(src), bool)
        return _least_squares(src[inl], dst[inl]), "ransac", inl
    rot = _mean_rotation(np.asarray(given_ext)[:, :, :3].transpose(0, 2, 1) @ np.asarray(pred_ext)[:, :, :3])
    inl = _pair_consensus(src @ rot.T, dst, INLIER_FRACTION * spread, seed)
    return _least_squares(src[inl], dst[inl], rot), "orientations", inl


def _pair_consensus(a, b, thresh: float, seed: int, most: int = 2000) -> np.ndarray:
    """Inliers of the best scale and translation (b ≈ s·a + t) that two views fix, over all pairs (or
    `most` drawn ones); every view where no pair has two inliers."""
    n = len(a)
    i, j = np.triu_indices(n, 1)
    if len(i) > most:
        pick = np.random.default_rng(seed).choice(len(i), most, replace=False)
        i, j = i[pick], j[pick]
    da, db = a[j] - a[i], b[j] - b[i]
    norm = np.sum(da * da, -1)
    ok = norm > 0
    s = np.sum(da * db, -1)[ok] / norm[ok]
    t = (b[i] + b[j])[ok] / 2 - s[:, None] * (a[i] + a[j])[ok] / 2
    inl = np.linalg.norm(s[:, None, None] * a[None] + t[:, None] - b[None], axis=-1) <= thresh
    if not len(inl) or inl.sum(1).max() < 2:
        return np.ones(n, bool)
    return inl[np.argmax(inl.sum(1))]


def in_frame(rec, poses, seed: int = 0):
    """`rec` in the frame and scale of `poses` (a file, see `poses`, or {image name or view index:
    3×4 / 4×4 camera-from-world}); its `alignment` is the PoseAlignment."""
    given, where = read_poses(poses, rec.names)
    idx = sorted(given)
    names = [rec.names[i] for i in idx]
    pred, gt = np.asarray(rec.extrinsic, np.float64)[idx], np.stack([given[i] for i in idx])
    sim, method, inl = fit(pred, gt, names, seed)
    err = np.linalg.norm(sim.points(centres(pred)) - centres(gt), axis=-1)
    dst = centres(gt)
    ext = sim.cameras(rec.extrinsic)
    ext[idx] = gt
    out = with_cameras(rec, ext, rec.intrinsic, depth_scale=sim.scale, points=sim.points)
    report = PoseAlignment(where, names, [n for n, ok in zip(names, inl) if not ok], sim.scale,
                           sim.rotation.tolist(), sim.translation.tolist(), method,
                           float(np.sqrt(np.mean(err[inl] ** 2))), float(np.sqrt(np.mean(err ** 2))),
                           float(np.sqrt(np.mean(np.sum((dst - dst.mean(0)) ** 2, -1)))))
    before = rec.cameras_before_ba
    if before is not None:
        before = (sim.cameras(before[0]).astype(np.float32), before[1])
    return dataclasses.replace(out, alignment=report, cameras_before_ba=before)
