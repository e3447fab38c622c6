"""VGGT's BaseTrackerPredictor: iterative track refinement with a time/space EfficientUpdateFormer.

Module and parameter names mirror the official tree (`virual_tracks` is the official spelling), so
`track_head.tracker.*` checkpoint keys map by path. Tokens are [b, n, s, d]: b batch, n tracks
(+ virtual tracks), s views, d channels.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from vggt3_jax.config import TrackHeadConfig
from vggt3_jax.nn.layers import Mlp, Precision, layer_norm, linear
from vggt3_jax.ops import tracking
from vggt3_jax.ops.attention import sdpa


class MultiheadAttention(nnx.Module):
    """torch.nn.MultiheadAttention (batch_first, packed in-projection kept in PyTorch's layout)."""

    def __init__(self, dim: int, heads: int, prec: Precision, rngs: nnx.Rngs):
        init = nnx.initializers.xavier_uniform()
        self.in_proj_weight = nnx.Param(init(rngs.params(), (3 * dim, dim), prec.param_dtype))
        self.in_proj_bias = nnx.Param(jnp.zeros((3 * dim,), prec.param_dtype))
        self.out_proj = linear(dim, dim, prec, rngs)
        self.heads = heads

    def __call__(self, x_bnd, ctx_bmd, key_mask=None):
        w, bias = self.in_proj_weight[...], self.in_proj_bias[...]
        d = x_bnd.shape[-1]
        q = x_bnd @ w[:d].T + bias[:d]
        k = ctx_bmd @ w[d : 2 * d].T + bias[d : 2 * d]
        v = ctx_bmd @ w[2 * d :].T + bias[2 * d :]
        split = lambda t: t.reshape(*t.shape[:-1], self.heads, d // self.heads)  # noqa: E731
        o = sdpa(split(q), split(k), split(v), key_mask=key_mask)
        return self.out_proj(o.reshape(x_bnd.shape))


class AttnBlock(nnx.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float, prec: Precision, rngs: nnx.Rngs):
        self.norm1 = layer_norm(dim, 1e-5, prec, rngs)
        self.norm2 = layer_norm(dim, 1e-5, prec, rngs)
        self.attn = MultiheadAttention(dim, heads, prec, rngs)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim, prec, rngs)

    def __call__(self, x, key_mask=None):
        x = self.norm1(x)  # official quirk: the residual starts from the normalised tokens
        x = x + self.attn(x, x, key_mask)
        return x + self.mlp(self.norm2(x))


class CrossAttnBlock(nnx.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float, prec: Precision, rngs: nnx.Rngs):
        self.norm1 = layer_norm(dim, 1e-5, prec, rngs)
        self.norm_context = layer_norm(dim, 1e-5, prec, rngs)
        self.norm2 = layer_norm(dim, 1e-5, prec, rngs)
        self.cross_attn = MultiheadAttention(dim, heads, prec, rngs)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim, prec, rngs)

    def __call__(self, x, ctx):
        x = self.norm1(x)
        x = x + self.cross_attn(x, self.norm_context(ctx))
        return x + self.mlp(self.norm2(x))


class EfficientUpdateFormer(nnx.Module):
    """Attention over time (each track across views) and space (tracks <-> virtual tracks per view)."""

    def __init__(self, cfg: TrackHeadConfig, din: int, dout: int, prec: Precision, rngs: nnx.Rngs):
        hid, heads, r = cfg.hidden_size, cfg.num_heads, cfg.mlp_ratio
        self.input_norm = layer_norm(din, 1e-5, prec, rngs)
        self.input_transform = linear(din, hid, prec, rngs)
        self.output_norm = layer_norm(hid, 1e-5, prec, rngs)
        self.flow_head = linear(hid, dout, prec, rngs)
        self.virual_tracks = nnx.Param(jax.random.normal(rngs.params(), (1, cfg.num_virtual_tracks, 1, hid),
                                                         prec.param_dtype))
        blocks = lambda cls: nnx.List([cls(hid, heads, r, prec, rngs) for _ in range(cfg.depth)])  # noqa: E731
        self.time_blocks = blocks(AttnBlock)
        self.space_virtual_blocks = blocks(AttnBlock)
        self.space_point2virtual_blocks = blocks(CrossAttnBlock)
        self.space_virtual2point_blocks = blocks(CrossAttnBlock)

    def __call__(self, x_bnsd, view_mask=None):
        """x [b, n, s, din], view_mask [b, s] (0 = padded view: no track attends to it) -> [b, n, s, dout]."""
        tokens = self.input_transform(self.input_norm(x_bnsd))
        init = tokens
        b, n, s, d = tokens.shape
        virtual = jnp.broadcast_to(self.virual_tracks[...].astype(tokens.dtype), (b, self.virual_tracks.shape[1], s, d))
        tokens = jnp.concatenate([tokens, virtual], axis=1)
        m = tokens.shape[1]
        time_mask = None if view_mask is None else jnp.repeat(view_mask, m, axis=0)  # [(b m), s]
        for i, time_block in enumerate(self.time_blocks):  # one space block after every time block
            tokens = time_block(tokens.reshape(b * m, s, d), time_mask).reshape(b, m, s, d)
            space = tokens.transpose(0, 2, 1, 3).reshape(b * s, m, d)
            point, virt = space[:, :n], space[:, n:]
            virt = self.space_virtual2point_blocks[i](virt, point)
            virt = self.space_virtual_blocks[i](virt)
            point = self.space_point2virtual_blocks[i](point, virt)
            tokens = jnp.concatenate([point, virt], axis=1).reshape(b, s, m, d).transpose(0, 2, 1, 3)
        return self.flow_head(self.output_norm(tokens[:, :n] + init))


