"""Refinement (pycolmap) and known intrinsics on a posed synthetic scene SIFT can match (tests/ba_scene.py):
from a random start (the mapper path), from a perturbed one (the BA path), with given poses held fixed and
one shared camera, from a track head's tracks, and where nothing matches or pycolmap fails (the predicted
cameras kept, the views named, no abort)."""

import json

import numpy as np
import pytest
from ba_scene import textured_scene
from scipy.spatial.transform import Rotation

from vggt3_jax.data.images import Frame, InputError
from vggt3_jax.data.preprocess import intrinsics_to_original
from vggt3_jax.data.synthetic import make_scene
from vggt3_jax.eval.metrics import relative_pose_errors
from vggt3_jax.reconstruction import Reconstruction
from vggt3_jax.reconstruction.ba import geometry as matching
from vggt3_jax.reconstruction.ba import refine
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


def _rot_errors(a, b):
    """Rotation errors (deg) of every pair's relative pose: the frame (gauge) does not enter."""
    return relative_pose_errors(np.asarray(a, np.float64), np.asarray(b, np.float64))[0]


def _view_rot_errors(a, b):
    """Each view's rotation error (deg) after the one rotation that best maps frame a onto frame b."""
    m = sum(rb.T @ ra for ra, rb in zip(np.asarray(a)[:, :, :3], np.asarray(b)[:, :, :3]))
    u, _, vt = np.linalg.svd(m)
    align = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt  # b-world from a-world rotation, transposed
    return np.array([Rotation.from_matrix(ra @ align.T @ rb.T).magnitude() for ra, rb in
                     zip(np.asarray(a, np.float64)[:, :, :3], np.asarray(b, np.float64)[:, :, :3])]) * 180 / np.pi


@pytest.fixture(scope="module")
def scene():
    return textured_scene(3, 24, (256, 256))  # neighbours 9° apart, ~100 of 276 pairs verified


def _random_start(sc, seed=0):
    rng = np.random.default_rng(seed)
    rots = Rotation.random(len(sc.extrinsic), random_state=seed).as_matrix()
    return np.concatenate([rots, rng.normal(size=(len(rots), 3, 1))], 2)


@pytest.mark.slow
def test_random_start_registers_by_the_mapper(scene):
    """Issue 24's bar: from cameras with random rotations, >= 95 % of the views register with < 1° error."""
    start = _random_start(scene)
    out = _rec(scene, start).refine()
    rep = out.refine_report
    assert rep.path.startswith("mapper") and rep.criterion["agreeing_pairs"] < 0.5 and rep.error is None
    assert "BA" not in rep.criterion["candidates"] and "mapper (COLMAP's intrinsics)" in rep.criterion["candidates"]
    assert rep.pairs_matched == 276 and rep.pairs_verified > 50 and rep.tracks > 1000
    idx = [int(n[1:-4]) for n in rep.refined]
    err = _view_rot_errors(out.extrinsic[idx], scene.extrinsic[idx])
    assert len(idx) >= 0.95 * 24 and err.max() < 1.0, (len(idx), err)
    assert "COLMAP's incremental mapper" in rep.lines()[0] and "fit the predicted cameras (" in rep.lines()[1]
    assert rep.reproj_after_px < 0.5 and not rep.reproj_before_px < 5  # the random cameras explain nothing
    for n in rep.dropped:  # unregistered views keep their (random) predicted cameras
        np.testing.assert_array_equal(out.extrinsic[int(n[1:-4])], start[int(n[1:-4])].astype(np.float32))


