"""The one runtime: weights placed once (no transfer on later calls, in every mode), the sharded
program's only collectives, every sharding rule used, options with one default each, safe loading."""

import os
import re

import jax
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import load_file, save_file
from util import assemble_weights

import vggt3_jax
from vggt3_jax import parallel, runtime
from vggt3_jax.config.options import INFER_TTT_STEPS, TRAIN_TTT_STEPS, ExecOptions, RunOptions
from vggt3_jax.train.step import TrainConfig

N, H, W = 8, 28, 42


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return vggt3_jax.load_model(assemble_weights("vggt3_tiny", str(tmp_path_factory.mktemp("rt") / "w.safetensors")),
                                progress=False)


def _images(b=1, n=N, seed=0):
    return np.random.default_rng(seed).uniform(size=(b, n, 3, H, W)).astype(np.float32)


@pytest.mark.parametrize("how", ["plain", "mesh", "stream", "map_query"])
def test_second_call_transfers_nothing_implicitly(model, how):
    """Weights are placed once: a second call under transfer_guard('disallow') would fail on any
    implicit host<->device copy (the runtime's own input placement is explicit)."""
    x = jax.device_put(_images())
    mesh = parallel.make_mesh(views=4) if how == "mesh" else None
    kw = {"mesh": mesh} if how == "mesh" else {"stream_chunk": 3} if how == "stream" else {}

    x_map, x_query = x[:, :6], x[:, 6:]

    def call():
        if how == "map_query":
            return model.query(model.map(x_map), x_query)
        return model(x, **kw)

    first = call()
    with jax.transfer_guard("disallow"):
        second = call()
    np.testing.assert_array_equal(np.asarray(first["depth"]), np.asarray(second["depth"]))


def _collectives(model, mesh):
    text = runtime.lower(model, "predict", _images(), mesh=mesh).compile().as_text()
    found = []
    for line in text.splitlines():
        m = re.search(r"= (.*?) (all-reduce|all-gather|all-to-all|collective-permute|reduce-scatter)(-start)?\(", line)
        if m:
            shapes = [tuple(int(d) for d in s.split(",") if d) for s in re.findall(r"\w+\[([\d,]*)\]", m.group(1))]
            found.append((m.group(2), shapes))
    return found