class GroupNorm1(nnx.Module):
    """torch.nn.GroupNorm(1, C) on [.., C] tokens: each token normalised over its channels."""

    def __init__(self, dim: int, prec: Precision):
        self.weight = nnx.Param(jnp.ones((dim,), prec.param_dtype))
        self.bias = nnx.Param(jnp.zeros((dim,), prec.param_dtype))

    def __call__(self, x):
        mean = x.mean(-1, keepdims=True)
        var = ((x - mean) ** 2).mean(-1, keepdims=True)
        return (x - mean) / jnp.sqrt(var + 1e-5) * self.weight[...] + self.bias[...]


class BaseTrackerPredictor(nnx.Module):
    def __init__(self, cfg: TrackHeadConfig, prec: Precision, rngs: nnx.Rngs):
        c, r = cfg.features, cfg.corr_radius
        self.cfg = cfg
        self.tdim = 3 * c + 4  # [flow embedding + flow/max_scale ×2, correlation, track feature]
        self.corr_mlp = Mlp(cfg.corr_levels * (2 * r + 1) ** 2, cfg.hidden_size, c, prec, rngs)
        self.query_ref_token = nnx.Param(jax.random.normal(rngs.params(), (1, 2, self.tdim), prec.param_dtype))
        self.updateformer = EfficientUpdateFormer(cfg, self.tdim, c + 2, prec, rngs)
        self.fmap_norm = layer_norm(c, 1e-5, prec, rngs)
        self.ffeat_norm = GroupNorm1(c, prec)
        self.ffeat_updater = nnx.Dict({"0": linear(c, c, prec, rngs)})  # "1" is the GELU
        self.vis_predictor = nnx.Dict({"0": linear(c, 1, prec, rngs)})
        if cfg.predict_conf:
            self.conf_predictor = nnx.Dict({"0": linear(c, 1, prec, rngs)})

    def __call__(self, query_bn2, fmaps_bshwc, iters: int, view_mask=None):
        """Queries [b, n, 2] (pixels of view 0), feature maps [b, s, h, w, C] at 1/stride of the image
        -> (tracks per iteration [b, s, n, 2] in image pixels, vis [b, s, n], conf [b, s, n] or None)."""
        cfg = self.cfg
        fmaps = self.fmap_norm(fmaps_bshwc)
        b, s, h, w, c = fmaps.shape
        query = query_bn2 / float(cfg.stride)
        coords = jnp.broadcast_to(query[:, None], (b, s, *query.shape[1:]))
        feats = jax.vmap(lambda f, q: tracking.bilinear_sample(f, q, "border"))(fmaps[:, 0], query)
        feats = jnp.broadcast_to(feats[:, None], (b, s, *feats.shape[1:]))  # [b, s, n, C]
        levels = tracking.pyramid(fmaps, cfg.corr_levels)
        pos = jax.vmap(lambda q: tracking.query_pos_embed(q, h, w, self.tdim, cfg.pos_embed_float32))(query)
        ref = self.query_ref_token[...]
        ref = jnp.concatenate([ref[:, :1], jnp.broadcast_to(ref[:, 1:], (1, s - 1, self.tdim))], axis=1)

        def step(carry, _):
            coords, feats = carry
            coords = jax.lax.stop_gradient(coords)
            x = self._inputs(feats, coords, levels) + pos[:, :, None] + ref[:, None].astype(pos.dtype)
            delta = self.updateformer(x, view_mask).transpose(0, 2, 1, 3)  # [b, s, n, C + 2]
            upd = self.ffeat_updater["0"](self.ffeat_norm(delta[..., 2:]))
            feats = feats + jax.nn.gelu(upd, approximate=False)
            coords = (coords + delta[..., :2]).at[:, 0].set(query)  # view 0 stays at the query
            return (coords, feats), coords * cfg.stride

        # one traced iteration run `iters` times (the weights are read-only closures): compiles once
        (coords, feats), preds_i = jax.lax.scan(step, (coords, feats), length=iters)
        preds = list(preds_i)
        vis = jax.nn.sigmoid(self.vis_predictor["0"](feats)[..., 0])
        conf = jax.nn.sigmoid(self.conf_predictor["0"](feats)[..., 0]) if cfg.predict_conf else None
        return preds, vis, conf

    def _inputs(self, feats_bsnc, coords_bsn2, levels):
        """The update transformer's input [b, n, s, 3C + 4]: flow embedding, correlations, track features."""
        cfg = self.cfg
        corr = jnp.concatenate([
            jax.vmap(jax.vmap(lambda f, m, xy, k=k: tracking.corr_sample(f, m, xy / 2**k, cfg.corr_radius)))(
                feats_bsnc, lvl, coords_bsn2) for k, lvl in enumerate(levels)], axis=-1)
        corr = self.corr_mlp(corr.transpose(0, 2, 1, 3))  # [b, n, s, C]
        flows = (coords_bsn2 - coords_bsn2[:, :1]).transpose(0, 2, 1, 3)  # [b, n, s, 2]
        emb = tracking.flow_embedding(flows.reshape(-1, 2), cfg.features // 2).reshape(*flows.shape[:3], -1)
        emb = jnp.concatenate([emb, flows / cfg.max_scale, flows / cfg.max_scale], axis=-1)
        return jnp.concatenate([emb, corr, feats_bsnc.transpose(0, 2, 1, 3)], axis=-1)
