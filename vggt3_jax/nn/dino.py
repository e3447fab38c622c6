"""DINOv2 ViT-L/14 with 4 registers: VGGT's `aggregator.patch_embed` (fine-tuned, loaded from VGGT)."""

from __future__ import annotations

import jax.numpy as jnp
from flax import nnx

from vggt3_jax.config import DinoConfig
from vggt3_jax.nn.blocks import Attention, Block
from vggt3_jax.nn.layers import Precision, layer_norm
from vggt3_jax.ops.resize import resize_bicubic_antialias


class PatchEmbed(nnx.Module):
    def __init__(self, cfg: DinoConfig, prec: Precision, rngs: nnx.Rngs):
        p = cfg.patch_size
        self.proj = nnx.Conv(3, cfg.embed_dim, (p, p), strides=p, padding="VALID", dtype=prec.dtype,
                             param_dtype=prec.param_dtype, rngs=rngs)

    def __call__(self, x_nhwc):
        y = self.proj(x_nhwc)
        return y.reshape(y.shape[0], -1, y.shape[-1])  # row-major (h, w) tokens


def interpolate_pos_embed(pos_embed_1nc, h: int, w: int):
    """The stored [1, 1+g², C] embedding at an h×w patch grid (official: bicubic-AA, offset 0, fp32)."""
    n_stored = pos_embed_1nc.shape[1] - 1
    if n_stored == h * w and h == w:
        return pos_embed_1nc
    g = int(round(n_stored**0.5))
    grid = pos_embed_1nc[0, 1:].reshape(g, g, -1)
    patch = resize_bicubic_antialias(grid, (h, w)).reshape(1, h * w, -1)
    return jnp.concatenate([pos_embed_1nc[:, :1], patch], axis=1)


class DinoVisionTransformer(nnx.Module):
    def __init__(self, cfg: DinoConfig, prec: Precision, rngs: nnx.Rngs):
        c, g = cfg.embed_dim, cfg.img_size // cfg.patch_size
        init = nnx.initializers.normal(1e-6)
        self.cls_token = nnx.Param(init(rngs.params(), (1, 1, c), prec.param_dtype))
        self.pos_embed = nnx.Param(nnx.initializers.truncated_normal(0.02)(rngs.params(), (1, 1 + g * g, c),
                                                                            prec.param_dtype))
        self.register_tokens = nnx.Param(init(rngs.params(), (1, cfg.num_register_tokens, c), prec.param_dtype))
        if cfg.has_mask_token:  # in the VGGT checkpoint, never used at inference
            self.mask_token = nnx.Param(jnp.zeros((1, c), prec.param_dtype))
        self.patch_embed = PatchEmbed(cfg, prec, rngs)
        self.blocks = nnx.List([
            Block(c, cfg.mlp_ratio, 1e-6, cfg.init_values, Attention(c, cfg.num_heads, prec, rngs), prec, rngs)
            for _ in range(cfg.depth)])
        self.norm = layer_norm(c, 1e-6, prec, rngs)
        self.patch_size = cfg.patch_size

    def __call__(self, x_nhwc):
        """Normalised images [n, H, W, 3] -> final-LN patch tokens [n, h·w, C] (cls/registers dropped)."""
        n, hh, ww, _ = x_nhwc.shape
        h, w = hh // self.patch_size, ww // self.patch_size
        x = self.patch_embed(x_nhwc)
        cls = jnp.broadcast_to(self.cls_token[...], (n, 1, x.shape[-1]))
        x = jnp.concatenate([cls, x], axis=1) + interpolate_pos_embed(self.pos_embed[...], h, w)
        reg = jnp.broadcast_to(self.register_tokens[...], (n, *self.register_tokens.shape[1:]))
        x = jnp.concatenate([x[:, :1], reg, x[:, 1:]], axis=1)  # registers get no position embedding
        for blk in self.blocks:
            x, _ = blk(x)
        return self.norm(x)[:, 1 + reg.shape[1]:]
