"""Metrics against closed forms and brute force; ground truth scores perfectly."""

import numpy as np
import pytest

from vggt3_jax.data.synthetic import look_at, make_scene
from vggt3_jax.eval import metrics, protocols

RNG = np.random.default_rng(0)


def _rot(axis, deg):
    a = np.radians(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx


def _trajectory(n=12):
    return np.stack([look_at(np.array([3 * np.sin(a), 0.2 * np.cos(3 * a), -3 * np.cos(a)]), RNG.normal(0, .1, 3))
                     for a in np.linspace(0, 2, n)])


def _sim3_of_world(ext, s, R, t):
    """The same cameras seen in a world transformed by X' = s R X + t."""
    out = ext.copy()
    out[:, :, :3] = ext[:, :, :3] @ R.T
    out[:, :, 3] = s * ext[:, :, 3] - out[:, :, :3] @ t
    return out


def test_umeyama_recovers_a_random_sim3():
    src = RNG.normal(size=(50, 3))
    R, s, t = _rot(RNG.normal(size=3), 73), 2.7, RNG.normal(size=3)
    s2, R2, t2 = metrics.umeyama(src, s * src @ R.T + t)
    assert s2 == pytest.approx(s) and np.allclose(R2, R) and np.allclose(t2, t)


def test_ground_truth_scores_perfectly_and_sim3_is_free():
    gt = _trajectory()
    moved = _sim3_of_world(gt, 0.37, _rot([1, 2, 3], 40), np.array([1.0, -2, 0.5]))
    for pred in (gt, moved):  # poses are only defined up to Sim(3): both score perfectly
        assert metrics.ate(pred, gt) == pytest.approx(0, abs=1e-9)
        rpe_t, rpe_r = metrics.rpe(pred, gt)
        assert rpe_t == pytest.approx(0, abs=1e-9) and rpe_r == pytest.approx(0, abs=1e-5)
        assert metrics.mean_average_accuracy(pred, gt) == 1.0


def test_rotated_camera_gives_its_angle():
    gt = _trajectory()
    pred = gt.copy()
    pred[5, :, :3] = _rot([0, 1, 0], 7.5) @ gt[5, :, :3]  # camera 5 turned 7.5° about its own y axis
    pred[5, :, 3] = _rot([0, 1, 0], 7.5) @ gt[5, :, 3]  # ... about its centre (centre unchanged)
    assert metrics.ate(pred, gt) == pytest.approx(0, abs=1e-9)
    r_err, _ = metrics.relative_pose_errors(pred, gt)
    i, j = np.triu_indices(len(gt), 1)
    np.testing.assert_allclose(r_err[(i == 5) | (j == 5)], 7.5, atol=1e-6)
    np.testing.assert_allclose(r_err[(i != 5) & (j != 5)], 0.0, atol=1e-5)
    # mAA: pairs with view 5 (max error ≥ 7.5°) fail thresholds 1..7°, pass 8..30; the others always pass
    frac = ((i == 5) | (j == 5)).mean()
    assert metrics.mean_average_accuracy(pred, gt) == pytest.approx(1 - frac * 7 / 30)


def test_ate_and_rpe_against_brute_force():
    gt = _trajectory(8)
    pred = gt.copy()
    pred[:, :, 3] += RNG.normal(0, 0.05, (8, 3))
    c_p, c_g = metrics.camera_centres(pred), metrics.camera_centres(gt)
    best = np.inf  # brute force: the Umeyama optimum is the least-squares minimum; no Sim(3) does better
    for _ in range(200):
        s, R, t = metrics.umeyama(c_p + RNG.normal(0, 0.01, c_p.shape), c_g)
        best = min(best, np.sqrt(np.mean(np.sum((s * c_p @ R.T + t - c_g) ** 2, -1))))
    assert metrics.ate(pred, gt) <= best + 1e-12
    # RPE translation by explicit 4×4 products, with the trajectory already at the right scale
    def c2w(e):
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = e[:, :3].T, -e[:, :3].T @ e[:, 3]
        return m

    errs = []
    for k in range(7):
        dp = np.linalg.inv(c2w(pred[k])) @ c2w(pred[k + 1])
        dg = np.linalg.inv(c2w(gt[k])) @ c2w(gt[k + 1])
        errs.append(np.linalg.norm((np.linalg.inv(dg) @ dp)[:3, 3]))
    s = metrics.umeyama(c_p, c_g)[0]
    assert s == pytest.approx(1.0, abs=0.05)  # so rpe's own rescaling changes the errors by a few % only
    assert metrics.rpe(pred, gt)[0] == pytest.approx(np.sqrt(np.mean(np.square(errs))), rel=0.1)


def test_depth_metrics_closed_forms():
    gt = RNG.uniform(1, 5, (3, 10, 10))
    valid = np.ones_like(gt, bool)
    assert metrics.depth_metrics(3.0 * gt, gt, valid) == {"abs_rel": pytest.approx(0), "delta_1.25": 1.0,
                                                          "scale": pytest.approx(1 / 3)}
    gt2 = np.full((1, 4, 4), 2.0)
    pred = gt2 + 0.5  # a constant offset on a flat scene: median scale 2/2.5 undoes it exactly
    assert metrics.depth_metrics(pred, gt2, np.ones_like(gt2, bool))["abs_rel"] == pytest.approx(0)
    gt3 = np.array([[[1.0, 2.0, 4.0]]])
    out = metrics.depth_metrics(gt3 + 1.0, gt3, np.ones_like(gt3, bool))  # median scale = 2/3
    p = (gt3 + 1) * 2 / 3
    assert out["abs_rel"] == pytest.approx(np.mean(np.abs(p - gt3) / gt3))
    assert out["delta_1.25"] == pytest.approx(np.mean(np.maximum(p / gt3, gt3 / p) < 1.25))


def test_chamfer_and_normals():
    pts = RNG.normal(size=(500, 3))
    assert metrics.chamfer(pts, pts)["chamfer"] == 0
    shifted = metrics.chamfer(pts + [0.001, 0, 0], pts)
    assert shifted["accuracy"] <= 0.001 + 1e-12 and shifted["completeness"] <= 0.001 + 1e-12
    yy, xx = np.meshgrid(np.linspace(0, 1, 20), np.linspace(0, 1, 20), indexing="ij")
    plane = np.stack([xx, yy, np.zeros_like(xx)], -1)
    n = metrics.pointmap_normals(plane)
    np.testing.assert_allclose(np.abs(n[..., 2]), 1.0)
    assert metrics.normal_consistency(plane.reshape(-1, 3), n.reshape(-1, 3), plane.reshape(-1, 3),
                                      n.reshape(-1, 3)) == pytest.approx(1.0)


def test_localization_errors_after_map_alignment():
    gt = _trajectory(10)
    pred = _sim3_of_world(gt, 0.5, _rot([0, 0, 1], 30), np.array([0.3, 0, 0]))
    pred[9, :, 3] += pred[9, :, :3] @ np.array([0.0, 0.0, 0.05 * 0.5])  # query 9 off by 5 cm (pred units × 0.5)
    res = metrics.localization_errors(pred, gt, np.arange(8), np.array([8, 9]))
    assert res["translation"][0] == pytest.approx(0, abs=1e-9)
    assert res["translation"][1] == pytest.approx(0.05, rel=1e-6)
    assert res["within_10cm_10deg"] == 1.0 and max(res["rotation_deg"]) == pytest.approx(0, abs=1e-5)


def test_protocol_scores_ground_truth_perfectly():
    scene = make_scene(0, num_views=12, hw=(28, 28))
    gt_pts = protocols.unproject(scene.depth, scene.K, scene.extrinsic)
    assert protocols.pose_scores(scene.extrinsic, scene.extrinsic)["ate"] == pytest.approx(0, abs=1e-9)
    pm = protocols.pointmap_scores(gt_pts, gt_pts, scene.valid, protocols.keyframes(12))
    assert pm["chamfer"] == pytest.approx(0, abs=1e-9) and pm["normal_consistency"] == pytest.approx(1.0)
    # the synthetic depth is exact: unprojected pixels of two views agree where they overlap
    assert protocols.keyframes(24).tolist() == [0, 3, 5, 8, 10, 13, 15, 18, 20, 23]
