"""Official constructor arguments (as in the fixtures' and the hub's config.json) -> ModelConfig."""

from __future__ import annotations

from .config import (AggregatorConfig, CameraHeadConfig, DinoConfig, DPTHeadConfig, MixerConfig,
                     ModelConfig)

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


def from_hub_kwargs(d: dict) -> ModelConfig:
    """`VGGT(img_size, patch_size, embed_dim, enable_*)` kwargs: the 1B layout with these overrides."""
    from configs.vggt_1b import config as vggt_1b

    base = vggt_1b()
    img, patch, dim = d.get("img_size", 518), d.get("patch_size", 14), d.get("embed_dim", 1024)
    if (img, patch, dim) != (518, 14, 1024):
        raise ValueError(f"hub config with img_size={img}, patch_size={patch}, embed_dim={dim}: only the "
                         "VGGT-1B layout (518, 14, 1024) has a known architecture; pass config= explicitly")
    return base.replace(
        camera_head=base.camera_head if d.get("enable_camera", True) else None,
        depth_head=base.depth_head if d.get("enable_depth", True) else None,
        point_head=base.point_head if d.get("enable_point", True) else None,
    )
