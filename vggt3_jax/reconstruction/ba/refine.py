"""Bundle adjustment of a reconstruction's cameras (pycolmap), from correspondences checked against the
predicted geometry.

Correspondences (vggt3_jax.reconstruction.ba.matching): SIFT features matched across the views to compare, kept where
a RANSAC epipolar geometry and the predicted depth agree; tracks join the matches across views. With a
model that has a track head, its tracks replace SIFT (vggt3_jax.reconstruction.ba.tracks), checked the same way. The
largest group of views connected by tracks is adjusted; each 3-D point starts triangulated from the
predicted cameras (or, for narrow baselines, lifted with the predicted depth). pycolmap's bundle
adjustment (Cauchy loss, gauge fixed by two cameras) refines poses, focal lengths (unless fixed) and
points; observations that still reproject badly are removed and it runs again. A view left with too
few inliers keeps its predicted camera and is named in the report: one hard view never aborts the run.
Features and bundle adjustment use the original images (the model sees at most 518 px); the refined
focal lengths are returned at the model-input resolution.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys

import numpy as np

from vggt3_jax.data.preprocess import intrinsics_to_model, intrinsics_to_original
from vggt3_jax.ops.geometry import extri_intri_to_pose_encoding, unproject_depth_map_to_point_map
from vggt3_jax.reconstruction.ba.matching import correspondences, largest_component, lift, project, triangulate
from vggt3_jax.reconstruction.ba.tracks import correspondences as tracked


@dataclasses.dataclass
class RefineReport:
    refined: list  # view names whose cameras bundle adjustment refined
    dropped: list  # view names left with too few inliers (their predicted cameras are kept)
    inliers: dict  # name -> observations that survived the final filter
    tracks: int
    reproj_before_px: float  # mean reprojection error of the kept observations, predicted cameras
    reproj_after_px: float  # the same observations after bundle adjustment
    source: str = "SIFT"  # where the correspondences came from: "SIFT" or "track head"

    def to_json(self) -> dict:
        nan_free = lambda x: None if isinstance(x, float) and not np.isfinite(x) else x  # noqa: E731
        return {k: nan_free(v) for k, v in dataclasses.asdict(self).items()}

    def lines(self) -> list[str]:
        if not self.refined:
            return ["bundle adjustment: no view had enough matches consistent with the predicted geometry; "
                    "the predicted cameras are kept"]
        out = [f"bundle adjustment: {len(self.refined)} views refined, {self.tracks} tracks ({self.source}), "
               f"mean reprojection error {self.reproj_before_px:.2f} px -> {self.reproj_after_px:.2f} px"]
        if self.dropped:
            out.append(f"  kept the predicted camera (too few inliers) for: {', '.join(self.dropped)}")
        return out


def _colmap_model(names, sizes_hw, K, ext, kps, tracks, points, colors, views):
    import pycolmap

    rec = pycolmap.Reconstruction()
    for i in views:
        cam = pycolmap.Camera(model="PINHOLE", width=int(sizes_hw[i][1]), height=int(sizes_hw[i][0]),
                              params=[K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2]], camera_id=i + 1)
        rec.add_camera_with_trivial_rig(cam)
        image = pycolmap.Image(name=names[i], keypoints=kps[i], camera_id=i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(ext[i][:, :3]), ext[i][:, 3]))
    ids = []
    for track, xyz, rgb in zip(tracks, points, colors):
        tr = pycolmap.Track()
        for v, k in track:
            tr.add_element(v + 1, k)
        ids.append(rec.add_point3D(np.asarray(xyz, np.float64), tr, np.asarray(rgb, np.uint8)))
    return rec, ids


def _observations(rec):
    """(image_id, point2D index, point3D id, reprojection error px) of every observation."""
    out = []
    for pid, pt in rec.points3D.items():
        for el in pt.track.elements:
            image = rec.images[el.image_id]
            xy = image.project_point(pt.xyz)
            err = np.inf if xy is None else float(np.linalg.norm(xy - image.points2D[el.point2D_idx].xy))
            out.append((el.image_id, el.point2D_idx, pid, err))
    return out


def _adjust(rec, refine_focal: bool):
    """pycolmap's bundle adjuster over every registered view, gauge fixed by two cameras (a free
    similarity would leave the normal equations singular), Cauchy loss, its log lines silenced."""
    import pycolmap

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length, opts.refine_principal_point, opts.refine_extra_params = refine_focal, False, False
    opts.print_summary = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY  # robust to the matches that slip through
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    with _native_stderr_quiet():
        pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()


@contextlib.contextmanager
def _native_stderr_quiet():
    """COLMAP and Ceres log through glog straight to file descriptor 2, whatever pycolmap.logging says."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _filter(rec, max_px: float, min_inliers: int):
    """Remove observations reprojecting worse than max_px, then de-register the views left with fewer than
    min_inliers and those no longer connected (by shared points) to the largest group: bundle adjustment
    fixes the gauge once, so a second group would float free."""
    for image_id, idx, pid, err in _observations(rec):
        if err > max_px and rec.exists_point3D(pid):
            rec.delete_observation(image_id, idx)
    while True:
        counts = {i: 0 for i in rec.reg_image_ids()}
        for image_id, *_ in _observations(rec):
            counts[image_id] += 1
        strong = [i for i, c in counts.items() if c >= min_inliers]
        tracks = [[(el.image_id, 0) for el in pt.track.elements] for pt in rec.points3D.values()]
        keep = set(largest_component([[e for e in t if e[0] in strong] for t in tracks], strong))
        weak = [i for i in counts if i not in keep]
        if not weak:
            return
        for i in weak:
            rec.deregister_frame(rec.images[i].frame_id)


