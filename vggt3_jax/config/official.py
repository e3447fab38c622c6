"""Official constructor arguments (as in the fixtures' and the hub's config.json) -> ModelConfig."""

from __future__ import annotations

import dataclasses

from vggt3_jax.config.presets import preset
from vggt3_jax.config.schema import (
    AggregatorConfig,
    CameraHeadConfig,
    DinoConfig,
    DPTHeadConfig,
    MixerConfig,
    ModelConfig,
    TrackHeadConfig,
)

_DEFAULT_LAYERS = (4, 11, 17, 23)


def _pick(cls, d: dict, **rename) -> dict:
    names = {f.name for f in cls.__dataclass_fields__.values()}
    out = {}
    for k, v in d.items():
        k = rename.get(k, k)
        if k in names:
            out[k] = tuple(v) if isinstance(v, list) else v
    return out


def _dpt(d: dict | None, layers, ttt: bool) -> DPTHeadConfig | None:
    if d is None:
        return None
    kw = _pick(DPTHeadConfig, d)
    kw.setdefault("intermediate_layer_idx", tuple(layers))
    kw["pos_embed_float32"] = not ttt  # VGG-T³'s DPT keeps its uv embedding in the token dtype
    if d.get("feature_only"):
        raise ValueError("feature_only DPT heads (track head) are not supported")
    return DPTHeadConfig(**kw)


def _mixer(d: dict) -> MixerConfig:
    attn = d.get("global_attn_class") or d.get("aggregator.global_blocks.*.attn")
    if not attn:
        return MixerConfig(kind="softmax")
    conv = attn.get("short_conv_size_qkv", [0, 0, 3])
    if conv[0] or conv[1]:
        raise ValueError(f"short_conv_size_qkv={conv}: only a ShortConv on V is supported")
    kw = dict(kind="ttt", fast_mlp_ratio=int(attn.get("mlp_ratio", 4)), base_lr=attn.get("base_lr", 0.01),
              ns_steps=attn.get("muon_update_steps", 5), short_conv_size=conv[2])
    if attn.get("div_lr_by_seq_len"):
        raise ValueError("div_lr_by_seq_len=True is not supported")
    return MixerConfig(**kw)


def from_official(d: dict) -> ModelConfig:
    agg = d["aggregator"]
    dino_d = d.get("aggregator.patch_embed", {})
    layers = d.get("intermediate_layer_idx", _DEFAULT_LAYERS)
    mixer = _mixer(d)
    # the VGG-T³ aggregator deletes DINO's unused mask_token; VGGT keeps it
    dino = DinoConfig(**_pick(DinoConfig, dino_d), has_mask_token=mixer.kind != "ttt")
    if dino_d.get("interpolate_antialias", True) is not True or dino_d.get("interpolate_offset", 0.0) != 0.0:
        raise ValueError("only VGGT's pos-embed interpolation (antialias, offset 0) is supported")
    cam = d.get("camera_head")
    return ModelConfig(
        name=d.get("fixture", "official"),
        dino=dino,
        aggregator=AggregatorConfig(**_pick(AggregatorConfig, agg)),
        camera_head=CameraHeadConfig(**_pick(CameraHeadConfig, cam)) if cam else None,
        depth_head=_dpt(d.get("depth_head"), layers, mixer.kind == "ttt"),
        point_head=_dpt(d.get("point_head"), layers, mixer.kind == "ttt"),
        mixer=mixer,
    )


def from_hub_config(d: dict) -> tuple[ModelConfig | None, str | None]:
    """A Hugging Face config.json (constructor kwargs) -> (config, None), or (None, why it is not understood).

    Both published shapes: VGGT-1B's `img_size/patch_size/embed_dim` (+ `enable_*`), and VGG-T³'s,
    whose `global_attn_class` is a hydra-style dict: its `_target_` class decides softmax or TTT.
    Keys not listed here are ignored (the hub files carry training-only ones).
    """
    attn = d.get("global_attn_class")
    target = attn.get("_target_", "") if isinstance(attn, dict) else ""
    kind = target.rsplit(".", 1)[-1]
    if attn is not None and kind not in ("FastWeightAttention", "Attention"):
        return None, f"unknown global_attn_class {target or attn!r}"
    img, patch, dim = d.get("img_size", 518), d.get("patch_size", 14), d.get("embed_dim", 1024)
    if (img, patch, dim) != (518, 14, 1024):
        return None, f"img_size={img}, patch_size={patch}, embed_dim={dim} is not the 1B layout (518, 14, 1024)"
    base = preset("vggt3_1b" if kind == "FastWeightAttention" else "vggt_1b")
    try:
        mixer = _mixer({"global_attn_class": attn}) if kind == "FastWeightAttention" else base.mixer
    except ValueError as e:
        return None, str(e)
    depth = d.get("depth", base.aggregator.depth)
    layers = tuple(d.get("intermediate_layer_idx", base.depth_head.intermediate_layer_idx))
    if depth != base.aggregator.depth or max(layers) >= depth:
        return None, f"depth={depth}, intermediate_layer_idx={list(layers)} is not a known layout"
    heads = {"camera_head": d.get("enable_camera", True), "depth_head": d.get("enable_depth", True),
             "point_head": d.get("enable_point", d.get("use_point_head", True)),
             "track_head": d.get("enable_track", d.get("use_track_head", kind != "FastWeightAttention"))}
    kw = {h: (dataclasses.replace(base_head(base, h), intermediate_layer_idx=layers) if h != "camera_head"
              else base.camera_head) if on else None for h, on in heads.items()}
    return base.replace(mixer=mixer, **kw), None


def base_head(base: ModelConfig, name: str):
    """The preset's head config, or VGGT-1B's default for a head the preset does not have (a track head)."""
    head = getattr(base, name)
    return head if head is not None else TrackHeadConfig()