def test_bundle_adjustment_from_a_close_start(scene):
    """A start 3° off: the prediction agrees with the verified pairs, BA refines it in its own frame and
    scale; a blank view (nothing to match) is named and keeps its camera."""
    start = _perturb(scene.extrinsic, 3.0)
    rec = _rec(scene, start, extra_blank_view=True)
    out = rec.refine(intrinsics=scene.K[0].astype(np.float64))
    rep = out.refine_report
    assert rep.path.startswith("BA") and rep.criterion["agreeing_pairs"] >= 0.5, rep.lines()
    assert "v24.png" in rep.dropped and len(rep.refined) >= 22 and rep.inliers["v24.png"] == 0
    np.testing.assert_array_equal(out.extrinsic[24], rec.extrinsic[24])
    idx = [int(n[1:-4]) for n in rep.refined]
    before = _rot_errors(start[idx], scene.extrinsic[idx]).mean()
    after = _rot_errors(out.extrinsic[idx], scene.extrinsic[idx]).mean()
    assert before > 1.0 and after < 0.1 * before, (before, after)
    assert rep.reproj_after_px < 0.5 < 2 < rep.reproj_before_px
    centres = lambda e: np.einsum("sji,sj->si", e[:, :, :3], -e[:, :, 3])  # noqa: E731
    assert np.abs(centres(out.extrinsic[idx]) - centres(scene.extrinsic[idx])).max() < 0.1
    assert f"{len(idx)} of 25 views registered" in rep.lines()[0] and "v24.png" in rep.lines()[-1]
    np.testing.assert_allclose(out.predictions["world_points_from_depth"][1],  # outputs follow the cameras
                               np.asarray(refine.with_cameras(out, out.extrinsic, out.intrinsic)
                                          .predictions["world_points_from_depth"][1]), atol=1e-5)
    json.dumps(rep.to_json(), allow_nan=False)


@pytest.mark.slow
def test_fixed_poses_and_one_shared_camera(scene):
    """Three views' true poses given and held fixed, one SIMPLE_RADIAL camera for all: those poses come
    back exactly, the others land in their frame (the true one), every view has the same camera."""
    start = _perturb(scene.extrinsic, 3.0, seed=2)
    given = {v: scene.extrinsic[v] for v in (0, 8, 16)}
    out = _rec(scene, start).refine(fixed_poses=given, shared_camera=True, camera_model="SIMPLE_RADIAL")
    rep = out.refine_report
    for v, pose in given.items():
        np.testing.assert_array_equal(out.extrinsic[v], pose.astype(np.float32))
    idx = [int(n[1:-4]) for n in rep.refined]
    assert len(idx) >= 22
    err = _view_rot_errors(out.extrinsic[idx], scene.extrinsic[idx])  # the frame is the given poses' one
    R = out.extrinsic[idx][:, :, :3].astype(np.float64)
    absolute = [Rotation.from_matrix(r @ g[:, :3].T).magnitude() * 180 / np.pi for r, g in zip(R, scene.extrinsic[idx])]
    assert err.max() < 0.3 and max(absolute) < 0.3, (err, absolute)
    assert len({json.dumps(c) for c in rep.cameras.values()}) == 1
    assert next(iter(rep.cameras.values()))["model"] == "SIMPLE_RADIAL"
    np.testing.assert_allclose(out.intrinsic[idx], np.broadcast_to(out.intrinsic[idx[0]], (len(idx), 3, 3)))
    np.testing.assert_allclose(out.intrinsic[0, 0, 0], scene.K[0, 0, 0], rtol=0.02)
    with pytest.raises(ValueError, match="fixed_poses must map view indices"):
        _rec(scene, start).refine(fixed_poses={30: scene.extrinsic[0]})
    with pytest.raises(ValueError, match="camera_model must be one of PINHOLE, SIMPLE_RADIAL, OPENCV"):
        _rec(scene, start).refine(camera_model="FISHEYE")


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


def test_refinement_from_tracks(scene):
    """Track-head correspondences (here a perfect head's) through the whole refinement, with original
    images twice the model's size: the pixel conventions and the model -> original mapping must hold."""
    start = _perturb(scene.extrinsic, 3.0, seed=1)
    rec = _rec(scene, start, scale=2.0)
    tracker = _true_tracker(scene)
    out = rec.refine(intrinsics=intrinsics_to_original(scene.K[0], rec.frames[0]), tracker=tracker, track_queries=4)
    rep = out.refine_report
    assert tracker.calls == [0, 8, 15, 23] and rep.source == "track head" and "(track head)" in "\n".join(rep.lines())
    assert len(rep.refined) >= 23 and rep.reproj_after_px < 0.05 and rep.reproj_before_px > 1.0
    idx = [int(n[1:-4]) for n in rep.refined]
    before = _rot_errors(start[idx], scene.extrinsic[idx]).mean()
    after = _rot_errors(out.extrinsic[idx], scene.extrinsic[idx]).mean()
    assert before > 1.0 and after < 0.05 * before, (before, after)


