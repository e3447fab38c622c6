"""View-sharded inference on 8 fake CPU devices, exact padding, streaming: all equal the plain forward.

In float64, so the bound (1e-10 of each array's scale) is tight and no float32 summation-order noise
can decide a result; the larger grid is `slow`, one case of each kind stays in the fast tier."""

import jax
import numpy as np
import pytest
from util import assemble_weights, rel_err

import vggt3_jax
from vggt3_jax.parallel import make_mesh

KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
TOL = 1e-10  # of max|ref|, in float64


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = assemble_weights("vggt3_tiny", str(tmp_path_factory.mktemp("p") / "w.safetensors"))
    with jax.enable_x64(True):
        return vggt3_jax.load_model(path, dtype="float64", progress=False)


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def _images(n, b=1, seed=0):
    return np.random.default_rng(seed).uniform(size=(b, n, 3, 28, 42))


_REF = {}


def _reference(model, n, steps):
    if (n, steps) not in _REF:
        _REF[n, steps] = {k: np.asarray(v) for k, v in model(_images(n, b=2), ttt_steps=steps).items() if k in KEYS}
    return _REF[n, steps]


def _assert_same(out, ref):
    for k in KEYS:
        assert np.asarray(out[k]).shape == ref[k].shape, k
        assert rel_err(out[k], ref[k]) <= TOL, (k, rel_err(out[k], ref[k]))


# every mesh with every view count (even, padded to the mesh, several views per device); the padded
# count runs 2 inner steps and the others 1, so every mesh runs both (a step repeats the same psum'd fit)
_FAST = {((1, 8), 13, 2), ((2, 4), 8, 1)}
GRID = [pytest.param(m, n, 2 if n == 13 else 1, marks=() if (m, n, 2 if n == 13 else 1) in _FAST else pytest.mark.slow,
                     id=f"{m[0]}x{m[1]}-n{n}") for m in [(1, 8), (2, 4), (1, 2)] for n in [8, 13, 24]]


@pytest.mark.parametrize("mesh_shape,n,steps", GRID)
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


@pytest.mark.parametrize("chunk", [3, pytest.param(1, marks=pytest.mark.slow), pytest.param(5, marks=pytest.mark.slow)])
def test_streaming_equals_in_memory(model, chunk):
    _assert_same(model(_images(13, b=2), ttt_steps=2, stream_chunk=chunk), _reference(model, 13, 2))


def test_auto_chunk_fits_the_memory_budget(model):
    """stream_chunk="auto": in memory when all fits, else a minibatch whose compiled footprint is under the
    budget (and so is every step the streamed run measured), same outputs; below one view, MemoryError."""
    from vggt3_jax import runtime
    from vggt3_jax.config.options import ExecOptions
    from vggt3_jax.runtime.budget import footprint

    images = _images(13, b=2)
    fp = {v: footprint(model, "predict", images, v, ExecOptions(ttt_steps=2)) for v in (1, 3, 13)}
    stats = {}
    runtime.run(model, "predict", images, ttt_steps=2, stream_chunk="auto", memory_budget=fp[13], stats=stats)
    assert stats["stream_chunk"] is None and "peak_device_bytes" not in stats
    preds, _ = runtime.run(model, "predict", images, ttt_steps=2, stream_chunk="auto", memory_budget=fp[3],
                           stats=stats)
    chunk = stats["stream_chunk"]
    assert 1 <= chunk < 13 and footprint(model, "predict", images, chunk, ExecOptions(ttt_steps=2)) <= fp[3], stats
    assert stats["peak_device_bytes"] <= fp[3], (stats, fp)
    _assert_same(preds, _reference(model, 13, 2))
    with pytest.raises(MemoryError, match="one view per device"):
        runtime.run(model, "predict", images, stream_chunk="auto", memory_budget=fp[1] - 1)


