"""FastWeightAttention: VGG-T³'s test-time-training layer in place of a global softmax attention."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from vggt3_jax import parallel
from vggt3_jax.config import AggregatorConfig, MixerConfig
from vggt3_jax.config.options import MixArgs
from vggt3_jax.nn.layers import Precision, linear
from vggt3_jax.ops import ttt
from vggt3_jax.ops.conv import conv_general_dilated
from vggt3_jax.ops.rope import rope_2d


class FastWeightBuffer(nnx.Variable):
    """Initial fast weights: fixed buffers (in the checkpoint, never trained)."""


class ShortConv(nnx.Module):
    """Depthwise k×k conv over one view's patch grid (the official `short_conv_qkv.2`)."""

    def __init__(self, dim: int, k: int, prec: Precision, rngs):
        bound = 1.0 / math.sqrt(k * k)  # PyTorch's default (kaiming-uniform, a=√5) for a depthwise conv
        self.conv = nnx.Conv(dim, dim, (k, k), padding=((k // 2, k // 2),) * 2, feature_group_count=dim,
                             use_bias=False, dtype=prec.dtype, param_dtype=prec.param_dtype,
                             kernel_init=_uniform(bound), rngs=rngs, conv_general_dilated=conv_general_dilated)

    def __call__(self, v_bspc, grid):
        """Conv on the patch tokens of each view; camera/register tokens pass through unchanged."""
        _, hp, wp, ps = grid
        b, s, p, c = v_bspc.shape
        patches = v_bspc[:, :, ps:].reshape(b * s, hp, wp, c)
        patches = self.conv(patches).reshape(b, s, hp * wp, c).astype(v_bspc.dtype)
        return jnp.concatenate([v_bspc[:, :, :ps], patches], axis=2)


def _uniform(bound):
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def inv_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))


