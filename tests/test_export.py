"""Exported programs (runtime/export.py): accelerator programs built on this CPU hold none of the CPU-only
lowerings and take the weights as arguments; sharded and query programs lower over the 8-device mesh;
a cpu program written by `infer.py export` and read back with `load_exported` equals the model's call."""

import json
import os
import re

import jax
import numpy as np
import pytest
from util import assemble_weights

import vggt3_jax
from vggt3_jax.cli import infer
from vggt3_jax.ops.attention import PER_HEAD_MIN_KEYS


@pytest.fixture(scope="module")
def tiny3(tmp_path_factory):
    path = assemble_weights("vggt3_tiny", str(tmp_path_factory.mktemp("w") / "tiny3.safetensors"))
    return path, vggt3_jax.load_model(path, progress=False)


def _images(s, h=42, w=70, seed=0):
    return np.random.default_rng(seed).uniform(0, 1, (s, 3, h, w)).astype(np.float32)


def per_head_loops(text: str) -> int:
    """While loops whose body is one head's attention: the per-head path is `lax.map` over heads, so a
    loop of length num_heads whose body holds the [b, n, m] logits einsum (3-D, one batch dim)."""
    return len(re.findall(r"stablehlo\.dot_general[^\n]*batching_dims = \[0\] x \[0\], contracting_dims = \[2\] x "
                          r"\[2\][^\n]*: \(tensor<\d+x\d+x\d+x[a-z]", text))


def grouped_convolutions(text: str) -> int:
    """Convolutions with feature_group_count > 1 (the ShortConv's depthwise one as a library convolution)."""
    return sum(int(g) > 1 for g in re.findall(r"feature_group_count = (\d+)", text))


def test_the_cpu_lowerings_follow_the_target_platforms(vggt_tiny_model):
    """8 views of 42×70: 160 keys in each global attention, the per-head path on CPU. Exported for cpu
    first, then for accelerators at the same shape (a reused trace would carry the loop over)."""
    keys = 8 * (3 * 5 + 1 + vggt_tiny_model.config.aggregator.num_register_tokens)
    assert keys >= PER_HEAD_MIN_KEYS
    loops = {p: per_head_loops(vggt_tiny_model.export((8, 42, 70), p).mlir_module())
             for p in (("cpu",), ("cuda",), ("tpu",), ("cpu", "cuda"))}
    assert loops[("cpu",)] >= vggt_tiny_model.config.aggregator.depth  # one per global layer at least
    assert loops[("cuda",)] == loops[("tpu",)] == loops[("cpu", "cuda")] == 0, loops


def test_depthwise_convolutions_follow_the_target_platforms(tiny3):
    _, model = tiny3
    cpu, tpu = (model.export((2, 28, 42), p).mlir_module() for p in (("cpu",), ("tpu",)))
    assert grouped_convolutions(cpu) == 0  # multiply-adds (ops/conv.py)
    assert grouped_convolutions(tpu) == model.config.aggregator.depth  # one ShortConv per TTT layer


def test_the_weights_are_arguments_not_constants(vggt_tiny_model):
    exported = vggt_tiny_model.export((2, 28, 42), ("cuda", "tpu"))
    leaves = jax.tree.leaves(vggt_tiny_model.state)
    assert len(exported.in_avals) == len(leaves) + 2  # every weight, then images and view_mask
    weight_bytes = sum(a.size * a.dtype.itemsize for a in leaves)
    assert len(exported.serialize()) < weight_bytes / 4, (len(exported.serialize()), weight_bytes)
    # the constants it does hold are shape tables (e.g. the DPT heads' uv embedding factors)
    found = re.findall(r'stablehlo\.constant dense<"0x[0-9A-F]+">\s*: tensor<((?:\d+x)*\d+)x[a-z]',
                       exported.mlir_module())
    constants = {tuple(int(d) for d in dims.split("x")) for dims in found}
    assert constants and not constants & {tuple(a.shape) for a in leaves if a.size >= 256}


