"""Exports of a reconstruction: npz, PLY, GLB with camera frustums, COLMAP, depth PNGs, cameras.json.

Every writer writes into a staging folder; `staged_output` moves the finished files into place only
when all of them succeeded, so a failure leaves no partial outputs.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from vggt3_jax.data.images import VIDEO_EXTS, needs_reorienting, read_image
from vggt3_jax.io import folders
from vggt3_jax.io.atomic import replaced_dir, staged_dir, write_json  # noqa: F401  (the exports' writers)
from vggt3_jax.io.colmap import pycolmap

staged_output = staged_dir  # the folder writer of every export


def check_writable(out_dir: str, overwrite: bool | None = None, inputs=()):
    """Fail before any work if `out_dir` cannot become the output folder (`io.folders.check_output`).

    overwrite=False (the reconstruct command): an existing non-empty folder is refused; True: it will be
    replaced whole, if it holds only a previous run's outputs; None: files are added to an existing
    folder (localize, evaluate). An output folder that contains one of `inputs` is refused.
    """
    folders.check_output(out_dir, overwrite, inputs)


def write_ply(path: str, xyz: np.ndarray, rgb: np.ndarray):
    """Binary PLY point cloud with colours (opens in open3d, MeshLab, CloudCompare)."""
    import trimesh

    trimesh.PointCloud(np.asarray(xyz, np.float32), colors=np.asarray(rgb, np.uint8)).export(path, file_type="ply")


def _frustum(c2w: np.ndarray, K: np.ndarray, hw, size: float, color):
    """A camera cone (apex at the centre, base on the image plane at depth `size`) as a trimesh mesh."""
    import trimesh

    h, w = hw
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    rays = np.c_[(corners[:, 0] - K[0, 2]) / K[0, 0], (corners[:, 1] - K[1, 2]) / K[1, 1], np.ones(4)]
    pts = np.vstack([[0, 0, 0], rays * size])
    world = pts @ c2w[:3, :3].T + c2w[:3, 3]
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    faces = np.vstack([faces, faces[:, ::-1]])  # two-sided
    return trimesh.Trimesh(world, faces, face_colors=np.tile(color, (len(faces), 1)), process=False)


def write_glb(path: str, xyz, rgb, extrinsic, intrinsic, hw):
    """Points and one frustum per camera in a GLB; the first camera's frame, OpenCV axes flipped to glTF's."""
    import trimesh

    c2w = np.linalg.inv(np.concatenate([extrinsic, np.tile([[[0, 0, 0, 1]]], (len(extrinsic), 1, 1))], 1))
    gl = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV (x right, y down, z forward) -> glTF (y up, z back)
    scene = trimesh.Scene()
    if len(xyz):
        scene.add_geometry(trimesh.PointCloud(np.asarray(xyz) @ gl[:3, :3].T, colors=rgb), geom_name="points",
                           node_name="points")
        lo, hi = np.percentile(xyz, [5, 95], axis=0)
        size = 0.05 * float(np.linalg.norm(hi - lo)) or 0.1
    else:
        size = 0.1
    cmap = cv2.applyColorMap(np.linspace(0, 255, max(len(c2w), 2)).astype(np.uint8)[:, None], cv2.COLORMAP_RAINBOW)
    for i, pose in enumerate(c2w):
        color = np.r_[cmap[i, 0, ::-1], 255].astype(np.uint8)
        scene.add_geometry(_frustum(gl @ pose, intrinsic[i], hw, size, color), node_name=f"camera_{i:04d}",
                           geom_name=f"camera_{i:04d}")
    scene.export(path, file_type="glb")


def write_depth_pngs(folder: str, depth: np.ndarray, names: list[str]) -> list[float]:
    """16-bit PNG per view (value·scale = depth, scale in cameras.json) and a colour preview."""
    os.makedirs(folder, exist_ok=True)
    scales = []
    for d, name in zip(depth, names):
        stem = os.path.splitext(name)[0]
        d = np.nan_to_num(np.asarray(d, np.float64), nan=0.0, posinf=0.0)
        scale = max(float(d.max()), 1e-12) / 65535.0
        cv2.imwrite(os.path.join(folder, f"{stem}.png"), np.round(d / scale).astype(np.uint16))
        lo, hi = np.percentile(d, [2, 98])
        norm = np.clip((d - lo) / max(hi - lo, 1e-12), 0, 1)
        cv2.imwrite(os.path.join(folder, f"{stem}_preview.png"),
                    cv2.applyColorMap((255 * (1 - norm)).astype(np.uint8), cv2.COLORMAP_TURBO))
        scales.append(scale)
    return scales


CAMERA_MODELS = ("PINHOLE", "SIMPLE_RADIAL", "OPENCV")


def camera_params(model: str, K) -> list[float]:
    """COLMAP parameters of `model` for a pinhole K, zero distortion: PINHOLE fx fy cx cy, SIMPLE_RADIAL
    f cx cy k (f the mean of fx and fy), OPENCV fx fy cx cy k1 k2 p1 p2."""
    fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    if model == "PINHOLE":
        return [fx, fy, cx, cy]
    if model == "SIMPLE_RADIAL":
        return [(fx + fy) / 2, cx, cy, 0.0]
    if model == "OPENCV":
        return [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0]
    raise ValueError(f"camera model {model!r}: expected one of {', '.join(CAMERA_MODELS)}")


def write_colmap(folder: str, names, orig_hw, K_orig, extrinsic, xyz, rgb, uv_orig, view_idx,
                 camera_model: str = "PINHOLE", shared: bool = False, params: dict | None = None):
    """A COLMAP sparse model (cameras, images, points3D; pycolmap's binary format) at the original
    image sizes, each 3-D point observed by the pixel it came from. One `camera_model` camera per image
    (zero distortion), or with `shared` one for all (view 0's; every image must have its size).
    params: {view index: the model's parameters} where something estimated them (bundle adjustment)."""
    camera_params(camera_model, K_orig[0])  # the model name checked before anything is written
    if shared and len({tuple(hw) for hw in orig_hw}) > 1:
        raise ValueError("shared camera: the images have different sizes; one camera needs images of one size")
    os.makedirs(folder, exist_ok=True)
    rec = pycolmap.Reconstruction()
    keypoints = [[] for _ in names]
    point_ids = [[] for _ in names]
    for j, (v, uv) in enumerate(zip(view_idx, uv_orig)):
        point_ids[v].append(j)
        keypoints[v].append(uv)
    for i, name in enumerate(names):
        K, (h, w) = K_orig[i], orig_hw[i]
        cam_id = 1 if shared else i + 1
        if not shared or i == 0:
            p = (params or {}).get(i) or camera_params(camera_model, K)
            cam = pycolmap.Camera(model=camera_model, width=int(w), height=int(h), params=list(p), camera_id=cam_id)
            rec.add_camera_with_trivial_rig(cam)
        kp = np.asarray(keypoints[i], np.float64).reshape(-1, 2)
        image = pycolmap.Image(name=name, keypoints=kp, camera_id=cam_id, image_id=i + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(extrinsic[i][:, :3], np.float64)),
                                np.asarray(extrinsic[i][:, 3], np.float64))
        rec.add_image_with_trivial_frame(image, pose)
    for i in range(len(names)):
        for k, j in enumerate(point_ids[i]):
            track = pycolmap.Track()
            track.add_element(i + 1, k)
            rec.add_point3D(np.asarray(xyz[j], np.float64), track, np.asarray(rgb[j], np.uint8))
    rec.write(folder)
    return rec


def write_original_images(folder: str, frames, model_images) -> None:
    """images/ beside sparse/0 (the layout splatting trainers read): each input under its output name.

    Image files are linked or copied unchanged (re-encoded only when EXIF rotates them, so the pixels
    match the intrinsics); video frames are decoded again at their original resolution; arrays are
    written as the model saw them.
    """
    import re
    import shutil

    os.makedirs(folder, exist_ok=True)
    videos: dict = {}
    for i, f in enumerate(frames):
        dst = os.path.join(folder, f.name)
        m = re.search(r"_(\d+)\.png$", f.name)
        if f.source == "<array>" or not os.path.isfile(f.source):
            _write_rgb(dst, np.moveaxis(np.asarray(model_images[i]), 0, -1))
        elif m and f.source.lower().endswith(VIDEO_EXTS):
            videos.setdefault(f.source, {})[int(m.group(1))] = dst
        elif needs_reorienting(f.source):  # EXIF turns or flips it (a 180° turn keeps its size)
            _write_rgb(dst, read_image(f.source))
        else:
            try:
                os.link(f.source, dst)
            except OSError:
                shutil.copyfile(f.source, dst)
    for path, wanted in videos.items():
        cap = cv2.VideoCapture(path)
        for i in range(max(wanted) + 1):
            ok, bgr = cap.read()
            if not ok:
                break
            if i in wanted:
                cv2.imwrite(wanted[i], bgr)
        cap.release()


def _write_rgb(path: str, rgb01: np.ndarray):
    bgr = (np.clip(rgb01, 0, 1) * 255).round().astype(np.uint8)[..., ::-1]
    jpeg = os.path.splitext(path)[1].lower() in (".jpg", ".jpeg")  # PNG refuses (and warns on) the JPEG option
    if not cv2.imwrite(path, bgr, [cv2.IMWRITE_JPEG_QUALITY, 95] if jpeg else []):
        raise OSError(f"{path}: could not be written")


def distortion_coeffs(model: str, params) -> dict:
    """nerfstudio's OPENCV coefficients (k1, k2, p1, p2) of a COLMAP camera's parameters."""
    k = {"SIMPLE_RADIAL": {"k1": 3}, "RADIAL": {"k1": 3, "k2": 4},
         "OPENCV": {"k1": 4, "k2": 5, "p1": 6, "p2": 7}}.get(model, {})
    return {"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0} | {n: float(params[i]) for n, i in k.items()}


def transforms_json(names, orig_hw, K_orig, extrinsic, distortion: dict | None = None) -> dict:
    """nerfstudio's transforms.json: per frame the camera-to-world matrix in OpenGL axes (x right, y up,
    z back) and intrinsics at the original image size (pixel centres at +½, as COLMAP); distortion
    {view index: {k1, k2, p1, p2}} per frame where something estimated it (else 0)."""
    gl = np.diag([1.0, -1.0, -1.0, 1.0])
    frames = []
    for i, (name, (h, w), K, ext) in enumerate(zip(names, orig_hw, K_orig, extrinsic)):
        c2w = np.linalg.inv(np.vstack([np.asarray(ext, np.float64), [0, 0, 0, 1]]))
        frames.append({"file_path": f"images/{name}", "transform_matrix": (c2w @ gl).tolist(),
                       "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
                       "w": int(w), "h": int(h), **(distortion or {}).get(i, {})})
    return {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "ply_file_path": "points.ply",
            "frames": frames}
