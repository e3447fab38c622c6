"""Official constructor arguments (as in the fixtures' and the hub's config.json) -> ModelConfig."""

from __future__ import annotations

import dataclasses
import json
import numbers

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
_INT, _NUM, _BOOL = "a whole number", "a number", "true or false"


def read_json_object(path: str) -> dict:
    """A JSON file holding an object (a config file): anything else is one ValueError naming the file."""
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not UTF-8 text (byte {e.start}); expected a JSON file") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(d, dict):
        kind = {list: "an array", str: "a string", bool: "a boolean", type(None): "null"}.get(type(d), "a number")
        raise ValueError(f"{path}: holds {kind}, not a JSON object ({{...}}); expected a config file")
    return d


class ConfigTypeError(ValueError):
    """A config value of the wrong type (a damaged or hand-edited file, not a layout we do not know)."""


def from_file(path: str, build, d: dict):
    """build(d) for a config read from `path`: whatever a malformed value makes the builders raise
    (a wrong type, a missing key, a rule of the dataclasses) is one ValueError naming the file."""
    try:
        return build(d)
    except (TypeError, ValueError, KeyError, AttributeError, IndexError) as e:
        why = f"missing key {e.args[0]!r}" if isinstance(e, KeyError) else str(e)
        raise ValueError(why if path in why else f"{path}: {why}") from None


def _is(v, kind: str) -> bool:
    if kind == _BOOL:
        return isinstance(v, bool)
    base = numbers.Integral if kind == _INT else numbers.Real
    return isinstance(v, base) and not isinstance(v, bool)


def _get(d: dict, key: str, kind: str, default):
    """d[key] (or default) when it is of `kind`: a config value of another type is a ValueError naming it."""
    v = d.get(key, default)
    if kind == "a list of whole numbers":
        ok = isinstance(v, (list, tuple)) and len(v) > 0 and all(_is(x, _INT) for x in v)
    else:
        ok = _is(v, kind)
    if not ok:
        raise ConfigTypeError(f"{key}={json.dumps(v) if not isinstance(v, tuple) else list(v)}: expected {kind}")
    return v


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
    if not isinstance(attn, dict):
        raise ConfigTypeError(f"global_attn_class={json.dumps(attn)}: expected an object of constructor arguments")
    conv = _get(attn, "short_conv_size_qkv", "a list of whole numbers", [0, 0, 3])
    if len(conv) != 3 or conv[0] or conv[1]:
        raise ValueError(f"short_conv_size_qkv={conv}: only a ShortConv on V is supported")
    kw = dict(kind="ttt", fast_mlp_ratio=int(_get(attn, "mlp_ratio", _NUM, 4)),
              base_lr=_get(attn, "base_lr", _NUM, 0.01), ns_steps=_get(attn, "muon_update_steps", _INT, 5),
              short_conv_size=conv[2])
    if _get(attn, "div_lr_by_seq_len", _BOOL, False):
        raise ValueError("div_lr_by_seq_len=True is not supported")
    return MixerConfig(**kw)


def _obj(d: dict, key: str, default=None):
    v = d.get(key, default)
    if v is not None and not isinstance(v, dict):
        raise ConfigTypeError(f"{key}={json.dumps(v)}: expected an object of constructor arguments")
    return v


