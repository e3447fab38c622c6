"""infer.py end to end on generated photos with the tiny VGG-T³; every export re-read by its own library."""

import json
import os
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest
from util import assemble_weights

from vggt3_jax.cli import infer as cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return assemble_weights("vggt3_tiny", str(tmp_path_factory.mktemp("ck") / "tiny3.safetensors"))


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    d = tmp_path_factory.mktemp("photos")
    rng = np.random.default_rng(0)
    for i, (w, h) in enumerate([(160, 120), (120, 160), (140, 140)]):  # phone photos of mixed sizes
        cv2.imwrite(str(d / f"img{i}.jpg"), (rng.uniform(size=(h, w, 3)) * 255).astype(np.uint8))
    (d / "notes.txt").write_text("not an image")
    return d


@pytest.fixture(scope="module")
def reconstruction(ckpt, photos, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "out"
    code = cli.main([str(photos), "--checkpoint", ckpt, "--output", str(out), "--size", "70"])
    assert code == 0
    return out


def test_outputs_reread_by_their_libraries(reconstruction, photos):
    import pycolmap
    import trimesh

    out = reconstruction
    pred = np.load(out / "predictions.npz")
    assert pred["depth"].shape == (3, 70, 70, 1) and pred["extrinsic"].shape == (3, 3, 4)
    assert {"pose_enc", "world_points", "intrinsic", "world_points_from_depth", "images"} <= set(pred.files)
    cams = json.loads((out / "cameras.json").read_text())
    assert [v["name"] for v in cams["views"]] == ["img0.jpg", "img1.jpg", "img2.jpg"]
    ply = trimesh.load(out / "points.ply")
    conf = pred["depth_conf"]
    assert 0 < len(ply.vertices) <= int((conf >= np.percentile(conf, 50)).sum())
    assert ply.colors.shape[0] == len(ply.vertices)
    glb = trimesh.load(out / "scene.glb")
    assert sum(name.startswith("camera_") for name in glb.geometry) == 3
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_images() == 3 and rec.num_points3D() == len(ply.vertices)
    for img in rec.images.values():
        cam = rec.cameras[img.camera_id]
        view = next(v for v in cams["views"] if v["name"] == img.name)
        h, w = view["original_size_hw"]
        assert (cam.height, cam.width) == (h, w)  # intrinsics at the original image size
        np.testing.assert_allclose(cam.params, np.array(view["intrinsic"])[[0, 1, 0, 1], [0, 1, 2, 2]], rtol=1e-6)
        np.testing.assert_allclose(cam.params[2:], [w / 2, h / 2], rtol=1e-6)  # principal point: image centre
        np.testing.assert_allclose(img.cam_from_world().matrix(), np.array(view["cam_from_world"]), atol=1e-5)
        # images/ beside sparse/0 holds the original image under the model's name (what trainers open)
        assert cv2.imread(str(out / "images" / img.name)).shape[:2] == (h, w)
        np.testing.assert_array_equal(cv2.imread(str(out / "images" / img.name)), cv2.imread(str(photos / img.name)))
    # nerfstudio transforms.json: the same cameras, OpenGL axes, intrinsics at the original size
    tf = json.loads((out / "transforms.json").read_text())
    assert [f["file_path"] for f in tf["frames"]] == [f"images/{v['name']}" for v in cams["views"]]
    for f, view in zip(tf["frames"], cams["views"]):
        c2w = np.array(f["transform_matrix"]) @ np.diag([1.0, -1.0, -1.0, 1.0])  # back to OpenCV axes
        np.testing.assert_allclose(c2w, np.array(view["world_from_cam"]), atol=1e-6)
        K = np.array(view["intrinsic"])
        np.testing.assert_allclose([f["fl_x"], f["fl_y"], f["cx"], f["cy"]], K[[0, 1, 0, 1], [0, 1, 2, 2]])
        assert [f["h"], f["w"]] == view["original_size_hw"]
    d16 = cv2.imread(str(out / "depth" / "img1.png"), cv2.IMREAD_UNCHANGED)
    assert d16.dtype == np.uint16
    np.testing.assert_allclose(d16 * cams["views"][1]["depth_png_scale"], pred["depth"][1, ..., 0],
                               rtol=1e-3, atol=2 * cams["views"][1]["depth_png_scale"])
    assert cv2.imread(str(out / "depth" / "img1_preview.png")).shape == (70, 70, 3)


def test_localize_and_convert(reconstruction, photos, ckpt, tmp_path, capsys):
    code = cli.main(["localize", str(photos / "img2.jpg"), "--scene", str(reconstruction), "--checkpoint", ckpt,
                     "--size", "70", "--output", str(tmp_path)])
    assert code == 0 and "img2.jpg: camera centre" in capsys.readouterr().out
    poses = json.loads((tmp_path / "poses.json").read_text())["queries"]
    assert len(poses) == 1 and np.asarray(poses[0]["world_from_cam"]).shape == (4, 4)
    assert cli.main(["convert", ckpt, str(tmp_path / "saved")]) == 0
    assert cli.main([str(photos / "img0.jpg"), "--checkpoint", str(tmp_path / "saved"), "--size", "70",
                     "--output", str(tmp_path / "one")]) == 0  # one image works too
    assert np.load(tmp_path / "one" / "predictions.npz")["depth"].shape[0] == 1


def test_overwrite_replaces_the_whole_output_folder(photos, ckpt, tmp_path, capsys):
    out = tmp_path / "out"
    run = [str(photos / "img0.jpg"), "--checkpoint", ckpt, "--size", "70", "--output", str(out)]
    assert cli.main([str(photos), *run[1:]]) == 0  # 3 views
    (out / "mine.txt").write_text("the user's own file")
    assert cli.main(run) == 2 and "--overwrite" in capsys.readouterr().err
    assert (out / "mine.txt").exists() and len(os.listdir(out / "depth")) > 1  # refused: untouched
    assert cli.main([*run, "--overwrite"]) == 2  # not a previous run's outputs alone: still refused
    assert "holds files vggt3-jax did not write (mine.txt)" in capsys.readouterr().err
    assert (out / "mine.txt").exists() and len(os.listdir(out / "depth")) > 1
    (out / "mine.txt").unlink()
    (out / "depth" / sorted(os.listdir(out / "depth"))[0]).unlink()  # changed inside, still the run's own
    assert cli.main([*run, "--overwrite"]) == 0
    assert np.load(out / "predictions.npz")["depth"].shape[0] == 1
    assert len(json.loads((out / "cameras.json").read_text())["views"]) == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind


def _bad_cases(tmp, photos, ckpt):
    (tmp / "empty").mkdir()
    (tmp / "txt").mkdir()
    (tmp / "txt" / "a.txt").write_text("x")
    ok, buf = cv2.imencode(".jpg", np.zeros((40, 40, 3), np.uint8))
    (tmp / "trunc.jpg").write_bytes(buf.tobytes()[:200])
    (tmp / "fake.jpg").write_bytes(b"hello")
    cv2.imwrite(str(tmp / "huge.png"), np.zeros((14, 20000), np.uint8))
    (tmp / "bad.mp4").write_bytes(b"\0" * 64)
    (tmp / "bad.safetensors").write_bytes(b"\0" * 64)
    (tmp / "afile").write_text("x")
    (tmp / "used").mkdir()
    (tmp / "used" / "depth_0.png").write_bytes(b"a previous run's output")
    img = str(photos / "img0.jpg")
    return [
        ([str(tmp / "missing")], "missing: no such file or folder"),
        ([str(tmp / "empty")], "empty: the folder is empty"),
        ([str(tmp / "txt")], "no images found"),
        ([str(tmp / "trunc.jpg")], "trunc.jpg: truncated JPEG"),
        ([str(tmp / "fake.jpg")], "fake.jpg: not a JPEG file (it holds text); expected a JPEG image"),
        ([str(tmp / "huge.png")], "huge.png: 20000×14 pixels; expected at most 16384"),
        ([str(tmp / "bad.mp4")], "bad.mp4: not a readable video"),
        ([img, "--checkpoint", str(tmp / "bad.safetensors")], "bad.safetensors: not a readable safetensors"),
        ([img, "--checkpoint", ckpt, "--model", "vggt"], "this is a vggt3 checkpoint; --model vggt expected"),
        ([img, "--checkpoint", ckpt, "--config", "tiny"], "does not match the model"),
        ([img, "--output", str(tmp / "afile" / "out")], "afile is a file, so no output folder can be made there"),
        ([img, "--output", str(tmp / "afile")], "afile: is an existing file; expected a folder for the outputs"),
        ([img, "--output", str(tmp / "used")], "used: the output folder is not empty (1 entries); pass --overwrite"),
        ([img, "--fps", "0"], "--fps 0: expected a positive number of frames per second"),
        ([img, "--size", "50"], "--size 50: expected a positive multiple of 14"),
        ([img, "--stream-chunk", "0"], "--stream-chunk 0: expected a positive number of views or 'auto'"),
        ([img, "--intrinsics", str(tmp / "nope.json")], "nope.json: no such file; expected intrinsics as JSON"),
        ([img, "--focal-px", "-1"], "--focal-px -1: expected a positive focal length"),
        ([img, "--focal-px", "500", "--intrinsics", str(tmp / "afile")], "give --intrinsics or --focal-px, not both"),
    ]


def test_bad_input_table(tmp_path, photos, ckpt, capsys):
    for argv, message in _bad_cases(tmp_path, photos, ckpt):
        out = tmp_path / "never"
        extra = [] if "--output" in argv else ["--output", str(out)]
        extra += [] if "--checkpoint" in argv else ["--checkpoint", ckpt]
        code = cli.main([*argv, *extra, "--size", "70"] if "--size" not in argv else [*argv, *extra])
        err = capsys.readouterr().err
        assert code == 2, (argv, err)
        assert message in err and err.count("\n") <= 2 and "Traceback" not in err, (argv, err)
        temps = [p for p in tmp_path.iterdir() if p.name.startswith((".never.", ".tmp-", ".old-"))]
        assert not out.exists() and not temps, temps
    assert os.listdir(tmp_path / "used") == ["depth_0.png"]  # a refused --output is left as it was


def test_real_process_exit_code_and_no_traceback(tmp_path):
    r = subprocess.run([sys.executable, os.path.join(ROOT, "infer.py"), str(tmp_path / "nope")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "nope: no such file or folder" in r.stderr


def test_no_arguments_without_demo_model_is_a_clear_message(capsys, monkeypatch, tmp_path):
    monkeypatch.setattr(cli, "DEMO_DIR", str(tmp_path / "no-demo"))
    assert cli.main([]) == 2
    assert "no images given and no bundled example scene" in capsys.readouterr().err


def test_no_arguments_reconstructs_the_bundled_example(tmp_path, monkeypatch):
    if not os.path.isdir(os.path.join(cli.DEMO_DIR, "model")):
        pytest.skip("no bundled demo model in this checkout")
    monkeypatch.chdir(tmp_path)
    assert cli.main([]) == 0  # python infer.py: demo model, example scene, ./output
    pred = np.load(tmp_path / "output" / "predictions.npz")
    assert pred["depth"].shape == (8, 70, 70, 1) and (tmp_path / "output" / "sparse" / "0" / "images.bin").exists()


def test_bundle_adjustment_and_known_intrinsics(tmp_path, capsys):
    """--ba on the bundled example with a known focal length: one report line, bundle_adjustment.json,
    and the COLMAP cameras carry the known focal length."""
    import pycolmap

    example = os.path.join(ROOT, "vggt3_jax", "demo", "example")
    out = tmp_path / "ba"
    assert cli.main([example, "--checkpoint", "demo", "--ba", "--focal-px", "61.5", "--output", str(out)]) == 0
    cap = capsys.readouterr()
    assert "bundle adjustment: " in cap.out and "bundle adjustment took " in cap.out
    assert "matching: " in cap.err and "pair/s]" in cap.err  # the progress bar over the matched view pairs
    report = json.loads((out / "bundle_adjustment.json").read_text())
    assert set(report) >= {"refined", "dropped", "inliers", "tracks", "reproj_before_px", "reproj_after_px"}
    assert len(report["refined"]) + len(report["dropped"]) == 8
    cams = pycolmap.Reconstruction(str(out / "sparse" / "0")).cameras
    np.testing.assert_allclose([c.params[0] for c in cams.values()], 61.5, rtol=1e-5)  # fixed in BA
    out2 = tmp_path / "known"
    assert cli.main([example, "--checkpoint", "demo", "--focal-px", "61.5", "--output", str(out2)]) == 0
    assert "known intrinsics replace the predicted ones" in capsys.readouterr().out
    cams = pycolmap.Reconstruction(str(out2 / "sparse" / "0")).cameras
    np.testing.assert_allclose([c.params[0] for c in cams.values()], 61.5, rtol=1e-5)
    from vggt3_jax.reconstruction import Reconstruction  # the viewer's toggle: the predicted poses, kept

    np.testing.assert_array_equal(Reconstruction.open(str(out)).cameras_before_ba[0],
                                  Reconstruction.open(str(out2)).extrinsic)
    one = os.path.join(example, sorted(os.listdir(example))[0])
    assert cli.main([one, "--checkpoint", "demo", "--ba", "--output", str(tmp_path / "one")]) == 0
    text = capsys.readouterr().out
    assert "bundle adjustment needs at least 2 views: skipped" in text and "reconstructed 1 view ->" in text


@pytest.mark.slow
def test_ctrl_c_or_sigterm_at_any_phase_is_one_line_and_no_output(tmp_path):
    """SIGINT while JAX imports, while the model loads and compiles, while it runs and while it saves:
    exit 130, one line, nothing written (also when a library swallows the KeyboardInterrupt). infer.py
    installs its SIGINT handler itself, so an inherited 'ignore SIGINT' does not matter (and no
    preexec_fn forks this multithreaded process)."""
    import signal
    import time

    example = os.path.join(ROOT, "vggt3_jax", "demo", "example")
    cmd = [sys.executable, os.path.join(ROOT, "infer.py"), example, "--checkpoint", "demo", "--stream-chunk", "1"]
    # the delays are shares of an uninterrupted run's time once its programs are in the compilation cache
    # (fixed delays missed the later phases where the cache made the run shorter than them)
    for k in range(2):
        t = time.perf_counter()
        subprocess.run(cmd + ["--output", str(tmp_path / f"whole{k}")], check=True, capture_output=True)
    whole = time.perf_counter() - t
    interrupted = 0
    for share, sig in ((0.0, signal.SIGINT), (0.35, signal.SIGTERM), (0.85, signal.SIGINT), (0.6, signal.SIGTERM)):
        delay = max(1.0, share * whole)  # 1 s: while JAX imports
        out = tmp_path / f"out{share}"
        p = subprocess.Popen(cmd + ["--output", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(delay)
        if p.poll() is not None:  # finished first: nothing to interrupt at this delay
            p.communicate()
            continue
        p.send_signal(sig)  # SIGTERM (schedulers, preemption) is handled as SIGINT, exit 128 + 15
        _, err = p.communicate(timeout=300)
        text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", err)  # the cursor moves of progress bars clearing
        lines = [ln for ln in text.replace("\r", "\n").splitlines() if ln.strip() and "%|" not in ln]
        if p.returncode == 0:  # it finished between poll and signal: complete outputs, then a quiet exit
            assert (out / "predictions.npz").is_file() and lines == [], lines
            continue
        assert p.returncode == 128 + sig and lines == ["interrupted: nothing was written"], (delay, whole, p.returncode,
                                                                                          lines)
        assert not out.exists() and not [f for f in os.listdir(tmp_path) if f.startswith(f".out{share}")]
        interrupted += 1
    assert interrupted >= 3, "the run finished before most interrupts: it was too short to test"
