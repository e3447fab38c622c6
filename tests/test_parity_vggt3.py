"""Parity with the official VGG-T³ (nv-dvl/vgg-ttt @ 5f3fc65) on the vggt3_tiny golden vectors.

Criteria from the fixture README: float64 (primary: float32 cannot tell a summed gradient from a mean)
≤ 1e-12 where all float32 islands are copied (70×70), ≤ 5e-7 on 42×70 (pos-embed interpolation in
float64, as for VGGT); float32 ≤ 2e-5. Arrays the official code returns in float32 (map/query pts3d)
carry float32 rounding: compared after rounding ours the same way.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from util import CASES, assemble_weights, compare_all, load_case

import vggt3_jax
from vggt3_jax import runtime
from vggt3_jax.config.options import MixArgs, RunOptions
from vggt3_jax.ops import ttt
from vggt3_jax.ops.rope import rope_2d
from vggt3_jax.runtime.localization import Scene

F64_TOL = {"s3_70x70": 1e-12, "s1_70x70": 1e-12, "s3_42x70": 5e-7}


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return assemble_weights("vggt3_tiny", str(tmp_path_factory.mktemp("w3") / "vggt3_tiny.safetensors"))


@pytest.fixture(scope="module")
def model_f64(weights):
    with jax.enable_x64(True):
        return vggt3_jax.load_model(weights, dtype="float64", progress=False)


@pytest.fixture(scope="module")
def model_f32(weights):
    return vggt3_jax.load_model(weights, progress=False)


def _check(model, case, steps, tol):
    ref = load_case("vggt3_tiny", f"{case}_steps{steps}")
    dt = model.state["aggregator"]["camera_token"][...].dtype
    images = ref["images"].astype(dt)
    preds, extras = runtime.run(model, "predict", images, ttt_steps=steps, internals=True)
    out = {k: v for k, v in vggt3_jax.with_geometry(preds).items() if k != "images"}
    out["pose_enc_list"] = np.stack(out["pose_enc_list"])
    agg = model.module.aggregator
    with jax.default_matmul_precision("highest"):
        out["dino_tokens"] = agg.dino_tokens(agg.normalize(jnp.asarray(images)))
    out.update({f"agg_{i}": t for i, t in extras["layers"].items()})
    compare_all(out, ref, tol)


def test_checkpoint_is_detected_as_vggt3(model_f32):
    assert model_f32.config.mixer.kind == "ttt" and model_f32.config.name == "tiny_ttt"
    assert not model_f32.config.dino.has_mask_token


@pytest.mark.parametrize("steps", [1, 2])
@pytest.mark.parametrize("case", CASES)
def test_float64_parity(model_f64, case, steps):
    with jax.enable_x64(True):
        _check(model_f64, case, steps, F64_TOL[case])


@pytest.mark.parametrize("steps", [1, 2])
@pytest.mark.parametrize("case", CASES)
def test_float32_parity(model_f32, case, steps):
    assert not jax.config.jax_enable_x64
    _check(model_f32, case, steps, 2e-5)


def _layer0(model, ref):
    """Every stage of global layer 0, from the fixture's input tokens."""
    blk = model.module.aggregator.global_blocks[0]
    attn = blk.attn
    x = jnp.asarray(ref["tokens_in"])
    pos = jnp.asarray(ref["pos"])
    grid = (3, 5, 5, 5)
    with jax.default_matmul_precision("highest"):
        z = blk.norm1(x)
        qkv = attn.qkv(z).reshape(1, 90, 3, 4, 16)
        v_conv = attn.short_conv_qkv["2"](qkv[:, :, 2].reshape(1, 3, 30, 64), grid).reshape(1, 90, 4, 16)
        q, k, v, rates = attn.project(z, pos, grid)
        out = {"attn_in": z, "q_raw": qkv[:, :, 0], "k_raw": qkv[:, :, 1], "v_raw": qkv[:, :, 2],
               "v_after_conv": v_conv, "lr_logits": attn.lr_fc(z),
               "q_after_conv": qkv[:, :, 0], "k_after_conv": qkv[:, :, 1]}  # the ShortConv is on V only
        for name, t in (("q", qkv[:, :, 0]), ("k", qkv[:, :, 1])):  # the stages project() chains
            silu = jax.nn.silu(t)
            out[f"{name}_after_silu"] = silu
            out[f"{name}_after_rope"] = rope_2d(silu, pos, attn.rope_freq)
        out.update(q_after_l2=q[0], k_after_l2=k[0], v_after_silu=v[0])  # [1, h, n, d]: the fixture's (B·H, n, d)
        out.update({f"lr{j}": r[0][..., None] for j, r in enumerate(rates)})
        w = attn.initial_weights(1, q.dtype)
        out.update({f"w{j}_init": t[0] for j, t in enumerate(w)})
        norms = ttt.FastWeights(*(ttt.col_norms(t) for t in w))
        for step in (1, 2):
            g = ttt.inner_grad(w, k, v, rates)
            w = ttt.muon_update(w, g, norms, **attn.update_kw())
            for j in range(3):
                out[f"G{j}_step{step}"], out[f"NS_G{j}_step{step}"] = g[j][0], ttt.newton_schulz(g[j])[0]
                out[f"w{j}_step{step}"] = w[j][0]
        for steps in (1, 2):
            mix = MixArgs(grid=grid, opts=RunOptions(ttt_steps=steps))
            out[f"attn_out_steps{steps}"] = attn(z, pos, mix)[0]
            out[f"block_out_steps{steps}"] = blk(x, pos, mix)[0]
            fitted = attn.fit(lambda w: ttt.inner_grad(w, k, v, rates), 1, q.dtype, steps)
            out[f"out_before_proj_steps{steps}"] = jnp.swapaxes(ttt.fast_apply(fitted, q), 1, 2).reshape(1, 90, 64)
    for name in ("q_raw", "k_raw", "v_raw", "v_after_conv", "q_after_conv", "k_after_conv", "q_after_silu",
                 "k_after_silu", "q_after_rope", "k_after_rope"):
        out[name] = jnp.moveaxis(out[name], 2, 1)  # the fixture holds pre-RoPE stages as (B, H, N, d)
    return out


