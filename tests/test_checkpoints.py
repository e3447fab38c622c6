"""Reading official state dicts, mapping them by path (tiny and full size), orbax save/load."""

import ast
import json
import os
import shutil
import sys

import numpy as np
import pytest
from flax import nnx
from util import SHARED, fixture_path, load_case, rel_err

import vggt3_jax
from vggt3_jax.checkpoints import saved
from vggt3_jax.checkpoints.convert import CheckpointMismatchError, check, convert, mapping
from vggt3_jax.checkpoints.load import abstract_module as _abstract
from vggt3_jax.checkpoints.readers import StateDict, read_state_dict
from vggt3_jax.data.images import InputError
from vggt3_jax.io import folders


def _spec_shapes(name):
    path = os.path.join(SHARED, "spec", name)
    if not os.path.exists(path):
        pytest.skip(f"{path} not found: the full-size key lists live in the shared spec folder (CI has it)")
    shapes = {}
    with open(path) as f:
        for line in f:
            key, shape = line.rstrip("\n").split("\t")
            shapes[key] = tuple(ast.literal_eval(shape))
    return shapes


def _nnx_shapes(abstract):
    return {p: tuple(v.shape) for p, v in nnx.to_flat_state(nnx.state(abstract, nnx.Variable))}


def test_torch_zip_reader_matches_torch_save():
    sd = read_state_dict(fixture_path("torch_zip.pt"))
    expected = np.load(fixture_path("torch_expected.npz"))
    assert sorted(sd.keys()) == sorted(expected.files)
    for k in expected.files:
        got = sd.get(k)
        assert got.shape == sd.shapes[k] == expected[k].shape, k
        np.testing.assert_array_equal(got, expected[k], err_msg=k)
    assert sd.get("half").dtype == np.float16 and sd.get("index").dtype == np.int64


def test_legacy_pt_without_torch_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # as if torch were not installed
    with pytest.raises(ImportError, match=r"torch_legacy\.pt.*legacy.*pip install 'vggt3-jax\[torch\]'"):
        read_state_dict(fixture_path("torch_legacy.pt"))


def test_legacy_pt_with_torch():
    pytest.importorskip("torch", reason="the legacy .pt path needs the optional torch extra")
    sd = read_state_dict(fixture_path("torch_legacy.pt"))
    np.testing.assert_array_equal(sd.get("transposed"), np.load(fixture_path("torch_expected.npz"))["transposed"])


def test_vggt_1b_full_size_mapping_without_weights():
    shapes = _spec_shapes("vggt_1b_keys.tsv")
    assert len(shapes) == 1797
    abstract = _abstract(vggt3_jax.preset("vggt_1b"))
    entries = mapping(abstract)
    report = check(entries, _nnx_shapes(abstract), shapes)
    assert len(entries) == 1797  # every key, the 394 of the track head included
    assert not report["missing"] and not report["unmapped"] and not report["misshaped"], report
    assert not report["skipped"]
    n_params = sum(int(np.prod(s)) for s in _nnx_shapes(abstract).values())
    assert n_params == 1_256_537_516  # the official total


def _tampered(shapes):
    bad = dict(shapes)
    bad["aggregator.frame_blocks.0.attn.qkv.weight"] = (10, 64)  # mis-shaped
    del bad["camera_head.embed_pose.bias"]  # missing
    bad["aggregator.unexpected.weight"] = (3,)  # unmapped
    return StateDict("tampered.safetensors", bad, lambda k: np.zeros(bad[k], np.float32))


def test_mismatch_error_names_every_problem(vggt_tiny_weights):
    sd = read_state_dict(vggt_tiny_weights)
    with pytest.raises(CheckpointMismatchError) as err:
        convert(_abstract(vggt3_jax.preset("tiny")), _tampered(dict(sd.shapes)), progress=False)
    msg = str(err.value)
    assert "tampered.safetensors" in msg
    assert "aggregator.frame_blocks.0.attn.qkv.weight: checkpoint (10, 64), model expects (192, 64)" in msg
    assert "missing (1): camera_head.embed_pose.bias" in msg
    assert "unmapped (1): aggregator.unexpected.weight" in msg


