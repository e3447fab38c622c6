"""VGGT's camera head: adaLN-modulated trunk over the views' camera tokens, 4 refinement iterations."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from vggt3_jax.config import CameraHeadConfig
from vggt3_jax.config.options import MixArgs
from vggt3_jax.nn.blocks import Attention, Block
from vggt3_jax.nn.layers import Mlp, Precision, layer_norm, linear
from vggt3_jax.ops import attention
from vggt3_jax.ops.activations import activate_pose

POSE_DIM = 9  # absT_quaR_FoV


class CameraHead(nnx.Module):
    def __init__(self, cfg: CameraHeadConfig, prec: Precision, rngs: nnx.Rngs):
        c = cfg.dim_in
        self.cfg = cfg
        self.token_norm = layer_norm(c, 1e-5, prec, rngs)
        self.trunk = nnx.List([
            Block(c, cfg.mlp_ratio, 1e-5, cfg.init_values, Attention(c, cfg.num_heads, prec, rngs), prec, rngs)
            for _ in range(cfg.trunk_depth)])
        self.trunk_norm = layer_norm(c, 1e-5, prec, rngs)
        self.empty_pose_tokens = nnx.Param(jnp.zeros((1, 1, POSE_DIM), prec.param_dtype))
        self.embed_pose = linear(POSE_DIM, c, prec, rngs)
        self.poseLN_modulation = nnx.Dict({"1": linear(c, 3 * c, prec, rngs)})  # index 0 is the SiLU
        self.adaln_norm = layer_norm(c, 1e-6, prec, rngs, affine=False)
        self.pose_branch = Mlp(c, c // 2, POSE_DIM, prec, rngs)

    def __call__(self, cam_tokens_bsc, num_iterations: int | None = None, view_mask=None):
        """Camera tokens of the last layer [b, s, 2C] -> list of activated pose encodings [b, s, 9].

        view_mask [b, s] (1 real, 0 padding) keeps padded views out of the trunk's attention. From
        VIEWS_PER_STEP views on, `_tiled` runs the same function with memory that grows by a few [s, 2C]
        buffers with s (unrolled and whole it held ~50 of them: 250 MiB at 10,000 views of the tiny model).
        """
        cfg = self.cfg
        b, s, _ = cam_tokens_bsc.shape
        iterations = num_iterations or cfg.num_iterations
        if s >= VIEWS_PER_STEP:
            return self._tiled(cam_tokens_bsc, iterations, MixArgs(token_mask=view_mask))
        tokens = self.token_norm(cam_tokens_bsc)
        mix = MixArgs(token_mask=view_mask)
        pred, outs = None, []
        for _ in range(iterations):
            # the modulation reads the raw (pre-activation) running sum, detached as in the official code
            inp = jnp.broadcast_to(self.empty_pose_tokens[...], (b, s, POSE_DIM)) if pred is None \
                else jax.lax.stop_gradient(pred)
            h = self._modulated(tokens, inp)
            for blk in self.trunk:  # softmax attention across the s views
                h, _ = blk(h, mix=mix)
            delta = self.pose_branch(self.trunk_norm(h))
            pred = delta if pred is None else pred + delta
            outs.append(activate_pose(pred, cfg.trans_act, cfg.quat_act, cfg.fl_act))
        return outs

    def _tiled(self, cam_tokens_bsc, iterations: int, mix: MixArgs):
        """The same head for many views: per-view parts VIEWS_PER_STEP views at a time, attention across
        views in tiles, the iterations a `lax.scan` (one iteration's buffers, reused)."""
        cfg = self.cfg
        b, s, _ = cam_tokens_bsc.shape
        tokens = by_views(self.token_norm, cam_tokens_bsc)
        empty = jnp.broadcast_to(self.empty_pose_tokens[...], (b, s, POSE_DIM))

        def iteration(pred, i):  # pred starts at 0: 0 + delta is delta exactly, as the first iteration's
            h = by_views(self._modulated, tokens, jnp.where(i == 0, empty, jax.lax.stop_gradient(pred)))
            for blk in self.trunk:
                y, _ = blk.attn(by_views(blk.norm1, h), None, mix, impl="chunked")
                h = by_views(blk.finish, h, y)
            pred = pred + by_views(lambda t: self.pose_branch(self.trunk_norm(t)), h)
            return pred, by_views(lambda p: activate_pose(p, cfg.trans_act, cfg.quat_act, cfg.fl_act), pred)

        zero = jnp.zeros((b, s, POSE_DIM), jnp.promote_types(empty.dtype, tokens.dtype))
        _, outs = jax.lax.scan(iteration, zero, jnp.arange(iterations))
        return list(outs)

    def _modulated(self, tokens, inp):
        shift, scale, gate = jnp.split(self.poseLN_modulation["1"](jax.nn.silu(self.embed_pose(inp))), 3, -1)
        return gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens


VIEWS_PER_STEP = 1024  # from this many views on, the camera head runs its per-view parts in steps of it


def by_views(fn, *xs_bs):
    """fn over [b, VIEWS_PER_STEP, ...] slices of the views axis, one after another (`lax.map`): the
    per-view parts' intermediates exist for one slice at a time. The last slice is zero-padded (each
    view is computed on its own, so padding changes no real view) and the padding dropped."""
    out = jax.lax.map(lambda args: fn(*args), tuple(attention.blocks(x, VIEWS_PER_STEP) for x in xs_bs))
    return attention.unblocks(out, xs_bs[0].shape[1])
