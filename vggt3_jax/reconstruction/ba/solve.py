"""Cameras from pycolmap's verified correspondences: bundle adjustment from the predicted cameras, or
COLMAP's incremental mapper, then the result brought into the frame of the predicted (or given) cameras.

Every function takes the temporary database (`database`) and returns or edits a pycolmap.Reconstruction
whose image ids are the database's; view i is the image named `database.NAME.format(i)`.
"""

from __future__ import annotations

import os

import numpy as np

from vggt3_jax.io.colmap import pycolmap
from vggt3_jax.reconstruction.ba.database import NAME, native_quiet
from vggt3_jax.reconstruction.ba.geometry import project


def view_of(model, image_id: int) -> int:
    return int(model.images[image_id].name[:-4])


def registered(model) -> dict:
    """{view index: image_id} of the registered images."""
    return {view_of(model, i): i for i in model.reg_image_ids()}


def start_model(db_path, ids: dict, cameras: dict, ext, views) -> pycolmap.Reconstruction:
    """The predicted (or given) poses of `views` with the database's keypoints and the start cameras."""
    model = pycolmap.Reconstruction()
    for cam in cameras.values():
        model.add_camera_with_trivial_rig(cam)
    db = pycolmap.Database.open(db_path)
    try:
        for v in views:
            image_id, cam_id = ids[v]
            kp = np.asarray(db.read_keypoints(image_id), np.float64)[:, :2]
            image = pycolmap.Image(name=NAME.format(v), keypoints=kp, camera_id=cam_id, image_id=image_id)
            model.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.asarray(ext[v], np.float64)))
    finally:
        db.close()
    return model


def triangulate(model, db_path, folder: str) -> pycolmap.Reconstruction:
    """COLMAP's point triangulator: tracks from the verified matches, points from the fixed poses."""
    opts = mapper_options(fix_intrinsics=True, num_views=model.num_images())
    out = os.path.join(folder, "triangulated")
    os.makedirs(out, exist_ok=True)
    with native_quiet():
        return pycolmap.triangulate_points(model, db_path, folder, out, clear_points=True, options=opts,
                                           refine_intrinsics=False)


def adjust(model, *, fix_intrinsics: bool, refine_extra: bool, constant: set):
    """pycolmap's bundle adjuster (Cauchy loss) over every registered view; the views in `constant`
    keep their poses, and with fewer than two of them two cameras fix the gauge."""
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = not fix_intrinsics
    opts.refine_principal_point = False
    opts.refine_extra_params = refine_extra and not fix_intrinsics
    opts.print_summary = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY  # robust to matches that slip through
    config = pycolmap.BundleAdjustmentConfig()
    reg = registered(model)
    for image_id in reg.values():
        config.add_image(image_id)
    fixed = [reg[v] for v in constant if v in reg]
    for image_id in fixed:
        config.set_constant_rig_from_world_pose(model.images[image_id].frame_id)
    if len(fixed) < 2:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    with native_quiet():
        pycolmap.create_default_bundle_adjuster(opts, config, model).solve()


def observations(model):
    """(view [n], image_id [n], point2D index [n], xyz [n, 3], observed xy [n, 2]) of every observation."""
    rows, xyz, obs = [], [], []
    for pid, pt in model.points3D.items():
        for el in pt.track.elements:
            rows.append((view_of(model, el.image_id), el.image_id, el.point2D_idx, pid))
            xyz.append(pt.xyz)
            obs.append(model.images[el.image_id].points2D[el.point2D_idx].xy)
    rows = np.asarray(rows, np.int64).reshape(-1, 4)
    return rows, np.asarray(xyz, np.float64).reshape(-1, 3), np.asarray(obs, np.float64).reshape(-1, 2)


def errors(model, rows, xyz, obs) -> np.ndarray:
    """Reprojection error (px) of each observation under the model's cameras (inf behind a camera)."""
    out = np.full(len(rows), np.inf)
    for k, (_, image_id, _, _) in enumerate(rows):
        xy = model.images[image_id].project_point(xyz[k])
        if xy is not None:
            out[k] = np.linalg.norm(np.asarray(xy) - obs[k])
    return out


def filter_model(model, max_px: float, min_obs: int, keep: set) -> None:
    """Remove observations reprojecting worse than max_px, then de-register views left with fewer than
    min_obs (those in `keep`, the given poses, stay)."""
    rows, xyz, obs = observations(model)
    for (_, image_id, idx, pid), err in zip(rows, errors(model, rows, xyz, obs)):
        if err > max_px and model.exists_point3D(int(pid)):
            model.delete_observation(int(image_id), int(idx))
    counts = {i: 0 for i in model.reg_image_ids()}
    for pt in model.points3D.values():
        for el in pt.track.elements:
            counts[el.image_id] += 1
    for image_id, n in counts.items():
        if n < min_obs and view_of(model, image_id) not in keep:
            model.deregister_frame(model.images[image_id].frame_id)