def test_non_strict_still_rejects_misshaped_but_allows_missing(vggt_tiny_weights):
    sd = read_state_dict(vggt_tiny_weights)
    shapes = dict(sd.shapes)
    del shapes["camera_head.embed_pose.bias"]
    partial = StateDict("partial", shapes, sd.get)
    arrays, report = convert(_abstract(vggt3_jax.preset("tiny")), partial, strict=False, progress=False)
    assert report["missing"] == ["camera_head.embed_pose.bias"] and len(arrays) == len(shapes)
    with pytest.raises(CheckpointMismatchError, match="mis-shaped"):
        convert(_abstract(vggt3_jax.preset("tiny")), _tampered(dict(sd.shapes)), strict=False, progress=False)


def test_hugging_face_folder_with_official_config(vggt_tiny_weights, vggt_tiny_model, tmp_path):
    folder = tmp_path / "hf"
    folder.mkdir()
    shutil.copy(vggt_tiny_weights, folder / "model.safetensors")
    shutil.copy(fixture_path("vggt_tiny", "config.json"), folder / "config.json")
    model = vggt3_jax.load_model(str(folder), progress=False)
    assert model.config.aggregator == vggt_tiny_model.config.aggregator
    assert model.config.dino == vggt_tiny_model.config.dino
    ref = load_case("vggt_tiny", "s1_70x70")
    assert rel_err(model(ref["images"])["depth"], ref["depth"]) <= 2e-5


def test_config_from_json_file_and_auto_detection(vggt_tiny_weights, vggt_tiny_model):
    from_json = vggt3_jax.load_model(vggt_tiny_weights, config=fixture_path("vggt_tiny", "config.json"),
                                     progress=False)
    detected = vggt3_jax.load_model(vggt_tiny_weights, progress=False)
    assert detected.config == vggt_tiny_model.config
    for field in ("dino", "aggregator", "camera_head", "depth_head", "point_head"):
        assert getattr(from_json.config, field) == getattr(vggt_tiny_model.config, field), field


def test_orbax_round_trip_is_exact(vggt_tiny_model, tmp_path):
    path = vggt_tiny_model.save(str(tmp_path / "saved"))
    assert sorted(os.listdir(path)) == sorted(["params", saved.MARKER, folders.OUTPUT_MARK])
    with open(os.path.join(path, saved.MARKER)) as f:
        assert json.load(f)["config"]["name"] == "tiny"
    loaded = vggt3_jax.load_model(path)
    ref = load_case("vggt_tiny", "s1_70x70")
    a, b = vggt_tiny_model(ref["images"]), loaded(ref["images"])
    for k in ("pose_enc", "depth", "world_points_conf"):
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
    with pytest.raises(InputError, match="the output folder is not empty"):
        vggt_tiny_model.save(path)


def test_failed_save_leaves_nothing_behind(vggt_tiny_model, tmp_path, monkeypatch):
    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(saved, "write_json", boom)
    with pytest.raises(OSError, match="disk full"):
        vggt_tiny_model.save(str(tmp_path / "saved"))
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("bad,err,match", [
    ("does/not/exist.safetensors", FileNotFoundError, "does not exist"),
    ("weights.npy", ValueError, "unknown checkpoint format"),
])
def test_bad_checkpoint_paths(tmp_path, bad, err, match):
    path = tmp_path / bad
    if not bad.startswith("does"):
        path.write_bytes(b"\0" * 16)
    with pytest.raises(err, match=match):
        vggt3_jax.load_model(str(path))


def test_corrupt_safetensors_is_a_clear_error(tmp_path):
    path = tmp_path / "broken.safetensors"
    path.write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="broken.safetensors: not a readable safetensors file"):
        vggt3_jax.load_model(str(path))
