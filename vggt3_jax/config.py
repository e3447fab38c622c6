"""Frozen dataclass configs for VGGT / VGG-T³, preset lookup and the official JSON format.

Architecture lives here; execution options (steps, mesh, streaming) are call arguments.
Field names follow the official constructor arguments so official JSON maps one to one.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import sys
from dataclasses import dataclass, field
from typing import Any

DTYPES = ("float32", "bfloat16", "float64")
MIXERS = ("softmax", "softmax_entropy", "ttt")


@dataclass(frozen=True)
class DinoConfig:
    """DINOv2 ViT with registers, used as VGGT's patch embed (`aggregator.patch_embed`)."""

    img_size: int = 518  # fixes the stored pos_embed grid (img_size // patch_size)²
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    init_values: float = 1.0
    has_mask_token: bool = True  # VGGT keeps the unused mask_token; VGG-T³ deletes it


@dataclass(frozen=True)
class AggregatorConfig:
    """Alternating frame / global attention trunk."""

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    qk_norm: bool = True
    rope_freq: float = 100.0
    init_values: float = 0.01


@dataclass(frozen=True)
class CameraHeadConfig:
    dim_in: int = 2048
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    init_values: float = 0.01
    trans_act: str = "linear"
    quat_act: str = "linear"
    fl_act: str = "relu"
    num_iterations: int = 4


@dataclass(frozen=True)
class DPTHeadConfig:
    dim_in: int = 2048
    patch_size: int = 14
    output_dim: int = 2
    activation: str = "exp"
    conf_activation: str = "expp1"
    features: int = 256
    out_channels: tuple[int, ...] = (256, 512, 1024, 1024)
    intermediate_layer_idx: tuple[int, ...] = (4, 11, 17, 23)
    pos_embed: bool = True
    pos_embed_float32: bool = True  # official VGGT rounds the uv embedding to float32; VGG-T³ does not
    feature_only: bool = False  # the track head's feature extractor: features out, no output_conv2
    down_ratio: int = 1  # output at (H, W) / down_ratio


@dataclass(frozen=True)
class TrackHeadConfig:
    """VGGT's TrackHead: a feature-only DPT (H/2 × W/2) and the iterative BaseTrackerPredictor."""

    dim_in: int = 2048
    patch_size: int = 14
    features: int = 128  # feature-map channels = the tracker's latent_dim
    iters: int = 4
    predict_conf: bool = True
    stride: int = 2  # = the feature extractor's down_ratio
    corr_levels: int = 7
    corr_radius: int = 4
    hidden_size: int = 384
    depth: int = 6  # tracker blocks (time and space)
    num_heads: int = 8
    mlp_ratio: float = 4.0
    num_virtual_tracks: int = 64
    max_scale: int = 518
    out_channels: tuple[int, ...] = (256, 512, 1024, 1024)
    intermediate_layer_idx: tuple[int, ...] = (4, 11, 17, 23)
    # the official tracker samples its 2-D sincos table in float32 even in a float64 run; kept for parity
    pos_embed_float32: bool = True

    @property
    def feature_extractor(self) -> DPTHeadConfig:
        return DPTHeadConfig(dim_in=self.dim_in, patch_size=self.patch_size, features=self.features,
                             out_channels=self.out_channels, intermediate_layer_idx=self.intermediate_layer_idx,
                             pos_embed=False, feature_only=True, down_ratio=self.stride)


@dataclass(frozen=True)
class MixerConfig:
    """The global token mixer of every global block."""

    kind: str = "softmax"  # one of MIXERS
    entropy_ref_tokens: int = 24 * 37 * 37  # N_T of softmax_entropy: λ' = λ·max(1, log_{N_T} N)
    # TTT layer (VGG-T³), official defaults of only_ttt_ft.yaml
    fast_mlp_ratio: int = 4
    base_lr: float = 0.01
    ns_steps: int = 5
    ns_coeffs: tuple[float, float, float] = (3.4445, -4.7750, 2.0315)
    ns_eps: float = 1e-7
    l2_eps: float = 1e-5
    weight_norm_eps: float = 1e-5
    update_scale: float = 1.0  # m in W <- W + m·NS(G)
    short_conv_size: int = 3  # depthwise ShortConv2D on V (0 disables)