def _align(ext_pred, ext_ref, views):
    """Refined cameras in the predicted frame and scale: the first refined view keeps its predicted pose,
    the camera centres keep the predicted spread (bundle adjustment fixes neither)."""
    r = views[0]
    rot_a = ext_ref[r][:, :3].T @ ext_pred[r][:, :3]  # predicted world -> refined world (rotation)
    centre = lambda e: -e[:, :3].T @ e[:, 3]  # noqa: E731
    c_pred = np.stack([centre(ext_pred[i]) for i in views])
    c_ref = np.stack([centre(ext_ref[i]) for i in views])
    spread_ref = np.linalg.norm(c_ref - c_ref[0], axis=-1).mean()
    scale = spread_ref / max(np.linalg.norm(c_pred - c_pred[0], axis=-1).mean(), 1e-12) if len(views) > 1 else 1.0
    out = ext_pred.copy()
    for k, i in enumerate(views):
        rot = ext_ref[i][:, :3] @ rot_a
        c = rot_a.T @ (c_ref[k] - c_ref[0]) / max(scale, 1e-12) + c_pred[0]
        out[i] = np.concatenate([rot, (-rot @ c)[:, None]], axis=1)
    return out


def with_intrinsics(rec, K_orig):
    """`rec` with known intrinsics (original image size; [3, 3] shared or [S, 3, 3]) replacing the
    predicted ones, and the outputs that depend on them (pose encoding, points from depth) recomputed."""
    K_orig = np.asarray(K_orig, np.float64)
    if K_orig.shape == (3, 3):
        K_orig = np.broadcast_to(K_orig, (len(rec.frames), 3, 3))
    ok = K_orig.shape == (len(rec.frames), 3, 3)
    if not ok or not np.isfinite(K_orig).all() or (K_orig[:, [0, 1], [0, 1]] <= 0).any():
        raise ValueError(f"intrinsics must be finite [3, 3] or [{len(rec.frames)}, 3, 3] with positive focal "
                         f"lengths; got shape {K_orig.shape}")
    K = np.stack([intrinsics_to_model(k, f) for k, f in zip(K_orig, rec.frames)])
    return with_cameras(rec, rec.extrinsic, K)


def with_cameras(rec, extrinsic, intrinsic):
    """`rec` with these cameras ([S, 3, 4] camera-from-world, [S, 3, 3] at model size) and the outputs
    that depend on them (pose encoding, points from depth) recomputed."""

    p = dict(rec.predictions)
    p["extrinsic"], p["intrinsic"] = np.asarray(extrinsic, np.float32), np.asarray(intrinsic, np.float32)
    hw = p["images"].shape[-2:]
    p["pose_enc"] = np.asarray(extri_intri_to_pose_encoding(p["extrinsic"], p["intrinsic"], hw))
    p["world_points_from_depth"] = np.asarray(unproject_depth_map_to_point_map(p["depth"], p["extrinsic"],
                                                                                p["intrinsic"]))
    return dataclasses.replace(rec, predictions=p)


