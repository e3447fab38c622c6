"""Linearised initialisation: VGGT weights -> VGG-T³, and the mask of what fine-tuning trains.

VGG-T³ starts from VGGT-1B: every tensor is reused (the global attention's qkv and proj included),
VGGT's global q/k LayerNorms and DINO's unused mask_token are dropped, and the new parts keep the
official default init: fast-weight buffers N(0, 2/fan_in), lr projection and ShortConv from
PyTorch's default (uniform ±1/√fan_in). Only the global attention's qkv, proj, lr projection and
ShortConv train (official `^aggregator.global_blocks.\\d+.attn`).
"""

from __future__ import annotations

import re

import jax
from flax import nnx

from vggt3_jax.checkpoints.load import load_model
from vggt3_jax.config import ttt_config
from vggt3_jax.model import Model, init_module

TRAINABLE = re.compile(r"^aggregator/global_blocks/\d+/attn/(qkv|proj|lr_fc|short_conv_qkv)/")


def _path(p) -> str:
    return "/".join(str(x) for x in p)


def linearize(source, config=None, *, seed: int = 0, dtype: str = "float32") -> Model:
    """A VGG-T³ Model initialised from a VGGT Model or checkpoint path (`load_model` formats)."""
    vggt = source if isinstance(source, Model) else load_model(source, config, dtype=dtype, progress=False)
    if vggt.config.is_ttt:
        raise ValueError("linearize expects a VGGT (softmax) model; this one is already VGG-T³")
    cfg = ttt_config(vggt.config).replace(dtype=dtype)
    graphdef, state = nnx.split(init_module(cfg, seed))
    old = dict(nnx.to_flat_state(vggt.state))
    new = dict(nnx.to_flat_state(state))
    for path, var in new.items():
        if path in old and old[path].shape == var.shape:
            var.set_value(old[path][...].astype(var.dtype))
    return Model(nnx.merge(graphdef, nnx.from_flat_state(new)))


def trainable_mask(model: Model):
    """A bool pytree over `nnx.state(model.module, nnx.Param)`: True where fine-tuning updates."""
    params = nnx.state(model.module, nnx.Param)
    flat = nnx.to_flat_state(params)
    return nnx.from_flat_state({p: bool(TRAINABLE.match(_path(p) + "/")) for p, _ in flat})


def count(model: Model, mask=None) -> tuple[int, int]:
    """(trainable, total) parameter counts under `mask` (default: the fine-tuning mask)."""
    params = nnx.state(model.module, nnx.Param)
    mask = trainable_mask(model) if mask is None else mask
    sizes = jax.tree.leaves(jax.tree.map(lambda v: v.size, params))
    flags = jax.tree.leaves(mask)
    return sum(s for s, f in zip(sizes, flags) if f), sum(sizes)


__all__ = ["linearize", "trainable_mask", "ttt_config", "count"]
