"""Invariances every global mixer must keep: view permutation (view 0 fixed) and exact masked padding.

Run in float64 so the bound is tight (1e-10 of the array's scale) and float32 round-off, which moves
with summation order and machine, cannot decide the result."""

import jax
import numpy as np
import pytest
from util import assemble_weights, load_case, rel_err

import vggt3_jax

KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


@pytest.fixture(scope="module", params=["softmax", "softmax_entropy", "ttt"])
def model(request, tmp_path_factory):
    kind = request.param
    name = "vggt3_tiny" if kind == "ttt" else "vggt_tiny"
    weights = assemble_weights(name, str(tmp_path_factory.mktemp(kind) / "w.safetensors"))
    config = vggt3_jax.preset("tiny_ttt" if kind == "ttt" else "tiny")
    if kind == "softmax_entropy":  # a small reference length so the 4-view sequences really get rescaled
        config = config.replace(mixer=config.mixer.__class__(kind=kind, entropy_ref_tokens=50))
    with jax.enable_x64(True):
        return vggt3_jax.load_model(weights, config=config, dtype="float64", progress=False)


TOL = 1e-10


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def _images():
    base = load_case("vggt_tiny", "s3_70x70")["images"].astype(np.float64)
    extra = np.random.default_rng(7).uniform(size=(1, 1, 3, 70, 70))
    return np.concatenate([base, extra], axis=1)  # 4 views


def test_permuting_views_after_the_first_permutes_outputs(model):
    images = _images()
    perm = [0, 3, 1, 2]
    a, b = model(images), model(images[:, perm])
    for k in KEYS:
        assert rel_err(b[k], np.asarray(a[k])[:, perm]) <= TOL, k


def test_masked_padding_views_change_nothing(model):
    images = _images()
    pad = np.random.default_rng(3).uniform(size=(1, 3, 3, 70, 70))  # arbitrary content
    padded = np.concatenate([images, pad], axis=1)
    mask = np.array([[1, 1, 1, 1, 0, 0, 0]], np.float32)
    a, b = model(images), model(padded, view_mask=mask)
    for k in KEYS:
        assert rel_err(np.asarray(b[k])[:, :4], a[k]) <= TOL, k
    unmasked = model(padded)  # without the mask the padding views do change the real ones
    assert np.abs(np.asarray(unmasked["pose_enc"])[:, :4] - np.asarray(a["pose_enc"])).max() > 1e-4
