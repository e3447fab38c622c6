"""`resolve_config`: a ModelConfig from a config, a preset name, a JSON file (ours or the official
constructor arguments) or a dict."""

from __future__ import annotations

import os
from typing import Any

from vggt3_jax.config.official import from_file, from_hub_config, from_official, read_json_object
from vggt3_jax.config.presets import preset
from vggt3_jax.config.schema import ModelConfig


def resolve_config(config: Any) -> ModelConfig:
    """A ModelConfig from a config object, a preset name, or a JSON file path."""
    if isinstance(config, ModelConfig):
        return config
    if isinstance(config, dict):
        return from_json_dict(config)
    if isinstance(config, (str, os.PathLike)):
        s = os.fspath(config)
        if s.endswith(".json") or os.path.sep in s or os.path.isfile(s):
            if not os.path.isfile(s):
                raise FileNotFoundError(f"config file {s!r} does not exist")
            return from_file(s, lambda d: from_json_dict(d, source=s), read_json_object(s))
        return preset(s)
    raise TypeError(f"config must be a ModelConfig, a preset name or a JSON path, got {type(config).__name__}")


def from_json_dict(d: dict, source: str = "<dict>") -> ModelConfig:
    """Our own `ModelConfig.to_dict()` JSON, or official constructor arguments (fixture / hub format)."""
    if "dino" in d and "mixer" in d:
        return ModelConfig.from_dict(d)
    if "aggregator" in d:

        return from_official(d)
    if {"embed_dim", "img_size", "global_attn_class"} & set(d):  # VGGT.__init__ kwargs of a hub config.json

        cfg, why = from_hub_config(d)
        if cfg is None:
            raise ValueError(f"config {source}: {why}; pass a preset name or our ModelConfig JSON instead")
        return cfg
    raise ValueError(f"config {source}: expected our ModelConfig JSON or official constructor arguments "
                     f"(keys 'aggregator', 'camera_head', ... or 'img_size', 'embed_dim'); got keys {sorted(d)}")
