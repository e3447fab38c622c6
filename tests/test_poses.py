"""Known poses in, the user's frame and scale out (Reconstruction.in_frame, --poses): the robust Sim(3) with
outliers, the pose file formats, a synthetic scene predicted in another frame and scale (in memory and on
disk), and the round trip on a shared posed set through the command line (the bundled demo model)."""

import json
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.util import SHARED, rel_err
from vggt3_jax.data.images import Frame, InputError
from vggt3_jax.data.synthetic import make_scene
from vggt3_jax.io import export
from vggt3_jax.io.sink import write_frames
from vggt3_jax.reconstruction import Reconstruction
from vggt3_jax.reconstruction import frame as F
from vggt3_jax.reconstruction.blocks import unproject, with_cameras
from vggt3_jax.reconstruction.poses import read_poses

TRUE = F.Sim3(3.5, Rotation.from_euler("xyz", [30, -50, 120], degrees=True).as_matrix(), np.array([1.0, -2, 5]))
INV = F.Sim3(1 / TRUE.scale, TRUE.rotation.T, -TRUE.rotation.T @ TRUE.translation / TRUE.scale)


def _cameras(n, seed=1, line=False):
    rng = np.random.default_rng(seed)
    rot = Rotation.random(n, random_state=seed).as_matrix()
    c = np.c_[np.linspace(-3, 3, n), 0.5 * np.linspace(-3, 3, n), np.zeros(n)] if line else rng.normal(size=(n, 3)) * 2
    return np.concatenate([rot, -rot @ c[:, :, None]], 2)


@pytest.mark.parametrize("line", [False, True])
def test_sim3_recovered_despite_outlier_cameras(line):
    gt = _cameras(12, line=line)
    pred = INV.cameras(gt)
    pred[[3, 7]] = F.Sim3(1.0, np.eye(3), np.array([0.4, -0.3, 0.5])).cameras(pred[[3, 7]])  # two bad predictions
    sim, method, inl = F.fit(pred, gt, [f"v{i}" for i in range(12)])
    assert method == ("orientations" if line else "ransac")  # a line fixes no rotation about itself
    assert list(np.nonzero(~inl)[0]) == [3, 7]
    assert abs(sim.scale - TRUE.scale) < 1e-9 and np.abs(sim.rotation - TRUE.rotation).max() < 1e-9
    np.testing.assert_allclose(sim.translation, TRUE.translation, atol=1e-9)
    two, method, _ = F.fit(pred[:2], gt[:2], ["a", "b"])  # two poses: orientations and the baseline
    assert method == "orientations" and abs(two.scale - TRUE.scale) < 1e-9
    with pytest.raises(InputError, match="at least 2 given poses"):
        F.fit(pred[:1], gt[:1], ["a"])


def _predicted(n=8, hw=(48, 64), outliers=(1, 4)):
    """(truth, a reconstruction predicting it in the INV frame and scale, two views' cameras wrong)."""
    sc = make_scene(5, n, hw)
    ext = INV.cameras(sc.extrinsic)
    ext[list(outliers)] = F.Sim3(1.0, np.eye(3), np.array([0.3, 0.2, -0.4])).cameras(ext[list(outliers)])
    s, (h, w) = n, hw
    frames = [Frame(f"img_{i}.jpg", "<array>", hw, (0.0, 0.0), (1.0, 1.0)) for i in range(s)]
    depth = (sc.depth / TRUE.scale).astype(np.float32)[..., None]
    world = INV.points(unproject(sc.depth, sc.extrinsic, sc.K)).astype(np.float32)
    preds = {"images": np.moveaxis(sc.images, -1, 1).astype(np.float32), "depth": depth,
             "depth_conf": np.ones((s, h, w), np.float32), "world_points": world,
             "world_points_conf": np.ones((s, h, w), np.float32)}
    preds["extrinsic"], preds["intrinsic"] = ext.astype(np.float32), sc.K.astype(np.float32)
    return sc, with_cameras(Reconstruction(preds, frames), ext, sc.K)


