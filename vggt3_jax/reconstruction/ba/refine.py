"""Refined cameras for a reconstruction, by pycolmap: never worse than COLMAP alone on the same photos.

1. Correspondences (`database`): pycolmap's SIFT on the original images, matched over every view pair
   (up to `exhaustive_up_to` views; beyond, each view's best partners by the predicted overlap plus its
   neighbours in input order) and verified (RANSAC, relative poses), in a temporary COLMAP database whose
   cameras start from the predicted (or known) intrinsics. With a track head (VGGT-1B), its tracks are
   the matches instead (`tracks`), verified the same way.
2. The criterion: the share of the verified pairs' inlier matches in pairs that the predicted cameras
   explain — COLMAP's relative rotation of the pair within `agree_rot_deg` (10°) of the predicted one,
   and the median epipolar (Sampson) error of its matches under the predicted intrinsics and poses below
   `agree_deg` (2°, as an angle at a focal length of the image's larger side). At least `agree_min`
   (50 %): **BA** — COLMAP's point triangulator builds the tracks from the predicted poses of the agreeing views,
   pycolmap's bundle adjustment (Cauchy loss) refines poses, focal lengths (unless fixed) and points,
   observations reprojecting worse than `max_reproj_px` go, the tracks are triangulated again and it runs
   again; views still missing are then registered by COLMAP's incremental mapper continuing from that
   model (**BA + mapper**). Whatever the criterion says, COLMAP's incremental mapper also runs from
   scratch (**mapper**, its cameras starting from the prediction's intrinsics; without known intrinsics
   also from COLMAP's own guess and, for PINHOLE, its default SIMPLE_RADIAL model, as COLMAP alone),
   `mapper_runs` times from each start with different seeds. Of the models registering the most views
   and explaining at least 90 % of the most observations, BA's is taken if its mean reprojection error
   is within 25 % of the lowest (a near tie keeps the prediction's start), else the lowest-error run
   from COLMAP's own intrinsics, else the lowest-error run (`choose`).
3. The result is brought into the prediction's frame and scale by a robust Sim(3) from its camera centres
   to the predicted ones (LO-RANSAC), so depth maps (in the prediction's units) and every export stay
   consistent; with `fixed_poses`, into the frame of those poses, which are held fixed in bundle adjustment.
   Views neither path registers keep their predicted cameras and are named in the report. A pycolmap
   failure never aborts: the predicted cameras are kept and the report says why.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time

import numpy as np

from vggt3_jax.data.preprocess import intrinsics_to_model, intrinsics_to_original
from vggt3_jax.ops.geometry import extri_intri_to_pose_encoding, unproject_depth_map_to_point_map
from vggt3_jax.reconstruction.ba import database, solve
from vggt3_jax.reconstruction.ba import tracks as track_head
from vggt3_jax.reconstruction.ba.geometry import epipolar_angle, overlapping_pairs
from vggt3_jax.reconstruction.ba.report import RefineReport

__all__ = ["RefineReport", "refine", "with_cameras", "with_intrinsics"]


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


@dataclasses.dataclass(frozen=True)
class Options:
    fix_intrinsics: bool
    shared_camera: bool
    camera_model: str
    max_features: int
    max_pairs: int
    exhaustive_up_to: int
    agree_deg: float
    agree_rot_deg: float
    agree_min: float
    max_reproj_px: float
    min_inliers: int
    verify_px: float
    progress: bool
    mapper_runs: int = 2


def refine(rec, *, intrinsics=None, fix_intrinsics: bool | None = None, shared_camera: bool = False,
           camera_model: str = "PINHOLE", fixed_poses: dict | None = None, progress: bool = False,
           max_features: int = 8192, max_pairs: int = 20, exhaustive_up_to: int = 64, agree_deg: float = 2.0,
           agree_rot_deg: float = 10.0, agree_min: float = 0.5, max_reproj_px: float | None = None,
           min_inliers: int = 16, verify_px: float = 4.0, tracker=None, track_queries: int = 4,
           track_points: int = 512, mapper_runs: int = 2):
    """Refined cameras for `rec` -> (a new Reconstruction, RefineReport). See the module docstring.

    intrinsics: known K at the original image size ([3, 3] or [S, 3, 3]); they replace the predicted
    ones and stay fixed (fix_intrinsics defaults to True with them, False without).
    shared_camera: one camera (intrinsics) for every view, e.g. the frames of one video; every view's
    original image must then have the same size.
    camera_model: the COLMAP camera model refined: "PINHOLE" (fx, fy, cx, cy), "SIMPLE_RADIAL" (f, cx,
    cy, k) or "OPENCV" (fx, fy, cx, cy, k1, k2, p1, p2). The returned `intrinsic` is its pinhole part;
    every registered view's model and parameters (original pixels) are in the report's `cameras`.
    fixed_poses: {view index: [3, 4] camera-from-world in `rec`'s frame} held fixed in bundle
    adjustment (returned exactly); the result is then in the frame of those poses.
    progress: bars over feature extraction and the view pairs matched (or the query views tracked).
    agree_deg, agree_rot_deg, agree_min: the criterion choosing BA or the mapper (module docstring).
    max_reproj_px: observations reprojecting worse go (original pixels; default 4 px at 1024 px, at least 2).
    mapper_runs: how many times COLMAP's mapper runs from scratch from each start, each from its own
    seed (one run can converge to a wrong model; `choose` says which model is taken).
    tracker: correspondences from a track head (`tracks.model_tracker`) instead of SIFT: `track_points`
    corners in each of `track_queries` query views, followed through every view.
    """
    fixed = _check(rec, camera_model, shared_camera, fixed_poses)
    known = intrinsics is not None
    if known:
        rec = with_intrinsics(rec, intrinsics)
    side = max(max(f.orig_hw) for f in rec.frames)
    opts = Options((known if fix_intrinsics is None else bool(fix_intrinsics)), bool(shared_camera), camera_model,
                   max_features, max_pairs, exhaustive_up_to, agree_deg, agree_rot_deg, agree_min,
                   max_reproj_px or max(2.0, 4.0 * side / 1024), min_inliers, verify_px, progress,
                   max(1, int(mapper_runs)))
    K_orig = (np.broadcast_to(np.asarray(intrinsics, np.float64), (len(rec.frames), 3, 3)).copy() if known else
              np.stack([intrinsics_to_original(k, f) for k, f in zip(rec.intrinsic.astype(np.float64), rec.frames)]))
    if shared_camera:  # one camera: the views' mean
        K_orig[:] = K_orig.mean(0)
    ext = rec.extrinsic.astype(np.float64)
    for v, pose in fixed.items():
        ext[v] = pose
    report = RefineReport.empty(rec.names, "SIFT" if tracker is None else "track head")
    start, model = time.time(), None
    with tempfile.TemporaryDirectory(prefix="vggt3_ba_") as tmp:
        try:
            model = _run(rec, tmp, K_orig, ext, fixed, opts, report, tracker, track_queries, track_points)
        except Exception as e:  # noqa: BLE001 — any pycolmap failure: keep the prediction, say why
            report.error, model = f"{type(e).__name__}: {e}", None
        out = _result(rec, model, K_orig, ext, fixed, report)
    report.seconds = time.time() - start
    return out, report


def _check(rec, camera_model, shared_camera, fixed_poses) -> dict:
    s = len(rec.frames)
    if s < 2:
        raise ValueError("bundle adjustment needs at least 2 views")
    if camera_model not in database.CAMERA_MODELS:
        raise ValueError(f"camera_model must be one of {', '.join(database.CAMERA_MODELS)}; got {camera_model!r}")
    if shared_camera and len({tuple(f.orig_hw) for f in rec.frames}) > 1:
        raise ValueError("shared_camera needs every original image to have the same size; got "
                         f"{sorted({tuple(f.orig_hw) for f in rec.frames})}")
    fixed = {}
    for v, pose in (fixed_poses or {}).items():
        pose = np.asarray(pose, np.float64)
        if not (isinstance(v, (int, np.integer)) and 0 <= v < s) or pose.shape != (3, 4) or not np.isfinite(pose).all():
            raise ValueError(f"fixed_poses must map view indices in [0, {s}) to finite [3, 4] camera-from-world "
                             f"matrices; got {v!r} -> shape {pose.shape}")
        fixed[int(v)] = pose
    return fixed


def _correspond(rec, tmp, K_orig, opts: Options, report, tracker, track_queries, track_points):
    """The database with verified matches; its cameras start from K_orig -> (path, {view: (image, camera)})."""
    db = os.path.join(tmp, "database.db")
    names = database.write_images(rec, tmp)
    if tracker is None:
        database.extract(db, tmp, names, shared=opts.shared_camera, max_features=opts.max_features,
                         progress=opts.progress)
    else:
        kps, matches = track_head.correspondences(rec, tracker, queries=track_queries, max_points=track_points,
                                                  progress=opts.progress)
        database.import_tracks(db, tmp, names, kps, matches, shared=opts.shared_camera)
    ids = database.image_ids(db)
    cameras = {cid: database.camera(K_orig[v], rec.frames[v].orig_hw, opts.camera_model, cid, opts.fix_intrinsics)
               for v, (_, cid) in sorted(ids.items(), reverse=True)}  # shared: view 0's
    database.set_cameras(db, cameras)
    if tracker is None:
        p = rec.predictions
        pairs = overlapping_pairs(rec.depth.astype(np.float64), p["intrinsic"].astype(np.float64),
                                  p["extrinsic"].astype(np.float64), rec._inside_original(), opts.max_pairs,
                                  exhaustive_up_to=opts.exhaustive_up_to)
        database.match(db, tmp, pairs, max_error_px=opts.verify_px, progress=opts.progress)
    else:
        pairs = sorted(matches)
        database.verify(db, opts.verify_px)
    report.pairs_matched = len(pairs)
    return db, ids, cameras


def _agreement(geoms: dict, K_orig, ext, frames, opts: Options):
    """(the share of the verified pairs' inlier matches in pairs that the predicted cameras explain, the
    views agreeing on at least half of theirs, pairs compared). A pair agrees when its relative rotation
    (COLMAP's, from the matches and the start intrinsics) is within `agree_rot_deg` of the predicted one
    AND the median epipolar error of its matches under the predicted cameras is below `agree_deg`
    (`geometry.epipolar_angle`): either alone can agree with a wrong prediction (wrong intrinsics make
    the rotations agree; the epipolar test is blind to some turns)."""
    votes: dict = {}
    agree = []  # (agrees, inliers): a pair's vote weighs its inlier count
    for (i, j), (xy_i, xy_j, rot) in geoms.items():
        side = float(max(*frames[i].orig_hw, *frames[j].orig_hw))
        err = np.median(epipolar_angle(K_orig[i], K_orig[j], ext[i], ext[j], xy_i, xy_j, side))
        ok = bool(err < opts.agree_deg)
        if rot is not None:
            cos = (np.trace((ext[j][:, :3] @ ext[i][:, :3].T).T @ rot) - 1) / 2
            ok &= bool(np.degrees(np.arccos(np.clip(cos, -1, 1))) < opts.agree_rot_deg)
        agree.append((ok, len(xy_i)))
        for v in (i, j):
            votes.setdefault(v, []).append(agree[-1])
    share = lambda b: sum(n for ok, n in b if ok) / max(sum(n for _, n in b), 1)  # noqa: E731
    views = sorted(v for v, b in votes.items() if share(b) >= 0.5)
    return float(share(agree)), views, len(agree)


def _run(rec, tmp, K_orig, ext, fixed, opts: Options, report, tracker, track_queries, track_points):
    db, ids, cameras = _correspond(rec, tmp, K_orig, opts, report, tracker, track_queries, track_points)
    geoms = database.verified(db)
    report.pairs_verified = len(geoms)
    share, agreeing, compared = _agreement(geoms, K_orig, ext, rec.frames, opts)
    report.criterion = {"agreeing_pairs": share, "pairs_compared": compared, "agree_deg": opts.agree_deg,
                        "agree_rot_deg": opts.agree_rot_deg, "agree_min": opts.agree_min}
    if not geoms:
        return None
    models = {}  # path -> model
    if share >= opts.agree_min and len(set(agreeing) | set(fixed)) >= 2:
        path, model = _ba_path(db, tmp, ids, cameras, ext, sorted(set(agreeing) | set(fixed)), fixed, geoms, opts)
        models[path] = model
    _mapped(models, "mapper", db, tmp, opts, len(ext))
    if not opts.fix_intrinsics:  # COLMAP's own start (a focal length of 1.2 x the larger side), as COLMAP alone
        model = "SIMPLE_RADIAL" if opts.camera_model == "PINHOLE" else opts.camera_model  # COLMAP's default
        database.set_cameras(db, {cid: database.camera(_default_K(cam), (cam.height, cam.width), model, cid, False)
                                  for cid, cam in cameras.items()})
        _mapped(models, "mapper (COLMAP's intrinsics)", db, tmp, opts, len(ext))
    score = {k: (m.num_reg_images(), m.compute_num_observations(), m.compute_mean_reprojection_error())
             for k, m in models.items() if m is not None}
    report.criterion["candidates"] = {k: list(v) for k, v in score.items()}
    if not score or max(score.values())[0] < 2:
        return None
    chosen = choose(score)
    report.path, report.criterion["chosen"] = chosen.split(", seed")[0], chosen
    return _into_frame(models[chosen], ext, fixed, opts, report)


def choose(score: dict) -> str:
    """The candidate {name: (views, observations, mean reprojection px)} taken, of those registering the
    most views and explaining at least CLOSE_OBS of the most observations among them: BA from the
    prediction if its error is within BA_EDGE of the lowest (a near tie keeps the prediction's start),
    else the mapper run from COLMAP's own intrinsics with the lowest error, else any mapper run's lowest.
    Observations alone mislead: a run that converged to a wrong model can explain more of them, worse (on
    the HoloLens clip 11,227 at 0.74 px and 28° off, against 11,011 at 0.50 px and 0.7°). Started from
    the demo model's intrinsics, the mapper lands a few degrees off where COLMAP's own guess does not
    (templeRing: 46,269 at 0.293 px and 2.5° against 47,509 at 0.296 px and 0.9°), and the data cannot
    tell the two apart; so the prediction's intrinsics are kept only where they register more views or
    explain more observations, and otherwise the mapper does what COLMAP alone would."""
    most = max(v[0] for v in score.values())
    top = {k: v for k, v in score.items() if v[0] == most}
    obs = max(v[1] for v in top.values())
    close = {k: v[2] for k, v in top.items() if v[1] >= CLOSE_OBS * obs}
    low = min(close.values())
    ba = [k for k in close if k.startswith("BA") and close[k] * (1 - BA_EDGE) <= low]
    own = [k for k in close if k.startswith("mapper (COLMAP's intrinsics)")]
    return min(ba or own or close, key=close.get)


CLOSE_OBS = 0.9
# BA from a good start and the mapper reach the same cameras at errors up to ~11 % apart (a synthetic
# scene 3° off: 0.130 px against 0.117 px); a mapper run gone wrong is ~50 % worse (0.74 against 0.50 px)
BA_EDGE = 0.2


def _mapped(models: dict, name: str, db, tmp, opts: Options, num_views: int) -> None:
    """COLMAP's mapper from scratch, opts.mapper_runs times from different seeds, into `models`."""
    for seed in range(opts.mapper_runs):
        key = name if seed == 0 else f"{name}, seed {seed}"
        models[key] = solve.map_views(db, tmp, f"mapped_{len(models)}", fix_intrinsics=opts.fix_intrinsics,
                                      num_views=num_views, seed=seed)


def _default_K(cam) -> np.ndarray:
    f = 1.2 * max(cam.width, cam.height)
    return np.array([[f, 0, cam.width / 2], [0, f, cam.height / 2], [0, 0, 1.0]])


def _ba_path(db, tmp, ids, cameras, ext, views, fixed, geoms, opts: Options):
    """BA from the predicted poses of `views`; the views it could not place then go to COLMAP's mapper
    continuing from that model -> (path, model)."""
    model = _adjust_from_prediction(db, tmp, ids, cameras, ext, views, fixed, opts)
    matched = {v for pair in geoms for v in pair}
    if matched - set(solve.registered(model)):
        more = solve.map_views(db, tmp, "continued", fix_intrinsics=opts.fix_intrinsics, num_views=len(ext),
                               start=model)
        if more is not None and more.num_reg_images() > model.num_reg_images():
            solve.adjust(more, fix_intrinsics=opts.fix_intrinsics, refine_extra=True, constant=set(fixed))
            return "BA + mapper", more
    return "BA", model


def _adjust_from_prediction(db, tmp, ids, cameras, ext, views, fixed, opts: Options):
    """BA from the predicted poses: triangulate, adjust, filter, re-triangulate from the refined poses, adjust."""
    model = solve.start_model(db, ids, cameras, ext, [v for v in views if v in ids])
    for _ in range(2):
        model = solve.triangulate(model, db, tmp)
        solve.adjust(model, fix_intrinsics=opts.fix_intrinsics, refine_extra=True, constant=set(fixed))
        solve.filter_model(model, opts.max_reproj_px, opts.min_inliers, keep=set(fixed))
    solve.adjust(model, fix_intrinsics=opts.fix_intrinsics, refine_extra=True, constant=set(fixed))
    return model


def _into_frame(model, ext, fixed, opts: Options, report):
    """The model in the frame of the given poses (held fixed in a last adjustment) or of the prediction."""
    reg = solve.registered(model)
    given = {v: ext[v] for v in fixed if v in reg}
    if report.path != "BA" or len(given) < 2:  # BA with two given poses is in their frame already
        report.scale = solve.align(model, given if len(given) >= 3 else {v: ext[v] for v in range(len(ext))})
    if given:
        for v, pose in given.items():
            solve.set_pose(model, reg[v], pose)
        solve.adjust(model, fix_intrinsics=opts.fix_intrinsics, refine_extra=True, constant=set(given))
        solve.filter_model(model, opts.max_reproj_px, opts.min_inliers, keep=set(given))
    return model


def _result(rec, model, K_orig, ext, fixed, report):
    """The refined cameras where the model registered a view, the predicted (or given) ones elsewhere."""
    names, s = rec.names, len(rec.frames)
    ext_out, K_out = ext.copy(), rec.intrinsic.astype(np.float64).copy()
    reg = solve.registered(model) if model is not None else {}
    for v, image_id in reg.items():
        image = model.images[image_id]
        ext_out[v] = image.cam_from_world().matrix()
        cam = model.cameras[image.camera_id]
        K_out[v] = intrinsics_to_model(np.asarray(cam.calibration_matrix(), np.float64), rec.frames[v])
        report.cameras[names[v]] = {"model": cam.model_name, "params": [float(x) for x in cam.params]}
    for v, pose in fixed.items():
        ext_out[v] = pose
    report.refined = [names[v] for v in sorted(reg)]
    report.dropped = [names[v] for v in range(s) if v not in reg]
    if model is not None and reg:
        report.tracks = model.num_points3D()
        for pt in model.points3D.values():
            for el in pt.track.elements:
                report.inliers[names[solve.view_of(model, el.image_id)]] += 1
        report.reproj_before_px, report.reproj_after_px = solve.reprojection(model, K_orig, ext)
    return with_cameras(rec, ext_out, K_out)