def mapper_options(*, fix_intrinsics: bool, num_views: int, seed: int = 0) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = min(os.cpu_count() or 1, 8)
    opts.random_seed = seed
    opts.min_model_size = min(10, max(2, num_views // 2))
    opts.ba_refine_focal_length = opts.ba_refine_extra_params = not fix_intrinsics
    opts.mapper.abs_pose_refine_focal_length = opts.mapper.abs_pose_refine_extra_params = not fix_intrinsics
    return opts


def map_views(db_path, folder: str, name: str, *, fix_intrinsics: bool, num_views: int, start=None, seed: int = 0):
    """COLMAP's incremental mapper -> its largest model, or None. `start`: a model to continue from
    (the views bundle adjustment placed), the mapper then registers the others. `seed`: its RANSAC's
    (runs from other seeds can converge elsewhere: another initial pair, another local minimum)."""
    out = os.path.join(folder, name)
    os.makedirs(out, exist_ok=True)
    kw = {}
    if start is not None:
        kw["input_path"] = os.path.join(folder, "start")
        os.makedirs(kw["input_path"], exist_ok=True)
        start.write(kw["input_path"])
    opts = mapper_options(fix_intrinsics=fix_intrinsics, num_views=num_views, seed=seed)
    opts.fix_existing_frames = start is not None  # the adjusted views stay; a last adjustment moves all
    with native_quiet():
        models = pycolmap.incremental_mapping(db_path, folder, out, opts, **kw)
    models = [m for m in models.values() if m.num_reg_images() >= 2]
    return max(models, key=lambda m: m.num_reg_images()) if models else None


def centre(ext) -> np.ndarray:
    return -ext[:, :3].T @ ext[:, 3]


def align(model, target: dict, robust_frac: float = 0.1) -> float:
    """Move `model` into the frame of the target cameras {view: [3, 4]} by a Sim(3) from its camera centres
    to theirs (LO-RANSAC, inliers within `robust_frac` of the targets' spread; least squares if that
    fails); with fewer than three common views, by the first one's pose and the pair's distance.
    Returns the scale applied."""
    reg = registered(model)
    views = [v for v in sorted(reg) if v in target]
    if not views:
        return 1.0
    src = np.stack([model.images[reg[v]].projection_center() for v in views])
    tgt = np.stack([centre(target[v]) for v in views])
    sim = None
    if len(views) >= 3:
        spread = float(np.median(np.linalg.norm(tgt - np.median(tgt, 0), axis=-1)))
        ransac = pycolmap.RANSACOptions()
        ransac.max_error, ransac.random_seed = max(robust_frac * spread, 1e-9), 0
        found = pycolmap.estimate_sim3d_robust(src, tgt, ransac)
        sim = found["tgt_from_src"] if found and found.get("num_inliers", 0) >= 3 else pycolmap.estimate_sim3d(src, tgt)
    if sim is None or not np.isfinite(sim.scale) or sim.scale <= 0:
        v0 = views[0]
        rot = target[v0][:, :3].T @ model.images[reg[v0]].cam_from_world().rotation.matrix()
        scale = 1.0
        if len(views) >= 2 and np.linalg.norm(src[1] - src[0]) > 1e-12:
            scale = np.linalg.norm(tgt[1] - tgt[0]) / np.linalg.norm(src[1] - src[0])
        sim = pycolmap.Sim3d(scale, pycolmap.Rotation3d(rot), tgt[0] - scale * rot @ src[0])
    model.transform(sim)
    return float(sim.scale)


def set_pose(model, image_id: int, ext) -> None:
    model.frames[model.images[image_id].frame_id].rig_from_world = pycolmap.Rigid3d(np.asarray(ext, np.float64))


def reprojection(model, K_pred, ext_pred):
    """Median reprojection error (px) of the model's observations through the predicted pinhole cameras
    (original size, same frame) and through the model's own cameras -> (before, after)."""
    rows, xyz, obs = observations(model)
    if not len(rows):
        return float("nan"), float("nan")
    before = np.full(len(rows), np.inf)
    for v in np.unique(rows[:, 0]):
        m = rows[:, 0] == v
        xy, z = project(K_pred[v], ext_pred[v], xyz[m])
        before[m] = np.where(z > 0, np.linalg.norm(xy - obs[m], axis=-1), np.inf)
    return float(np.median(before)), float(np.median(errors(model, rows, xyz, obs)))