def _check_in_frame(sc, out, given):
    assert sorted(out.alignment.outliers) == ["img_1.jpg", "img_4.jpg"]
    for i in given:
        assert rel_err(out.extrinsic[i], sc.extrinsic[i]) < 1e-6  # given poses exactly (float32)
    for i in (6, 7):  # not given, well predicted: the Sim(3) brings them onto the truth
        assert rel_err(out.extrinsic[i], sc.extrinsic[i]) < 1e-5
    assert rel_err(out.depth, sc.depth) < 1e-5  # depth in the truth's units
    truth_pts = unproject(sc.depth, sc.extrinsic, sc.K)
    assert rel_err(np.asarray(out.predictions["world_points"]), truth_pts) < 1e-5
    wpd = np.asarray(out.predictions["world_points_from_depth"])
    assert rel_err(wpd[[0, 6]], truth_pts[[0, 6]]) < 1e-5
    assert out.alignment.residual_rms < 1e-5 * out.alignment.spread_rms < out.alignment.residual_rms_all


def test_in_frame_puts_every_output_in_the_given_frame_and_units():
    sc, rec = _predicted()
    given = [0, 1, 2, 3, 4, 5]  # a subset, the two bad predictions among them
    out = rec.in_frame({f"img_{i}.jpg": sc.extrinsic[i] for i in given})
    _check_in_frame(sc, out, given)
    assert rec.alignment is None and rel_err(rec.depth, sc.depth / TRUE.scale) < 1e-6  # rec itself untouched


def _write_formats(tmp_path, sc, idx):
    names = [f"img_{i}.jpg" for i in idx]
    hw = [sc.depth.shape[1:]] * len(idx)
    ext = sc.extrinsic[idx]
    out = {"json": tmp_path / "poses.json", "transforms": tmp_path / "transforms.json",
           "colmap_bin": tmp_path / "sparse", "images_txt": tmp_path / "images.txt"}
    out["json"].write_text(json.dumps({n: np.vstack([e, [0, 0, 0, 1]]).tolist() for n, e in zip(names, ext)}))
    export.write_json(str(out["transforms"]), export.transforms_json(names, hw, sc.K[idx], ext))
    model = export.write_colmap(str(out["colmap_bin"]), names, hw, sc.K[idx], ext, np.zeros((0, 3)),
                                np.zeros((0, 3), np.uint8), np.zeros((0, 2)), np.zeros(0, int))
    lines = []
    for im in model.images.values():
        q = im.cam_from_world().rotation.quat  # x, y, z, w
        t = im.cam_from_world().translation
        lines += [" ".join(map(str, [im.image_id, q[3], q[0], q[1], q[2], *t, im.camera_id, im.name])), ""]
    out["images_txt"].write_text("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n" + "\n".join(lines))
    return out


def test_pose_files_and_their_errors(tmp_path):
    sc, rec = _predicted()
    idx = [0, 2, 5, 6]
    for kind, path in _write_formats(tmp_path, sc, idx).items():
        given, where = read_poses(str(path), rec.names)
        assert sorted(given) == idx and where == str(path), kind
        for i in idx:
            np.testing.assert_allclose(given[i], sc.extrinsic[i], atol=1e-9, err_msg=kind)
    (tmp_path / "bad.json").write_text(json.dumps({"img_0.jpg": sc.extrinsic[0].tolist(),
                                                   "nope.png": sc.extrinsic[1].tolist()}))
    with pytest.raises(InputError, match=r"bad.json: poses for 1 image\(s\) not among the views: nope.png"):
        read_poses(str(tmp_path / "bad.json"), rec.names)
    (tmp_path / "one.json").write_text(json.dumps({"img_0.jpg": sc.extrinsic[0].tolist()}))
    with pytest.raises(InputError, match="fewer than 2 views have given poses"):
        rec.in_frame(str(tmp_path / "one.json"))
    with pytest.raises(InputError, match="not a rotation"):
        read_poses({"img_0.jpg": 2 * sc.extrinsic[0]}, rec.names)
    with pytest.raises(InputError, match="no such file"):
        read_poses(str(tmp_path / "missing.json"), rec.names)


