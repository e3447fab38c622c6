"""The track head's math: bilinear sampling, the correlation pyramid, and its two embeddings.

Coordinates are pixels (x, y) of the map they index, sampled as `grid_sample(align_corners=True)`:
x = 0 is the centre of the first column, W-1 of the last. Feature maps are channels-last [.., H, W, C].
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


def bilinear_sample(fmap_hwc, xy_n2, padding: str = "zeros"):
    """fmap [H, W, C] at points [n, 2] -> [n, C]; "zeros" reads 0 outside, "border" clamps the points."""
    h, w = fmap_hwc.shape[:2]
    x, y = xy_n2[:, 0], xy_n2[:, 1]
    if padding == "border":
        x, y = jnp.clip(x, 0, w - 1), jnp.clip(y, 0, h - 1)
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    out = 0
    for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        out = out + wgt * _pixels(fmap_hwc, (x0 + dx).astype(jnp.int32), (y0 + dy).astype(jnp.int32))
    return out


def _pixels(fmap_hwc, xi, yi):
    """fmap at integer pixels (any shape), 0 outside the map."""
    h, w = fmap_hwc.shape[:2]
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    v = fmap_hwc[jnp.clip(yi, 0, h - 1), jnp.clip(xi, 0, w - 1)]
    return jnp.where(inside[..., None], v, 0)


def avg_pool2(fmap_hwc):
    """2×2 average pooling, stride 2, odd edges dropped (PyTorch avg_pool2d(2))."""
    h, w, c = fmap_hwc.shape[-3:]
    x = fmap_hwc[..., : h // 2 * 2, : w // 2 * 2, :]
    return x.reshape(*x.shape[:-3], h // 2, 2, w // 2, 2, c).mean(axis=(-4, -2))


def pyramid(fmap_hwc, levels: int) -> list:
    out = [fmap_hwc]
    for _ in range(levels - 1):
        out.append(avg_pool2(out[-1]))
    return out


def corr_sample(feat_nc, fmap_hwc, xy_n2, radius: int):
    """Correlation of each track's feature with the map, bilinearly sampled on a (2r+1)² grid of
    integer offsets around its point -> [n, (2r+1)²], offset (a, b) at index a·(2r+1)+b, a along x.

    Equal to sampling the full correlation volume (feat·fmap)/sqrt(C) (the official CorrBlock), but
    only the (2r+2)² pixels each window touches are correlated: all offsets share one fractional part.
    """
    c = fmap_hwc.shape[-1]
    x, y = xy_n2[:, 0], xy_n2[:, 1]
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = (x - x0)[:, None, None], (y - y0)[:, None, None]
    k = jnp.arange(-radius, radius + 2)
    xi = (x0[:, None] + k).astype(jnp.int32)  # [n, 2r+2]
    yi = (y0[:, None] + k).astype(jnp.int32)
    win = _pixels(fmap_hwc, xi[:, :, None], yi[:, None, :])  # [n, a (x), b (y), C]
    corr = jnp.einsum("nc,nabc->nab", feat_nc, win) / math.sqrt(c)
    out = ((1 - fx) * (1 - fy) * corr[:, :-1, :-1] + fx * (1 - fy) * corr[:, 1:, :-1]
           + (1 - fx) * fy * corr[:, :-1, 1:] + fx * fy * corr[:, 1:, 1:])
    return out.reshape(out.shape[0], -1)


def flow_embedding(flows_n2, dim: int, round_float32: bool = True):
    """Interleaved sin/cos of x and of y with linear frequencies arange(0, dim, 2)·1000/dim -> [n, 2·dim].

    The official code writes these into float32 buffers even in a float64 run (round_float32 keeps that).
    """
    freq = np.arange(0, dim, 2, dtype=np.float32) * np.float32(1000.0 / dim)
    parts = []
    for i in range(2):
        arg = flows_n2[:, i : i + 1] * jnp.asarray(freq, flows_n2.dtype)
        pe = jnp.stack([jnp.sin(arg), jnp.cos(arg)], axis=-1).reshape(arg.shape[0], dim)
        parts.append(pe.astype(jnp.float32).astype(flows_n2.dtype) if round_float32 else pe)
    return jnp.concatenate(parts, axis=-1)


def sincos_table(dim: int, h: int, w: int) -> np.ndarray:
    """The tracker's 2-D sincos position table [h, w, dim] (float64): the first dim/2 channels encode x
    (the column), the rest y; each half is [sin, cos] of pos·10000^(-2i/(dim/2))."""
    def one(d, pos):
        omega = 1.0 / 10000 ** (np.arange(d // 2, dtype=np.float64) / (d / 2.0))
        out = pos.reshape(-1, 1) * omega
        return np.concatenate([np.sin(out), np.cos(out)], axis=1)

    ys, xs = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    return np.concatenate([one(dim // 2, xs), one(dim // 2, ys)], axis=1).reshape(h, w, dim)


def sample_float32_like_torch(table_hwc: np.ndarray, xy_n2):
    """`bilinear_sample(..., "border")` of a float32 table as PyTorch's CPU grid_sample computes it:
    coordinates rounded to float32, normalised and unnormalised in float32, corners accumulated with
    fused multiply-adds. The official tracker samples its position table this way even in a float64
    run, so a float64 port must too to agree to 1e-8 (the refinement loop amplifies a 1-ulp change).
    The FMAs are exact products in float64 rounded once to float32 (double rounding: ~2⁻²⁹ per op).
    """
    f32, f64 = jnp.float32, jnp.float64
    h, w, _ = table_hwc.shape
    xy = xy_n2.astype(f32)
    scale = jnp.asarray([2 / max(w - 1, 1), 2 / max(h - 1, 1)], f32)
    bar = jax.lax.optimization_barrier  # keeps XLA from contracting these float32 steps into FMAs
    xy = bar(xy * scale) - jnp.float32(1)
    half = jnp.asarray([np.float32(w - 1) / np.float32(2), np.float32(h - 1) / np.float32(2)], f32)
    xy = (xy + jnp.float32(1)) * half
    x = jnp.clip(xy[:, 0], 0, w - 1)
    y = jnp.clip(xy[:, 1], 0, h - 1)
    x0, y0 = jnp.floor(x), jnp.floor(y)
    we, ns = x - x0, y - y0
    e, s = 1 - we, 1 - ns
    table = jnp.asarray(table_hwc.astype(np.float32))
    xi, yi = x0.astype(jnp.int32), y0.astype(jnp.int32)
    corners = ((0, 0, s * e), (1, 0, s * we), (0, 1, ns * e), (1, 1, ns * we))
    acc = None
    for dx, dy, wgt in corners:
        v = _pixels(table, xi + dx, yi + dy)
        term = v.astype(f64) * wgt[:, None].astype(f64)
        acc = term.astype(f32) if acc is None else (term + acc.astype(f64)).astype(f32)
    return acc


def query_pos_embed(query_xy_n2, h: int, w: int, dim: int, float32_quirk: bool):
    """The tracker's position embedding at the frame-0 query points -> [n, dim] in the points' dtype."""
    table = sincos_table(dim, h, w)
    if float32_quirk and query_xy_n2.dtype == jnp.float64:
        return sample_float32_like_torch(table, query_xy_n2).astype(jnp.float64)
    src = table.astype(np.float32) if float32_quirk else table
    return bilinear_sample(jnp.asarray(src, query_xy_n2.dtype), query_xy_n2, "border")
