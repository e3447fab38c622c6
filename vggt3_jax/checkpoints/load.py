"""load_model: official weights (.safetensors / .pt), Hugging Face folders and ids, saved models -> Model.

What a name means ("demo", a path, a Hugging Face id) is checkpoints.names' rule.

The architecture comes from, in order: `config=`; a saved model's own config; a Hugging Face
folder's config.json (both published shapes: VGGT-1B's constructor kwargs and VGG-T³'s hydra-style
attention classes), checked against the checkpoint's keys and shapes; the checkpoint's keys and shapes
alone. When config.json is missing, not understood or disagrees with the weights, the weights decide
and one line says so. Non-finite weights are refused, naming the tensor.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Any

import numpy as np
from flax import nnx

from vggt3_jax.checkpoints import names, saved
from vggt3_jax.checkpoints.convert import CheckpointMismatchError, check, convert, mapping
from vggt3_jax.checkpoints.readers import hub_config, read_state_dict
from vggt3_jax.config import ModelConfig, preset, resolve_config
from vggt3_jax.config.official import from_file, from_hub_config
from vggt3_jax.config.schema import ttt_config
from vggt3_jax.model import Model, check_dtype, init_module, param_dtype
from vggt3_jax.nn.vggt import VGGT

log = logging.getLogger("vggt3_jax")
AUTO_PRESETS = ("vggt_1b", "vggt3_1b", "tiny", "tiny_ttt", "tiny_track")  # tried in order when the weights decide


def abstract_module(cfg: ModelConfig) -> VGGT:
    return nnx.eval_shape(lambda: VGGT(cfg))


def _nest(flat: dict) -> dict:
    out: dict = {}
    for path, v in flat.items():
        d = out
        for k in path[:-1]:
            d = d.setdefault(k, {})
        d[path[-1]] = v
    return out


def matches(cfg: ModelConfig, shapes: dict) -> bool:
    """True when cfg's parameter tree maps exactly onto the checkpoint's keys and shapes."""
    abstract = abstract_module(cfg)
    nnx_shapes = {p: tuple(v.shape) for p, v in nnx.to_flat_state(nnx.state(abstract, nnx.Variable))}
    report = check(mapping(abstract), nnx_shapes, shapes)
    return not (report["missing"] or report["unmapped"] or report["misshaped"])


def _variant_for_keys(cfg: ModelConfig, shapes: dict) -> ModelConfig:
    """cfg with the heads and global mixer the checkpoint's keys say it has."""
    heads = ("camera_head", "depth_head", "point_head", "track_head")
    has = {h: any(k.startswith(h + ".") for k in shapes) for h in heads}
    if any(k.endswith("global_blocks.0.attn.w0") for k in shapes) and not cfg.is_ttt:
        cfg = ttt_config(cfg)
    return cfg.replace(**{h: None for h, present in has.items() if not present})


def detect_config(state_dict) -> ModelConfig:
    """The first preset (with the heads and mixer the keys show) whose tree matches the checkpoint exactly."""
    shapes = dict(state_dict.shapes)
    for name in AUTO_PRESETS:
        cfg = preset(name)
        if shapes.get("aggregator.camera_token", (None,))[-1] != cfg.aggregator.embed_dim:
            continue  # cheap pre-filter before building the abstract tree
        cfg = _variant_for_keys(cfg, shapes)
        if matches(cfg, shapes):
            return cfg
    raise CheckpointMismatchError(f"{state_dict.source}: no preset ({', '.join(AUTO_PRESETS)}) matches this "
                                  "checkpoint; pass config= (a preset name, a ModelConfig or a JSON file)")


def _config_for(path: str, config: Any, state_dict) -> ModelConfig:
    if config is not None:
        return resolve_config(config)
    hub = hub_config(path) if os.path.isdir(path) else None
    if hub is None:
        return detect_config(state_dict)
    cfg, why = from_file(os.path.join(path, "config.json"), from_hub_config, hub)
    shapes = dict(state_dict.shapes)
    if cfg is not None and matches(cfg, shapes):
        return cfg
    detected = detect_config(state_dict)
    why = why or f"it describes {_describe(cfg)} but the weights are {_describe(detected)}"
    log.warning("%s: config.json not used (%s); using the architecture of the weights: %s",
                path, why, detected.name)
    return detected


def _describe(cfg: ModelConfig) -> str:
    heads = [h for h in ("camera", "depth", "point", "track") if getattr(cfg, f"{h}_head")]
    return f"{cfg.mixer.kind} global attention, depth {cfg.aggregator.depth}, heads {'+'.join(heads) or 'none'}"


def _check_finite(flat: dict, source: str):
    for path, a in flat.items():
        a = np.asarray(a)
        if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
            bad = int(a.size - np.isfinite(a).sum())
            raise ValueError(f"{source}: tensor {'.'.join(map(str, path))} has {bad} non-finite value(s) "
                             "(NaN/Inf); the checkpoint is damaged")


def load_model(path: str, config: Any = None, dtype: str = "float32", *, strict: bool = True,
               progress: bool = True) -> Model:
    """Load an official weights file (.safetensors / .pt), a Hugging Face folder or model id ("org/name",
    through huggingface_hub's cache; HF_HUB_OFFLINE=1: the cache only), or a saved model. "demo" always
    names the bundled demo model; an existing path wins over an id of the same name.

    `config` may be a ModelConfig, a preset name, or a JSON file in the official constructor-argument
    format; by default it comes from the saved model / the folder's config.json / the checkpoint's shapes.
    The returned Model's weights are on the default device.
    """
    check_dtype(dtype)
    source = names.resolve(path)
    log.info(source.line)
    if progress and source.notable:  # an id's cached folder, or a name that could have meant another thing
        print(source.line, file=sys.stderr)
    path = source.path
    if os.path.isdir(path) and saved.is_saved_model(path):
        saved.check_files(path)  # before any work: a damaged file is named at once
        cfg = resolve_config(config) if config is not None else from_file(
            os.path.join(path, saved.MARKER), ModelConfig.from_dict, saved.read_saved_config(path))
        cfg = cfg.replace(dtype=dtype)
        graphdef, abstract_state = nnx.split(abstract_module(cfg))
        restored = saved.load_params(path, nnx.to_pure_dict(abstract_state))
        module = _as_module(graphdef, abstract_state, restored)
        _check_finite({p: v[...] for p, v in nnx.to_flat_state(nnx.state(module))}, path)
        return Model(module)
    state_dict = read_state_dict(path)
    cfg = _config_for(path, config, state_dict).replace(dtype=dtype)
    abstract = abstract_module(cfg)
    arrays, _ = convert(abstract, state_dict, strict=strict, dtype=param_dtype(dtype), progress=progress)
    _check_finite(arrays, state_dict.source)
    graphdef, state = nnx.split(abstract)
    if not strict:  # keep fresh initial values where the checkpoint has nothing
        _, state = nnx.split(init_module(cfg))
    nnx.replace_by_pure_dict(state, _nest(arrays))
    return Model(nnx.merge(graphdef, state))


def _as_module(graphdef, abstract_state, pure: dict):
    nnx.replace_by_pure_dict(abstract_state, pure)
    return nnx.merge(graphdef, abstract_state)


__all__ = ["load_model", "detect_config", "matches", "abstract_module", "AUTO_PRESETS"]