def test_on_disk_reconstruction_is_transformed_block_by_block(tmp_path):
    sc, rec = _predicted()
    pred = tmp_path / "run" / "predictions"
    pred.mkdir(parents=True)
    for k, v in rec.predictions.items():
        np.save(pred / f"{k}.npy", np.asarray(v))
    write_frames(str(pred), rec.frames)
    lazy = Reconstruction.open(str(tmp_path / "run"))
    given = [0, 1, 2, 3, 4, 5]
    out = lazy.in_frame({i: sc.extrinsic[i] for i in given})
    assert type(out.predictions["depth"]).__name__ == "DiskArray"  # never loaded whole
    assert os.path.dirname(out.predictions["depth"].path).endswith(".derived")
    _check_in_frame(sc, out, given)
    out.save(str(tmp_path / "run"))  # completed in place: the transformed arrays move into predictions/
    assert not (pred / ".derived").exists()
    again = Reconstruction.open(str(tmp_path / "run"))
    _check_in_frame(sc, again, given)
    cams = json.load(open(tmp_path / "run" / "cameras.json"))
    assert "the frame and units of the given poses" in cams["convention"]
    assert json.load(open(tmp_path / "run" / "pose_alignment.json"))["outliers"] == ["img_1.jpg", "img_4.jpg"]


def _temple(n=4):
    root = os.path.join(SHARED, "data", "middlebury_templeRing")
    if not os.path.isdir(root):
        pytest.skip(f"{root} not found: the posed sets live in the shared data folder (CI has it), not in the repo")
    lines = sorted(ln.split() for ln in open(os.path.join(root, "templeR_par.txt")).read().splitlines()[1:]
                   if ln.strip())[:n]
    v = np.array([[float(x) for x in f[1:]] for f in lines])
    ext = np.concatenate([v[:, 9:18].reshape(-1, 3, 3), v[:, 18:21, None]], axis=2)
    return [os.path.join(root, f[0]) for f in lines], ext


@pytest.mark.slow
def test_cli_round_trip_on_templering_ground_truth(tmp_path):
    """Given templeRing's ground-truth poses, every export's cameras are them (1e-6 relative) and depth
    carries the Sim(3)'s scale (metres): the depth PNGs, the predictions and the points agree."""
    import cv2
    import pycolmap

    from vggt3_jax.cli.infer import main

    paths, gt = _temple()
    names = [os.path.basename(p) for p in paths]
    poses = tmp_path / "gt.json"
    poses.write_text(json.dumps({n: e.tolist() for n, e in zip(names, gt)}))
    out = tmp_path / "out"
    assert main([*paths, "--poses", str(poses), "--ba", "--shared-camera", "--camera-model", "OPENCV",
                 "--output", str(out), "-q"]) == 0  # BA holds every given pose fixed, fits one OPENCV camera
    rec = Reconstruction.open(str(out))
    cams = json.load(open(out / "cameras.json"))["views"]
    tf = json.load(open(out / "transforms.json"))["frames"]
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    by_name = {im.name: im.cam_from_world().matrix() for im in model.images.values()}
    for i, n in enumerate(names):
        assert rel_err(rec.extrinsic[i], gt[i]) < 1e-6
        assert rel_err(cams[i]["cam_from_world"], gt[i]) < 1e-6
        c2w = np.asarray(tf[i]["transform_matrix"]) @ np.diag([1.0, -1, -1, 1])
        assert rel_err(np.linalg.inv(c2w)[:3], gt[i]) < 1e-6
        assert rel_err(by_name[n], gt[i]) < 1e-6
    assert len(model.cameras) == 1 and model.cameras[1].model.name == "OPENCV"
    fitted = json.load(open(out / "bundle_adjustment.json"))["cameras"]
    if fitted:  # the distortion BA fitted goes into sparse/0 and transforms.json, else zero
        k = fitted[names[0]]["params"]
        np.testing.assert_allclose(model.cameras[1].params, k, rtol=1e-9)
        assert [tf[0][c] for c in ("k1", "k2", "p1", "p2")] == pytest.approx(k[4:])
    else:
        assert np.all(model.cameras[1].params[4:] == 0)
    align = json.load(open(out / "pose_alignment.json"))
    assert align["given"] == names and align["scale"] > 0
    # depth in the poses' units: the model's own depth times the Sim(3)'s scale (the toy demo model's
    # depth is no measurement of the temple, so the scale, not a ground truth, is what can be checked)
    import vggt3_jax

    plain = vggt3_jax.reconstruct(vggt3_jax.load_model("demo"), paths)
    np.testing.assert_allclose(rec.depth, align["scale"] * plain.depth, rtol=2e-6)
    np.testing.assert_allclose(np.asarray(rec.predictions["world_points_from_depth"]),
                               unproject(rec.depth, rec.extrinsic, rec.intrinsic), rtol=1e-5, atol=1e-6)
    png = cv2.imread(str(out / "depth" / (os.path.splitext(names[0])[0] + ".png")), cv2.IMREAD_UNCHANGED)
    assert abs(png.max() * cams[0]["depth_png_scale"] - rec.depth[0].max()) < 1e-6 * rec.depth[0].max()


