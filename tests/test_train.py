"""Training: losses against hand values, loss goes down, frozen parameters stay, and a sharded step
equals a single-device step (end-to-end: test_train_e2e.py, resume after a kill; test_train_cli.py, the CLI)."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from train_util import make_scenes
from train_util import trainer as _trainer

import vggt3_jax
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


def test_the_learning_rate_input_is_adamw_on_the_schedule():
    """The step scales the optimiser's direction by -lr from the host's schedule: the same updates as
    optax's AdamW (clipped) with that schedule inside, over warm-up and decay."""
    import optax

    from vggt3_jax.train.step import TrainConfig, optimizer, program_config, schedule

    cfg = TrainConfig(steps=6, lr=3e-2, ref_batch=4, warmup=2, weight_decay=0.1, clip=0.5)
    rng = np.random.default_rng(0)
    params = {"a": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32), "b": jnp.asarray(rng.normal(size=5), jnp.float32)}
    ref_tx = optax.chain(optax.clip_by_global_norm(cfg.clip), optax.adamw(
        schedule(cfg, 8), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay))
    tx, sched = optimizer(cfg), schedule(cfg, 8)
    ref_p, ref_s, p, s = params, ref_tx.init(params), params, tx.init(params)
    for step in range(cfg.steps):
        g = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape), jnp.float32), params)
        u, ref_s = ref_tx.update(g, ref_s, ref_p)
        ref_p = optax.apply_updates(ref_p, u)
        u, s = tx.update(g, s, p)
        p = optax.apply_updates(p, jax.tree.map(lambda x: -np.float32(sched(step)) * x, u))
        for x, y in zip(jax.tree.leaves(p), jax.tree.leaves(ref_p)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    assert float(sched(0)) < float(sched(2)) > float(sched(5))  # warm-up, then decay: the test saw both
    # the compiled step does not depend on the schedule, so runs with other --steps/--lr share it
    assert program_config(cfg) == program_config(dataclasses.replace(cfg, steps=99, lr=1.0, warmup=7))
    assert program_config(cfg) != program_config(dataclasses.replace(cfg, remat=None))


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
    from vggt3_jax.cli.train import build_mesh

    assert dict(build_mesh("2x4").shape) == {"data": 2, "views": 4}
    assert build_mesh("none") is None and dict(build_mesh(None).shape) == {"data": 8, "views": 1}
    with pytest.raises(ValueError, match="DATAxVIEWS"):
        build_mesh("4")
    with pytest.raises(ValueError, match="needs 12 devices"):
        build_mesh("3x4")


def test_camera_covisibility_follows_the_viewing_directions():
    """Without depth, co-visibility comes from the cameras: a camera sees itself, a neighbour sharing
    its view sees most of it, one looking away sees none; on a synthetic room it ranks pairs as the
    depth-based co-visibility does."""
    from vggt3_jax.data.scenes import SceneData
    from vggt3_jax.train.data import camera_covisibility, covisibility

    K = np.array([[30.0, 0, 14], [0, 30.0, 14], [0, 0, 1]])

    def look(yaw):  # cameras on a circle of radius 2 looking at the origin (yaw 0) or away (yaw π)
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
        return np.c_[R, [0.0, 0.0, 2.0]]
    ext = np.stack([look(0.0), look(0.2), look(np.pi)])
    ext[2, :, 3] = [0.0, 0.0, -2.0]  # where camera 0 is, facing away from the origin
    sc = SceneData(["a", "b", "c"], np.zeros((3, 28, 28, 3), np.float32), None, np.stack([K] * 3), ext)
    c = camera_covisibility(sc)
    assert np.allclose(np.diag(c), 1) and c[0, 1] > 0.5 and c[0, 2] == 0 and c[2, 0] == 0
    room = make_scene(4, 8, (28, 28))
    by_depth, by_cams = covisibility(room), covisibility(dataclasses.replace(room, depth=None))
    off = ~np.eye(8, dtype=bool)
    assert np.corrcoef(by_depth[off], by_cams[off])[0, 1] > 0.5


def test_scenes_without_depth_train_the_camera_loss_alone(scenes, tmp_path):
    from vggt3_jax.data.scenes import load_scene, write_scene
    from vggt3_jax.train.losses import total_loss

    folder = write_scene(str(tmp_path / "cams"), dataclasses.replace(load_scene(scenes[0]), depth=None))
    data = Batches([folder], views=4, batch=1, long_side=28)
    assert data.camera_only == [folder]
    batch = data(0)
    assert (batch["depth"] == 0).all() and batch["valid"].any()
    assert 0 <= batch["images"].min() <= batch["images"].max() <= 1
    model = vggt3_jax.build_model("tiny_ttt")
    _, terms = total_loss(model(batch["images"][0], ttt_steps=1), batch)
    assert float(terms["camera"]) > 0 and np.isfinite(float(terms["total"]))
    assert all(float(terms[k]) == 0 for k in terms if k.startswith(("depth_", "point_")))


def test_a_block_of_the_batch_reads_only_its_views(scenes, monkeypatch):
    """Batches.block (what each process builds on a mesh) is exactly that slice of the whole batch and
    decodes only those views' files."""
    from vggt3_jax.data import scenes as scene_mod

    data = Batches(scenes, views=4, batch=4, long_side=28)
    whole = data(3)
    reads = []
    real = scene_mod.read_image
    monkeypatch.setattr(scene_mod, "read_image", lambda path: reads.append(path) or real(path))
    part = data.block(3, slice(2, 4), slice(1, 3))
    assert len(reads) == 4  # 2 collections × 2 views, nothing else
    for k, v in whole.items():
        np.testing.assert_array_equal(part[k], v[2:4, 1:3], err_msg=k)
