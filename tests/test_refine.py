"""Bundle adjustment and known intrinsics: the pieces alone, and the whole refinement on a posed synthetic
scene whose cameras were perturbed (it must bring them back, and drop an unmatchable view by name)."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vggt3_jax.data.images import Frame, InputError
from vggt3_jax.data.preprocess import intrinsics_to_original
from vggt3_jax.data.synthetic import make_scene
from vggt3_jax.eval.metrics import relative_pose_errors
from vggt3_jax.reconstruction import Reconstruction
from vggt3_jax.reconstruction.ba import matching, refine
from vggt3_jax.reconstruction.intrinsics import from_focal, read_intrinsics

FRAME = Frame("a.png", "<array>", (480, 640), (3.0, -5.0), (640 / 70, 480 / 56))


def _perturb(ext, deg, seed=0):
    rng = np.random.default_rng(seed)
    out = ext.copy()
    for i in range(1, len(ext)):
        d_rot = Rotation.from_rotvec(rng.normal(size=3) * np.radians(deg) / np.sqrt(3)).as_matrix()
        c = -ext[i][:, :3].T @ ext[i][:, 3] + rng.normal(size=3) * 0.02
        rot = d_rot @ ext[i][:, :3]
        out[i] = np.concatenate([rot, (-rot @ c)[:, None]], 1)
    return out


def _rec(sc, ext, extra_blank_view=False, scale=1.0):
    images = np.moveaxis(sc.images, -1, 1).astype(np.float32)
    depth, K = sc.depth.astype(np.float32), sc.K.astype(np.float32)
    if extra_blank_view:  # a view with nothing to match (a lens cap): must be dropped, not abort the run
        images = np.concatenate([images, np.full_like(images[:1], 0.5)])
        depth, K, ext = np.concatenate([depth, depth[:1]]), np.concatenate([K, K[:1]]), np.concatenate([ext, ext[:1]])
    s, _, h, w = images.shape
    orig_hw = (round(h * scale), round(w * scale))  # scale ≠ 1: original images larger than the model's
    frames = [Frame(f"v{i}.png", "<array>", orig_hw, (0.0, 0.0), (scale, scale)) for i in range(s)]
    preds = {"images": images, "depth": depth[..., None], "depth_conf": np.ones((s, h, w), np.float32),
             "extrinsic": ext.astype(np.float32), "intrinsic": K}
    return refine.with_cameras(Reconstruction(preds, frames), preds["extrinsic"], K)


def _rot_errors(a, b):
    """Rotation errors (deg) of every pair's relative pose: the frame (gauge) does not enter."""
    return relative_pose_errors(np.asarray(a, np.float64), np.asarray(b, np.float64))[0]


@pytest.fixture(scope="module")
def scene():
    return make_scene(3, 20, (240, 240))  # neighbours 18° apart: 20-50 verified matches per pair


def test_bundle_adjustment_recovers_perturbed_cameras(scene):
    start = _perturb(scene.extrinsic, 3.0)
    rec = _rec(scene, start, extra_blank_view=True)
    out = rec.refine(intrinsics=scene.K[0].astype(np.float64))
    report = out.refine_report
    assert "v20.png" in report.dropped and len(report.refined) >= 8  # the blank view is named, kept as given
    np.testing.assert_array_equal(out.extrinsic[20], rec.extrinsic[20])
    idx = [int(n[1:-4]) for n in report.refined]
    before = _rot_errors(start[idx], scene.extrinsic[idx]).mean()
    after = _rot_errors(out.extrinsic[idx], scene.extrinsic[idx]).mean()
    assert before > 1.0 and after < 0.2 * before, (before, after)
    assert report.reproj_after_px < 1.0 < report.reproj_before_px
    assert min(report.inliers[n] for n in report.refined) >= 16 and report.inliers["v20.png"] == 0
    assert f"{len(idx)} views refined" in report.lines()[0] and "v20.png" in report.lines()[1]
    # outputs that depend on the cameras follow them
    np.testing.assert_allclose(out.predictions["world_points_from_depth"][1],
                               np.asarray(refine.with_cameras(out, out.extrinsic, out.intrinsic)
                                          .predictions["world_points_from_depth"][1]), atol=1e-5)
    json.dumps(report.to_json(), allow_nan=False)


