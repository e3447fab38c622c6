"""Known camera poses from a file (`--poses FILE`): {view index: [3, 4] camera-from-world, OpenCV axes}.

Formats:
  COLMAP      a model folder (images.bin or images.txt beside cameras/points3D), or an images.txt alone
  nerfstudio  transforms.json: per frame `file_path` and `transform_matrix`, camera-to-world in OpenGL
              axes (x right, y up, z back), turned here into OpenCV camera-from-world
  JSON        {"<image name>": 3×4 or 4×4 camera-from-world, ...}; or this project's cameras.json
Poses are matched to the views by image name (the names of frames.json: file names; video frames
<video>_<index>.png), or by file stem when the extensions differ; any subset of the views may be given,
but a name that matches no view is an error (a misspelt name would silently drop a pose).
"""

from __future__ import annotations

import json
import os

import numpy as np
from scipy.spatial.transform import Rotation

from vggt3_jax.data.images import InputError
from vggt3_jax.io.colmap import pycolmap

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def _pose(m, where: str) -> np.ndarray:
    """A checked [3, 4] camera-from-world from a 3×4 / 4×4 matrix (kept exactly as given)."""
    try:
        a = np.asarray(m, np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape not in ((3, 4), (4, 4)) or not np.isfinite(a).all():
        raise InputError(f"{where}: expected a 3×4 or 4×4 camera-from-world matrix, got {m!r}"[:300])
    if a.shape == (4, 4) and not np.allclose(a[3], [0, 0, 0, 1], atol=1e-6):
        raise InputError(f"{where}: the last row of a 4×4 pose must be 0 0 0 1, got {a[3].tolist()}")
    r = a[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) <= 0:
        raise InputError(f"{where}: the 3×3 part is not a rotation (orthonormal, determinant +1)")
    return a[:3].copy()


def _colmap_txt(path: str) -> dict:
    """images.txt: IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, each followed by a POINTS2D line."""
    out, lines = {}, iter(open(path).read().splitlines())
    for ln in lines:
        f = ln.split()
        if not f or f[0].startswith("#"):
            continue
        if len(f) < 10:
            raise InputError(f"{path}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', got {ln!r}")
        try:
            q, t = np.array(f[1:5], float), np.array(f[5:8], float)
        except ValueError:
            raise InputError(f"{path}: not numbers in {ln!r}; expected a COLMAP images.txt") from None
        rot = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # COLMAP's quaternions are w first
        out[" ".join(f[9:])] = np.concatenate([rot, t[:, None]], 1)
        next(lines, None)  # the observations line (may be empty)
    return out


def _colmap_model(folder: str) -> dict:
    if os.path.isfile(os.path.join(folder, "images.txt")):
        return _colmap_txt(os.path.join(folder, "images.txt"))
    try:
        rec = pycolmap.Reconstruction(folder)
    except Exception as e:  # pycolmap raises its own types for missing or damaged files
        raise InputError(f"{folder}: not a readable COLMAP model ({str(e).splitlines()[0][:200]}); expected "
                         "cameras, images and points3D (.bin or .txt)") from None
    return {im.name: np.asarray(im.cam_from_world().matrix(), np.float64) for im in rec.images.values()}


def _from_json(path: str) -> dict:
    try:
        with open(path) as f:
            d = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None
    if isinstance(d, dict) and isinstance(d.get("frames"), list):  # nerfstudio transforms.json
        out = {}
        for i, fr in enumerate(d["frames"]):
            if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
                raise InputError(f"{path}: frames[{i}] has no file_path and transform_matrix (nerfstudio)")
            c2w = np.asarray(_pose(fr["transform_matrix"], f"{path} frames[{i}]").tolist() + [[0, 0, 0, 1]])
            out[os.path.basename(str(fr["file_path"]))] = np.linalg.inv(c2w @ GL_TO_CV)[:3]
        return out
    if isinstance(d, dict) and isinstance(d.get("views"), list):  # this project's cameras.json
        return {v["name"]: v.get("cam_from_world") for v in d["views"] if isinstance(v, dict) and "name" in v}
    if isinstance(d, dict) and d:
        return d
    raise InputError(f"{path}: expected {{image name: 3×4/4×4 camera-from-world}}, a nerfstudio transforms.json "
                     "or cameras.json")


def _read(path: str) -> dict:
    if os.path.isdir(path):
        if not any(os.path.isfile(os.path.join(path, f"images.{e}")) for e in ("bin", "txt")):
            raise InputError(f"{path}: no images.bin or images.txt; expected a COLMAP model folder")
        return _colmap_model(path)
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file or folder; expected a COLMAP model, images.txt, transforms.json "
                         "or JSON of camera-from-world per image name")
    if path.endswith(".txt"):
        return _colmap_txt(path)
    if os.path.basename(path) == "images.bin":
        return _colmap_model(os.path.dirname(path) or ".")
    return _from_json(path)


def match(entries: dict, names: list[str], where: str) -> dict[int, np.ndarray]:
    """{view index: checked pose} from {image name (or view index): matrix}."""
    exact = {n: i for i, n in enumerate(names)}
    stems: dict = {}
    for i, n in enumerate(names):
        stems.setdefault(os.path.splitext(n)[0], []).append(i)
    out, unknown = {}, []
    for key, m in entries.items():
        if isinstance(key, (int, np.integer)) and 0 <= key < len(names):
            i = int(key)
        elif str(key) in exact or os.path.basename(str(key)) in exact:
            i = exact.get(str(key), exact.get(os.path.basename(str(key))))
        elif len(stems.get(os.path.splitext(os.path.basename(str(key)))[0], [])) == 1:
            i = stems[os.path.splitext(os.path.basename(str(key)))[0]][0]
        else:
            unknown.append(str(key))
            continue
        out[i] = _pose(m, f"{where} [{key!r}]")
    if unknown:
        more = f" and {len(unknown) - 8} more" if len(unknown) > 8 else ""
        raise InputError(f"{where}: poses for {len(unknown)} image(s) not among the views: {', '.join(unknown[:8])}"
                         f"{more}; expected the views' names (as in frames.json, e.g. {names[0]})")
    if not out:
        raise InputError(f"{where}: no poses given; expected poses for some of the views")
    return dict(sorted(out.items()))


def read_poses(poses, names: list[str]) -> tuple[dict[int, np.ndarray], str]:
    """({view index: [3, 4] float64 camera-from-world}, where from) for a path (see the module docstring)
    or a dict {image name or view index: 3×4 / 4×4}."""
    if isinstance(poses, dict):
        return match(poses, names, "poses"), "poses"
    path = os.fspath(poses)
    return match(_read(path), names, path), path
