"""VGGT's camera head: adaLN-modulated trunk over the views' camera tokens, 4 refinement iterations."""

from __future__ import annotations

import math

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

    def __call__(self, cam_tokens_bsc, num_iterations: int | None = None, view_mask=None, views=None):
        """Camera tokens of the last layer [b, s, 2C] -> list of activated pose encodings [b, s, 9].

        view_mask [b, s] (1 real, 0 padding) keeps padded views out of the trunk's attention. From
        VIEWS_PER_STEP views on (or whenever `views` schedules the passes: `runtime.camera_steps` runs
        them through host memory) the head runs as `by_steps`, the same function with memory that grows
        by a few [s, 2C] buffers with s (unrolled and whole it held ~50: 250 MiB at 10,000 views of the
        tiny model).
        """
        cfg = self.cfg
        b, s, _ = cam_tokens_bsc.shape
        iterations = num_iterations or cfg.num_iterations
        if views is not None or s >= VIEWS_PER_STEP:
            return self.by_steps(cam_tokens_bsc, iterations, view_mask, views or InMemory(self))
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

    def by_steps(self, cam_tokens_bsc, iterations: int, view_mask, views):
        """The same head as passes of per-view steps over VIEWS_PER_STEP views at a time (`views.map`):
        a trunk block's attention across views needs only every view's keys and values, which one pass
        makes whole for the next (`views.map_whole`); each step's queries come from its own views. The
        token norm is recomputed where it is read (one [s, 2C] buffer less to keep); `views.iterate`
        runs the refinement iterations (in memory: a `lax.scan`, one iteration's buffers reused)."""
        b, s, _ = cam_tokens_bsc.shape
        keep = views.keys_mask(jnp.ones((b, s), bool) if view_mask is None else view_mask.astype(bool))

        def iteration(pred, first):  # pred starts at 0: 0 + delta is delta exactly, as the first iteration's
            h = views.map(_modulated, (cam_tokens_bsc, pred), (first,))
            for i in range(len(self.trunk)):
                kv = views.map_whole(_keys_values, (h,), static=(i,))
                h = views.map(_attended, (h,), (*kv, keep), static=(i,), into=h)
            return views.map(_refined, (h, pred))  # (pred, its activated pose)

        zero = jnp.zeros((b, s, POSE_DIM), jnp.promote_types(self.empty_pose_tokens.dtype, cam_tokens_bsc.dtype))
        return views.iterate(iteration, zero, iterations)

    def _modulated(self, tokens, inp):
        shift, scale, gate = jnp.split(self.poseLN_modulation["1"](jax.nn.silu(self.embed_pose(inp))), 3, -1)
        return gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens


VIEWS_PER_STEP = 1024  # from this many views on, the camera head runs its per-view parts in steps of it


# by_steps' per-view steps, fn(head, *args): functions of the module, so a jitted step compiles once
def _modulated(head, cam_tokens, pred, first):
    empty = jnp.broadcast_to(head.empty_pose_tokens[...], pred.shape)
    return head._modulated(head.token_norm(cam_tokens), jnp.where(first, empty, jax.lax.stop_gradient(pred)))


def _keys_values(head, h, i):
    blk = head.trunk[i]
    return blk.attn.heads(blk.norm1(h))[1:]


def _attended(head, h, k, v, keep, i):
    """Trunk block i for these views, attending across the keys and values of every view."""
    blk = head.trunk[i]
    attn = blk.attn
    q = attn.heads(blk.norm1(h))[0]
    o = attention.sdpa(q, k, v, scale=1.0 / math.sqrt(q.shape[-1]), dtype=attn.dtype, key_mask=keep,
                       impl="chunked")
    return blk.finish(h, attn.proj(o.reshape(h.shape)))


def _refined(head, h, pred):
    cfg = head.cfg
    pred = pred + head.pose_branch(head.trunk_norm(h))
    return pred, activate_pose(pred, cfg.trans_act, cfg.quat_act, cfg.fl_act)


class InMemory:
    """by_steps in one program: each pass a `lax.map` over [b, VIEWS_PER_STEP] slices of the views (the
    last one zero-padded: each view is computed on its own, so padding changes no real view)."""

    def __init__(self, head):
        self.head = head

    def map(self, fn, blocked, whole=(), static=(), into=None):
        n = blocked[0].shape[1]
        out = jax.lax.map(lambda xs: fn(self.head, *xs, *whole, *static),
                          tuple(attention.blocks(x, VIEWS_PER_STEP) for x in blocked))
        return jax.tree.map(lambda o: attention.unblocks(o, n), out)

    def map_whole(self, fn, blocked, static=()):
        return self.map(fn, blocked, static=static)

    def keys_mask(self, keep):
        return keep

    def iterate(self, iteration, pred, iterations: int):
        _, outs = jax.lax.scan(lambda p, i: iteration(p, i == 0), pred, jnp.arange(iterations))
        return list(outs)
