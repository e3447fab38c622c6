"""Softmax attention (VGGT's global and frame mixer) and the entropy-scaled variant."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from vggt3_jax.ops import target


def entropy_scale(num_tokens, ref_tokens: int):
    """λ'/λ = max(1, log_{N_T} N): keeps attention entropy from growing with the token count N.

    `num_tokens` may be an int or an array (the real tokens of each sequence when views are padded).
    """
    if isinstance(num_tokens, int):
        return max(1.0, math.log(num_tokens) / math.log(ref_tokens))
    return jnp.maximum(1.0, jnp.log(num_tokens) / math.log(ref_tokens))


# Below this many keys the per-head loop gains nothing on XLA:CPU (64 × 26 tokens: 0.97× the library's
# time; 8 × 261: 0.53×; 2 × 930: 0.25×) and costs ~20 % more compile time (the tiny test models).
PER_HEAD_MIN_KEYS = 128


def sdpa(q_bnhk, k_bnhk, v_bnhk, *, scale: float | None = None, dtype=None, key_mask=None, impl: str = "auto"):
    """softmax(q kᵀ·scale) v over the token axis n; scale defaults to 1/sqrt(k).

    `dtype` (e.g. bfloat16) casts the operands, as PyTorch autocast does for SDPA. `key_mask` [b, m]
    (True = attend) excludes padded keys exactly. `impl`: "library" is `jax.nn.dot_product_attention`
    (the backend may pick a fused kernel: cuDNN on GPU); "per_head" loops over heads (fast on XLA:CPU,
    where the library call is 3× slower); "auto" takes per_head from PER_HEAD_MIN_KEYS keys on when every
    platform the program is traced for is CPU (`ops.target`: an exported accelerator program never
    holds the loop), the library elsewhere. All compute the same function (float64 exactly: the library
    path then runs the einsum reference, as the library's softmax is float32).
    """
    if dtype is not None:
        q_bnhk, k_bnhk, v_bnhk = (t.astype(dtype) for t in (q_bnhk, k_bnhk, v_bnhk))
    if scale is None:
        scale = 1.0 / math.sqrt(q_bnhk.shape[-1])
    if impl == "auto":
        big = k_bnhk.shape[1] >= PER_HEAD_MIN_KEYS
        impl = "per_head" if target.cpu_only() and big else "library"
    if impl == "per_head":
        return attention_per_head(q_bnhk, k_bnhk, v_bnhk, scale=scale, key_mask=key_mask)
    if impl != "library":
        raise ValueError(f"attention impl {impl!r}: expected auto, library or per_head")
    if q_bnhk.dtype == jnp.float64:  # the library's softmax runs in float32; keep float64 runs exact
        return attention_reference(q_bnhk, k_bnhk, v_bnhk, scale=scale, key_mask=key_mask)
    mask = None if key_mask is None else key_mask.astype(bool)[:, None, None, :]
    return jax.nn.dot_product_attention(q_bnhk, k_bnhk, v_bnhk, scale=scale, mask=mask)


def attention_per_head(q_bnhk, k_bnhk, v_bnhk, *, scale: float, key_mask=None):
    """One head at a time (`lax.map`), batched over b; logits and softmax in at least float32.

    On XLA:CPU this runs 2–3.5× faster than one batched einsum or the library call at VGGT's shapes
    (benchmarks/vs_pytorch.py): each head's [n, m] logits stay in cache between the two matmuls and the
    softmax, and the softmax is normalised after the second matmul ([n, k] divides instead of [n, m]).
    Heads are never sharded (parallel.RULES), so the loop runs over a replicated axis.
    """
    acc = jnp.promote_types(q_bnhk.dtype, jnp.float32)
    keep = None if key_mask is None else key_mask.astype(bool)[:, None, :]  # [b, 1, m]

    def head(qkv):
        q, k, v = qkv  # [b, n, k] each
        logits = jnp.einsum("bnk,bmk->bnm", q, k, preferred_element_type=acc) * scale
        if keep is not None:  # a finite floor: a row with no real key averages instead of NaN
            logits = jnp.where(keep, logits, jnp.finfo(acc).min)
        p = jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True))
        o = jnp.einsum("bnm,bmk->bnk", p.astype(v.dtype), v, preferred_element_type=acc)
        return (o / jnp.sum(p, axis=-1, keepdims=True)).astype(v.dtype)

    out_hbnk = jax.lax.map(head, tuple(jnp.moveaxis(t, 2, 0) for t in (q_bnhk, k_bnhk, v_bnhk)))
    return jnp.moveaxis(out_hbnk, 0, 2)


def attention_reference(q_bnhk, k_bnhk, v_bnhk, *, scale: float, key_mask=None):
    """Plain einsum attention (tests)."""
    logits = jnp.einsum("bnhk,bmhk->bhnm", q_bnhk, k_bnhk) * scale
    if key_mask is not None:
        logits = jnp.where(key_mask.astype(bool)[:, None, None, :], logits, -jnp.inf)
    return jnp.einsum("bhnm,bmhk->bnhk", jax.nn.softmax(logits, axis=-1), v_bnhk)
