"""FastWeightAttention: VGG-T³'s test-time-training layer in place of a global softmax attention."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from .. import parallel
from ..config import AggregatorConfig, MixerConfig
from ..ops import ttt
from ..ops.rope import rope_2d
from .layers import Precision, linear


class FastWeightBuffer(nnx.Variable):
    """Initial fast weights: fixed buffers (in the checkpoint, never trained)."""


class ShortConv(nnx.Module):
    """Depthwise k×k conv over one view's patch grid (the official `short_conv_qkv.2`)."""

    def __init__(self, dim: int, k: int, prec: Precision, rngs):
        bound = 1.0 / math.sqrt(k * k)  # PyTorch's default (kaiming-uniform, a=√5) for a depthwise conv
        self.conv = nnx.Conv(dim, dim, (k, k), padding=((k // 2, k // 2),) * 2, feature_group_count=dim,
                             use_bias=False, dtype=prec.dtype, param_dtype=prec.param_dtype,
                             kernel_init=_uniform(bound), rngs=rngs)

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

    def project(self, x_bnd, pos_bn2, grid):
        """-> q, k (SiLU, RoPE, L2), v (ShortConv, SiLU) [b, n, h, d] and per-token rates [b, n, h] (fp32)."""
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
        return q, k, v, ttt.Rates(lr[:, :, 0], lr[:, :, 1], lr[:, :, 2])

    def initial_weights(self, b: int, dtype) -> ttt.FastWeights:
        return ttt.FastWeights(*(jnp.broadcast_to(w[...].astype(dtype), (b, *w.shape))
                                 for w in (self.w0, self.w1, self.w2)))

    def update_kw(self) -> dict:
        cfg = self.cfg
        return dict(scale=cfg.update_scale, ns_steps=cfg.ns_steps, ns_coeffs=cfg.ns_coeffs, ns_eps=cfg.ns_eps,
                    norm_eps=cfg.weight_norm_eps)

    def output(self, w: ttt.FastWeights, q_bnhd):
        b, n, h, d = q_bnhd.shape
        return self.proj(ttt.fast_apply(w, q_bnhd).reshape(b, n, h * d))

    def __call__(self, x_bnd, pos_bn2, *, grid, ttt_steps: int = 1, token_mask=None, fast_weights=None,
                 grad_reduce=None, return_weights: bool = False):
        """Fit the fast weights on all tokens (unless `fast_weights` are given, frozen) and apply them to q.

        token_mask [b, n] (1 real, 0 padding) zeroes padded tokens' rates: they add exactly nothing to G.
        Under an active mesh (vggt3_jax.parallel) each device fits on its own views and the gradients
        are summed across devices before Newton–Schulz.
        """
        if parallel.current() is not None and grad_reduce is None:
            out, w = self._sharded(x_bnd, pos_bn2, grid, ttt_steps, token_mask, fast_weights)
        else:
            out, w = self.local(x_bnd, pos_bn2, grid, ttt_steps, token_mask, fast_weights, grad_reduce)
        return (out, w) if return_weights else out

    def local(self, x_bnd, pos_bn2, grid, ttt_steps, token_mask=None, fast_weights=None, grad_reduce=None):
        q, k, v, rates = self.project(x_bnd, pos_bn2, grid)
        if token_mask is not None:
            rates = ttt.Rates(*(r * token_mask[..., None].astype(r.dtype) for r in rates))
        if fast_weights is None:
            w0 = self.initial_weights(x_bnd.shape[0], q.dtype)
            fast_weights = ttt.fit(w0, k, v, rates, ttt_steps, grad_reduce, **self.update_kw())
        return self.output(fast_weights, q), fast_weights

    def _sharded(self, x_bnd, pos_bn2, grid, ttt_steps, token_mask, fast_weights):
        ctx = parallel.current()
        if grid[0] % ctx.views:
            raise ValueError(f"{grid[0]} views do not split over {ctx.views} devices (pad them first)")
        local_grid = (grid[0] // ctx.views, *grid[1:])
        mask = jnp.ones(x_bnd.shape[:2], x_bnd.dtype) if token_mask is None else token_mask
        tok, w_names = ("batch", "views", None), ("batch", None, None, None)
        frozen = () if fast_weights is None else tuple(fast_weights)

        def fn(mod, x, pos, m, *fw):
            out, w = mod.local(x, pos, local_grid, ttt_steps, m, ttt.FastWeights(*fw) if fw else None,
                               parallel.psum_views)
            return (out, *w)

        out, *w = parallel.shard_module_call(self, fn, (x_bnd, pos_bn2, mask, *frozen),
                                             (tok, tok, ("batch", "views"), *(w_names,) * len(frozen)),
                                             (tok, w_names, w_names, w_names))
        return out, ttt.FastWeights(*w)
