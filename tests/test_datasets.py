"""Training-set converters on small samples written in each dataset's real on-disk layout (never
downloaded): COLMAP + depth maps (COLMAP's dense .bin, .npy, 16-bit PNG), MegaDepth (dense0/ with
.h5 depth), CO3Dv2 (frame_annotations.jgz, PyTorch3D NDC cameras, float16-bit depth PNGs, masks).
Convention changes are checked by projecting known points both ways."""

import gzip
import json
import os

import cv2
import numpy as np
import pytest

from vggt3_jax.data import converters
from vggt3_jax.data.co3d import from_co3d
from vggt3_jax.data.images import InputError
from vggt3_jax.data.synthetic import make_scene
from vggt3_jax.io.export import write_colmap


@pytest.fixture(scope="module")
def scene():
    return make_scene(7, 4, (28, 42))  # H ≠ W: a transposed depth map cannot pass


def _write_images(folder, scene):
    os.makedirs(folder, exist_ok=True)
    for n, im in zip(scene.names, scene.images):
        cv2.imwrite(os.path.join(folder, n), (im * 255).round().astype(np.uint8)[..., ::-1])


def _write_colmap_depth(path, d):
    """COLMAP's dense format (read_write_dense.py): "width&height&channels&" then float32, column-major."""
    h, w = d.shape
    with open(path, "wb") as f:
        f.write(f"{w}&{h}&1&".encode())
        f.write(np.asarray(d, np.float32).T.reshape(-1, order="F").tobytes())


def _sparse(tmp, scene):
    write_colmap(str(tmp), scene.names, [scene.images.shape[1:3]] * len(scene.names), scene.K, scene.extrinsic,
                 np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 2)), np.zeros(0, int))


@pytest.mark.parametrize("fmt", ["colmap_bin", "npy", "png_mm"])
def test_colmap_with_depth_maps(scene, tmp_path, fmt):
    _write_images(tmp_path / "images", scene)
    _sparse(tmp_path / "sparse", scene)
    (tmp_path / "depth").mkdir()
    for n, d in zip(scene.names, scene.depth):
        if fmt == "colmap_bin":
            _write_colmap_depth(str(tmp_path / "depth" / f"{n}.geometric.bin"), d)
        elif fmt == "npy":
            np.save(tmp_path / "depth" / f"{os.path.splitext(n)[0]}.npy", d)
        else:
            cv2.imwrite(str(tmp_path / "depth" / f"{os.path.splitext(n)[0]}.png"), np.round(d * 1000).astype(np.uint16))
    scale = 1e-3 if fmt == "png_mm" else 1.0
    back = converters.from_colmap(str(tmp_path / "sparse"), str(tmp_path / "images"), str(tmp_path / "depth"), scale)
    tol = 5e-4 if fmt == "png_mm" else 0
    np.testing.assert_allclose(back.depth, scene.depth, atol=tol)
    np.testing.assert_allclose(back.extrinsic, scene.extrinsic, atol=1e-9)
    (tmp_path / "depth" / os.listdir(tmp_path / "depth")[0]).unlink()
    with pytest.raises(InputError, match="no depth map for"):
        converters.from_colmap(str(tmp_path / "sparse"), str(tmp_path / "images"), str(tmp_path / "depth"))


def test_megadepth_layout(scene, tmp_path):
    h5py = pytest.importorskip("h5py")
    root = tmp_path / "0015" / "dense0"
    _write_images(root / "imgs", scene)
    _sparse(root / "sparse", scene)
    (root / "depths").mkdir()
    for n, d in zip(scene.names, scene.depth):
        with h5py.File(root / "depths" / f"{os.path.splitext(n)[0]}.h5", "w") as f:
            f.create_dataset("depth", data=d.astype(np.float32))
    back = converters.from_megadepth(str(tmp_path / "0015"))
    np.testing.assert_array_equal(back.depth, scene.depth.astype(np.float32))
    with pytest.raises(InputError, match="no dense"):
        converters.from_megadepth(str(tmp_path))


FLIP = np.diag([-1.0, -1.0, 1.0])


