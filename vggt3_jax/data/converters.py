"""Converters from public layouts to the scene format: COLMAP (+ depth maps, MegaDepth), TUM RGB-D,
DTU/IDR projection matrices (CO3Dv2: `co3d.py`)."""

from __future__ import annotations

import os

import cv2
import numpy as np

from vggt3_jax.data.images import IMAGE_EXTS, InputError, read_image
from vggt3_jax.data.scenes import SceneData
from vggt3_jax.io.colmap import pycolmap


def from_colmap(sparse_dir: str, image_dir: str, depth_dir: str | None = None, depth_scale: float = 1.0,
                depth_unit: str = "scene") -> SceneData:
    """A COLMAP sparse model (read with pycolmap) and its images, with depth maps when `depth_dir` holds
    one per image (`read_depth_map`: COLMAP's NAME.geometric.bin / .photometric.bin, .npy, 16-bit .png,
    MegaDepth's .h5; values × depth_scale = depth along the optical axis). Distortion is ignored (each
    camera's calibration matrix is used): give undistorted images (`colmap image_undistorter`)."""
    if not os.path.isdir(sparse_dir):
        raise InputError(f"{sparse_dir}: no such folder; expected a COLMAP sparse model (cameras/images.bin|txt)")
    if depth_dir is not None and not os.path.isdir(depth_dir):
        raise InputError(f"{depth_dir}: no such folder; expected the depth maps of the model's images")
    try:
        rec = pycolmap.Reconstruction(sparse_dir)
    except Exception as e:
        raise InputError(f"{sparse_dir}: not a readable COLMAP model ({e})") from None
    names, images, Ks, exts, depths = [], [], [], [], []
    for image_id in sorted(rec.images, key=lambda i: rec.images[i].name):
        im = rec.images[image_id]
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        names.append(im.name)
        images.append(read_image(os.path.join(image_dir, im.name)))
        Ks.append(np.asarray(cam.calibration_matrix(), np.float64))
        exts.append(np.asarray(im.cam_from_world().matrix(), np.float64))
        if depth_dir is not None:
            d = read_depth_map(find_depth_map(depth_dir, im.name), depth_scale)
            if d.shape != images[-1].shape[:2]:
                raise InputError(f"{depth_dir}: the depth of {im.name} is {d.shape[1]}×{d.shape[0]}, its image "
                                 f"{images[-1].shape[1]}×{images[-1].shape[0]}; expected the same size")
            depths.append(d)
    if not names:
        raise InputError(f"{sparse_dir}: the model has no posed images")
    return SceneData(names, np.stack(images), np.stack(depths) if depths else None, np.stack(Ks), np.stack(exts),
                     depth_unit)


DEPTH_SUFFIXES = (".geometric.bin", ".photometric.bin", ".npy", ".png", ".h5")


def find_depth_map(folder: str, image_name: str) -> str:
    """The depth map of `image_name` in `folder`: NAME + suffix (COLMAP) or STEM + suffix."""
    stem = os.path.splitext(image_name)[0]
    for base in (image_name, stem):
        for suffix in DEPTH_SUFFIXES:
            path = os.path.join(folder, base + suffix)
            if os.path.isfile(path):
                return path
    raise InputError(f"{folder}: no depth map for {image_name} (looked for {stem}{{{','.join(DEPTH_SUFFIXES)}}} "
                     f"and {image_name}.geometric.bin)")


def read_depth_map(path: str, scale: float = 1.0) -> np.ndarray:
    """[H, W] float32 depth (0 where unknown) × scale, from COLMAP's dense .bin ("w&h&c&" then float32 in
    column-major order), .npy, a 16-bit .png or an .h5 with a "depth" dataset (MegaDepth; needs h5py)."""
    if path.endswith(".bin"):
        with open(path, "rb") as f:
            header = b""
            while header.count(b"&") < 3:
                ch = f.read(1)
                if not ch:
                    raise InputError(f"{path}: not a COLMAP depth map (no 'width&height&channels&' header)")
                header += ch
            w, h, c = (int(v) for v in header.split(b"&")[:3])
            data = np.fromfile(f, np.float32)
        if data.size != w * h * c:
            raise InputError(f"{path}: {data.size} values for a {w}×{h}×{c} COLMAP depth map")
        d = data.reshape((c, h, w))[0]  # column-major (w, h, c) == row-major (c, h, w)
    elif path.endswith(".npy"):
        d = np.load(path)
    elif path.endswith(".h5"):
        try:
            import h5py
        except ImportError:
            raise InputError(f"{path}: reading MegaDepth .h5 depth needs h5py: pip install h5py") from None
        with h5py.File(path, "r") as f:
            d = np.asarray(f["depth"])
    else:
        d = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if d is None or d.dtype != np.uint16 or d.ndim != 2:
            raise InputError(f"{path}: expected a 16-bit single-channel depth PNG")
    d = np.asarray(d, np.float32) * np.float32(scale)
    return np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)


