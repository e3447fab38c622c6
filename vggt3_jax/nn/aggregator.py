"""VGGT's aggregator: DINO patch tokens, camera/register tokens, alternating frame/global blocks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vggt3_jax import parallel
from vggt3_jax.config import ModelConfig
from vggt3_jax.config.options import MixArgs, RunOptions
from vggt3_jax.nn.blocks import Attention, Block
from vggt3_jax.nn.dino import DinoVisionTransformer
from vggt3_jax.nn.layers import Precision
from vggt3_jax.nn.mixers import make_global_mixer
from vggt3_jax.ops.rope import patch_positions

# ImageNet statistics; float32 values as the official (non-persistent) buffers hold them
_RESNET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
_RESNET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def special_tokens(tok_12xc, b: int, s: int, first_view: bool = True):
    """[b, s, x, c] tokens: variant 0 for frame 0 (if first_view), variant 1 for all other frames."""
    other = jnp.broadcast_to(tok_12xc[:, 1:2], (b, s, *tok_12xc.shape[2:]))
    if not first_view:
        return other
    return jnp.concatenate([jnp.broadcast_to(tok_12xc[:, 0:1], (b, 1, *tok_12xc.shape[2:])), other[:, 1:]], 1)


class Aggregator(nnx.Module):
    def __init__(self, cfg: ModelConfig, prec: Precision, rngs: nnx.Rngs):
        a = cfg.aggregator
        c = a.embed_dim
        self.patch_embed = DinoVisionTransformer(cfg.dino, prec, rngs)
        init = nnx.initializers.normal(1e-6)
        self.camera_token = nnx.Param(init(rngs.params(), (1, 2, 1, c), prec.param_dtype))
        self.register_token = nnx.Param(init(rngs.params(), (1, 2, a.num_register_tokens, c), prec.param_dtype))

        def block(attn):
            return Block(c, a.mlp_ratio, 1e-5, a.init_values, attn, prec, rngs, a.ffn_bias)

        self.frame_blocks = nnx.List([
            block(Attention(c, a.num_heads, prec, rngs, qkv_bias=a.qkv_bias, proj_bias=a.proj_bias,
                            qk_norm=a.qk_norm, rope_freq=a.rope_freq)) for _ in range(a.depth)])
        self.global_blocks = nnx.List([block(make_global_mixer(a, cfg.mixer, prec, rngs)) for _ in range(a.depth)])
        self.patch_size = cfg.patch_size
        self.patch_start_idx = 1 + a.num_register_tokens
        self.kept_layers = cfg.kept_layers

    def normalize(self, images_bs3hw):
        """[0, 1] images [b, s, 3, H, W] -> ImageNet-normalised channels-last [b, s, H, W, 3]."""
        dt = self.camera_token[...].dtype
        mean, std = jnp.asarray(_RESNET_MEAN, dt), jnp.asarray(_RESNET_STD, dt)
        return (jnp.moveaxis(images_bs3hw.astype(dt), 2, -1) - mean) / std

    def dino_tokens(self, x_bshw3):
        """Final-LN DINO patch tokens [b·s, h·w, C] of normalised images."""
        return self.patch_embed(x_bshw3.reshape(-1, *x_bshw3.shape[2:]))

    def embed(self, images_bs3hw, first_view: bool = True, layout=None):
        """Images in [0, 1] -> initial tokens [b, s, P, C] ([cam, reg×R, patches]) and positions [P, 2]."""
        b, s, _, hh, ww = images_bs3hw.shape
        patches = self.dino_tokens(self.normalize(images_bs3hw))
        patches = patches.reshape(b, s, *patches.shape[1:]).astype(self.camera_token[...].dtype)
        cam = special_tokens(self.camera_token[...], b, s, first_view)
        reg = special_tokens(self.register_token[...], b, s, first_view)
        tokens = parallel.constrain(layout, jnp.concatenate([cam, reg, patches], axis=2), *parallel.TOKENS)
        pos = patch_positions(hh // self.patch_size, ww // self.patch_size, self.patch_start_idx)
        return tokens, pos

    def __call__(self, images_bs3hw, opts: RunOptions, view_mask=None, fast_weights=None, first_view: bool = True):
        """-> ({layer: [b, s, P, 2C] = concat(frame out, global out)} for the kept layers only, the
        per-layer fitted fast weights (a list, empty for softmax mixers)).

        view_mask [b, s] (1 real, 0 padding); fast_weights: frozen, per layer (localization queries);
        first_view False gives every view the other-view camera/register tokens.
        """
        kept, weights, _ = aggregate(self, InMemory(images_bs3hw, opts, view_mask, first_view), fast_weights)
        return kept, weights


class InMemory:
    """The aggregator's stages on whole arrays of all views, traced into one program (jit, grad and
    shard_map callers; on a mesh each block shards itself through opts.layout). The streaming
    scheduler (vggt3_jax.runtime.streaming) implements the same five stages over host minibatches."""

    def __init__(self, images_bs3hw, opts: RunOptions, view_mask=None, first_view: bool = True):
        self.images, self.opts, self.view_mask, self.first_view = images_bs3hw, opts, view_mask, first_view

    def embed(self, agg: Aggregator):
        tokens, self.pos = agg.embed(self.images, self.first_view, self.opts.layout)
        self.grid = (tokens.shape[1], *(d // agg.patch_size for d in self.images.shape[-2:]), agg.patch_start_idx)
        return tokens

    def frame(self, block, tokens):
        return frame_step(block, tokens, self.pos, self.opts)

    def mix(self, block, tokens, frozen):
        return global_step(block, tokens, self.pos, mix_args(self.view_mask, frozen, self.grid, self.opts))

    keep = staticmethod(lambda frame_out, global_out: layer_output(frame_out, global_out))
    camera_tokens = staticmethod(lambda frame_out, global_out: camera_tokens(frame_out, global_out))


def aggregate(agg: Aggregator, stages, fast_weights=None):
    """The aggregator's layer loop, the one both execution paths run: embed, then per layer a frame
    block and a global block (softmax attention, or the TTT layer's fit + apply; with frozen
    `fast_weights` apply only), keeping the layers the heads read.

    stages: `InMemory` (whole arrays) or the streaming scheduler's (host minibatches); their token
    values are opaque here. -> ({kept layer: stages.keep(frame out, global out)}, the per-layer
    fast weights (TTT mixers; empty for softmax), the last layer's camera tokens).
    """
    tokens = stages.embed(agg)
    kept, weights, cam = {}, [], None
    last = len(agg.frame_blocks) - 1
    for i in range(last + 1):
        frame_out = stages.frame(agg.frame_blocks[i], tokens)
        tokens, w = stages.mix(agg.global_blocks[i], frame_out, None if fast_weights is None else fast_weights[i])
        if w is not None:
            weights.append(w)
        if i in agg.kept_layers:
            kept[i] = stages.keep(frame_out, tokens)
        if i == last:
            cam = stages.camera_tokens(frame_out, tokens)
    return kept, weights, cam


def layer_output(frame_out, global_out):
    """What the heads read of a kept layer: [b, s, P, 2C] = concat(frame block out, global block out)."""
    return jnp.concatenate([frame_out, global_out], axis=-1)


def camera_tokens(frame_out, global_out):
    """The camera head's input of the last layer: each view's camera token of both blocks, [b, s, 2C]."""
    return jnp.concatenate([frame_out[:, :, 0], global_out[:, :, 0]], axis=-1)


def mix_args(view_mask_bs, fast_weights, grid, opts: RunOptions) -> MixArgs:
    """What a global mixer gets besides tokens and positions: the per-token mask of these views, frozen
    fast weights (or None: fit here) and the (s, h, w, patch_start) grid of views."""
    p = grid[1] * grid[2] + grid[3]
    return MixArgs(token_mask=None if view_mask_bs is None else jnp.repeat(view_mask_bs, p, axis=1),
                   fast_weights=fast_weights, grid=grid, opts=opts)


def frame_step(block, tokens_bspc, pos_p2, opts: RunOptions):
    """A frame block: attention within each view."""
    b, s, p, c = tokens_bspc.shape
    pos = jnp.broadcast_to(pos_p2, (b * s, p, 2))
    out, _ = _call(block, tokens_bspc.reshape(b * s, p, c), pos, None, opts.remat)
    return parallel.constrain(opts.layout, out.reshape(b, s, p, c), *parallel.TOKENS)


def global_positions(pos_p2, b: int, s: int):
    return jnp.broadcast_to(jnp.tile(pos_p2, (s, 1)), (b, s * pos_p2.shape[0], 2))


def global_step(block, tokens_bspc, pos_p2, mix: MixArgs):
    """A global block over all views' tokens -> (tokens, the mixer's aux: fitted fast weights or None)."""
    b, s, p, c = tokens_bspc.shape
    out, aux = _call(block, tokens_bspc.reshape(b, s * p, c), global_positions(pos_p2, b, s), mix, mix.opts.remat)
    return parallel.constrain(mix.opts.layout, out.reshape(b, s, p, c), *parallel.TOKENS), aux


def global_grad(block, tokens_bspc, pos_p2, mix: MixArgs, w):
    """The TTT gradient of these views' tokens alone at fast weights w (one streamed minibatch)."""
    b, s, p, c = tokens_bspc.shape
    return block.attn.grad(block.norm1(tokens_bspc.reshape(b, s * p, c)), global_positions(pos_p2, b, s), mix, w)


def _call(block, x, pos, mix, remat: str | None):
    """block(x, pos, mix), rematerialised under the named checkpoint policy when `remat` is set."""
    if remat is None:
        return block(x, pos, mix)
    graphdef, state = nnx.split(block)

    def run(st, x, pos, mix):
        return nnx.merge(graphdef, st)(x, pos, mix)

    return jax.checkpoint(run, policy=getattr(jax.checkpoint_policies, remat))(state, x, pos, mix)
