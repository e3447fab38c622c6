"""Softmax attention (VGGT's global and frame mixer) and the entropy-scaled variant."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def entropy_scale(num_tokens, ref_tokens: int):
    """λ'/λ = max(1, log_{N_T} N): keeps attention entropy from growing with the token count N.

    `num_tokens` may be an int or an array (the real tokens of each sequence when views are padded).
    """
    if isinstance(num_tokens, int):
        return max(1.0, math.log(num_tokens) / math.log(ref_tokens))
    return jnp.maximum(1.0, jnp.log(num_tokens) / math.log(ref_tokens))


def sdpa(q_bnhk, k_bnhk, v_bnhk, *, scale: float | None = None, dtype=None, key_mask=None):
    """softmax(q kᵀ·scale) v over the token axis n; scale defaults to 1/sqrt(k).

    `dtype` (e.g. bfloat16) casts the operands, as PyTorch autocast does for SDPA. `key_mask` [b, m]
    (True = attend) excludes padded keys exactly.
    """
    if dtype is not None:
        q_bnhk, k_bnhk, v_bnhk = (t.astype(dtype) for t in (q_bnhk, k_bnhk, v_bnhk))
    if scale is None:
        scale = 1.0 / math.sqrt(q_bnhk.shape[-1])
    if q_bnhk.dtype == jnp.float64:  # jax.nn's softmax runs in float32; keep float64 parity runs exact
        return attention_reference(q_bnhk, k_bnhk, v_bnhk, scale=scale, key_mask=key_mask)
    mask = None if key_mask is None else key_mask.astype(bool)[:, None, None, :]
    return jax.nn.dot_product_attention(q_bnhk, k_bnhk, v_bnhk, scale=scale, mask=mask)


def attention_reference(q_bnhk, k_bnhk, v_bnhk, *, scale: float, key_mask=None):
    """Plain einsum attention (float64 runs and tests)."""
    logits = jnp.einsum("bnhk,bmhk->bhnm", q_bnhk, k_bnhk) * scale
    if key_mask is not None:
        logits = jnp.where(key_mask.astype(bool)[:, None, None, :], logits, -jnp.inf)
    return jnp.einsum("bhnm,bmhk->bnhk", jax.nn.softmax(logits, axis=-1), v_bnhk)
