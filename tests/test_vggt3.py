"""VGG-T³ beyond parity: full-size keys, linearised init, the trainable mask, Scene save/load, localization."""

import numpy as np
import pytest
from flax import nnx
from test_checkpoints import _nnx_shapes, _spec_shapes
from util import assemble_weights, load_case, rel_err

import vggt3_jax
from vggt3_jax.checkpoints.convert import check, mapping
from vggt3_jax.checkpoints.linearization import count, linearize, trainable_mask
from vggt3_jax.checkpoints.load import abstract_module as _abstract
from vggt3_jax.runtime.localization import Scene


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    w = assemble_weights("vggt3_tiny", str(tmp_path_factory.mktemp("v3") / "vggt3_tiny.safetensors"))
    return vggt3_jax.load_model(w, progress=False)


def test_vggt3_1b_full_size_mapping_without_weights():
    shapes = _spec_shapes("vggt3_1b_keys.tsv")
    assert len(shapes) == 1474
    abstract = _abstract(vggt3_jax.preset("vggt3_1b"))
    report = check(mapping(abstract), _nnx_shapes(abstract), shapes)
    assert not report["missing"] and not report["unmapped"] and not report["misshaped"], report
    assert len(mapping(abstract)) == 1450  # 1474 keys less the 24 ShortConv aliases
    n_params = sum(int(np.prod(s)) for s in _nnx_shapes(abstract).values())
    assert n_params == 1_210_865_304  # the official unique-tensor element count


def test_linearized_init_reuses_vggt_and_inits_the_new_parts(tmp_path):
    vggt = vggt3_jax.load_model(assemble_weights("vggt_tiny", str(tmp_path / "v.safetensors")), progress=False)
    lin = linearize(vggt, seed=0)
    assert lin.config.mixer.kind == "ttt" and not lin.config.dino.has_mask_token
    old, new = dict(nnx.to_flat_state(vggt.state)), dict(nnx.to_flat_state(lin.state))
    reused = [p for p in new if p in old]
    assert len(reused) == len(old) - 1 - 4 * 4  # all but mask_token and the global q/k norms
    for p in reused:
        np.testing.assert_array_equal(np.asarray(new[p][...]), np.asarray(old[p][...]), err_msg=str(p))
    attn = lin.module.aggregator.global_blocks[0].attn
    w0 = np.asarray(attn.w0[...])
    assert abs(w0.std() - np.sqrt(2 / 16)) < 0.05  # N(0, 2/fan_in), fan_in = head dim 16
    conv = np.asarray(attn.short_conv_qkv["2"].conv.kernel[...])
    assert np.abs(conv).max() <= 1 / 3 and conv.std() > 0.1  # PyTorch default: U(±1/√9)
    lr = np.asarray(attn.lr_fc.kernel[...])
    assert np.abs(lr).max() <= 1 / 8  # U(±1/√64)
    again = linearize(vggt, seed=0)  # deterministic
    np.testing.assert_array_equal(np.asarray(again.module.aggregator.global_blocks[0].attn.w0[...]), w0)
    out = lin(load_case("vggt_tiny", "s3_70x70")["images"], ttt_steps=1)
    assert np.isfinite(np.asarray(out["depth"])).all()


def test_trainable_mask_is_the_global_attention_only(model):
    trainable, total = count(model)
    c, h = 64, 4
    per_layer = (c * 3 * c + 3 * c) + (c * c + c) + (c * 3 * h + 3 * h) + 9 * c  # qkv, proj, lr_fc, ShortConv
    assert trainable == 4 * per_layer and total == model.num_params() - 3 * 4 * (4 * 16 * 64)  # buffers: not Params
    flat = {"/".join(map(str, p)): v for p, v in nnx.to_flat_state(trainable_mask(model))}
    assert flat["aggregator/global_blocks/2/attn/qkv/kernel"] and flat["aggregator/global_blocks/3/attn/lr_fc/bias"]
    assert not flat["aggregator/global_blocks/2/mlp/fc1/kernel"]
    assert not flat["aggregator/frame_blocks/0/attn/qkv/kernel"]
    assert not flat["camera_head/embed_pose/kernel"] and not flat["aggregator/global_blocks/0/norm1/scale"]


def test_scene_round_trip_and_query(model, tmp_path):
    ref = load_case("vggt3_tiny", "map_query_s3_70x70")
    scene = model.map(ref["map_images"])
    path = scene.save(str(tmp_path / "scene"))
    assert path.endswith(".npz") and [f.name for f in tmp_path.iterdir()] == ["scene.npz"]
    loaded = Scene.load(path)
    assert loaded.num_views == 2 and loaded.image_size == (70, 70) and loaded.ttt_steps == 2
    a, b = model.query(scene, ref["query_images"]), model.query(loaded, ref["query_images"])
    for k in ("pose_enc", "depth", "world_points"):
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
    assert a["pose_enc"].shape == (1, 1, 9)
    assert rel_err(a["depth"][0], ref["query_depth"]) <= 2e-5


def test_querying_mapping_views_reproduces_their_outputs(model):
    """Fast weights are frozen and applied per token, so a mapping view (other than view 0, whose special
    tokens differ) queried against its own scene gets exactly its mapping-pass depth and points."""
    images = load_case("vggt3_tiny", "s3_70x70_steps2")["images"]
    scene = model.map(images)
    full = model(images)
    q = model.query(scene, images[:, 1:])
    for k in ("depth", "depth_conf", "world_points"):
        np.testing.assert_allclose(np.asarray(q[k]), np.asarray(full[k])[:, 1:], rtol=1e-5, atol=1e-5, err_msg=k)
    # poses differ only through the camera head's context; they stay close to the mapping poses
    assert rel_err(q["pose_enc"], np.asarray(full["pose_enc"])[:, 1:]) < 0.5


def test_scene_errors(model, tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        Scene.load(str(tmp_path / "nope.npz"))
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    with pytest.raises(ValueError, match="not a scene saved by vggt3_jax"):
        Scene.load(str(bad))
    softmax = vggt3_jax.build_model("tiny")
    with pytest.raises(ValueError, match="localization needs a TTT model"):
        softmax.map(load_case("vggt_tiny", "s1_70x70")["images"])