def test_sharded_collectives_are_fast_weight_psums_and_camera_token_gathers(model):
    """The TTT fit's psum of G (3 tensors per layer and inner step) is the only all-reduce; everything
    XLA gathers is at most camera-token sized (one token per view), never the [S, P, C] tokens."""
    cfg = model.config
    found = _collectives(model, parallel.make_mesh(views=8))
    c, h = cfg.aggregator.embed_dim, cfg.aggregator.num_heads
    d, f = c // h, c // h * cfg.mixer.fast_mlp_ratio
    reduced = [s for kind, shapes in found if kind == "all-reduce" for s in shapes]
    assert sorted(set(reduced)) == sorted({(1, h, d, f), (1, h, f, d)}), reduced
    assert len(reduced) == cfg.aggregator.depth * INFER_TTT_STEPS * 3
    cam_elems = N * 2 * c  # [b=1, S, 2C] camera tokens
    p = 1 + cfg.aggregator.num_register_tokens + (H // 14) * (W // 14)
    others = [(kind, s) for kind, shapes in found if kind != "all-reduce" for s in shapes]
    assert others, "the camera head's attention over all views needs some gather"
    too_big = [(kind, s) for kind, s in others if np.prod(s) > cam_elems]
    assert not too_big and cam_elems < N * p * c, too_big


def test_every_sharding_rule_is_used(model, monkeypatch):
    used = set()
    spec = parallel.Layout.spec

    def recording(self, *names):
        used.update(n for n in names if n is not None)
        return spec(self, *names)

    monkeypatch.setattr(parallel.Layout, "spec", recording)
    mesh = parallel.make_mesh(views=4, data=2)
    prep = runtime.prepare(model, "map", runtime.validate_images(_images(b=2), 14), ExecOptions(mesh=mesh))
    with jax.set_mesh(mesh):
        jax.eval_shape(lambda st, inp: runtime.forward(nnx.merge(model.graphdef, st), "map", inp, prep.opts),
                       model.placed_state(mesh), runtime.place(prep.inputs, mesh))
    assert {name for name, _ in parallel.RULES} <= used, set(dict(parallel.RULES)) - used


def test_defaults_are_the_official_steps(model):
    """Unset, inference fits 2 inner steps (the official setting) and training 1."""
    assert model.map(_images()).ttt_steps == INFER_TTT_STEPS == 2
    assert ExecOptions().ttt_steps == RunOptions().ttt_steps == INFER_TTT_STEPS
    assert TrainConfig().ttt_steps == TRAIN_TTT_STEPS == 1


BAD_OPTIONS = [(dict(ttt_steps=-1), "ttt_steps must be"), (dict(ttt_steps=True), "ttt_steps must be"),
               (dict(stream_chunk=0), "stream_chunk must be"), (dict(stream_chunk="4"), "stream_chunk must be"),
               (dict(frames_chunk=0), "frames_chunk must be"), (dict(host_offload="gpu"), "host_offload must be"),
               (dict(memory_budget=-5), "memory_budget must be"), (dict(mesh="2x4"), "mesh must be"),
               (dict(chunk=4), "unknown execution options")]


@pytest.mark.parametrize("bad,message", BAD_OPTIONS, ids=[next(iter(b)) + "=" + repr(next(iter(b.values())))
                                                          for b, _ in BAD_OPTIONS])
def test_a_bad_option_fails_at_every_entry_before_anything_runs(model, bad, message, monkeypatch):
    """One rule per option, the same message whichever entry point takes it; nothing is compiled."""
    monkeypatch.setattr(runtime.core, "_apply", None)  # any attempt to run would fail differently
    images = _images()
    entries = [lambda: model(images, **bad), lambda: model.map(images, **bad),
               lambda: vggt3_jax.reconstruct(model, images[0], **bad), lambda: runtime.run(model, "map", images, **bad),
               lambda: runtime.lower(model, "predict", images, **bad)]
    for call in entries:
        with pytest.raises((ValueError, TypeError), match=message):
            call()


def test_streaming_a_softmax_model_is_refused_for_auto_and_numbers_alike(tmp_path):
    softmax = vggt3_jax.load_model(assemble_weights("vggt_tiny", str(tmp_path / "w.safetensors")), config="tiny",
                                   progress=False)
    for chunk in ("auto", 4):
        with pytest.raises(ValueError, match="stream_chunk needs a TTT model"):
            softmax(_images(), stream_chunk=chunk)


def test_batch_must_split_over_the_data_axis_in_every_mode(model):
    mesh = parallel.make_mesh(views=4, data=2)
    for call in (lambda: model(_images(), mesh=mesh), lambda: model.map(_images(), mesh=mesh),
                 lambda: model(_images(), mesh=mesh, stream_chunk=2)):
        with pytest.raises(ValueError, match="batch 1 does not split over the mesh's data axis"):
            call()


def test_non_finite_weights_are_refused_naming_the_tensor(tmp_path):
    sd = load_file(assemble_weights("vggt_tiny", str(tmp_path / "w.safetensors")))
    sd["depth_head.scratch.output_conv1.bias"][3] = np.nan
    save_file(sd, str(tmp_path / "nan.safetensors"))
    with pytest.raises(ValueError, match=r"nan\.safetensors: tensor depth_head\.scratch\.output_conv1\.bias has 1 "
                                         r"non-finite"):
        vggt3_jax.load_model(str(tmp_path / "nan.safetensors"), progress=False)


def test_non_finite_predictions_fail_infer_with_one_line_and_no_outputs(tmp_path, capsys):
    """Finite weights that overflow (a 1e30 bias before exp) make infinite depth: one line, exit 2."""
    from vggt3_jax.cli.infer import main

    sd = load_file(assemble_weights("vggt_tiny", str(tmp_path / "w.safetensors")))
    sd["depth_head.scratch.output_conv2.2.bias"][:] = 1e30
    save_file(sd, str(tmp_path / "overflow.safetensors"))
    import cv2

    os.makedirs(tmp_path / "photos")
    for i in range(2):
        cv2.imwrite(str(tmp_path / "photos" / f"{i}.png"), (np.random.default_rng(i).uniform(size=(70, 70, 3)) * 255
                                                            ).astype(np.uint8))
    out = tmp_path / "out"
    code = main([str(tmp_path / "photos"), "--checkpoint", str(tmp_path / "overflow.safetensors"), "--size", "70",
                 "--output", str(out)])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]  # beside progress bars
    assert code == 2 and len(err) == 1 and "not finite" in err[0] and "depth" in err[0], err
    assert not out.exists() and not [p for p in os.listdir(tmp_path) if p.startswith(".out")]


def test_json_refuses_nan(tmp_path):
    from vggt3_jax.io.atomic import write_json

    with pytest.raises(ValueError):
        write_json(str(tmp_path / "x.json"), {"fx": float("nan")})
    assert os.listdir(tmp_path) == []


def test_cameras_that_come_out_infinite_are_refused_before_anything_is_written(tmp_path):
    """The fixture VGGT (random weights) on real photos: a finite pose encoding whose field of view is
    ~0, so the focal length is infinite. reconstruct refuses it in one line, in memory and out of core
    (its cameras were once unchecked, and saving failed on an infinite number in cameras.json)."""
    vggt = vggt3_jax.load_model(assemble_weights("vggt_tiny", str(tmp_path / "w.safetensors")), config="tiny",
                                progress=False)
    photos = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "vggt3_jax", "demo",
                          "example")
    for out in (None, str(tmp_path / "out")):
        with pytest.raises(ValueError, match=r"not finite \((extrinsic|intrinsic|world_points_from_depth)"):
            vggt3_jax.reconstruct(vggt, photos, output_dir=out)
    assert not os.path.exists(tmp_path / "out")
