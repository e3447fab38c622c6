"""Configuration: the architecture schema, the official/hub config adapters, presets, execution options."""

from vggt3_jax.config.presets import list_presets, preset, preset_module
from vggt3_jax.config.resolve import from_json_dict, resolve_config
from vggt3_jax.config.schema import (
    DTYPES,
    MIXERS,
    AggregatorConfig,
    CameraHeadConfig,
    DinoConfig,
    DPTHeadConfig,
    MixerConfig,
    ModelConfig,
    TrackHeadConfig,
    ttt_config,
)

__all__ = ["DTYPES", "MIXERS", "AggregatorConfig", "CameraHeadConfig", "DinoConfig", "DPTHeadConfig", "MixerConfig",
           "ModelConfig", "TrackHeadConfig", "from_json_dict", "list_presets", "preset", "preset_module",
           "resolve_config", "ttt_config"]
