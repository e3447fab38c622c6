"""The VGG-T³ test-time-training core: SwiGLU fast weights fitted to map keys -> values.

Per layer and head, T(x) = (silu(x W0) ⊙ (x W2)) W1 with W0, W2: [d, f] and W1: [f, d]. One inner step:

    G_j = −∂L_j/∂W_j,   L_j = −Σ_i η_{j,i} ⟨T(k_i), v_i⟩      (sum over all tokens i of all views)
    W_j ← W_j + m · NS5(G_j),  then columns rescaled to their initial norms

η_{j,i} is token i's learning rate for matrix j. One backward pass of `jax.grad` gives all three G_j:
the per-matrix rate only scales the *weight* gradient of the matmul that uses W_j, so it lives in a
custom VJP of that matmul (`lr_matmul`); cotangents flowing to other matrices stay unweighted. The
custom VJP is itself differentiable, so training differentiates through the inner update.

Layouts: tokens [b, h, n, d]; per-token rates [b, h, n]; fast weights [b, h, d, f] / [b, h, f, d].
Head-major tokens (the official layout too) put the token axis n second-minor in every operand, so the
weight gradients' contractions over n run as matmuls on the buffers as they are; with token-major
[b, n, h, d] XLA:CPU copied each [h, f, n] hidden tensor to a transposed layout first (the closed-form
gradient at h=8, n=33,408, d=32, f=128: 1.17 s token-major, 0.78 s head-major; `benchmarks/ttt_layer.py`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


class FastWeights(NamedTuple):
    w0: jax.Array  # [b, h, d, f]  gate
    w1: jax.Array  # [b, h, f, d]  down
    w2: jax.Array  # [b, h, d, f]  up


class Rates(NamedTuple):
    lr0: jax.Array  # [b, h, n]
    lr1: jax.Array
    lr2: jax.Array


@jax.custom_vjp
def lr_matmul(x_bhnd, w_bhdf, lr_bhn):
    """x @ W per head, whose weight gradient is weighted per token: dW = Σ_i lr_i x_iᵀ dy_i."""
    return jnp.einsum("bhnd,bhdf->bhnf", x_bhnd, w_bhdf)


def _lr_matmul_fwd(x, w, lr):
    return lr_matmul(x, w, lr), (x, w, lr)


def _lr_matmul_bwd(res, dy_bhnf):
    x, w, lr = res
    dx = jnp.einsum("bhnf,bhdf->bhnd", dy_bhnf, w)
    dw = jnp.einsum("bhnd,bhnf->bhdf", x * lr[..., None], dy_bhnf)
    return dx, dw, jnp.zeros_like(lr)  # the rates only weight the fit; they get no gradient of their own here


lr_matmul.defvjp(_lr_matmul_fwd, _lr_matmul_bwd)


def fast_apply(w: FastWeights, x_bhnd):
    """T(x) = (silu(x W0) ⊙ (x W2)) W1 per head: [b, h, n, d] -> [b, h, n, d]."""
    g = jnp.einsum("bhnd,bhdf->bhnf", x_bhnd, w.w0)
    u = jnp.einsum("bhnd,bhdf->bhnf", x_bhnd, w.w2)
    return jnp.einsum("bhnf,bhfd->bhnd", jax.nn.silu(g) * u, w.w1)


def inner_loss(w: FastWeights, k_bhnd, v_bhnd, rates: Rates):
    """L = −Σ_i ⟨T(k_i), v_i⟩ with each matrix's weight gradient weighted by its per-token rate."""
    g = lr_matmul(k_bhnd, w.w0, rates.lr0)
    u = lr_matmul(k_bhnd, w.w2, rates.lr2)
    hidden = jax.nn.silu(g) * u
    pred = lr_matmul(hidden, w.w1, rates.lr1)
    return -jnp.sum(pred * v_bhnd)