def test_sharded_map_and_query_programs_over_the_8_device_mesh(tiny3):
    _, model = tiny3
    mesh = vggt3_jax.make_mesh(views=8)
    mapped = model.export((3, 28, 42), ("cuda", "tpu"), mesh, "map")
    assert mapped.nr_devices == 8 and mapped.platforms == ("cuda", "tpu")
    spec = dict(zip(range(len(mapped.in_avals)), mapped.in_shardings_jax(mesh)))
    assert spec[len(mapped.in_avals) - 2].spec == jax.sharding.PartitionSpec("data", "views")  # images
    assert mapped.in_avals[-2].shape == (1, 8, 3, 28, 42)  # 3 views padded to the views axis
    out = jax.tree.unflatten(mapped.out_tree, mapped.out_avals)
    assert len(out[1]["fast_weights"]) == model.config.aggregator.depth
    query = model.export((1, 2, 28, 42), ("tpu",), mesh, "query", map_views=5)
    args = jax.tree.unflatten(query.in_tree, query.in_avals)[0][1]
    assert args["map_cam_tokens"].shape == (1, 5, 2 * model.config.aggregator.embed_dim)
    assert [tuple(a.shape) for a in args["fast_weights"][0]] == [tuple(a.shape) for a in out[1]["fast_weights"][0]]


def test_infer_export_round_trip_equals_the_model(tiny3, tmp_path, capsys):
    path, model = tiny3
    out = tmp_path / "program"
    assert infer.main(["export", "--checkpoint", path, "--views", "3", "--size", "42", "70", "--platforms", "cpu",
                       "--output", str(out)]) == 0
    assert "exported tiny_ttt" in capsys.readouterr().out
    meta = json.loads((out / "program.json").read_text())
    assert meta["platforms"] == ["cpu"] and meta["mode"] == "predict" and meta["model"] == "tiny_ttt"
    assert [i["name"] for i in meta["inputs"]] == ["images", "view_mask"]
    assert meta["inputs"][0]["shape"] == [1, 3, 3, 42, 70]
    assert meta["weights"]["count"] == len(jax.tree.leaves(model.state))
    images = _images(3)
    got, ref = vggt3_jax.load_exported(str(out))(images), model(images)
    assert sorted(got) == sorted(ref)
    for k in ref:
        for g, r in zip(jax.tree.leaves(got[k]), jax.tree.leaves(ref[k]), strict=True):
            np.testing.assert_allclose(np.asarray(g), np.asarray(r), rtol=1e-6, atol=1e-6, err_msg=k)


@pytest.mark.parametrize("argv, message", [
    (["--platforms", "cuda,gpu"], "--platforms cuda,gpu"),
    (["--mode", "query"], "--map-views"),
    (["--size", "40", "70"], "--size 40 70"),
])
def test_infer_export_bad_flags_are_one_line(tiny3, tmp_path, capsys, argv, message):
    code = infer.main(["export", "--checkpoint", tiny3[0], "--views", "2", "--output", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: ") and message in err and "\n" not in err
    assert not os.path.exists(tmp_path / "o")


def test_map_and_query_programs_read_back_equal_the_model(tiny3, tmp_path):
    """Run, not only lowered: the map program's scene and the query program's poses match the model's."""
    _, model = tiny3
    mapping, queries = _images(3, 28, 42, seed=1), _images(2, 28, 42, seed=2)
    vggt3_jax.save_exported(model, str(tmp_path / "map"), (3, 28, 42), mode="map")
    vggt3_jax.save_exported(model, str(tmp_path / "query"), (2, 28, 42), mode="query", map_views=3)
    scene, preds = vggt3_jax.load_exported(str(tmp_path / "map"))(mapping)
    ref_scene, ref_preds = model.map(mapping, return_predictions=True)
    np.testing.assert_allclose(np.asarray(preds["depth"]), np.asarray(ref_preds["depth"]), rtol=1e-6, atol=1e-6)
    for got, ref in zip(jax.tree.leaves(scene.fast_weights), jax.tree.leaves(ref_scene.fast_weights), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-6, atol=1e-6)
    got = vggt3_jax.load_exported(str(tmp_path / "query"))(queries, scene=scene)
    ref = model.query(ref_scene, queries)
    np.testing.assert_allclose(np.asarray(got["pose_enc"]), np.asarray(ref["pose_enc"]), rtol=1e-6, atol=1e-6)