@dataclass(frozen=True)
class ModelConfig:
    name: str = "vggt_1b"
    dino: DinoConfig = field(default_factory=DinoConfig)
    aggregator: AggregatorConfig = field(default_factory=AggregatorConfig)
    camera_head: CameraHeadConfig | None = field(default_factory=CameraHeadConfig)
    depth_head: DPTHeadConfig | None = field(default_factory=DPTHeadConfig)
    point_head: DPTHeadConfig | None = field(
        default_factory=lambda: DPTHeadConfig(output_dim=4, activation="inv_log"))
    track_head: TrackHeadConfig | None = None  # VGGT-1B has one; VGG-T³ checkpoints do not
    mixer: MixerConfig = field(default_factory=MixerConfig)
    dtype: str = "float32"  # compute dtype of the trunk: float32 | bfloat16 | float64

    def __post_init__(self):
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {DTYPES}, got {self.dtype!r}")
        if self.mixer.kind not in MIXERS:
            raise ValueError(f"mixer.kind must be one of {MIXERS}, got {self.mixer.kind!r}")
        if self.dino.embed_dim != self.aggregator.embed_dim:
            raise ValueError("dino.embed_dim must equal aggregator.embed_dim")
        for head in (self.depth_head, self.point_head, self.track_head):
            if head and max(head.intermediate_layer_idx) >= self.aggregator.depth:
                raise ValueError(f"intermediate_layer_idx {head.intermediate_layer_idx} exceeds depth "
                                 f"{self.aggregator.depth}")

    @property
    def patch_size(self) -> int:
        return self.dino.patch_size

    @property
    def matmul_precision(self) -> str:
        """The precision policy, one for inference and training: fp32/fp64 models run their matmuls at
        "highest" (true fp32, no TF32: parity with PyTorch fp32); bf16 models at "default" (bf16 operands)."""
        return "default" if self.dtype == "bfloat16" else "highest"

    @property
    def kept_layers(self) -> tuple[int, ...]:
        """Aggregator layers any head reads (the camera head reads the last one)."""
        keep = {self.aggregator.depth - 1} if self.camera_head else set()
        for head in (self.depth_head, self.point_head, self.track_head):
            if head:
                keep.update(head.intermediate_layer_idx)
        return tuple(sorted(keep))

    def replace(self, **kw) -> ModelConfig:
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        subs = {"dino": DinoConfig, "aggregator": AggregatorConfig, "camera_head": CameraHeadConfig,
                "depth_head": DPTHeadConfig, "point_head": DPTHeadConfig, "mixer": MixerConfig,
                "track_head": TrackHeadConfig}
        kw = {}
        for k, v in d.items():
            if k in subs and v is not None:
                v = subs[k](**{f: tuple(x) if isinstance(x, list) else x for f, x in v.items()})
            kw[k] = v
        return cls(**kw)


def _preset_dir() -> str:
    """The preset files: the repository's top-level configs/ (source and editable installs) or their copy
    installed as vggt3_jax/presets (wheels). Loaded by path: no top-level `configs` package is installed,
    so nothing can clash with another package of that name, and vggt3_jax never imports it by name."""
    here = os.path.dirname(os.path.abspath(__file__))
    for folder in (os.path.join(here, "presets"), os.path.join(os.path.dirname(here), "configs")):
        if os.path.isfile(os.path.join(folder, "vggt3_1b.py")):
            return folder
    raise RuntimeError(f"no preset folder next to {here} (expected ../configs or presets/)")


def list_presets() -> list[str]:
    return sorted(f[:-3] for f in os.listdir(_preset_dir()) if f.endswith(".py") and not f.startswith("_"))


def preset_module(name: str):
    """The preset file `configs/<name>.py` as a module (cached)."""
    names = list_presets()
    if name not in names:
        raise ValueError(f"unknown config preset {name!r}; available: {', '.join(names)}")
    key = f"vggt3_jax._presets.{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, os.path.join(_preset_dir(), f"{name}.py"))
        mod = importlib.util.module_from_spec(spec)
        sys.modules[key] = mod
        spec.loader.exec_module(mod)
    return sys.modules[key]


def preset(name: str, **kw) -> ModelConfig:
    """A named preset (tiny, vggt_1b, ...): `configs/<name>.py`'s config(**kw)."""
    return preset_module(name).config(**kw)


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
            with open(s) as f:
                try:
                    d = json.load(f)
                except json.JSONDecodeError as e:
                    raise ValueError(f"config file {s!r} is not valid JSON: {e}") from None
            return from_json_dict(d, source=s)
        return preset(s)
    raise TypeError(f"config must be a ModelConfig, a preset name or a JSON path, got {type(config).__name__}")


def from_json_dict(d: dict, source: str = "<dict>") -> ModelConfig:
    """Our own `ModelConfig.to_dict()` JSON, or official constructor arguments (fixture / hub format)."""
    if "dino" in d and "mixer" in d:
        return ModelConfig.from_dict(d)
    if "aggregator" in d:
        from .official_config import from_official

        return from_official(d)
    if {"embed_dim", "img_size", "global_attn_class"} & set(d):  # VGGT.__init__ kwargs of a hub config.json
        from .official_config import from_hub_config

        cfg, why = from_hub_config(d)
        if cfg is None:
            raise ValueError(f"config {source}: {why}; pass a preset name or our ModelConfig JSON instead")
        return cfg
    raise ValueError(f"config {source}: expected our ModelConfig JSON or official constructor arguments "
                     f"(keys 'aggregator', 'camera_head', ... or 'img_size', 'embed_dim'); got keys {sorted(d)}")
