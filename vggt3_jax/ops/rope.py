"""VGGT's 2-D rotary position embedding and token positions."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def patch_positions(h: int, w: int, num_special: int) -> np.ndarray:
    """(y, x) positions of one frame's tokens, [num_special + h·w, 2] int32.

    Patches are row-major with a +1 offset; special tokens (camera, registers) sit at (0, 0), where
    the rotation is the identity. No frame index is encoded.
    """
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    pos = np.stack([yy.ravel(), xx.ravel()], axis=-1) + 1
    return np.concatenate([np.zeros((num_special, 2), np.int64), pos]).astype(np.int32)


def _rotate_half(x):
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([-x2, x1], axis=-1)


def _inv_freq(k: int, base: float) -> np.ndarray:
    """1/base^(2i/k) in float32 (numpy's powf: XLA's fast pow is off by an ulp, visible in float64 runs)."""
    e = np.arange(0, k, 2, dtype=np.float32) / np.float32(k)
    return (np.float32(1.0) / np.power(np.float32(base), e)).astype(np.float32)


def _rope_1d(x_bnhk, pos_bn, base: float):
    """Rotate-half (NeoX) RoPE on the last axis by integer positions pos_bn (broadcast over heads)."""
    k = x_bnhk.shape[-1]
    # The official code computes frequencies and angles in float32, then casts to the token dtype.
    inv_freq = _inv_freq(k, base)
    ang = (pos_bn.astype(jnp.float32)[..., None] * inv_freq).astype(x_bnhk.dtype)
    ang = jnp.concatenate([ang, ang], axis=-1)[..., None, :]  # [b, n, 1, k]
    return x_bnhk * jnp.cos(ang) + _rotate_half(x_bnhk) * jnp.sin(ang)


def rope_2d(x_bnhk, pos_bn2, base: float = 100.0):
    """2-D RoPE: the first half of the head dim is rotated by y, the second half by x.

    x_bnhk: [b, n, h, k] queries or keys; pos_bn2: [b, n, 2] integer (y, x) positions.
    """
    y, x = jnp.split(x_bnhk, 2, axis=-1)
    return jnp.concatenate([_rope_1d(y, pos_bn2[..., 0], base), _rope_1d(x, pos_bn2[..., 1], base)], axis=-1)