def refine(rec, *, intrinsics=None, fix_intrinsics: bool | None = None, shared_camera: bool = False,
           camera_model: str = "PINHOLE", fixed_poses: dict | None = None, progress: bool = False,
           max_features: int = 4096, max_pairs: int = 10, thresh_px: float | None = None,
           max_reproj_px: float | None = None, min_inliers: int = 16, tracker=None, track_queries: int = 4,
           track_points: int = 512):
    """Refined cameras for `rec` -> (a new Reconstruction, RefineReport). See the module docstring.

    intrinsics: known K at the original image size ([3, 3] or [S, 3, 3]); they replace the predicted
    ones and stay fixed (fix_intrinsics defaults to True with them, False without).
    shared_camera: one camera (intrinsics) for every view, e.g. the frames of one video; then every
    view's original image must have the same size.
    camera_model: the COLMAP camera model bundle adjustment fits: "PINHOLE" (fx, fy, cx, cy),
    "SIMPLE_RADIAL" (f, cx, cy, k) or "OPENCV" (fx, fy, cx, cy, k1, k2, p1, p2). The returned
    `intrinsic` is the pinhole part; distortion parameters are in the report (`cameras`).
    fixed_poses: {view index: [3, 4] camera-from-world in `rec`'s frame} held fixed in bundle
    adjustment; the result is then in the frame of those poses (no Sim(3) back to the prediction).
    progress: bars over feature extraction and the view pairs matched (or the query views tracked).
    tracker: correspondences from a track head (`tracks.model_tracker`) instead of SIFT: `track_points`
    corners in each of `track_queries` query views, followed through every view.
    """
    if shared_camera or camera_model != "PINHOLE" or fixed_poses:
        raise NotImplementedError("shared_camera, camera_model and fixed_poses arrive with the pycolmap pipeline")
    known = None
    if intrinsics is not None:
        rec = with_intrinsics(rec, intrinsics)
        known = np.broadcast_to(np.asarray(intrinsics, np.float64), (len(rec.frames), 3, 3))
    fix = (intrinsics is not None) if fix_intrinsics is None else fix_intrinsics
    names, frames, (s, _, h, w) = rec.names, rec.frames, rec.predictions["images"].shape
    if s < 2:
        raise ValueError("bundle adjustment needs at least 2 views")
    thresh = thresh_px or 0.1 * max(h, w)
    orig_side = max(max(f.orig_hw) for f in frames)
    max_reproj = max_reproj_px or max(2.0, 8.0 * orig_side / 1024)
    K, ext, depth = rec.intrinsic.astype(np.float64), rec.extrinsic.astype(np.float64), rec.depth.astype(np.float64)
    epipolar = max(1.0, orig_side / 1024)
    if tracker is None:
        kps, kps_m, tracks = correspondences(rec, max_features, max_pairs, thresh, epipolar, progress)
    else:
        kps, kps_m, tracks = tracked(rec, tracker, queries=track_queries, max_points=track_points,
                                     thresh_px=thresh, epipolar_px=epipolar, progress=progress)
    source = "SIFT" if tracker is None else "track head"
    seen = np.bincount([v for t in tracks for v, _ in t], minlength=s)
    views = [i for i in range(s) if seen[i] >= min_inliers]
    for _ in range(2):  # keep the tracks' observations in those views, then their best-connected group
        tracks = [t for t in ([(v, k) for v, k in t if v in views] for t in tracks) if len(t) >= 2]
        views = largest_component(tracks, views)
    if len(views) < 2 or not tracks:
        return rec, RefineReport([], names, dict.fromkeys(names, 0), 0, float("nan"), float("nan"), source)
    # known intrinsics go into the adjustment exactly as given (original pixels, like the keypoints)
    K_orig = known if known is not None else np.stack([intrinsics_to_original(k, f) for k, f in zip(K, frames)])
    points = [_initial_point(t, kps, kps_m, depth, K, K_orig, ext, 4 * max_reproj) for t in tracks]
    rgb = np.moveaxis(rec.predictions["images"], 1, -1)
    colors = [(rgb[v][tuple(np.clip(np.floor(kps_m[v][k][::-1]).astype(int), 0, [h - 1, w - 1]))] * 255).round()
              for (v, k), *_ in tracks]  # each track's first observation
    model, ids = _colmap_model(names, [f.orig_hw for f in frames], K_orig, ext, kps, tracks, points, colors, views)
    for _ in range(2):  # adjust, drop what still reprojects badly, adjust again
        _adjust(model, not fix)
        _filter(model, max_reproj, min_inliers)
    return _result(rec, model, dict(zip(ids, points)), K_orig, ext, source)


def _initial_point(track, kps, kps_m, depth, K, K_orig, ext, max_err):
    """Triangulated from the initial cameras where that reprojects within max_err (wide baselines),
    else the median of the observations lifted with the predicted depth."""
    xyz, err = triangulate(K_orig, ext, [kps[v][k] for v, k in track], [v for v, _ in track])
    if err <= max_err:
        return xyz
    return np.median(np.stack([lift(depth[v], K[v], ext[v], kps_m[v][k][None])[0] for v, k in track]), 0)


def _result(rec, model, initial: dict, K_orig, ext, source: str):
    names = rec.names
    refined = sorted(i - 1 for i in model.reg_image_ids())
    obs = _observations(model)
    inliers = dict.fromkeys(names, 0)
    before = []
    for image_id, idx, pid, _ in obs:
        inliers[names[image_id - 1]] += 1
        xy, _ = project(K_orig[image_id - 1], ext[image_id - 1], initial[pid][None])
        before.append(np.linalg.norm(xy[0] - model.images[image_id].points2D[idx].xy))
    ext_ref, K_new = ext.copy(), rec.intrinsic.astype(np.float64).copy()
    for i in refined:
        ext_ref[i] = model.images[i + 1].cam_from_world().matrix()
        fx, fy, _, _ = model.cameras[i + 1].params
        sx, sy = rec.frames[i].scale_xy
        K_new[i, 0, 0], K_new[i, 1, 1] = fx / sx, fy / sy
    out = with_cameras(rec, _align(ext, ext_ref, refined) if refined else ext, K_new)
    report = RefineReport([names[i] for i in refined], [n for i, n in enumerate(names) if i not in refined],
                          inliers, model.num_points3D(), float(np.mean(before)) if before else float("nan"),
                          float(np.mean([e for *_, e in obs])) if obs else float("nan"), source)
    return out, report
