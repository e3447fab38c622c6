"""Global token mixers: the pluggable `attn` of every global block, chosen by MixerConfig.kind."""

from __future__ import annotations

from flax import nnx

from vggt3_jax.config import AggregatorConfig, MixerConfig
from vggt3_jax.nn.blocks import Attention
from vggt3_jax.nn.layers import Precision
from vggt3_jax.nn.ttt_attention import FastWeightAttention


def make_global_mixer(agg: AggregatorConfig, mixer: MixerConfig, prec: Precision, rngs: nnx.Rngs) -> nnx.Module:
    common = dict(qkv_bias=agg.qkv_bias, proj_bias=agg.proj_bias, rope_freq=agg.rope_freq)
    if mixer.kind == "softmax":
        return Attention(agg.embed_dim, agg.num_heads, prec, rngs, qk_norm=agg.qk_norm, **common)
    if mixer.kind == "softmax_entropy":
        return Attention(agg.embed_dim, agg.num_heads, prec, rngs, qk_norm=agg.qk_norm,
                         entropy_ref=mixer.entropy_ref_tokens, **common)
    if mixer.kind == "ttt":
        return FastWeightAttention(agg, mixer, prec, rngs)
    raise ValueError(f"unknown global mixer {mixer.kind!r}")
