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
from util import CASES, assemble_weights, load_case, rel_err

import vggt3_jax
from vggt3_jax.localization import map_scene, query_scene
from vggt3_jax.ops import ttt

ARRAYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf", "extrinsic", "intrinsic",
          "world_points_from_depth")
F64_TOL = {"s3_70x70": 1e-12, "s1_70x70": 1e-12, "s3_42x70": 5e-7}


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return assemble_weights("vggt3_tiny", str(tmp_path_factory.mktemp("w3") / "vggt3_tiny.safetensors"))


@pytest.fixture(scope="module")
def model_f64(weights):
    prev = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield vggt3_jax.load_model(weights, dtype="float64", progress=False)
    jax.config.update("jax_enable_x64", prev)


@pytest.fixture(scope="module")
def model_f32(weights):
    return vggt3_jax.load_model(weights, progress=False)


def _check(model, case, steps, tol):
    ref = load_case("vggt3_tiny", f"{case}_steps{steps}")
    dt = model.state["aggregator"]["camera_token"][...].dtype
    out = vggt3_jax.with_geometry(model(ref["images"].astype(dt), ttt_steps=steps))
    out["pose_enc_list"] = np.stack(out["pose_enc_list"])
    errs = {k: rel_err(out[k], ref[k]) for k in (*ARRAYS, "pose_enc_list")}
    assert max(errs.values()) <= tol, errs


def test_checkpoint_is_detected_as_vggt3(model_f32):
    assert model_f32.config.mixer.kind == "ttt" and model_f32.config.name == "tiny_ttt"
    assert not model_f32.config.dino.has_mask_token


@pytest.mark.parametrize("steps", [1, 2])
@pytest.mark.parametrize("case", CASES)
def test_float64_parity(model_f64, case, steps):
    _check(model_f64, case, steps, F64_TOL[case])


@pytest.mark.parametrize("steps", [1, 2])
@pytest.mark.parametrize("case", CASES)
def test_float32_parity(model_f32, case, steps):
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
               "v_after_conv": v_conv, "lr_logits": attn.lr_fc(z)}
        bh = lambda t: jnp.moveaxis(t[0], 1, 0)  # noqa: E731  [1, n, h, d] -> the fixture's (B·H, n, d)
        out.update(q_after_l2=bh(q), k_after_l2=bh(k), v_after_silu=bh(v))
        out.update({f"lr{j}": bh(r[..., None]) for j, r in enumerate(rates)})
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
            o = attn(z, pos, grid=grid, ttt_steps=steps)
            out[f"attn_out_steps{steps}"] = o
            out[f"block_out_steps{steps}"] = blk(x, pos, grid=grid, ttt_steps=steps)
            fitted = ttt.fit(attn.initial_weights(1, q.dtype), k, v, rates, steps, **attn.update_kw())
            out[f"out_before_proj_steps{steps}"] = ttt.fast_apply(fitted, q).reshape(1, 90, 64)
    for name in ("q_raw", "k_raw", "v_raw", "v_after_conv"):
        out[name] = jnp.moveaxis(out[name], 2, 1)  # the fixture holds pre-RoPE stages as (B, H, N, d)
    return out


def test_layer0_internals_float64(model_f64):
    ref = load_case("vggt3_tiny", "layer0_s3_70x70")
    out = _layer0(model_f64, ref)
    errs = {k: rel_err(v, ref[k]) for k, v in out.items()}
    assert max(errs.values()) <= 1e-12, errs


def test_layer0_internals_float32(model_f32):
    ref = load_case("vggt3_tiny", "layer0_s3_70x70")
    ref32 = dict(ref, tokens_in=ref["tokens_in"].astype(np.float32))
    out = _layer0(model_f32, ref32)
    errs = {k: rel_err(v, ref[k]) for k, v in out.items()}
    assert max(errs.values()) <= 2e-5, errs


def _map_query(model, ref):
    dt = model.state["aggregator"]["camera_token"][...].dtype
    scene, map_preds, map_layers = map_scene(model, ref["map_images"].astype(dt), return_internals=True)
    q_preds, q_layers, cam = query_scene(model, scene, ref["query_images"].astype(dt), return_internals=True)
    out = {"map_cam_tokens": scene.cam_tokens, "query_cam_tokens": cam}
    for i in range(4):
        out[f"map_agg_{i}"], out[f"query_agg_{i}"] = map_layers[i], q_layers[i]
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
    out = _map_query(model, ref)
    errs = {k: rel_err(v, ref[k]) for k, v in out.items()}
    # pts3d: ours rounded to float32 like the reference; one float32 ulp of rounding is 6e-8 relative
    tol = {k: (1.2e-7 if k.endswith("pts3d") else 1e-12) if dtype == "float64" else 2e-5 for k in errs}
    assert all(errs[k] <= tol[k] for k in errs), errs