@pytest.mark.parametrize("model", ["PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
def test_colmap_export_camera_model_and_one_shared_camera(tmp_path, model):
    import pycolmap

    sc, rec = _predicted()
    rec.to_colmap(str(tmp_path / "per"), camera_model=model)
    per = pycolmap.Reconstruction(str(tmp_path / "per"))
    assert len(per.cameras) == 8 and {c.model.name for c in per.cameras.values()} == {model}
    shared = rec.with_shared_camera()
    assert np.ptp(shared.intrinsic, axis=0).max() == 0
    shared.to_colmap(str(tmp_path / "one"), camera_model=model, shared_camera=True)
    one = pycolmap.Reconstruction(str(tmp_path / "one"))
    assert len(one.cameras) == 1 and one.cameras[1].model.name == model
    assert {im.camera_id for im in one.images.values()} == {1} and len(one.images) == 8
    params = one.cameras[1].params
    assert np.all(params[{"PINHOLE": 4, "SIMPLE_RADIAL": 3, "OPENCV": 4}[model]:] == 0)  # no distortion estimated
    np.testing.assert_allclose(params[:2] if model != "SIMPLE_RADIAL" else params[:1],
                               shared.intrinsic_original[0][[0, 1], [0, 1]][: 1 if model == "SIMPLE_RADIAL" else 2],
                               rtol=1e-5)
    odd = Reconstruction(rec.predictions, [*rec.frames[:-1], Frame("x.jpg", "<array>", (10, 10), (0, 0), (1, 1))])
    with pytest.raises(InputError, match="--shared-camera: the images have 2 different sizes"):
        odd.with_shared_camera()


@pytest.mark.slow
def test_cli_out_of_core_with_poses_at_the_original_size(tmp_path):
    from vggt3_jax.cli.infer import main

    paths, gt = _temple(3)
    names = [os.path.basename(p) for p in paths]
    poses = tmp_path / "gt.json"
    poses.write_text(json.dumps({n: e.tolist() for n, e in zip(names, gt)}))
    out = tmp_path / "ooc"
    assert main([*paths, "--poses", str(poses), "--depth-size", "original", "--out-of-core", "--output", str(out),
                 "-q"]) == 0
    assert not (out / "predictions" / ".derived").exists()
    rec = Reconstruction.open(str(out))
    assert rec.depth.shape == (3, 480, 640) and rec.model_input is not None
    for i in range(3):
        assert rel_err(rec.extrinsic[i], gt[i]) < 1e-6
    np.testing.assert_allclose(json.load(open(out / "cameras.json"))["views"][0]["cam_from_world"], gt[0],
                               rtol=1e-6, atol=1e-6 * np.abs(gt[0]).max())


@pytest.mark.slow
def test_localize_answers_in_the_frame_the_scene_was_put_in(tmp_path):
    import vggt3_jax
    from vggt3_jax.checkpoints.names import DEMO_DIR
    from vggt3_jax.cli.infer import main

    example = os.path.join(DEMO_DIR, "example")
    rec = vggt3_jax.reconstruct(vggt3_jax.load_model("demo"), example)
    rec.save(str(tmp_path / "plain"))
    rec.in_frame({i: TRUE.cameras(rec.extrinsic[i]) for i in (0, 2, 4, 6)}).save(str(tmp_path / "posed"))
    query = os.path.join(example, "view_03.png")
    for name in ("plain", "posed"):
        assert main(["localize", query, "--scene", str(tmp_path / name), "-q"]) == 0
    plain, posed = (json.load(open(tmp_path / n / "poses.json")) for n in ("plain", "posed"))
    assert "the frame and units of the poses" in posed["frame"] and "scene's world" in plain["frame"]
    want = TRUE.cameras(np.asarray(plain["queries"][0]["cam_from_world"]))
    assert rel_err(posed["queries"][0]["cam_from_world"], want) < 1e-5


def test_cli_refuses_a_missing_poses_file_before_any_work(tmp_path, capsys):
    from vggt3_jax.cli.infer import main

    assert main(["--poses", str(tmp_path / "nope.json"), "--output", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("nope.json: no such file or folder; expected a COLMAP model, images.txt, "
                            "transforms.json or JSON of camera-from-world per image name")
    assert "Traceback" not in "\n".join(err) and not (tmp_path / "out").exists()


@pytest.mark.slow
def test_cli_names_unknown_images_and_writes_nothing(tmp_path, capsys):
    from vggt3_jax.cli.infer import main

    (tmp_path / "p.json").write_text(json.dumps({"view_00.png": np.eye(4).tolist(), "holiday.jpg": np.eye(4).tolist()}))
    for ooc in ([], ["--out-of-core"]):
        assert main(["--poses", str(tmp_path / "p.json"), "--output", str(tmp_path / "out"), "-q", *ooc]) == 2
        err = capsys.readouterr().err
        assert "poses for 1 image(s) not among the views: holiday.jpg" in err and "Traceback" not in err
        assert not (tmp_path / "out").exists()


def test_real_rgbd_clip_comes_out_in_metres():
    """The HoloLens clip as a perfect model would predict it (ground-truth depth and cameras, in another
    frame and scale, one camera wrong): given its ground-truth poses, depth comes out in metres."""
    root = os.path.join(SHARED, "data", "dvmvs_hololens_000")
    if not os.path.isdir(root):
        pytest.skip(f"{root} not found: the posed sets live in the shared data folder (CI has it), not in the repo")
    import cv2

    sel = [ln.split() for ln in open(os.path.join(root, "frames_clip_0-29.txt")) if ln.strip()][:30:5]
    c2w = np.loadtxt(os.path.join(root, "poses_all.txt")).reshape(-1, 4, 4)[[int(s[1]) for s in sel]]
    gt = np.linalg.inv(c2w)[:, :3]
    depth = np.stack([cv2.imread(os.path.join(root, "depth", s[0]), cv2.IMREAD_UNCHANGED) / 1000.0 for s in sel])
    K = np.loadtxt(os.path.join(root, "K.txt"))
    n, (h, w) = len(sel), depth.shape[1:]
    ext = INV.cameras(gt)
    ext[2] = F.Sim3(1.0, np.eye(3), np.array([0.2, 0.0, 0.1])).cameras(ext[2])
    frames = [Frame(s[0], "<array>", (h, w), (0.0, 0.0), (1.0, 1.0)) for s in sel]
    preds = {"images": np.zeros((n, 3, h, w), np.float32), "depth": (depth / TRUE.scale).astype(np.float32)[..., None],
             "depth_conf": (depth > 0).astype(np.float32)}
    rec = with_cameras(Reconstruction(preds, frames), ext, np.tile(K, (n, 1, 1)))
    out = rec.in_frame({s[0]: g for s, g in zip(sel, gt)})
    # the file's rotations are orthonormal to ~3e-6 only, and the centres on a line leave the Sim(3)'s
    # rotation to the orientations: the scale comes out to ~1e-5
    assert out.alignment.outliers == [sel[2][0]] and abs(out.alignment.scale / TRUE.scale - 1) < 1e-4
    assert rel_err(out.depth, depth) < 1e-4 and rel_err(out.extrinsic, gt) < 1e-6