def test_layer0_internals_float64(model_f64):
    ref = load_case("vggt3_tiny", "layer0_s3_70x70")
    with jax.enable_x64(True):
        compare_all(_layer0(model_f64, ref), ref, 1e-12, inputs=("tokens_in", "pos"))


def test_layer0_internals_float32(model_f32):
    ref = load_case("vggt3_tiny", "layer0_s3_70x70")
    ref32 = dict(ref, tokens_in=ref["tokens_in"].astype(np.float32))
    compare_all(_layer0(model_f32, ref32), ref, 2e-5, inputs=("tokens_in", "pos"))


def _map_query(model, ref):
    dt = model.state["aggregator"]["camera_token"][...].dtype
    map_preds, map_x = runtime.run(model, "map", ref["map_images"].astype(dt), internals=True)
    scene = Scene.from_run(model, map_preds, map_x)
    q_preds, q_x = runtime.run(model, "query", ref["query_images"].astype(dt), scene=scene, internals=True)
    out = {"map_cam_tokens": scene.cam_tokens, "query_cam_tokens": q_x["cam_tokens"]}
    for i in range(4):
        out[f"map_agg_{i}"], out[f"query_agg_{i}"] = map_x["layers"][i], q_x["layers"][i]
        out.update({f"map_state_layer{i}_w{j}": scene.fast_weights[i][j][0] for j in range(3)})
    for pre, p in (("map", map_preds), ("query", q_preds)):
        g = vggt3_jax.with_geometry(dict(p))
        out[f"{pre}_pose"] = vggt3_jax.closed_form_inverse_se3(g["extrinsic"])[0]  # camera-to-world
        out[f"{pre}_intrinsics"], out[f"{pre}_depth"] = g["intrinsic"][0], g["depth"][0]
        out[f"{pre}_conf"] = g["depth_conf"][0]
        out[f"{pre}_pts3d"] = np.asarray(g["world_points_from_depth"][0]).astype(np.float32)  # official: float32
    return out


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_map_query_parity(request, dtype):
    model = request.getfixturevalue("model_f64" if dtype == "float64" else "model_f32")
    ref = load_case("vggt3_tiny", "map_query_s3_70x70")
    with jax.enable_x64(dtype == "float64"):
        out = _map_query(model, ref)
    # pts3d: ours rounded to float32 like the reference; one float32 ulp of rounding is 6e-8 relative
    tol = {k: (1.2e-7 if k.endswith("pts3d") else 1e-12) if dtype == "float64" else 2e-5 for k in out}
    compare_all(out, ref, tol, inputs=("map_images", "query_images"))