def inner_grad(w: FastWeights, k_bhnd, v_bhnd, rates: Rates) -> FastWeights:
    """G = −∇L: the ascent direction of the rate-weighted dot product, summed over tokens."""
    return jax.tree.map(jnp.negative, jax.grad(inner_loss)(w, k_bhnd, v_bhnd, rates))


def closed_form_grad(w: FastWeights, k, v, rates: Rates) -> FastWeights:
    """The official manual gradients (LaCT / VGG-T³), for tests."""
    g = jnp.einsum("bhnd,bhdf->bhnf", k, w.w0)
    u = jnp.einsum("bhnd,bhdf->bhnf", k, w.w2)
    sg = jax.nn.sigmoid(g)
    s = g * sg
    delta = jnp.einsum("bhnd,bhfd->bhnf", v, w.w1)
    dgate = delta * u * sg * (1 + g * (1 - sg))
    g1 = jnp.einsum("bhnf,bhnd->bhfd", rates.lr1[..., None] * s * u, v)
    g0 = jnp.einsum("bhnd,bhnf->bhdf", rates.lr0[..., None] * k, dgate)
    g2 = jnp.einsum("bhnd,bhnf->bhdf", rates.lr2[..., None] * k, delta * s)
    return FastWeights(g0, g1, g2)


def newton_schulz(g, steps: int = 5, coeffs=(3.4445, -4.7750, 2.0315), eps: float = 1e-7):
    """Approximate orthogonalisation UVᵀ of G = USVᵀ over the last two axes (Muon), batched.

    Frobenius pre-normalisation, the quintic iteration X ← aX + (bA + cA²)X with A = XXᵀ, and a
    transpose when rows > cols so A is the small Gram matrix. At least float32.
    """
    a, b, c = coeffs
    x = g.astype(jnp.promote_types(g.dtype, jnp.float32))
    tall = x.shape[-2] > x.shape[-1]
    if tall:
        x = jnp.swapaxes(x, -1, -2)
    x = x / (jnp.linalg.norm(x, axis=(-2, -1), keepdims=True) + eps)
    for _ in range(steps):
        gram = x @ jnp.swapaxes(x, -1, -2)
        x = a * x + (b * gram + c * gram @ gram) @ x
    return jnp.swapaxes(x, -1, -2) if tall else x


def col_norms(w):
    """L2 norm of each column (over the input axis −2), keepdims."""
    return jnp.linalg.norm(w, axis=-2, keepdims=True)


def muon_update(w: FastWeights, g: FastWeights, ref_norms: FastWeights, *, scale: float = 1.0,
                ns_steps: int = 5, ns_coeffs=(3.4445, -4.7750, 2.0315), ns_eps: float = 1e-7,
                norm_eps: float = 1e-5) -> FastWeights:
    """W ← W + scale·NS(G), then every column rescaled to its initial norm."""

    def one(wj, gj, cj):
        wj = wj + scale * newton_schulz(gj, ns_steps, ns_coeffs, ns_eps).astype(wj.dtype)
        return wj / (col_norms(wj) + norm_eps) * cj

    return FastWeights(*(one(*t) for t in zip(w, g, ref_norms)))


def fit(w_init: FastWeights, grad_fn: Callable[[FastWeights], FastWeights], steps: int,
        update: Callable | None = None, **update_kw) -> FastWeights:
    """`steps` inner steps; each gradient G = grad_fn(W) is over all tokens of all views at the previous W.

    grad_fn is where the execution differs and nothing else does: one local `inner_grad` (one device),
    the same plus a `lax.psum` over the views axis (sharded: the only communication distributed TTT
    needs), or a sum over host minibatches (streaming). `update` (default `muon_update`) may be a jitted
    copy of it when the loop runs eagerly.
    """
    ref = FastWeights(*(col_norms(t) for t in w_init))
    update = update or (lambda w, g, r: muon_update(w, g, r, **update_kw))
    w = w_init
    for _ in range(steps):
        w = update(w, grad_fn(w), ref)
    return w
