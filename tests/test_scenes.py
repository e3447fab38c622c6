"""The scene format, its loader's errors, the synthetic generator and the three converters' round trips."""

import json
import os
import time

import cv2
import numpy as np
import pytest
from util import SHARED

from vggt3_jax.data import converters
from vggt3_jax.data.images import InputError
from vggt3_jax.data.scenes import load_scene, open_scene, write_scene
from vggt3_jax.data.synthetic import make_scene
from vggt3_jax.eval import protocols


@pytest.fixture(scope="module")
def scene():
    return make_scene(3, num_views=6, hw=(42, 56))


def test_generator_is_fast_seeded_and_geometrically_exact():
    t = time.perf_counter()
    a = make_scene(7, num_views=24, hw=(70, 70))
    assert time.perf_counter() - t < 2.0
    b = make_scene(7, num_views=24, hw=(70, 70))
    np.testing.assert_array_equal(a.images, b.images)
    assert a.images.shape == (24, 70, 70, 3) and (a.depth > 0).all()
    # view 0's depth, unprojected, lands on view 1's depth where both see the same surface
    pts = protocols.unproject(a.depth[:1], a.K[:1], a.extrinsic[:1])[0].reshape(-1, 3)
    cam = pts @ a.extrinsic[1, :, :3].T + a.extrinsic[1, :, 3]
    uv = cam[:, :2] / cam[:, 2:] * a.K[1, 0, 0] + a.K[1, :2, 2]
    inside = (uv >= 0).all(1) & (uv[:, 0] < 69.5) & (uv[:, 1] < 69.5) & (cam[:, 2] > 0)
    u, v = np.round(uv[inside]).astype(int).T
    rel = np.abs(a.depth[1][v, u] - cam[inside, 2]) / cam[inside, 2]
    assert inside.mean() > 0.5 and np.median(rel) < 0.02


def test_write_load_round_trip(scene, tmp_path):
    write_scene(str(tmp_path / "s"), scene)
    back = load_scene(str(tmp_path / "s"))
    np.testing.assert_allclose(back.images, scene.images, atol=0.5 / 255 + 1e-6)  # 8-bit PNG
    np.testing.assert_array_equal(back.depth, scene.depth)
    np.testing.assert_allclose(back.K, scene.K)
    np.testing.assert_allclose(back.extrinsic, scene.extrinsic)