def test_streaming_on_a_mesh(model):
    out = model(_images(13, b=2), ttt_steps=2, stream_chunk=2, mesh=make_mesh(views=4, data=2))
    _assert_same(out, _reference(model, 13, 2))


@pytest.mark.slow
def test_softmax_runs_sharded_but_cannot_stream(vggt_tiny_weights):
    with jax.enable_x64(True):
        softmax = vggt3_jax.load_model(vggt_tiny_weights, config="tiny", dtype="float64", progress=False)
    images = _images(13)
    ref = softmax(images)
    out = softmax(images, mesh=make_mesh(views=8))
    for k in KEYS:
        assert rel_err(out[k], ref[k]) <= TOL, k
    with pytest.raises(ValueError, match="cannot stream"):
        softmax(images, stream_chunk=4)


@pytest.mark.slow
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


@pytest.mark.parametrize("mesh_shape", [None, (2, 2)], ids=["one-device", "2x2-mesh"])
def test_streaming_host_offload_kinds_agree(model, mesh_shape):
    """Tokens waiting in pinned host memory (the default where the backend has it, as XLA:CPU does)
    or as numpy copies: the same outputs; a sink (disk spill) gets numpy."""
    from vggt3_jax import runtime
    from vggt3_jax.runtime.streaming import offload_kind

    mesh = None if mesh_shape is None else make_mesh(views=mesh_shape[1], data=mesh_shape[0])
    outs = {}
    for kind in ("auto", "numpy"):
        stats = {}
        outs[kind], _ = runtime.run(model, "predict", _images(13, b=2), ttt_steps=2, stream_chunk=3, mesh=mesh,
                                    host_offload=kind, stats=stats)
        assert stats["host_offload"] == ("pinned_host" if kind == "auto" else "numpy")
        _assert_same(outs[kind], _reference(model, 13, 2))
    for k in KEYS:
        np.testing.assert_array_equal(np.asarray(outs["auto"][k]), np.asarray(outs["numpy"][k]))
    assert offload_kind(mesh, scratch="/tmp/spill") == "numpy"
    with pytest.raises(ValueError, match="spills the tokens to a scratch folder"):
        offload_kind(mesh, scratch="/tmp/spill", requested="pinned_host")
    with pytest.raises(ValueError, match="host_offload must be"):
        offload_kind(mesh, requested="gpu")


@pytest.mark.parametrize("mesh_shape", [None, pytest.param((2, 2), marks=pytest.mark.slow)],
                         ids=["one-device", "2x2-mesh"])
def test_streamed_camera_head_through_host_memory(model, mesh_shape, monkeypatch):
    """From VIEWS_PER_STEP views a streamed run's camera head runs its passes through host memory
    (`runtime.camera_steps.HostViews`): 4 views a step here, so 13 views (16 with padding) take 4 steps,
    and a localization's 12 mapping views go first in the head (7 steps in all, the last one padded)."""
    from vggt3_jax.nn import camera_head
    from vggt3_jax.runtime import camera_steps

    mesh = None if mesh_shape is None else make_mesh(views=mesh_shape[1], data=mesh_shape[0])
    images = _images(13, b=2)
    ref = _reference(model, 13, 2)
    scene = model.map(images[:, :12])
    q_ref = model.query(scene, images[:, 8:])
    steps = []
    monkeypatch.setattr(camera_head, "VIEWS_PER_STEP", 4)
    real_map = camera_steps.HostViews.map

    def counted(self, fn, *a, **k):
        steps.append(fn)
        return real_map(self, fn, *a, **k)

    monkeypatch.setattr(camera_steps.HostViews, "map", counted)
    _assert_same(model(images, ttt_steps=2, stream_chunk=2, mesh=mesh), ref)
    assert steps, "the streamed run's camera head did not run through host memory"
    q = model.query(scene, images[:, 8:], stream_chunk=2, mesh=mesh)
    for k in KEYS:
        assert rel_err(q[k], q_ref[k]) <= TOL, k
