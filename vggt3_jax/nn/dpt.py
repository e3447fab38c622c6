"""VGGT's DPT head (depth and point maps), with the official quirks kept for checkpoint parity."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vggt3_jax.config import DPTHeadConfig
from vggt3_jax.nn.layers import ConvTranspose, Precision, conv, layer_norm
from vggt3_jax.ops.activations import activate_head
from vggt3_jax.ops.posembed import uv_sincos_factors
from vggt3_jax.ops.resize import resize_bilinear_align_corners


class ResidualConvUnit(nnx.Module):
    def __init__(self, f: int, prec: Precision, rngs: nnx.Rngs):
        self.conv1 = conv(f, f, 3, prec, rngs, pad=1)
        self.conv2 = conv(f, f, 3, prec, rngs, pad=1)

    def __call__(self, x):
        # The official in-place ReLU overwrites x, so the skip connection adds relu(x), not x.
        r = jax.nn.relu(x)
        return self.conv2(jax.nn.relu(self.conv1(r))) + r


class FeatureFusionBlock(nnx.Module):
    def __init__(self, f: int, prec: Precision, rngs: nnx.Rngs, has_residual: bool = True):
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(f, prec, rngs)
        self.resConfUnit2 = ResidualConvUnit(f, prec, rngs)
        self.out_conv = conv(f, f, 1, prec, rngs)
        self.has_residual = has_residual

    def __call__(self, x, skip=None, size=None):
        if self.has_residual:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        size = size or (2 * x.shape[-3], 2 * x.shape[-2])
        return self.out_conv(resize_bilinear_align_corners(x, size))


class Scratch(nnx.Module):
    def __init__(self, cfg: DPTHeadConfig, prec: Precision, rngs: nnx.Rngs):
        f, oc = cfg.features, cfg.out_channels
        self.layer1_rn = conv(oc[0], f, 3, prec, rngs, pad=1, bias=False)
        self.layer2_rn = conv(oc[1], f, 3, prec, rngs, pad=1, bias=False)
        self.layer3_rn = conv(oc[2], f, 3, prec, rngs, pad=1, bias=False)
        self.layer4_rn = conv(oc[3], f, 3, prec, rngs, pad=1, bias=False)
        self.refinenet1 = FeatureFusionBlock(f, prec, rngs)
        self.refinenet2 = FeatureFusionBlock(f, prec, rngs)
        self.refinenet3 = FeatureFusionBlock(f, prec, rngs)
        self.refinenet4 = FeatureFusionBlock(f, prec, rngs, has_residual=False)
        if cfg.feature_only:  # the track head's extractor: features -> features, nothing after
            self.output_conv1 = conv(f, f, 3, prec, rngs, pad=1)
            return
        self.output_conv1 = conv(f, f // 2, 3, prec, rngs, pad=1)
        self.output_conv2 = nnx.Dict({"0": conv(f // 2, 32, 3, prec, rngs, pad=1),  # "1" is the ReLU
                                      "2": conv(32, cfg.output_dim, 1, prec, rngs)})

    def fuse(self, l1, l2, l3, l4):
        l1, l2, l3, l4 = self.layer1_rn(l1), self.layer2_rn(l2), self.layer3_rn(l3), self.layer4_rn(l4)
        out = self.refinenet4(l4, size=l3.shape[-3:-1])
        out = self.refinenet3(out, l3, size=l2.shape[-3:-1])
        out = self.refinenet2(out, l2, size=l1.shape[-3:-1])
        return self.output_conv1(self.refinenet1(out, l1))


class DPTHead(nnx.Module):
    def __init__(self, cfg: DPTHeadConfig, prec: Precision, rngs: nnx.Rngs):
        oc = cfg.out_channels
        self.cfg = cfg
        self.norm = layer_norm(cfg.dim_in, 1e-5, prec, rngs)  # one LayerNorm shared by all four levels
        self.projects = nnx.List([conv(cfg.dim_in, o, 1, prec, rngs) for o in oc])
        self.resize_layers = nnx.Dict({"0": ConvTranspose(oc[0], oc[0], 4, prec, rngs),
                                       "1": ConvTranspose(oc[1], oc[1], 2, prec, rngs),  # "2" is Identity
                                       "3": conv(oc[3], oc[3], 3, prec, rngs, stride=2, pad=1)})
        self.scratch = Scratch(cfg, prec, rngs)

    def _pos_embed(self, x_nhwc, aspect: float):
        if not self.cfg.pos_embed:
            return x_nhwc
        h, w, c = x_nhwc.shape[-3:]
        if self.cfg.pos_embed_float32:  # official VGGT: .float(), then the 0.1 scaling in float32
            scaled = lambda e: e.astype(np.float32) * np.float32(0.1)  # noqa: E731
        else:
            scaled = lambda e: e * 0.1  # noqa: E731
        # the [h, w, c] grid is broadcast in the graph from its per-column and per-row factors (the same
        # values elementwise): a constant of [h, w, c] would dominate an exported program's size
        eu, ev = (jnp.asarray(scaled(e), x_nhwc.dtype) for e in uv_sincos_factors(h, w, c, aspect))
        half = (h, w, c // 2)
        return x_nhwc + jnp.concatenate([jnp.broadcast_to(eu[None], half), jnp.broadcast_to(ev[:, None], half)], -1)

    def frames(self, layers_nqc: list, hw: tuple[int, int]):
        """Patch tokens of the four levels, each [n, h·w, C], for n frames -> (pred [n,H,W,d], conf [n,H,W]),
        or (feature_only) the feature maps [n, H/r, W/r, features] for down_ratio r."""
        H, W = hw
        ph, pw = H // self.cfg.patch_size, W // self.cfg.patch_size
        feats = []
        for k, x in enumerate(layers_nqc):
            x = self.norm(x).reshape(x.shape[0], ph, pw, -1)
            x = self._pos_embed(self.projects[k](x), W / H)
            if k != 2:
                x = self.resize_layers[str(k)](x)
            feats.append(x)
        r, p = self.cfg.down_ratio, self.cfg.patch_size
        out = resize_bilinear_align_corners(self.scratch.fuse(*feats), (int(ph * p / r), int(pw * p / r)))
        out = self._pos_embed(out, W / H)
        if self.cfg.feature_only:
            return out
        out = self.scratch.output_conv2["2"](jax.nn.relu(self.scratch.output_conv2["0"](out)))
        return activate_head(out, self.cfg.activation, self.cfg.conf_activation)

    def __call__(self, layers: dict, hw: tuple[int, int], patch_start_idx: int, frames_chunk: int = 8):
        """Aggregated layers {i: [b, s, P, 2C]} -> (pred [b, s, H, W, d], conf [b, s, H, W]), or the
        feature maps [b, s, H/r, W/r, features] of a feature_only head."""
        xs = [layers[i][:, :, patch_start_idx:] for i in self.cfg.intermediate_layer_idx]
        b, s = xs[0].shape[:2]
        flat = [x.reshape(b * s, *x.shape[2:]) for x in xs]
        # frames are independent: map over chunks of frames to bound activation memory
        outs = jax.lax.map(lambda t: self.frames([v[None] for v in t], hw),
                           flat, batch_size=min(frames_chunk, b * s))
        return jax.tree.map(lambda o: o[:, 0].reshape(b, s, *o.shape[2:]), outs)
