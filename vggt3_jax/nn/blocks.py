"""Attention and the pre-norm transformer Block (DINO blocks, frame/global blocks, camera trunk)."""

from __future__ import annotations

import math

import jax.numpy as jnp
from flax import nnx

from vggt3_jax.config.options import MixArgs
from vggt3_jax.nn.layers import LayerScale, Mlp, Precision, layer_norm, linear
from vggt3_jax.ops.attention import entropy_scale, sdpa
from vggt3_jax.ops.rope import rope_2d


class Attention(nnx.Module):
    """Multi-head softmax attention with optional qk LayerNorm and 2-D RoPE.

    `entropy_ref` turns on the entropy-scaled softmax: logits scale λ·max(1, log_{N_T} N).
    """

    def __init__(self, dim: int, num_heads: int, prec: Precision, rngs: nnx.Rngs, *, qkv_bias=True,
                 proj_bias=True, qk_norm=False, rope_freq: float | None = None, entropy_ref: int | None = None):
        self.num_heads = num_heads
        self.qkv = linear(dim, 3 * dim, prec, rngs, qkv_bias)
        self.proj = linear(dim, dim, prec, rngs, proj_bias)
        if qk_norm:  # one LayerNorm over the head dim, shared across heads
            self.q_norm = layer_norm(dim // num_heads, 1e-5, prec, rngs)
            self.k_norm = layer_norm(dim // num_heads, 1e-5, prec, rngs)
        self.qk_norm = qk_norm
        self.rope_freq = rope_freq
        self.entropy_ref = entropy_ref
        self.dtype = prec.dtype

    def qkv_heads(self, x_bnd):
        b, n, d = x_bnd.shape
        qkv = self.qkv(x_bnd).reshape(b, n, 3, self.num_heads, d // self.num_heads)
        return qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]

    def heads(self, x_bnd, pos_bn2=None):
        """q, k, v [b, n, h, k] as attended: qk-normed and rotated where the layer does."""
        q, k, v = self.qkv_heads(x_bnd)
        if self.qk_norm:
            q, k = self.q_norm(q), self.k_norm(k)
        if self.rope_freq is not None and pos_bn2 is not None:
            q, k = rope_2d(q, pos_bn2, self.rope_freq), rope_2d(k, pos_bn2, self.rope_freq)
        return q, k, v

    def __call__(self, x_bnd, pos_bn2=None, mix: MixArgs | None = None, impl: str = "auto"):
        """-> (out, None), the shape every token mixer returns. mix.token_mask [b, n] (1 = real): padded
        tokens are excluded as keys (their own outputs are dropped). impl: `ops.attention.sdpa`'s."""
        token_mask = None if mix is None else mix.token_mask
        b, n, d = x_bnd.shape
        q, k, v = self.heads(x_bnd, pos_bn2)
        if self.entropy_ref:  # per-sequence factor on q: the real token count decides, not the padding
            n_real = n if token_mask is None else jnp.sum(token_mask, axis=-1).astype(q.dtype)
            q = q * jnp.reshape(entropy_scale(n_real, self.entropy_ref), (-1, 1, 1, 1)).astype(q.dtype)
        o = sdpa(q, k, v, scale=1.0 / math.sqrt(d // self.num_heads), dtype=self.dtype, key_mask=token_mask,
                 impl=impl)
        return self.proj(o.reshape(b, n, d)), None


class Block(nnx.Module):
    """x += ls1(attn(norm1 x)); x += ls2(mlp(norm2 x)). `attn` is any token mixer module."""

    def __init__(self, dim: int, mlp_ratio: float, eps: float, init_values: float, attn: nnx.Module,
                 prec: Precision, rngs: nnx.Rngs, ffn_bias: bool = True):
        self.norm1 = layer_norm(dim, eps, prec, rngs)
        self.attn = attn
        self.ls1 = LayerScale(dim, init_values, prec)
        self.norm2 = layer_norm(dim, eps, prec, rngs)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim, prec, rngs, ffn_bias)
        self.ls2 = LayerScale(dim, init_values, prec)

    def __call__(self, x, pos=None, mix: MixArgs | None = None):
        """-> (x, aux): aux is what the mixer returns beside its output (a TTT layer's fitted fast
        weights; None for softmax attention)."""
        y, aux = self.attn(self.norm1(x), pos, mix)
        return self.finish(x, y), aux

    def finish(self, x, mixer_out):
        """The rest of the block once the token mixer has run on norm1(x)."""
        x = x + self.ls1(mixer_out)
        return x + self.ls2(self.mlp(self.norm2(x)))
