"""The public API: input validation, dtypes (bf16 bound), build_model, with_geometry."""

import jax
import numpy as np
import pytest
from util import load_case, rel_err

import vggt3_jax
from vggt3_jax.config.options import RunOptions

BF16_BOUND = 5e-2  # measured ≤ 1.1e-2 relative to max|fp32| on the tiny fixture; bf16 operands carry 3 digits


def test_bf16_mode_stays_near_fp32(vggt_tiny_model):
    ref = load_case("vggt_tiny", "s3_42x70")
    bf16 = vggt_tiny_model.astype("bfloat16")
    assert bf16.config.dtype == "bfloat16" and bf16.config.matmul_precision == "default"
    a, b = vggt_tiny_model(ref["images"]), bf16(ref["images"])
    for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        assert b[k].dtype == np.float32, k  # heads run in fp32, as the official autocast recipe
        err = rel_err(b[k], a[k])
        assert 0 < err <= BF16_BOUND, (k, err)  # > 0: the matmuls really ran in bf16


def test_bf16_keeps_fp32_residual_stream(vggt_tiny_model):
    bf16 = vggt_tiny_model.astype("bfloat16").module
    x = np.asarray(load_case("vggt_tiny", "s1_70x70")["images"])
    layers, _ = jax.jit(lambda m, im: m.aggregator(im, RunOptions()))(bf16, x)
    assert all(v.dtype == np.float32 for v in layers.values())


def test_float64_needs_x64():
    if jax.config.jax_enable_x64:
        pytest.skip("x64 is on in this process")
    with pytest.raises(ValueError, match="jax_enable_x64"):
        vggt3_jax.build_model("tiny", dtype="float64")


@pytest.mark.parametrize("shape,dtype,scale,match", [
    ((3, 70, 70), np.float32, 1, r"\[S,3,H,W\] or \[B,S,3,H,W\]"),
    ((1, 4, 70, 70), np.float32, 1, r"\[S,3,H,W\]"),
    ((1, 3, 70, 71), np.float32, 1, "multiples of 14"),
    ((1, 3, 70, 70), np.uint8, 1, "floating point"),
    ((1, 3, 70, 70), np.float32, 255, r"in \[0, 1\]"),
])
def test_bad_images(vggt_tiny_model, shape, dtype, scale, match):
    images = (np.random.default_rng(0).uniform(size=shape) * scale).astype(dtype)
    with pytest.raises(ValueError, match=match):
        vggt_tiny_model(images)


def test_build_model_and_presets():
    assert {"tiny", "vggt_1b"} <= set(vggt3_jax.list_presets())
    with pytest.raises(ValueError, match="unknown config preset 'nope'"):
        vggt3_jax.preset("nope")
    m = vggt3_jax.build_model("tiny", seed=3)
    assert m.num_params() == 1_523_128
    assert m.config.kept_layers == (0, 1, 2, 3)
    assert vggt3_jax.preset("vggt_1b").kept_layers == (4, 11, 17, 23)


def test_with_geometry_adds_official_helpers(vggt_tiny_model):
    ref = load_case("vggt_tiny", "s3_70x70")
    out = vggt3_jax.with_geometry(vggt_tiny_model(ref["images"]))
    assert out["extrinsic"].shape == (1, 3, 3, 4) and out["intrinsic"].shape == (1, 3, 3, 3)
    assert out["world_points_from_depth"].shape == (1, 3, 70, 70, 3)
    assert rel_err(out["world_points_from_depth"], ref["world_points_from_depth"]) <= 2e-5
