"""VGGT's camera head: adaLN-modulated trunk over the views' camera tokens, 4 refinement iterations."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from vggt3_jax.config import CameraHeadConfig
from vggt3_jax.config.options import MixArgs
from vggt3_jax.nn.blocks import Attention, Block
from vggt3_jax.nn.layers import Mlp, Precision, layer_norm, linear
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

        view_mask [b, s] (1 real, 0 padding) keeps padded views out of the trunk's attention.
        """
        cfg = self.cfg
        b, s, _ = cam_tokens_bsc.shape
        tokens = self.token_norm(cam_tokens_bsc)
        mix = MixArgs(token_mask=view_mask)
        pred, outs = None, []
        for _ in range(num_iterations or cfg.num_iterations):
            # the modulation reads the raw (pre-activation) running sum, detached as in the official code
            inp = jnp.broadcast_to(self.empty_pose_tokens[...], (b, s, POSE_DIM)) if pred is None \
                else jax.lax.stop_gradient(pred)
            shift, scale, gate = jnp.split(self.poseLN_modulation["1"](jax.nn.silu(self.embed_pose(inp))), 3, -1)
            h = gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens
            for blk in self.trunk:  # softmax attention across the s views
                h, _ = blk(h, mix=mix)
            delta = self.pose_branch(self.trunk_norm(h))
            pred = delta if pred is None else pred + delta
            outs.append(activate_pose(pred, cfg.trans_act, cfg.quat_act, cfg.fl_act))
        return outs