def test_opening_a_scene_reads_no_image(scene, tmp_path):
    write_scene(str(tmp_path / "s"), scene)
    os.remove(tmp_path / "s" / "images" / "000.png")  # view 0 gone: opening still works (size from scene.json)
    idx = open_scene(str(tmp_path / "s"))
    assert idx.hw == (42, 56) and len(idx) == 6 and idx.view(1)[0].shape == (42, 56, 3)
    with pytest.raises(InputError, match="000.png"):
        idx.view(0)
    meta = json.loads((tmp_path / "s" / "scene.json").read_text())
    (tmp_path / "s" / "scene.json").write_text(json.dumps(dict(meta, image_size=[40, 56])))
    with pytest.raises(InputError, match="view 1: image 56×42 differs"):  # a wrong size is caught at the read
        open_scene(str(tmp_path / "s")).view(1)
    (tmp_path / "s" / "scene.json").write_text(json.dumps(dict(meta, image_size=[42])))
    with pytest.raises(InputError, match=r"image_size must be \[height, width\]"):
        open_scene(str(tmp_path / "s"))
    del meta["image_size"]  # scenes written before the field: the size from view 0's image
    (tmp_path / "s" / "scene.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="000.png"):
        open_scene(str(tmp_path / "s"))


def test_views_read_from_many_threads_parse_depth_headers_one_at_a_time(scene, tmp_path, monkeypatch):
    """numpy parses .npy headers with ast.literal_eval, which CPython 3.11 breaks when threads overlap
    (SystemError "AST constructor recursion depth mismatch"); the training pipeline reads views from threads."""
    import ast
    import threading
    from concurrent.futures import ThreadPoolExecutor

    write_scene(str(tmp_path / "s"), scene)
    idx = open_scene(str(tmp_path / "s"))
    inside, most, lock, parse = [0], [0], threading.Lock(), ast.literal_eval

    def slow_parse(text):  # holds the parse open long enough for any other thread to overlap it
        with lock:
            inside[0] += 1
            most[0] = max(most[0], inside[0])
        time.sleep(0.01)
        with lock:
            inside[0] -= 1
        return parse(text)

    monkeypatch.setattr(ast, "literal_eval", slow_parse)
    with ThreadPoolExecutor(6) as pool:
        views = list(pool.map(idx.view, [i % len(idx) for i in range(24)]))
    np.testing.assert_array_equal(views[7][1], scene.depth[1])
    assert most[0] == 1


def test_loader_reports_bad_files(scene, tmp_path):
    with pytest.raises(InputError, match="no scene.json"):
        load_scene(str(tmp_path))
    write_scene(str(tmp_path / "s"), scene)
    meta = json.loads((tmp_path / "s" / "scene.json").read_text())
    meta["views"][2]["K"] = [[1, 0], [0, 1]]
    (tmp_path / "s" / "scene.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="view 2 K: expected a finite 3×3 matrix"):
        load_scene(str(tmp_path / "s"))
    os.remove(tmp_path / "s" / "depth" / "001.npy")
    meta["views"][2]["K"] = scene.K[2].tolist()
    (tmp_path / "s" / "scene.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="001.npy: depth file missing"):
        load_scene(str(tmp_path / "s"))


def test_colmap_round_trip(scene, tmp_path):
    from vggt3_jax.io.export import write_colmap

    img_dir = tmp_path / "images"
    img_dir.mkdir()
    for n, im in zip(scene.names, scene.images):
        cv2.imwrite(str(img_dir / n), (im * 255).round().astype(np.uint8)[..., ::-1])
    hw = [scene.images.shape[1:3]] * len(scene.names)
    write_colmap(str(tmp_path / "sparse"), scene.names, hw, scene.K, scene.extrinsic, np.zeros((0, 3)),
                 np.zeros((0, 3), np.uint8), np.zeros((0, 2)), np.zeros(0, int))
    back = converters.from_colmap(str(tmp_path / "sparse"), str(img_dir))
    assert back.names == scene.names
    np.testing.assert_allclose(back.K, scene.K, atol=1e-9)
    np.testing.assert_allclose(back.extrinsic, scene.extrinsic, atol=1e-9)


def _rot_to_quat_xyzw(r):
    w = np.sqrt(max(0.0, 1 + np.trace(r))) / 2
    return np.array([(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w])


def test_tum_round_trip(scene, tmp_path):
    (tmp_path / "rgb").mkdir(), (tmp_path / "depth").mkdir()
    rgb, dep, gt = [], [], []
    for i, (n, im, d, e) in enumerate(zip(scene.names, scene.images, scene.depth, scene.extrinsic)):
        ts = 1000.0 + i / 30
        cv2.imwrite(str(tmp_path / "rgb" / n), (im * 255).round().astype(np.uint8)[..., ::-1])
        cv2.imwrite(str(tmp_path / "depth" / n), np.round(d * 5000).astype(np.uint16))
        c2w_r, c = e[:, :3].T, -e[:, :3].T @ e[:, 3]
        rgb.append(f"{ts:.6f} rgb/{n}"), dep.append(f"{ts + 0.004:.6f} depth/{n}")
        gt.append(f"{ts + 0.002:.6f} " + " ".join(f"{x:.9f}" for x in [*c, *_rot_to_quat_xyzw(c2w_r)]))
    for name, rows in (("rgb.txt", rgb), ("depth.txt", dep), ("groundtruth.txt", gt)):
        (tmp_path / name).write_text("# tum\n" + "\n".join(rows) + "\n")
    back = converters.from_tum(str(tmp_path), scene.K[0])
    assert len(back.names) == len(scene.names)
    np.testing.assert_allclose(back.extrinsic, scene.extrinsic, atol=1e-6)
    np.testing.assert_allclose(back.depth, scene.depth, atol=1e-4)  # 1/5000 m steps


def test_dtu_idr_round_trip(scene, tmp_path):
    (tmp_path / "image").mkdir()
    mats = {}
    for i, (im, K, e) in enumerate(zip(scene.images, scene.K, scene.extrinsic)):
        cv2.imwrite(str(tmp_path / "image" / f"{i:06d}.png"), (im * 255).round().astype(np.uint8)[..., ::-1])
        mats[f"world_mat_{i}"] = np.vstack([K @ e, [0, 0, 0, 1]])
    np.savez(tmp_path / "cameras.npz", **mats)
    back = converters.from_dtu_idr(str(tmp_path))
    np.testing.assert_allclose(back.K, scene.K, atol=1e-6)
    np.testing.assert_allclose(back.extrinsic, scene.extrinsic, atol=1e-6)


def test_real_dtu_scene_converts():
    folder = os.path.join(SHARED, "data", "dtu_scan65_idr")
    if not os.path.isdir(folder):
        pytest.skip(f"{folder} not found: real DTU data lives in the shared data folder (CI has it)")
    s = converters.from_dtu_idr(folder)
    assert len(s.names) == 11 and s.images.shape[1:3] == (1200, 1600) and s.masks is not None
    assert np.allclose(s.K[:, 0, 0], s.K[:, 1, 1], rtol=0.01) and (s.K[:, 0, 0] > 1000).all()
    R = s.extrinsic[:, :, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