def _true_tracker(sc):
    """The track head of a perfect model: query pixels (centres at integers, as the head's) lifted with
    the true depth and projected into every view; visible where in front, inside and not occluded."""
    depth, K, ext = sc.depth.astype(np.float64), sc.K.astype(np.float64), sc.extrinsic
    s, h, w = depth.shape
    calls = []

    def tracker(q, xy):
        calls.append(q)
        pts = matching.lift(depth[q], K[q], ext[q], xy + 0.5)
        track, vis = [], []
        for v in range(s):
            p, z = matching.project(K[v], ext[v], pts)
            u, r = np.clip(np.floor(p).astype(int), 0, [w - 1, h - 1]).T
            inside = (z > 0) & (p >= 0).all(-1) & (p[:, 0] < w) & (p[:, 1] < h)
            vis.append(inside & (np.abs(depth[v][r, u] - z) < 0.02 * z))
            track.append(p - 0.5)
        return np.stack(track), np.stack(vis).astype(np.float32)

    tracker.calls = calls
    return tracker


def test_bundle_adjustment_from_tracks(scene):
    """Track-head correspondences (here a perfect head's) through the whole refinement, with original
    images twice the model's size: the pixel conventions and the model -> original mapping must hold."""
    start = _perturb(scene.extrinsic, 3.0, seed=1)
    rec = _rec(scene, start, scale=2.0)
    tracker = _true_tracker(scene)
    out = rec.refine(intrinsics=intrinsics_to_original(scene.K[0], rec.frames[0]), tracker=tracker, track_queries=4)
    report = out.refine_report
    assert tracker.calls == [0, 6, 13, 19] and report.source == "track head" and "(track head)" in report.lines()[0]
    assert len(report.refined) == 20 and report.reproj_after_px < 0.01 and report.reproj_before_px > 1.0
    before = _rot_errors(start, scene.extrinsic).mean()
    after = _rot_errors(out.extrinsic, scene.extrinsic).mean()
    assert before > 1.0 and after < 0.1 * before, (before, after)


def test_track_correspondences_drop_what_the_geometry_refutes(scene):
    """A head that sees everything everywhere (random tracks, vis = 1) yields no track at all: the
    predicted geometry and the epipolar check refute every observation but the query's own."""
    from vggt3_jax.reconstruction.ba import tracks

    rec = _rec(scene, scene.extrinsic)
    rng = np.random.default_rng(0)
    noise = lambda q, xy: (rng.uniform(0, 239, (20, len(xy), 2)), np.ones((20, len(xy))))  # noqa: E731
    _, kps_m, found = tracks.correspondences(rec, noise, queries=2, max_points=200, thresh_px=24, epipolar_px=1)
    assert len(found) < 5 and sum(map(len, kps_m)) < 10
    _, kps_m, found = tracks.correspondences(rec, _true_tracker(scene), queries=2, max_points=200, thresh_px=24,
                                             epipolar_px=1)
    assert len(found) > 200 and all(len(t) >= 2 and len({v for v, _ in t}) == len(t) for t in found)


def test_refine_without_matches_keeps_the_prediction(scene):
    rec = _rec(scene, scene.extrinsic)
    blank = dict(rec.predictions, images=np.full_like(rec.predictions["images"], 0.5))
    out = Reconstruction(blank, rec.frames).refine()
    assert out.refine_report.refined == [] and len(out.refine_report.dropped) == 20
    assert "kept" in out.refine_report.lines()[0]
    np.testing.assert_array_equal(out.extrinsic, rec.extrinsic)
    json.dumps(out.refine_report.to_json(), allow_nan=False)  # NaN errors become null


def test_align_undoes_a_similarity():
    ext = _perturb(make_scene(0, 5, (70, 70)).extrinsic, 10.0)
    sim_rot = Rotation.from_rotvec([0.2, -0.4, 0.1]).as_matrix()
    moved = ext.copy()  # the same cameras in a world rotated, scaled by 3 and shifted
    for i, e in enumerate(ext):
        c = -e[:, :3].T @ e[:, 3]
        rot = e[:, :3] @ sim_rot.T
        moved[i] = np.concatenate([rot, (-rot @ (3 * sim_rot @ c + [1, 2, 3]))[:, None]], 1)
    np.testing.assert_allclose(refine._align(ext, moved, list(range(5))), ext, atol=1e-9)


