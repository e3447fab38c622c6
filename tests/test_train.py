"""Training: losses against hand values, loss goes down, frozen parameters stay, and a sharded step
equals a single-device step (the end-to-end runs — resume after a kill, the CLI — are test_train_e2e.py)."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from train_util import make_scenes
from train_util import trainer as _trainer

from vggt3_jax.data.synthetic import make_scene
from vggt3_jax.parallel import make_mesh
from vggt3_jax.train import losses
from vggt3_jax.train.data import Batches, pick_views


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    return make_scenes(tmp_path_factory.mktemp("train_scenes"))


def test_loss_functions_hand_values():
    x = jnp.asarray(np.arange(12.0).reshape(1, 1, 2, 2, 3))
    m = jnp.ones((1, 1, 2, 2), bool)
    assert float(losses.gradient_loss(x + 1.0, x, m, scales=1)) == pytest.approx(0.0)  # a constant offset
    y = x.at[0, 0, 0, 0, 0].add(2.0)
    # |Δ| = 2 at one pixel: its x- and y-neighbour differences see 2 each, over 4 valid pixels
    assert float(losses.gradient_loss(y, x, m, scales=1)) == pytest.approx((2 + 2) / 4)
    raw = np.r_[np.random.default_rng(0).uniform(0, 1, 1500), 1000.0, 500.0]
    clamped = np.minimum(raw, 100.0)  # > 1000 values: clamp to 100, keep those below the 98% quantile
    want = clamped[clamped < np.quantile(clamped, 0.98, method="nearest")].mean()
    assert float(losses.quantile_filtered_mean(jnp.asarray(raw), jnp.ones(len(raw), bool))) == pytest.approx(want,
                                                                                                        rel=1e-5)
    small = jnp.asarray([1.0, 2.0, 300.0])  # ≤ 1000 values: the plain mean
    assert float(losses.quantile_filtered_mean(small, jnp.ones(3, bool))) == pytest.approx(101.0)


def test_loss_gradients_stay_finite_where_prediction_equals_ground_truth():
    """Two runs of the demo training stopped on NaN gradients: ‖Δ‖ and normals at exactly zero."""
    gt = jnp.asarray(np.random.default_rng(0).normal(size=(1, 1, 6, 6, 3)))
    pred = gt.at[0, 0, :3].set(gt[0, 0, :3] + 0.1).at[0, 0, 4, 4].set(gt[0, 0, 4, 3])  # Δ = 0 and a flat spot
    m = jnp.ones((1, 1, 6, 6), bool)

    def f(p):
        out = losses.regression_loss(p, jnp.full((1, 1, 6, 6), 2.0), gt, m, "normal")
        return out["conf"] + out["reg"] + out["grad"] + losses.gradient_loss(p, gt, m)

    assert np.isfinite(np.asarray(jax.grad(f)(pred))).all()


def test_camera_loss_and_gt_normalisation():
    sc = make_scene(0, 3, (28, 28))
    ext, K = jnp.asarray(sc.extrinsic[None]), jnp.asarray(sc.K[None])
    e, d, w = losses.normalize_gt(ext, jnp.asarray(sc.depth[None]), K, jnp.asarray(sc.valid[None]))
    np.testing.assert_allclose(np.asarray(e[0, 0]), np.eye(3, 4), atol=1e-5)  # camera 0 is the identity
    assert float(jnp.mean(jnp.linalg.norm(w, axis=-1))) == pytest.approx(1.0, rel=1e-3)  # mean distance 1
    from vggt3_jax.ops.geometry import extri_intri_to_pose_encoding

    gt = extri_intri_to_pose_encoding(e, K, (28, 28))
    pred = [gt + jnp.asarray([0.1, 0, 0, 0, 0, 0, 0, 0.2, 0.2])] * 4
    total, parts = losses.camera_loss(pred, e, K, (28, 28), jnp.ones((1, 3), bool))
    weights = sum(0.6 ** (3 - k) for k in range(4)) / 4
    assert float(parts["trans"]) == pytest.approx(weights * 0.1 / 3, rel=1e-5)
    assert float(parts["focal"]) == pytest.approx(weights * 0.2, rel=1e-5)
    assert float(total) == pytest.approx(float(parts["trans"] + 0.5 * parts["focal"]), rel=1e-6)


def test_collections_are_covisible(scenes):
    data = Batches(scenes, views=4, batch=2)
    assert os.path.isfile(os.path.join(scenes[0], "covis.npy"))
    c = data.covis[0]
    for seed in range(5):
        idx = pick_views(c, 4, np.random.default_rng(seed))
        assert len(set(idx)) == 4
        for k in range(1, 4):  # each added view is co-visible with a picked one whenever any candidate is
            best = max(c[i, j] for i in idx[:k] for j in range(len(c)) if j not in idx[:k])
            assert max(c[i, idx[k]] for i in idx[:k]) > 0.3 or best <= 0.3
    b1, b2 = data(5), data(5)
    np.testing.assert_array_equal(b1["images"], b2["images"])  # a pure function of the step


def test_steps_lower_the_loss_and_leave_frozen_parameters(scenes, tmp_path):
    tr = _trainer(scenes, tmp_path / "w", steps=8, save_every=100)
    frozen0 = jax.tree.map(np.asarray, tr.frozen)
    train0 = jax.tree.map(np.asarray, tr.train)
    hist = tr.run(8, progress=False)
    tr.close()
    losses_ = [h["total"] for h in hist]
    assert np.mean(losses_[-2:]) < np.mean(losses_[:2]), losses_
    for a, b in zip(jax.tree.leaves(frozen0), jax.tree.leaves(tr.frozen)):
        np.testing.assert_array_equal(a, np.asarray(b))  # bit-identical
    assert any(not np.array_equal(a, np.asarray(b)) for a, b in zip(jax.tree.leaves(train0),
                                                                     jax.tree.leaves(tr.train)))
    lines = [json.loads(x) for x in (tmp_path / "w" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == list(range(1, 9))
    assert {"camera", "depth_conf", "point_grad", "grad_norm", "update_norm", "param_norm", "lr"} <= set(lines[0])


@pytest.mark.slow
def test_sharded_step_equals_single_device(scenes, tmp_path):
    # no checkpoints here: the checkpoint path is covered by the resume tests
    single = _trainer(scenes, tmp_path / "a", steps=2, save_every=0)
    sharded = _trainer(scenes, tmp_path / "b", steps=2, save_every=0, mesh=make_mesh(views=4, data=2))
    h1, h2 = single.run(2, progress=False), sharded.run(2, progress=False)
    single.close(), sharded.close()
    assert sharded.step_fn._cache_size() == 1, "the second sharded step compiled the program again"
    np.testing.assert_allclose([h["total"] for h in h2], [h["total"] for h in h1], rtol=1e-5)
    # parameters after two AdamW steps: Adam divides by sqrt(v), so summation-order noise in near-zero
    # gradient entries shows up as up to ~0.3% of one step's update (lr ~1e-3): bound it at 1%
    for a, b in zip(jax.tree.leaves(single.train), jax.tree.leaves(sharded.train)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5)


def test_mesh_flag():
    from vggt3_jax.train.cli import build_mesh

    assert dict(build_mesh("2x4").shape) == {"data": 2, "views": 4}
    assert build_mesh("none") is None and dict(build_mesh(None).shape) == {"data": 8, "views": 1}
    with pytest.raises(ValueError, match="DATAxVIEWS"):
        build_mesh("4")
    with pytest.raises(ValueError, match="needs 12 devices"):
        build_mesh("3x4")


def test_prefetch_raises_the_producers_error():
    """A producer that dies must not leave the training loop waiting forever (it once hung CI)."""
    from vggt3_jax.train.data import prefetch

    def make(step):
        if step == 2:
            raise ValueError("bad scene at step 2")
        return step

    got = []
    with pytest.raises(ValueError, match="bad scene at step 2"):
        for step, item in prefetch(make, 0, 5):
            got.append(item)
    assert got == [0, 1]
    assert [s for s, _ in prefetch(lambda s: s, 3, 6)] == [3, 4, 5]
