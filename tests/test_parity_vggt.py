"""Parity with the official VGGT (facebookresearch/vggt @ 44b3afb) on the vggt_tiny golden vectors.

Criteria from the fixture README, per array, max|port − ref| / max|ref|:
  float64 (primary; the only run that sees e.g. a wrong LayerNorm eps): ≤ 1e-12 where every float32
    island of the official code is copied (the 70×70 cases); ≤ 5e-7 on 42×70, whose bicubic-AA
    pos-embed interpolation we run in float64 (torch's float32 summation order is not reproducible).
  float32: ≤ 2e-5.
Every array of every case is compared (DINO tokens and aggregated layers through the runtime's
internals), and float64 is switched on for the float64 tests alone.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from util import CASES, compare_all, load_case, rel_err

import vggt3_jax
from vggt3_jax import runtime

F64_TOL = {"s3_70x70": 1e-12, "s1_70x70": 1e-12, "s3_42x70": 5e-7}


@jax.jit
def _dino(module, images):
    agg = module.aggregator
    with jax.default_matmul_precision(module.config.matmul_precision):
        return agg.dino_tokens(agg.normalize(images))


def _outputs(model, ref):
    images = np.asarray(ref["images"], model.state["aggregator"]["camera_token"][...].dtype)
    preds, extras = runtime.run(model, "predict", images, internals=True)
    preds = vggt3_jax.with_geometry(preds)
    out = {k: v for k, v in preds.items() if k != "images"}
    out["pose_enc_list"] = np.stack(preds["pose_enc_list"])
    out["dino_tokens"] = _dino(model.module, jnp.asarray(images))
    out.update({f"agg_{i}": t for i, t in extras["layers"].items()})
    return out


@pytest.fixture(scope="module")
def model_f64(vggt_tiny_weights):
    with jax.enable_x64(True):
        return vggt3_jax.load_model(vggt_tiny_weights, config="tiny", dtype="float64", progress=False)


@pytest.mark.parametrize("case", CASES)
def test_float64_parity(model_f64, case):
    ref = load_case("vggt_tiny", case)
    with jax.enable_x64(True):
        out = _outputs(model_f64, ref)
        assert np.asarray(out["depth"]).dtype == np.float64
        assert np.asarray(out["intrinsic"]).dtype == np.float32  # as the official utility builds it
        compare_all(out, ref, F64_TOL[case])


@pytest.mark.parametrize("case", CASES)
def test_float32_parity(vggt_tiny_model, case):
    assert not jax.config.jax_enable_x64  # float32 parity really runs in 32-bit JAX
    ref = load_case("vggt_tiny", case)
    out = _outputs(vggt_tiny_model, ref)
    assert np.asarray(out["depth"]).dtype == np.float32
    compare_all(out, ref, 2e-5)


def test_output_layout(vggt_tiny_model):
    ref = load_case("vggt_tiny", "s3_42x70")
    preds = vggt_tiny_model(ref["images"][0])  # [S,3,H,W] input gets a batch axis, as the official model
    assert preds["pose_enc"].shape == (1, 3, 9)
    assert len(preds["pose_enc_list"]) == 4 and preds["pose_enc_list"][0].shape == (1, 3, 9)
    assert preds["depth"].shape == (1, 3, 42, 70, 1) and preds["depth_conf"].shape == (1, 3, 42, 70)
    assert preds["world_points"].shape == (1, 3, 42, 70, 3) and preds["world_points_conf"].shape == (1, 3, 42, 70)
    assert preds["images"].shape == (1, 3, 3, 42, 70)
    assert float(preds["depth_conf"].min()) > 1.0  # 1 + exp(.)


def test_frames_chunk_does_not_change_outputs(model_f64):
    """Chunking the DPT heads changes float32 round-off (1 value in 14,700 moved by 1.9e-6 on another
    machine), so the equivalence is checked where it can be tight: float64."""
    ref = load_case("vggt_tiny", "s3_70x70")
    with jax.enable_x64(True):
        images = ref["images"].astype(np.float64)
        a = model_f64(images, frames_chunk=8)
        b = model_f64(images, frames_chunk=2)  # 3 frames: a chunk of 2 and a remainder of 1
        for k in ("depth", "depth_conf", "world_points", "world_points_conf"):
            assert rel_err(a[k], b[k]) <= 1e-12, k  # float64 round-off is ~1e-16
