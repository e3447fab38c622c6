"""Parity with the official VGGT (facebookresearch/vggt @ 44b3afb) on the vggt_tiny golden vectors.

Criteria from the fixture README, per array, max|port − ref| / max|ref|:
  float64 (primary; the only run that sees e.g. a wrong LayerNorm eps): ≤ 1e-12 where every float32
    island of the official code is copied (the 70×70 cases); ≤ 5e-7 on 42×70, whose bicubic-AA
    pos-embed interpolation we run in float64 (torch's float32 summation order is not reproducible).
  float32: ≤ 2e-5.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from util import CASES, load_case, rel_err

import vggt3_jax

ARRAYS = ("pose_enc", "pose_enc_list", "depth", "depth_conf", "world_points", "world_points_conf",
          "extrinsic", "intrinsic", "world_points_from_depth")
F64_TOL = {"s3_70x70": 1e-12, "s1_70x70": 1e-12, "s3_42x70": 5e-7}


@jax.jit
def _internals(module, images):
    """DINO patch tokens and the aggregated layers, as the fixture stores them."""
    agg = module.aggregator
    return agg.dino_tokens(agg.normalize(images)), agg(images)[0]


def _outputs(model, ref):
    images = jnp.asarray(ref["images"], model.state["aggregator"]["camera_token"][...].dtype)
    preds = vggt3_jax.with_geometry(model(images))
    with jax.default_matmul_precision(model.precision):
        dino, layers = _internals(model.module, images)
    out = {k: preds[k] for k in ARRAYS}
    out["pose_enc_list"] = np.stack(preds["pose_enc_list"])
    out["dino_tokens"] = dino
    out.update({f"agg_{i}": layers[i] for i in range(4)})
    return out


def _compare(out, ref, tol):
    errs = {k: rel_err(out[k], ref[k]) for k in out}
    bad = {k: e for k, e in errs.items() if not e <= tol}
    assert not bad, f"above {tol}: {bad}"
    return errs


@pytest.fixture(scope="module")
def model_f64(vggt_tiny_weights):
    prev = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield vggt3_jax.load_model(vggt_tiny_weights, config="tiny", dtype="float64", progress=False)
    jax.config.update("jax_enable_x64", prev)


@pytest.mark.parametrize("case", CASES)
def test_float64_parity(model_f64, case):
    ref = load_case("vggt_tiny", case)
    out = _outputs(model_f64, ref)
    assert np.asarray(out["depth"]).dtype == np.float64
    assert np.asarray(out["intrinsic"]).dtype == np.float32  # as the official utility builds it
    _compare(out, ref, F64_TOL[case])


@pytest.mark.parametrize("case", CASES)
def test_float32_parity(vggt_tiny_model, case):
    ref = load_case("vggt_tiny", case)
    out = _outputs(vggt_tiny_model, ref)
    assert np.asarray(out["depth"]).dtype == np.float32
    _compare(out, ref, 2e-5)


def test_output_layout(vggt_tiny_model):
    ref = load_case("vggt_tiny", "s3_42x70")
    preds = vggt_tiny_model(ref["images"][0])  # [S,3,H,W] input gets a batch axis, as the official model
    assert preds["pose_enc"].shape == (1, 3, 9)
    assert len(preds["pose_enc_list"]) == 4 and preds["pose_enc_list"][0].shape == (1, 3, 9)
    assert preds["depth"].shape == (1, 3, 42, 70, 1) and preds["depth_conf"].shape == (1, 3, 42, 70)
    assert preds["world_points"].shape == (1, 3, 42, 70, 3) and preds["world_points_conf"].shape == (1, 3, 42, 70)
    assert preds["images"].shape == (1, 3, 3, 42, 70)
    assert float(preds["depth_conf"].min()) > 1.0  # 1 + exp(.)


def test_frames_chunk_does_not_change_outputs(vggt_tiny_model):
    ref = load_case("vggt_tiny", "s3_70x70")
    a = vggt_tiny_model(ref["images"], frames_chunk=8)
    b = vggt_tiny_model(ref["images"], frames_chunk=2)  # 3 frames: a chunk of 2 and a remainder of 1
    np.testing.assert_allclose(np.asarray(a["depth"]), np.asarray(b["depth"]), rtol=1e-6, atol=1e-6)
