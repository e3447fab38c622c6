"""Hugging Face folders: both published config.json shapes build the right architecture; a config.json
that is missing, partial, not understood or at odds with the weights lets the weights decide, in one line."""

import ast
import json
import logging
import os
import shutil

import pytest
from safetensors.numpy import load_file, save_file
from util import SHARED, assemble_weights, fixture_path

import vggt3_jax
from vggt3_jax.checkpoints.load import matches
from vggt3_jax.config.official import from_hub_config


def _hub(name):
    with open(fixture_path("hub_configs", f"{name}.config.json")) as f:
        return json.load(f)


def _spec_shapes(name):
    path = os.path.join(SHARED, "spec", name)
    if not os.path.exists(path):
        pytest.skip(f"{path} not found: the full-size key lists live in the shared spec folder (CI has it)")
    with open(path) as f:
        return {k: tuple(ast.literal_eval(s)) for k, s in (ln.rstrip("\n").split("\t") for ln in f)}


def test_vgg_ttt_config_is_the_vggt3_1b_architecture():
    cfg, why = from_hub_config(_hub("vgg-ttt"))
    assert why is None and cfg.mixer.kind == "ttt" and cfg.point_head is not None
    assert cfg.mixer.base_lr == 0.01 and cfg.mixer.ns_steps == 5 and cfg.mixer.short_conv_size == 3
    assert matches(cfg, _spec_shapes("vggt3_1b_keys.tsv"))  # every key of the published VGG-T³ weights


def test_vggt_1b_config_is_the_vggt_1b_architecture():
    cfg, why = from_hub_config(_hub("VGGT-1B"))
    assert why is None and cfg.mixer.kind == "softmax"
    shapes = {k: v for k, v in _spec_shapes("vggt_1b_keys.tsv").items()}
    assert cfg.track_head is not None and matches(cfg, shapes)  # all 1,797 keys, the track head's included
    assert from_hub_config({**_hub("VGGT-1B"), "enable_point": False})[0].point_head is None
    no_track = from_hub_config({**_hub("VGGT-1B"), "enable_track": False})[0]
    assert no_track.track_head is None and not matches(no_track, shapes)


@pytest.mark.parametrize("hub,why", [
    ({"global_attn_class": {"_target_": "other.Linformer", "_partial_": True}}, "unknown global_attn_class"),
    ({"img_size": 224, "embed_dim": 384}, "not the 1B layout"),
    ({"global_attn_class": {"_target_": "x.FastWeightAttention", "div_lr_by_seq_len": True}}, "div_lr_by_seq_len"),
])
def test_configs_not_understood_say_why(hub, why):
    cfg, reason = from_hub_config(hub)
    assert cfg is None and why in reason


def _folder(tmp_path, name, weights, config):
    folder = tmp_path / name
    folder.mkdir()
    shutil.copy(weights, folder / "model.safetensors")
    if config is not None:
        (folder / "config.json").write_text(json.dumps(config))
    return str(folder)


@pytest.mark.parametrize("config", ["vgg-ttt", "partial", "unknown"])
def test_weights_decide_when_config_json_disagrees(tmp_path, caplog, config):
    weights = assemble_weights("vggt3_tiny", str(tmp_path / "w.safetensors"))
    body = {"vgg-ttt": _hub("vgg-ttt"), "partial": {"use_track_head": False},
            "unknown": {"global_attn_class": {"_target_": "a.Mamba"}}}[config]
    with caplog.at_level(logging.WARNING, logger="vggt3_jax"):
        model = vggt3_jax.load_model(_folder(tmp_path, "hf", weights, body), progress=False)
    assert model.config.name == "tiny_ttt" and model.config.mixer.kind == "ttt"
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "config.json not used" in lines[0] and "tiny_ttt" in lines[0]
    assert "\n" not in lines[0]


def test_folder_without_config_json_and_without_a_head(tmp_path, caplog):
    sd = load_file(assemble_weights("vggt_tiny", str(tmp_path / "w.safetensors")))
    save_file({k: v for k, v in sd.items() if not k.startswith("point_head.")}, str(tmp_path / "np.safetensors"))
    with caplog.at_level(logging.WARNING, logger="vggt3_jax"):
        model = vggt3_jax.load_model(_folder(tmp_path, "hf", str(tmp_path / "np.safetensors"), None),
                                     progress=False)
    assert model.config.point_head is None and model.config.depth_head is not None and not caplog.records
    assert "world_points" not in model(sd_images())


def sd_images():
    import numpy as np

    return np.random.default_rng(0).uniform(size=(2, 3, 28, 28)).astype(np.float32)
