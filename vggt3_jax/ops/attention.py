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
# From this many keys (on CPU) one head's [n, m] logits (256 MiB at 8192², float32) give way to [block,
# block] tiles with an online softmax: the camera head attends across all N views, and at N = 10,000 its
# logits would be 400 MiB per head (the streamed run's largest step by 10×); tiled, memory is flat in N.
CHUNKED_MIN_KEYS = 8192
CHUNK = 512


def sdpa(q_bnhk, k_bnhk, v_bnhk, *, scale: float | None = None, dtype=None, key_mask=None, impl: str = "auto"):
    """softmax(q kᵀ·scale) v over the token axis n; scale defaults to 1/sqrt(k).

    `dtype` (e.g. bfloat16) casts the operands, as PyTorch autocast does for SDPA. `key_mask` [b, m]
    (True = attend) excludes padded keys exactly. `impl`: "library" is `jax.nn.dot_product_attention`
    (the backend may pick a fused kernel: cuDNN on GPU); "per_head" loops over heads (fast on XLA:CPU,
    where the library call is 3× slower); "chunked" tiles queries and keys with an online softmax
    (memory flat in n and m); "auto" takes per_head from PER_HEAD_MIN_KEYS keys on, and chunked from
    CHUNKED_MIN_KEYS on, when every platform the program is traced for is CPU (`ops.target`: an
    exported accelerator program never holds the loops), the library elsewhere (whose fused kernels,
    cuDNN's on GPU, tile by themselves). All compute the same
    function (float64 exactly: the library path then runs the einsum reference, as the library's
    softmax is float32).
    """
    if dtype is not None:
        q_bnhk, k_bnhk, v_bnhk = (t.astype(dtype) for t in (q_bnhk, k_bnhk, v_bnhk))
    if scale is None:
        scale = 1.0 / math.sqrt(q_bnhk.shape[-1])
    if impl == "auto":
        big = k_bnhk.shape[1] >= PER_HEAD_MIN_KEYS
        impl = "per_head" if target.cpu_only() and big else "library"
        impl = "chunked" if impl == "per_head" and k_bnhk.shape[1] >= CHUNKED_MIN_KEYS else impl
    if impl == "chunked":
        return attention_chunked(q_bnhk, k_bnhk, v_bnhk, scale=scale, key_mask=key_mask)
    if impl == "per_head":
        return attention_per_head(q_bnhk, k_bnhk, v_bnhk, scale=scale, key_mask=key_mask)
    if impl != "library":
        raise ValueError(f"attention impl {impl!r}: expected auto, library, per_head or chunked")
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


def blocks(x, size: int, fill=0):
    """[b, n, ...] -> [n / size, b, size, ...], n padded up to a multiple of size with `fill`."""
    pad = -x.shape[1] % size
    x = jnp.pad(x, [(0, 0), (0, pad)] + [(0, 0)] * (x.ndim - 2), constant_values=fill)
    return jnp.moveaxis(x.reshape(x.shape[0], -1, size, *x.shape[2:]), 1, 0)


def unblocks(x, n: int):
    """The inverse of `blocks`: [n / size, b, size, ...] -> [b, n, ...], the padding dropped."""
    return jnp.moveaxis(x, 0, 1).reshape(x.shape[1], -1, *x.shape[3:])[:, :n]


def attention_chunked(q_bnhk, k_bnhk, v_bnhk, *, scale: float, key_mask=None, block: int | None = None):
    """Flash-style attention: each [block] of queries scans the keys a [block] at a time, keeping a
    running max, denominator and output (the online softmax), so no [n, m] logits exist: memory is
    O(block²) per head whatever n and m. Key blocks are slices of the keys in place (no padded copy of
    them: the last block ends at m, and its keys an earlier block counted are masked out). Padded and
    masked keys get a finite floor, as per_head's."""
    b, n, h, k = q_bnhk.shape
    m = k_bnhk.shape[1]
    block = min(block or CHUNK, m)
    acc = jnp.promote_types(q_bnhk.dtype, jnp.float32)
    floor = jnp.finfo(acc).min
    keep = jnp.ones((b, m), bool) if key_mask is None else key_mask.astype(bool)

    def query_block(q):  # [b, block, h, k]
        def step(carry, j):
            o, den, mx = carry
            start = jnp.minimum(j * block, m - block)
            kb, vb = (jax.lax.dynamic_slice_in_dim(t, start, block, axis=1) for t in (k_bnhk, v_bnhk))
            keepb = jax.lax.dynamic_slice_in_dim(keep, start, block, axis=1) & (start + jnp.arange(block) >= j * block)
            s = jnp.einsum("bqhk,bmhk->bhqm", q, kb, preferred_element_type=acc) * scale
            s = jnp.where(keepb[:, None, None, :], s, floor)
            new = jnp.maximum(mx, jnp.max(s, axis=-1))
            p, fix = jnp.exp(s - new[..., None]), jnp.exp(mx - new)
            pv = jnp.einsum("bhqm,bmhk->bhqk", p.astype(vb.dtype), vb, preferred_element_type=acc)
            return (o * fix[..., None] + pv, den * fix + jnp.sum(p, axis=-1), new), None

        init = (jnp.zeros((b, h, block, k), acc), jnp.zeros((b, h, block), acc), jnp.full((b, h, block), floor))
        (o, den, _), _ = jax.lax.scan(step, init, jnp.arange(-(-m // block)))
        return jnp.moveaxis(o / den[..., None], 1, 2).astype(v_bnhk.dtype)  # [b, block, h, k]

    return unblocks(jax.lax.map(query_block, blocks(q_bnhk, block)), n)


def attention_reference(q_bnhk, k_bnhk, v_bnhk, *, scale: float, key_mask=None):
    """Plain einsum attention (tests)."""
    logits = jnp.einsum("bnhk,bmhk->bhnm", q_bnhk, k_bnhk) * scale
    if key_mask is not None:
        logits = jnp.where(key_mask.astype(bool)[:, None, None, :], logits, -jnp.inf)
    return jnp.einsum("bhnm,bmhk->bnhk", jax.nn.softmax(logits, axis=-1), v_bnhk)
