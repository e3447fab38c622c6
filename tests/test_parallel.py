"""View-sharded inference on 8 fake CPU devices, exact padding, streaming: all equal the plain forward."""

import jax
import numpy as np
import pytest
from util import assemble_weights, rel_err

import vggt3_jax
from vggt3_jax.parallel import make_mesh

KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
TOL = 1e-5  # relative, the bound; measured ≤ 1.2e-6


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return vggt3_jax.load_model(assemble_weights("vggt3_tiny", str(tmp_path_factory.mktemp("p") / "w.safetensors")),
                                progress=False)


def _images(n, b=1, seed=0):
    return np.random.default_rng(seed).uniform(size=(b, n, 3, 28, 42)).astype(np.float32)


_REF = {}


def _reference(model, n, steps):
    if (n, steps) not in _REF:
        _REF[n, steps] = {k: np.asarray(v) for k, v in model(_images(n, b=2), ttt_steps=steps).items() if k in KEYS}
    return _REF[n, steps]


def _assert_same(out, ref):
    for k in KEYS:
        assert np.asarray(out[k]).shape == ref[k].shape, k
        assert rel_err(out[k], ref[k]) <= TOL, (k, rel_err(out[k], ref[k]))


def test_eight_devices():
    assert jax.device_count() == 8


@pytest.mark.parametrize("steps", [1, 2])
@pytest.mark.parametrize("n", [8, 13, 24])
@pytest.mark.parametrize("mesh_shape", [(1, 8), (2, 4), (1, 2)], ids=["8", "2x4", "2"])
def test_sharded_equals_single_device(model, mesh_shape, n, steps):
    data, views = mesh_shape
    mesh = make_mesh(views=views, data=data)
    out = model(_images(n, b=2), ttt_steps=steps, mesh=mesh)
    _assert_same(out, _reference(model, n, steps))
    assert len(out["depth"].sharding.device_set) == data * views  # really spread over the mesh


def test_uneven_views_are_padded_with_masked_views(model):
    mesh = make_mesh(views=8)
    out = model(_images(13, b=2), ttt_steps=2, mesh=mesh)  # 13 views -> 16 with 3 masked
    assert out["pose_enc"].shape == (2, 13, 9)
    _assert_same(out, _reference(model, 13, 2))


@pytest.mark.parametrize("chunk", [1, 3, 5])
def test_streaming_equals_in_memory(model, chunk):
    _assert_same(model(_images(13, b=2), ttt_steps=2, stream_chunk=chunk), _reference(model, 13, 2))


def test_streaming_on_a_mesh(model):
    out = model(_images(13, b=2), ttt_steps=2, stream_chunk=2, mesh=make_mesh(views=4, data=2))
    _assert_same(out, _reference(model, 13, 2))


def test_softmax_runs_sharded_but_cannot_stream(vggt_tiny_model):
    images = _images(13)
    ref = vggt_tiny_model(images)
    out = vggt_tiny_model(images, mesh=make_mesh(views=8))
    for k in KEYS:
        assert rel_err(out[k], ref[k]) <= TOL, k
    with pytest.raises(ValueError, match="cannot stream"):
        vggt_tiny_model(images, stream_chunk=4)


def test_localization_on_a_sharded_scene(model):
    images = _images(13)
    plain, sharded = model.map(images[:, :12]), model.map(images[:, :12], mesh=make_mesh(views=8))
    assert sharded.num_views == 12
    for wp, ws in zip(plain.fast_weights, sharded.fast_weights):
        for a, b in zip(wp, ws):
            assert rel_err(b, a) <= TOL
    q_plain, q_sharded = model.query(plain, images[:, 12:]), model.query(sharded, images[:, 12:])
    for k in KEYS:
        assert rel_err(q_sharded[k], q_plain[k]) <= TOL, k


def test_mesh_errors(model):
    with pytest.raises(ValueError, match="needs 16 devices"):
        make_mesh(views=8, data=2)
    with pytest.raises(ValueError, match="batch 1 does not split"):
        model(_images(8), mesh=make_mesh(views=4, data=2))