def test_track_correspondences_verified_by_pycolmap(scene):
    """A head that sees everything everywhere (random tracks, vis = 1): nothing registers from its matches
    and the predicted cameras stay; a perfect head's matches pair every view with a query view."""
    from vggt3_jax.reconstruction.ba import tracks

    rec = _rec(scene, scene.extrinsic)
    rng = np.random.default_rng(0)
    noise = lambda q, xy: (rng.uniform(0, 255, (24, len(xy), 2)), np.ones((24, len(xy))))  # noqa: E731
    out = rec.refine(tracker=noise, track_queries=2, track_points=200)
    assert out.refine_report.refined == [] and out.refine_report.source == "track head"
    np.testing.assert_array_equal(out.extrinsic, rec.extrinsic)
    kps, matches = tracks.correspondences(rec, _true_tracker(scene), queries=2, max_points=200)
    assert len(kps) == 24 and all(0 in pair or 23 in pair for pair in matches) and len(matches) > 20
    assert all(m[:, 0].max() < len(kps[i]) and m[:, 1].max() < len(kps[j]) for (i, j), m in matches.items())


def test_refine_without_matches_or_with_pycolmap_failing_keeps_the_prediction(scene, monkeypatch):
    rec = _rec(scene, scene.extrinsic)
    blank = Reconstruction(dict(rec.predictions, images=np.full_like(rec.predictions["images"], 0.5)), rec.frames)
    out = blank.refine()
    assert out.refine_report.refined == [] and len(out.refine_report.dropped) == 24
    assert "the predicted cameras are kept" in out.refine_report.lines()[0]
    np.testing.assert_array_equal(out.extrinsic, rec.extrinsic)
    json.dumps(out.refine_report.to_json(), allow_nan=False)  # NaN errors become null

    def broken(*a, **k):
        raise RuntimeError("simulated pycolmap failure")

    monkeypatch.setattr(refine.database, "extract", broken)
    out = rec.refine()
    assert out.refine_report.error == "RuntimeError: simulated pycolmap failure"
    assert "pycolmap failed (RuntimeError: simulated pycolmap failure)" in out.refine_report.lines()[0]
    assert len(out.refine_report.dropped) == 24
    np.testing.assert_array_equal(out.extrinsic, rec.extrinsic)


def test_align_undoes_a_similarity():
    import pycolmap

    from vggt3_jax.reconstruction.ba import solve

    ext = _perturb(make_scene(0, 5, (70, 70)).extrinsic, 10.0)
    sim = pycolmap.Sim3d(3.0, pycolmap.Rotation3d(Rotation.from_rotvec([0.2, -0.4, 0.1]).as_matrix()), [1, 2, 3])
    model = pycolmap.Reconstruction()
    model.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=70, height=70,
                                                      params=[60, 60, 35, 35], camera_id=1))
    for i, e in enumerate(ext):
        model.add_image_with_trivial_frame(pycolmap.Image(name=f"{i:06d}.png", camera_id=1, image_id=i + 1),
                                           pycolmap.Rigid3d(e))
    model.transform(sim)  # the same cameras in a world rotated, scaled by 3 and shifted
    assert abs(solve.align(model, dict(enumerate(ext))) - 1 / 3) < 1e-9
    for i, e in enumerate(ext):
        np.testing.assert_allclose(model.images[i + 1].cam_from_world().matrix(), e, atol=1e-9)


def test_epipolar_criterion_judges_intrinsics_and_poses_together():
    """The BA-or-mapper criterion: matches of two true cameras fit them (0°); a second pose turned by 20°,
    or one pose for both views (a model that predicts no motion), do not."""
    sc = make_scene(1, 6, (200, 200))
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, (50, 3))
    xy = [matching.project(k, e, pts)[0] for k, e in zip(sc.K, sc.extrinsic)]
    angle = lambda K, e0, e1: np.median(matching.epipolar_angle(K[0], K[1], e0, e1, xy[0], xy[1], 200.0))  # noqa: E731
    assert angle(sc.K, sc.extrinsic[0], sc.extrinsic[1]) < 1e-6
    turned = sc.extrinsic[1].copy()
    turned[:, :3] = Rotation.from_rotvec([0.35, 0, 0]).as_matrix() @ turned[:, :3]
    assert angle(sc.K, sc.extrinsic[0], turned) > 1  # 1.5°: the rotation test catches what this misses
    assert angle(sc.K, sc.extrinsic[0], sc.extrinsic[0]) > 5
    assert angle(sc.K, sc.extrinsic[0], _perturb(sc.extrinsic, 3.0)[1]) < 1  # what BA repairs