class FastWeightAttention(nnx.Module):
    def __init__(self, agg: AggregatorConfig, mixer: MixerConfig, prec: Precision, rngs):
        c, h = agg.embed_dim, agg.num_heads
        d, f = c // h, (c // h) * mixer.fast_mlp_ratio
        self.num_heads, self.cfg, self.rope_freq = h, mixer, agg.rope_freq
        normal = jax.random.normal
        self.w0 = FastWeightBuffer(normal(rngs.params(), (h, d, f), prec.param_dtype) * math.sqrt(2 / d))
        self.w1 = FastWeightBuffer(normal(rngs.params(), (h, f, d), prec.param_dtype) * math.sqrt(2 / f))
        self.w2 = FastWeightBuffer(normal(rngs.params(), (h, d, f), prec.param_dtype) * math.sqrt(2 / d))
        self.qkv = linear(c, 3 * c, prec, rngs, agg.qkv_bias)
        self.proj = linear(c, c, prec, rngs, agg.proj_bias)
        bound = 1.0 / math.sqrt(c)  # PyTorch's default Linear init, as the official layer's lr_fc
        self.lr_fc = nnx.Linear(c, 3 * h, dtype=prec.dtype, param_dtype=prec.param_dtype,
                                kernel_init=_uniform(bound), bias_init=_uniform(bound), rngs=rngs)
        if mixer.short_conv_size:
            self.short_conv_qkv = nnx.Dict({"2": ShortConv(c, mixer.short_conv_size, prec, rngs)})  # V only

    def project(self, x_bnd, pos_bn2, grid, token_mask=None):
        """-> q, k (SiLU, RoPE, L2), v (ShortConv, SiLU) [b, h, n, d] and per-token rates [b, h, n] (fp32),
        head-major as ops/ttt wants them.

        token_mask [b, n] (1 real, 0 padding) zeroes padded tokens' rates: they add exactly nothing to G.
        """
        b, n, c = x_bnd.shape
        h, s = self.num_heads, grid[0]
        qkv = self.qkv(x_bnd).reshape(b, n, 3, h, c // h)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        if self.cfg.short_conv_size:
            v = self.short_conv_qkv["2"](v.reshape(b, s, n // s, c), grid).reshape(b, n, h, c // h)
        dt = jnp.promote_types(x_bnd.dtype, jnp.float32)  # the fit runs in (at least) fp32
        q, k, v = (jax.nn.silu(t.astype(dt)) for t in (q, k, v))
        q, k = rope_2d(q, pos_bn2, self.rope_freq), rope_2d(k, pos_bn2, self.rope_freq)
        eps = self.cfg.l2_eps
        q = q / (jnp.linalg.norm(q, axis=-1, keepdims=True) + eps)
        k = k / (jnp.linalg.norm(k, axis=-1, keepdims=True) + eps)
        lr = jax.nn.softplus(self.lr_fc(x_bnd).astype(dt) + inv_softplus(self.cfg.base_lr))
        lr = lr.reshape(b, n, 3, h)  # columns j·H + h: (lrs h), lrs outer
        if token_mask is not None:
            lr = lr * token_mask[:, :, None, None].astype(lr.dtype)
        rates = ttt.Rates(*(jnp.swapaxes(lr[:, :, j], 1, 2) for j in range(3)))
        q, k, v = (jnp.swapaxes(t, 1, 2) for t in (q, k, v))
        return q, k, v, rates

    def initial_weights(self, b: int, dtype) -> ttt.FastWeights:
        return ttt.FastWeights(*(jnp.broadcast_to(w[...].astype(dtype), (b, *w.shape))
                                 for w in (self.w0, self.w1, self.w2)))

    def update_kw(self) -> dict:
        cfg = self.cfg
        return dict(scale=cfg.update_scale, ns_steps=cfg.ns_steps, ns_coeffs=cfg.ns_coeffs, ns_eps=cfg.ns_eps,
                    norm_eps=cfg.weight_norm_eps)

    def fit(self, grad_fn, b: int, dtype, steps: int, update=None) -> ttt.FastWeights:
        """The fitted fast weights from the initial ones; grad_fn(W) is G over all tokens (see ttt.fit)."""
        return ttt.fit(self.initial_weights(b, dtype), grad_fn, steps, update, **self.update_kw())

    def output(self, w: ttt.FastWeights, q_bhnd):
        b, h, n, d = q_bhnd.shape
        return self.proj(jnp.swapaxes(ttt.fast_apply(w, q_bhnd), 1, 2).reshape(b, n, h * d))

    def __call__(self, x_bnd, pos_bn2, mix: MixArgs):
        """-> (out, fast weights): fit on all tokens (unless mix.fast_weights are given, frozen), apply to q.

        On a mesh (mix.opts.layout) each device fits on its own views and the gradients are summed
        across devices before Newton–Schulz.
        """
        def local(x, pos, mask, frozen, reduce):
            q, k, v, rates = self.project(x, pos, _local_grid(mix.grid, x.shape[1]), mask)
            w = frozen if frozen is not None else self.fit(
                lambda w: reduce(ttt.inner_grad(w, k, v, rates)), x.shape[0], q.dtype, mix.opts.ttt_steps)
            return self.output(w, q), w

        return self._per_device(local, mix, x_bnd, pos_bn2, mix.fast_weights, out_tokens=True)

    def grad(self, x_bnd, pos_bn2, mix: MixArgs, w: ttt.FastWeights) -> ttt.FastWeights:
        """G of these tokens only (summed over devices on a mesh): one minibatch's share when streaming."""
        def local(x, pos, mask, w, reduce):
            _, k, v, rates = self.project(x, pos, _local_grid(mix.grid, x.shape[1]), mask)
            return None, reduce(ttt.inner_grad(w, k, v, rates))

        return self._per_device(local, mix, x_bnd, pos_bn2, w, out_tokens=False)[1]

    def _per_device(self, local, mix: MixArgs, x, pos, w, out_tokens: bool):
        """local(x, pos, mask, w, reduce) -> (tokens | None, weights), on one device or per device of the
        mesh with the gradient reduce a psum over views."""
        layout = mix.opts.layout
        if layout is None:
            return local(x, pos, mix.token_mask, w, lambda g: g)
        mask = jnp.ones(x.shape[:2], jnp.float32) if mix.token_mask is None else mix.token_mask
        tok, fw = ("batch", "views", "embed"), parallel.FAST_WEIGHTS
        w_args = () if w is None else tuple(w)

        def fn(x, pos, m, *ws):
            out, w_out = local(x, pos, m, ttt.FastWeights(*ws) if ws else None, parallel.psum_views)
            return (out, *w_out) if out_tokens else tuple(w_out)

        res = layout.per_device(fn, (x, pos, mask, *w_args), (tok, tok[:2], tok[:2], *(fw,) * len(w_args)),
                                ((tok,) if out_tokens else ()) + (fw,) * 3)
        return (res[0], ttt.FastWeights(*res[1:])) if out_tokens else (None, ttt.FastWeights(*res))


def _local_grid(grid, n_local: int):
    """The (s, h, w, patch_start) grid of a device's own views, from its token count."""
    _, hp, wp, ps = grid
    return (n_local // (hp * wp + ps), hp, wp, ps)
