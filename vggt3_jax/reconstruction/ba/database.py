"""Correspondences by pycolmap, in a temporary COLMAP database: SIFT features of the original images,
matched over the chosen view pairs and geometrically verified (RANSAC E/F/H, relative poses), or a
track head's keypoints and matches verified the same way. COLMAP builds the tracks from these when it
triangulates or maps. Image i of the reconstruction is database image name `NAMES.format(i)`.
"""

from __future__ import annotations

import contextlib
import os
import sys

import cv2
import numpy as np
from tqdm import tqdm

from vggt3_jax.io.colmap import pycolmap
from vggt3_jax.reconstruction.ba.geometry import original_gray

NAME = "{:06d}.png"
CAMERA_MODELS = ("PINHOLE", "SIMPLE_RADIAL", "OPENCV")


@contextlib.contextmanager
def native_quiet():
    """COLMAP and Ceres log through glog straight to file descriptor 2, whatever pycolmap.logging says.
    Progress bars are drawn outside it (they write to the same descriptor)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def camera(K_orig, hw, model: str, camera_id: int, prior: bool) -> pycolmap.Camera:
    """A COLMAP camera of `model` at the original size with a pinhole start K (no distortion)."""
    fx, fy, cx, cy = K_orig[0, 0], K_orig[1, 1], K_orig[0, 2], K_orig[1, 2]
    params = {"PINHOLE": [fx, fy, cx, cy], "SIMPLE_RADIAL": [(fx + fy) / 2, cx, cy, 0.0],
              "OPENCV": [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0]}[model]
    cam = pycolmap.Camera(model=model, width=int(hw[1]), height=int(hw[0]), params=params, camera_id=camera_id)
    cam.has_prior_focal_length = prior
    return cam


def write_images(rec, folder: str) -> list[str]:
    """The original images, gray, as PNGs named NAME (pycolmap reads files; frames of a video or arrays
    have none, and a file's own EXIF turn must be the one the model saw)."""
    names = []
    for i, (f, im) in enumerate(zip(rec.frames, rec.predictions["images"])):
        names.append(NAME.format(i))
        cv2.imwrite(os.path.join(folder, names[-1]), original_gray(f, im))
    return names


def extract(db_path, image_dir, names, *, shared: bool, max_features: int, progress: bool, chunk: int = 4):
    """SIFT features into the database, a few images per call so that a bar can follow."""
    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.max_num_features = max_features
    opts.num_threads = min(os.cpu_count() or 1, 8)
    mode = pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE
    reader = pycolmap.ImageReaderOptions()
    bar = tqdm(total=len(names), desc="features", unit="view", disable=not progress, leave=False)
    for k in range(0, len(names), chunk):
        if shared and k:
            reader.existing_camera_id = 1
        with native_quiet():
            pycolmap.extract_features(db_path, image_dir, image_names=names[k:k + chunk], camera_mode=mode,
                                      reader_options=reader, extraction_options=opts, device=pycolmap.Device.cpu)
        bar.update(len(names[k:k + chunk]))
    bar.close()


def set_cameras(db_path, cameras: dict):
    """Replace the database's cameras {camera_id: pycolmap.Camera} (the prediction's or the known intrinsics)."""
    db = pycolmap.Database.open(db_path)
    try:
        for cam in cameras.values():
            db.update_camera(cam)
    finally:
        db.close()


def image_ids(db_path) -> dict:
    """{view index: (image_id, camera_id)} of the database's images."""
    db = pycolmap.Database.open(db_path)
    try:
        return {int(im.name[:-4]): (im.image_id, im.camera_id) for im in db.read_all_images()}
    finally:
        db.close()


def verification_options(max_error_px: float) -> pycolmap.TwoViewGeometryOptions:
    opts = pycolmap.TwoViewGeometryOptions()
    opts.compute_relative_pose = True  # the criterion compares the prediction's relative rotations to these
    opts.ransac.max_error = max_error_px
    opts.ransac.random_seed = 0
    return opts


def match(db_path, folder, pairs: list, *, max_error_px: float, progress: bool, chunk: int = 32):
    """Match and verify the view pairs [(i, j)], `chunk` pairs per call so that a bar can follow."""
    opts = pycolmap.FeatureMatchingOptions()
    opts.num_threads = min(os.cpu_count() or 1, 8)
    verify = verification_options(max_error_px)
    path = os.path.join(folder, "pairs.txt")
    bar = tqdm(total=len(pairs), desc="matching", unit="pair", disable=not progress, leave=False)
    for k in range(0, len(pairs), chunk):
        with open(path, "w") as f:
            f.writelines(f"{NAME.format(i)} {NAME.format(j)}\n" for i, j in pairs[k:k + chunk])
        with native_quiet():
            pycolmap.match_image_pairs(db_path, matching_options=opts,
                                       pairing_options=pycolmap.ImportedPairingOptions(match_list_path=path),
                                       verification_options=verify, device=pycolmap.Device.cpu)
        bar.update(len(pairs[k:k + chunk]))
    bar.close()


def import_tracks(db_path, image_dir, names, keypoints: list, matches: dict, *, shared: bool):
    """A track head's keypoints (original pixels, one [n, 2] per view) and raw matches {(i, j): [m, 2]}
    into the database (`verify` then checks them as SIFT's are)."""
    mode = pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE
    pycolmap.Database.open(db_path).close()  # import_images wants the file to exist
    with native_quiet():
        pycolmap.import_images(db_path, image_dir, camera_mode=mode, image_names=names)
    ids = image_ids(db_path)
    db = pycolmap.Database.open(db_path)
    try:
        for v, kp in enumerate(keypoints):
            db.write_keypoints(ids[v][0], np.asarray(kp, np.float32).reshape(-1, 2))
        for (i, j), m in matches.items():
            db.write_matches(ids[i][0], ids[j][0], np.asarray(m, np.uint32).reshape(-1, 2))
    finally:
        db.close()


def verify(db_path, max_error_px: float):
    """pycolmap's geometric verification of the matches already in the database."""
    with native_quiet():
        pycolmap.geometric_verification(db_path, two_view_geometry_options=verification_options(max_error_px))


def verified(db_path) -> dict:
    """{(i, j): (xy_i [n, 2], xy_j [n, 2], cam_j-from-cam_i rotation [3, 3] or None)}: the inlier matches
    (original pixels) and relative rotation of the verified view pairs, i < j."""
    ids = image_ids(db_path)
    view = {im_id: v for v, (im_id, _) in ids.items()}
    db = pycolmap.Database.open(db_path)
    try:
        pair_ids, geoms = db.read_two_view_geometries()
        kps = {v: np.asarray(db.read_keypoints(im_id), np.float64)[:, :2] for v, (im_id, _) in ids.items()}
    finally:
        db.close()
    usable = {pycolmap.TwoViewGeometryConfiguration.CALIBRATED, pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED,
              pycolmap.TwoViewGeometryConfiguration.PLANAR, pycolmap.TwoViewGeometryConfiguration.PANORAMIC,
              pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC}
    out = {}
    for pid, g in zip(pair_ids, geoms):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        m = np.asarray(g.inlier_matches, np.int64).reshape(-1, 2)
        if g.config not in usable or not len(m):
            continue
        rot = None
        with contextlib.suppress(Exception):  # none where COLMAP could not decompose a relative pose
            rot = np.asarray(g.cam2_from_cam1.rotation.matrix(), np.float64)
        i, j = view[a], view[b]
        xy_i, xy_j = kps[i][m[:, 0]], kps[j][m[:, 1]]
        out[(i, j) if i < j else (j, i)] = (xy_i, xy_j, rot) if i < j else (xy_j, xy_i, None if rot is None
                                                                             else rot.T)
    return out