def _co3d_sample(tmp_path, scene, fmt):
    """A CO3Dv2 category folder holding one sequence made from `scene`'s OpenCV cameras."""
    cat, seq = tmp_path / "teddybear", "101_1_1"
    for sub in ("images", "depths", "depth_masks", "masks"):
        (cat / seq / sub).mkdir(parents=True)
    h, w = scene.images.shape[1:3]
    rescale = np.full(2, min(h, w) / 2) if fmt == "ndc_isotropic" else np.array([w / 2, h / 2])
    frames = []
    Ks = scene.K + np.array([[0, 0, 1.7], [0, 0, -2.3], [0, 0, 0]])  # principal point off the centre
    for i, (im, d, K, E) in enumerate(zip(scene.images, scene.depth, Ks, scene.extrinsic)):
        stem = f"frame{i + 1:06d}"
        cv2.imwrite(str(cat / seq / "images" / f"{stem}.jpg"), (im * 255).round().astype(np.uint8)[..., ::-1],
                    [cv2.IMWRITE_JPEG_QUALITY, 100])
        cv2.imwrite(str(cat / seq / "depths" / f"{stem}.jpg.geometric.png"),
                    (d / 2.0).astype(np.float16).view(np.uint16))  # stored ÷ scale_adjustment
        valid = np.ones(d.shape, np.uint8) * 255
        valid[0] = 0  # the first row's depth is not trusted
        cv2.imwrite(str(cat / seq / "depth_masks" / f"{stem}.png"), valid)
        cv2.imwrite(str(cat / seq / "masks" / f"{stem}.png"), np.full(d.shape, 255, np.uint8))
        R, T = E[:, :3].T @ FLIP, FLIP @ E[:, 3]  # PyTorch3D row-vector camera with x left, y up
        vp = {"R": R.tolist(), "T": T.tolist(), "intrinsics_format": fmt,
              "focal_length": (np.array([K[0, 0], K[1, 1]]) / rescale).tolist(),
              "principal_point": ((np.array([w / 2, h / 2]) - K[:2, 2]) / rescale).tolist()}
        frames.append({"sequence_name": seq, "frame_number": i, "frame_timestamp": i / 30.0,
                       "image": {"path": f"teddybear/{seq}/images/{stem}.jpg", "size": [h, w]},
                       "depth": {"path": f"teddybear/{seq}/depths/{stem}.jpg.geometric.png",
                                 "scale_adjustment": 2.0, "mask_path": f"teddybear/{seq}/depth_masks/{stem}.png"},
                       "mask": {"path": f"teddybear/{seq}/masks/{stem}.png", "mass": float(h * w)},
                       "viewpoint": vp, "meta": {"frame_type": "test_known"}})
    frames.append(dict(frames[0], sequence_name="other_seq"))  # another sequence of the category
    with gzip.open(cat / "frame_annotations.jgz", "wt") as f:
        json.dump(frames, f)
    return str(cat), seq, frames


@pytest.mark.parametrize("fmt", ["ndc_isotropic", "ndc_norm_image_bounds"])
def test_co3d_cameras_project_as_pytorch3d_does(scene, tmp_path, fmt):
    cat, seq, frames = _co3d_sample(tmp_path, scene, fmt)
    back = from_co3d(cat, seq)
    assert back.names == [f"frame{i + 1:06d}.jpg" for i in range(4)]
    h, w = back.images.shape[1:3]
    pts = np.random.default_rng(0).uniform(-1, 1, (50, 3)) + [0, 0, 3]
    for i, vp in enumerate(f["viewpoint"] for f in frames[:4]):
        # PyTorch3D: X_view = X_world R + T; NDC = f · X_view[:2] / z + p with +x left, +y up; NDC -> pixels
        view = pts @ np.asarray(vp["R"]) + np.asarray(vp["T"])
        ndc = np.asarray(vp["focal_length"]) * view[:, :2] / view[:, 2:] + np.asarray(vp["principal_point"])
        s = np.full(2, min(h, w) / 2) if fmt == "ndc_isotropic" else np.array([w / 2, h / 2])
        px_p3d = np.array([w / 2, h / 2]) - ndc * s
        cam = pts @ back.extrinsic[i, :, :3].T + back.extrinsic[i, :, 3]
        px_cv = cam[:, :2] / cam[:, 2:] @ back.K[i, :2, :2].T + back.K[i, :2, 2]
        np.testing.assert_allclose(px_cv, px_p3d, atol=1e-9)
        np.testing.assert_allclose(cam[:, 2], view[:, 2], atol=1e-9)  # the same depth along the axis
    assert (back.depth[:, 0] == 0).all()  # masked by depth_masks
    np.testing.assert_allclose(back.depth[:, 1:], scene.depth[:, 1:], rtol=1e-3)  # float16 storage
    assert back.masks is not None and back.masks.all()
    with pytest.raises(InputError, match="no frames of sequence 'nope'"):
        from_co3d(cat, "nope")


def test_convert_command_line(scene, tmp_path, capsys):
    from vggt3_jax.cli import evaluate as cli
    from vggt3_jax.data.scenes import load_scene

    cat, seq, _ = _co3d_sample(tmp_path, scene, "ndc_isotropic")
    assert cli.main(["convert", "co3d", cat, str(tmp_path / "out"), "--sequence", seq]) == 0
    assert load_scene(str(tmp_path / "out")).depth.shape == (4, 28, 42)
    assert cli.main(["convert", "co3d", cat, str(tmp_path / "out2")]) == 2
    assert "needs --sequence" in capsys.readouterr().err