def from_official(d: dict) -> ModelConfig:
    agg = _obj(d, "aggregator")
    dino_d = _obj(d, "aggregator.patch_embed", {})
    layers = _get(d, "intermediate_layer_idx", "a list of whole numbers", _DEFAULT_LAYERS)
    mixer = _mixer(d)
    # the VGG-T³ aggregator deletes DINO's unused mask_token; VGGT keeps it
    dino = DinoConfig(**_pick(DinoConfig, dino_d), has_mask_token=mixer.kind != "ttt")
    if dino_d.get("interpolate_antialias", True) is not True or dino_d.get("interpolate_offset", 0.0) != 0.0:
        raise ValueError("only VGGT's pos-embed interpolation (antialias, offset 0) is supported")
    cam = _obj(d, "camera_head")
    return ModelConfig(
        name=d.get("fixture", "official"),
        dino=dino,
        aggregator=AggregatorConfig(**_pick(AggregatorConfig, agg)),
        camera_head=CameraHeadConfig(**_pick(CameraHeadConfig, cam)) if cam else None,
        depth_head=_dpt(_obj(d, "depth_head"), layers, mixer.kind == "ttt"),
        point_head=_dpt(_obj(d, "point_head"), layers, mixer.kind == "ttt"),
        mixer=mixer,
    )


def from_hub_config(d: dict) -> tuple[ModelConfig | None, str | None]:
    """A Hugging Face config.json (constructor kwargs) -> (config, None), or (None, why it is not understood).

    Both published shapes: VGGT-1B's `img_size/patch_size/embed_dim` (+ `enable_*`), and VGG-T³'s,
    whose `global_attn_class` is a hydra-style dict: its `_target_` class decides softmax or TTT.
    Keys not listed here are ignored (the hub files carry training-only ones). A value of the wrong
    type (`"depth": "24"`, an int `intermediate_layer_idx`) is a ConfigTypeError naming the key.
    """
    attn = d.get("global_attn_class")
    if isinstance(attn, str):  # a class path in another spelling: not understood, the weights decide
        return None, f"unknown global_attn_class {attn!r}"
    if attn is not None and not isinstance(attn, dict):
        raise ConfigTypeError(f"global_attn_class={json.dumps(attn)}: expected an object with a _target_ class")
    target = attn.get("_target_", "") if attn else ""
    if not isinstance(target, str):
        raise ConfigTypeError(f"global_attn_class._target_={json.dumps(target)}: expected a class name")
    kind = target.rsplit(".", 1)[-1]
    if attn is not None and kind not in ("FastWeightAttention", "Attention"):
        return None, f"unknown global_attn_class {target or attn!r}"
    img, patch, dim = (_get(d, k, _INT, v) for k, v in (("img_size", 518), ("patch_size", 14), ("embed_dim", 1024)))
    if (img, patch, dim) != (518, 14, 1024):
        return None, f"img_size={img}, patch_size={patch}, embed_dim={dim} is not the 1B layout (518, 14, 1024)"
    base = preset("vggt3_1b" if kind == "FastWeightAttention" else "vggt_1b")
    try:
        mixer = _mixer({"global_attn_class": attn}) if kind == "FastWeightAttention" else base.mixer
    except ConfigTypeError:
        raise
    except ValueError as e:
        return None, str(e)
    depth = _get(d, "depth", _INT, base.aggregator.depth)
    layers = tuple(_get(d, "intermediate_layer_idx", "a list of whole numbers", base.depth_head.intermediate_layer_idx))
    if depth != base.aggregator.depth or max(layers) >= depth:
        return None, f"depth={depth}, intermediate_layer_idx={list(layers)} is not a known layout"
    heads = {"camera_head": _get(d, "enable_camera", _BOOL, True), "depth_head": _get(d, "enable_depth", _BOOL, True),
             "point_head": _get(d, "enable_point", _BOOL, _get(d, "use_point_head", _BOOL, True)),
             "track_head": _get(d, "enable_track", _BOOL,
                                _get(d, "use_track_head", _BOOL, kind != "FastWeightAttention"))}
    kw = {h: (dataclasses.replace(base_head(base, h), intermediate_layer_idx=layers) if h != "camera_head"
              else base.camera_head) if on else None for h, on in heads.items()}
    return base.replace(mixer=mixer, **kw), None


def base_head(base: ModelConfig, name: str):
    """The preset's head config, or VGGT-1B's default for a head the preset does not have (a track head)."""
    head = getattr(base, name)
    return head if head is not None else TrackHeadConfig()