def test_pairs_from_the_predicted_overlap(scene):
    """Many views: each view's best partners by predicted overlap plus its input-order neighbours."""
    rec = _rec(scene, scene.extrinsic)
    p = rec.predictions
    pairs = matching.overlapping_pairs(rec.depth.astype(np.float64), p["intrinsic"].astype(np.float64),
                                       p["extrinsic"].astype(np.float64), rec._inside_original(), 3,
                                       exhaustive_up_to=10)
    assert {(i, i + 1) for i in range(23)} <= set(pairs) and len(pairs) < 276 // 2
    assert (0, 23) not in pairs  # the ends of the 216° arc do not overlap
    assert len(matching.overlapping_pairs(rec.depth, p["intrinsic"], p["extrinsic"], rec._inside_original(), 3)) == 276


def test_intrinsics_between_model_and_original_pixels(scene):
    K = np.array([[60.0, 0, 35.0], [0, 61.0, 28.0], [0, 0, 1]])
    cam = np.array([[0.1, -0.2, 2.0], [-0.3, 0.1, 3.0]])
    model_xy = (cam @ K.T)[:, :2] / cam[:, 2:]
    orig = intrinsics_to_original(K, FRAME)
    orig_xy = (cam @ orig.T)[:, :2] / cam[:, 2:]
    np.testing.assert_allclose(matching.to_model(orig_xy, FRAME), model_xy)  # one point, both pixel grids
    rec = _rec(scene, scene.extrinsic)
    known = np.array([[150.0, 0, 119.0], [0, 152.0, 121.0], [0, 0, 1]])
    np.testing.assert_allclose(rec.with_intrinsics(known).intrinsic_original, [known] * 24, rtol=1e-6)  # as given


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


def test_the_choice_between_candidate_models():
    """`choose`: the most views first; then, of the models within 10 % of the most observations, BA if
    its error is within 25 % of the lowest, else the lowest-error run from COLMAP's own intrinsics, else
    the lowest-error run. The numbers are COLMAP's mapper on the HoloLens clip from seeds 0-3 (seed 0
    converged to a model 28° off that explains the most observations) and refine's runs on templeRing."""
    from vggt3_jax.reconstruction.ba.refine import choose

    runs = {"mapper": (30, 11227, 0.737), "mapper, seed 1": (30, 11011, 0.500), "mapper, seed 2": (30, 10952, 0.501),
            "mapper, seed 3": (30, 9775, 0.489)}
    assert choose(runs) == "mapper, seed 1"  # seed 3's lower error explains 13 % fewer observations
    assert choose({**runs, "mapper (COLMAP's intrinsics)": (29, 12000, 0.3)}) == "mapper, seed 1"  # fewer views
    assert choose({**runs, "BA": (30, 10500, 0.6)}) == "BA"  # within 25 % of the lowest error: the prediction's
    assert choose({**runs, "BA": (30, 10500, 0.65)}) == "mapper, seed 1"
    assert choose({**runs, "BA": (30, 9000, 0.3)}) == "mapper, seed 1"  # 20 % fewer observations
    own = {f"mapper (COLMAP's intrinsics){s}": v for s, v in (("", (30, 11100, 0.74)), (", seed 1", (30, 11000, 0.52)))}
    assert choose({**runs, **own}) == "mapper (COLMAP's intrinsics), seed 1"
    temple = {"mapper": (47, 46269, 0.293), "mapper, seed 1": (47, 47523, 0.298),
              "mapper (COLMAP's intrinsics)": (47, 47509, 0.296), "BA + mapper": (42, 17466, 0.539)}
    assert choose(temple) == "mapper (COLMAP's intrinsics)"
    assert choose({**temple, "mapper": (47, 53000, 0.293)}) == "mapper"  # 10 % more observations
