"""Resampling as the official code does it: align-corners bilinear and antialiased bicubic."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _align_corners_taps(n_in: int, n_out: int):
    """Source indices and weights of torch's bilinear, align_corners=True: src = dst·(in−1)/(out−1)."""
    scale = (n_in - 1) / (n_out - 1) if n_out > 1 else 0.0
    src = np.arange(n_out, dtype=np.float64) * scale
    i0 = np.minimum(np.floor(src).astype(np.int32), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, (src - i0)


def resize_bilinear_align_corners(x_nhwc, out_hw: tuple[int, int]):
    """Bilinear resize of [..., h, w, c] to out_hw with align_corners=True (PyTorch semantics).

    jax.image.resize only offers half-pixel centres, which the DPT heads do not use.
    """
    h, w = x_nhwc.shape[-3:-1]
    ho, wo = out_hw
    y0, y1, ly = _align_corners_taps(h, ho)
    x0, x1, lx = _align_corners_taps(w, wo)
    ly = jnp.asarray(ly, x_nhwc.dtype)[:, None, None]
    lx = jnp.asarray(lx, x_nhwc.dtype)[:, None]
    rows0, rows1 = x_nhwc[..., y0, :, :], x_nhwc[..., y1, :, :]

    def lerp_w(r):
        return (1 - lx) * r[..., x0, :] + lx * r[..., x1, :]

    return (1 - ly) * lerp_w(rows0) + ly * lerp_w(rows1)


def resize_bicubic_antialias(x_hwc, out_hw: tuple[int, int]):
    """Antialiased bicubic (Keys a=−0.5, half-pixel centres) as torch's interpolate(antialias=True).

    At least float32 (the official pos-embed interpolation runs in float32). float64 input stays
    float64: torch's float32 summation order cannot be reproduced, so float64 runs drop this island.
    """
    dt = jnp.promote_types(x_hwc.dtype, jnp.float32)
    out = jax.image.resize(x_hwc.astype(dt), (*out_hw, x_hwc.shape[-1]), "bicubic", antialias=True)
    return out.astype(x_hwc.dtype)