def from_megadepth(scene_dir: str) -> SceneData:
    """A MegaDepth v1 scene: dense*/sparse (the undistorted COLMAP model), dense*/imgs, dense*/depths/*.h5
    (metric up to the scene's scale). The first dense* reconstruction is read."""
    dense = sorted(d for d in os.listdir(scene_dir) if d.startswith("dense")) if os.path.isdir(scene_dir) else []
    if not dense:
        raise InputError(f"{scene_dir}: no dense*/ folder; expected a MegaDepth scene (dense0/sparse, imgs, depths)")
    root = os.path.join(scene_dir, dense[0])
    return from_colmap(os.path.join(root, "sparse"), os.path.join(root, "imgs"), os.path.join(root, "depths"))


def _read_list(path: str):
    if not os.path.isfile(path):
        raise InputError(f"{path}: missing; expected a TUM list file ('timestamp value...' lines)")
    rows = []
    with open(path) as f:
        for line in f:
            if line.strip() and not line.startswith("#"):
                rows.append(line.split())
    return rows


def quat_to_rot(q_xyzw) -> np.ndarray:
    x, y, z, w = np.asarray(q_xyzw, np.float64) / np.linalg.norm(q_xyzw)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def from_tum(folder: str, K: np.ndarray, depth_factor: float = 5000.0, max_dt: float = 0.02,
             every: int = 1) -> SceneData:
    """A TUM RGB-D sequence: rgb.txt, depth.txt, groundtruth.txt (timestamp tx ty tz qx qy qz qw,
    camera-to-world); depth PNGs in 1/depth_factor metres. Frames are matched by nearest timestamp."""
    rgb = _read_list(os.path.join(folder, "rgb.txt"))
    dep = _read_list(os.path.join(folder, "depth.txt"))
    gt = np.array([[float(v) for v in r[:8]] for r in _read_list(os.path.join(folder, "groundtruth.txt"))])
    dt, dfile = np.array([float(r[0]) for r in dep]), [r[1] for r in dep]
    names, images, depths, exts = [], [], [], []
    for ts, fname in rgb[::every]:
        t = float(ts)
        di, gi = int(np.argmin(np.abs(dt - t))), int(np.argmin(np.abs(gt[:, 0] - t)))
        if abs(dt[di] - t) > max_dt or abs(gt[gi, 0] - t) > max_dt:
            continue
        raw = cv2.imread(os.path.join(folder, dfile[di]), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16:
            raise InputError(f"{os.path.join(folder, dfile[di])}: expected a 16-bit depth PNG")
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = quat_to_rot(gt[gi, 4:8]), gt[gi, 1:4]
        names.append(os.path.basename(fname))
        images.append(read_image(os.path.join(folder, fname)))
        depths.append(raw.astype(np.float32) / depth_factor)
        exts.append(np.linalg.inv(c2w)[:3])
    if not names:
        raise InputError(f"{folder}: no rgb frame has depth and a pose within {max_dt} s")
    return SceneData(names, np.stack(images), np.stack(depths), np.tile(np.asarray(K, float), (len(names), 1, 1)),
                     np.stack(exts), "m")


def decompose_projection(P: np.ndarray):
    """P = K [R | t] (3×4) -> (K with K[2,2] = 1, camera-from-world [R | t])."""
    K, R, c_h = cv2.decomposeProjectionMatrix(np.asarray(P[:3], np.float64))[:3]
    K = K / K[2, 2]
    c = (c_h[:3] / c_h[3]).ravel()
    fix = np.diag(np.sign(np.diag(K)))  # positive focal lengths (RQ is unique only up to signs)
    K, R = K @ fix, fix @ R
    return K, np.concatenate([R, (-R @ c)[:, None]], axis=1)


def from_dtu_idr(folder: str, use_scale_mat: bool = False) -> SceneData:
    """A DTU scene in IDR/NeuS layout: image/*.png, optional mask/*.png, cameras.npz with world_mat_i = K[R|t]
    (and scale_mat_i, which maps the unit sphere to the object; use_scale_mat works in that normalised frame)."""
    cam_path = os.path.join(folder, "cameras.npz")
    if not os.path.isfile(cam_path):
        raise InputError(f"{folder}: no cameras.npz; expected the IDR/NeuS DTU layout")
    cams = np.load(cam_path)
    img_dir = os.path.join(folder, "image")
    files = sorted(f for f in os.listdir(img_dir) if f.lower().endswith(IMAGE_EXTS))
    names, images, Ks, exts, masks = [], [], [], [], []
    for f in files:
        idx = int(os.path.splitext(f)[0])
        if f"world_mat_{idx}" not in cams:
            raise InputError(f"{cam_path}: no world_mat_{idx} for image {f}")
        P = cams[f"world_mat_{idx}"]
        if use_scale_mat:
            P = P @ cams[f"scale_mat_{idx}"]
        K, ext = decompose_projection(P)
        names.append(f)
        images.append(read_image(os.path.join(img_dir, f)))
        Ks.append(K), exts.append(ext)
        for mname in (f, f"{idx:03d}.png"):  # IDR names masks like the images, NeuS as 000.png
            mpath = os.path.join(folder, "mask", mname)
            if os.path.isfile(mpath):
                masks.append(cv2.imread(mpath, cv2.IMREAD_GRAYSCALE) > 127)
                break
    return SceneData(names, np.stack(images), None, np.stack(Ks), np.stack(exts), "mm",
                     np.stack(masks) if len(masks) == len(names) else None)
