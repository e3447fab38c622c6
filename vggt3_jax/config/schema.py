"""Frozen dataclass configs for VGGT / VGG-T³: what the network is.

Architecture lives here; execution options (steps, mesh, streaming) are call arguments.
Field names follow the official constructor arguments so official JSON maps one to one.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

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
    def is_ttt(self) -> bool:
        """VGG-T³: test-time-training global layers (fast weights: streaming, localization)."""
        return self.mixer.kind == "ttt"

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


def ttt_config(vggt: ModelConfig, mixer: MixerConfig | None = None) -> ModelConfig:
    """The VGG-T³ counterpart of a VGGT config (same sizes, TTT global mixer, no track head: the official
    VGG-T³ is built with use_track_head=False)."""
    dpt = {k: dataclasses.replace(getattr(vggt, k), pos_embed_float32=False)
           for k in ("depth_head", "point_head") if getattr(vggt, k) is not None}
    name = vggt.name.replace("vggt_", "vggt3_") if vggt.name.startswith("vggt_") else f"{vggt.name}_ttt"
    return vggt.replace(name=name, dino=dataclasses.replace(vggt.dino, has_mask_token=False),
                        mixer=mixer or MixerConfig(kind="ttt"), track_head=None, **dpt)