def test_intrinsics_between_model_and_original_pixels(scene):
    K = np.array([[60.0, 0, 35.0], [0, 61.0, 28.0], [0, 0, 1]])
    cam = np.array([[0.1, -0.2, 2.0], [-0.3, 0.1, 3.0]])
    model_xy = (cam @ K.T)[:, :2] / cam[:, 2:]
    orig = intrinsics_to_original(K, FRAME)
    orig_xy = (cam @ orig.T)[:, :2] / cam[:, 2:]
    np.testing.assert_allclose(matching.to_model(orig_xy, FRAME), model_xy)  # one point, both pixel grids
    rec = _rec(scene, scene.extrinsic)
    known = np.array([[150.0, 0, 119.0], [0, 152.0, 121.0], [0, 0, 1]])
    np.testing.assert_allclose(rec.with_intrinsics(known).intrinsic_original, [known] * 20, rtol=1e-6)  # as given


def test_triangulate_and_tracks():
    sc = make_scene(1, 3, (70, 70))
    X = np.array([0.1, 0.2, 0.3])
    obs = [matching.project(k, e, X[None])[0][0] for k, e in zip(sc.K, sc.extrinsic)]
    xyz, err = matching.triangulate(sc.K, sc.extrinsic, obs, [0, 1, 2])
    np.testing.assert_allclose(xyz, X, atol=1e-9) and err < 1e-6
    tracks = matching.build_tracks({(0, 1): np.array([[0, 5], [1, 6]]), (1, 2): np.array([[5, 9]]),
                                    (0, 2): np.array([[1, 7]]), (2, 3): np.array([[7, 2], [8, 2]])})
    assert [(0, 0), (1, 5), (2, 9)] in tracks
    assert all(len({v for v, _ in t}) == len(t) for t in tracks)  # 1-6, 1-7, 7-2 and 8-2 join two keypoints of view 2
    assert len(tracks) == 1
    linked = [[(0, 1), (1, 2)], [(2, 0), (3, 4)], [(1, 3), (0, 9)]]
    assert matching.largest_component(linked, [0, 1, 2, 3], min_shared=2) == [0, 1]  # 0-1 share two tracks
    assert matching.largest_component(linked, [0, 1, 2, 3], min_shared=3) == []  # nothing is linked strongly


def test_intrinsics_files(tmp_path):
    frames = [Frame("a.png", "a.png", (480, 640), (0, 0), (1, 1)), Frame("b.png", "b.png", (480, 640), (0, 0), (1, 1))]
    K = [[500.0, 0, 320.0], [0, 501.0, 240.0], [0, 0, 1]]
    (tmp_path / "shared.json").write_text(json.dumps({"K": K}))
    (tmp_path / "per.json").write_text(json.dumps({"a.png": K, "b.png": K}))
    (tmp_path / "cameras.txt").write_text("# COLMAP\n1 PINHOLE 640 480 500 501 320 240\n")
    for name in ("shared.json", "per.json", "cameras.txt"):
        np.testing.assert_allclose(read_intrinsics(str(tmp_path / name), frames), [K, K], err_msg=name)
    np.testing.assert_allclose(from_focal(500.0, frames)[0], [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    (tmp_path / "missing.json").write_text(json.dumps({"a.png": K}))
    with pytest.raises(InputError, match=r"missing\.json: no intrinsics for b\.png"):
        read_intrinsics(str(tmp_path / "missing.json"), frames)
    (tmp_path / "bad.json").write_text(json.dumps({"K": [[0, 0, 1], [0, 1, 1], [0, 0, 1]]}))
    with pytest.raises(InputError, match="bad.json: expected a 3×3 intrinsic matrix with positive focal"):
        read_intrinsics(str(tmp_path / "bad.json"), frames)
    (tmp_path / "two.txt").write_text("1 PINHOLE 640 480 500 501 320 240\n2 PINHOLE 640 480 1 1 1 1\n"
                                      "3 PINHOLE 640 480 1 1 1 1\n")
    with pytest.raises(InputError, match="3 cameras for 2 images"):
        read_intrinsics(str(tmp_path / "two.txt"), frames)
    with pytest.raises(InputError, match="expected a positive focal length"):
        from_focal(-3, frames)
