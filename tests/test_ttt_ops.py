"""The pure TTT core: jax.grad equals the official closed form, Newton–Schulz, the Muon update, masking."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vggt3_jax.config.options import resolve_steps
from vggt3_jax.ops import ttt

B, N, H, D, F = 2, 37, 3, 8, 24  # odd sizes to catch axis mix-ups


def _problem(seed=0, dtype=np.float64):
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(B, H, N, D))  # head-major tokens, as ops/ttt takes them
    k /= np.linalg.norm(k, axis=-1, keepdims=True)
    v = rng.normal(size=(B, H, N, D))
    w = ttt.FastWeights(rng.normal(size=(B, H, D, F)) * np.sqrt(2 / D), rng.normal(size=(B, H, F, D)) * np.sqrt(2 / F),
                        rng.normal(size=(B, H, D, F)) * np.sqrt(2 / D))
    rates = ttt.Rates(*(rng.uniform(0.001, 0.2, size=(B, H, N)) for _ in range(3)))
    cast = lambda t: jax.tree.map(lambda a: jnp.asarray(a, dtype), t)  # noqa: E731
    return cast(w), cast(k), cast(v), cast(rates)


def test_jax_grad_equals_official_closed_form(x64):
    w, k, v, rates = _problem()
    got, want = ttt.inner_grad(w, k, v, rates), ttt.closed_form_grad(w, k, v, rates)
    for g, c in zip(got, want):
        assert g.shape == c.shape
        np.testing.assert_allclose(np.asarray(g), np.asarray(c), rtol=1e-12, atol=1e-13)


def test_gradient_is_a_sum_over_tokens_and_masked_tokens_add_nothing(x64):
    w, k, v, rates = _problem()
    full = ttt.inner_grad(w, k, v, rates)
    a = ttt.inner_grad(w, k[:, :, :20], v[:, :, :20], ttt.Rates(*(r[:, :, :20] for r in rates)))
    b = ttt.inner_grad(w, k[:, :, 20:], v[:, :, 20:], ttt.Rates(*(r[:, :, 20:] for r in rates)))
    for f, x, y in zip(full, a, b):  # chunked accumulation (streaming, sharding) == one pass
        np.testing.assert_allclose(np.asarray(x + y), np.asarray(f), rtol=1e-12, atol=1e-13)
    mask = (np.arange(N) < 20).astype(np.float64)
    masked = ttt.inner_grad(w, k, v, ttt.Rates(*(r * mask for r in rates)))
    for m, x in zip(masked, a):
        np.testing.assert_allclose(np.asarray(m), np.asarray(x), rtol=1e-13, atol=1e-15)


def _optax_ns(g):
    from optax.contrib._muon import MuonDimensionNumbers, orthogonalize_via_newton_schulz

    dims = MuonDimensionNumbers(reduction_axis=g.ndim - 2, output_axis=g.ndim - 1)
    return orthogonalize_via_newton_schulz(g, jnp.asarray((3.4445, -4.7750, 2.0315)), 5, "frobenius", 1e-7, dims)


@pytest.mark.parametrize("shape", [(4, 16, 64), (4, 64, 16)])
def test_newton_schulz_matches_optax_and_is_scale_invariant(shape):
    g = jnp.asarray(np.random.default_rng(1).normal(size=shape), jnp.float32)
    ours = ttt.newton_schulz(g)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(_optax_ns(g)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(ttt.newton_schulz(0.01 * g)), np.asarray(ours), atol=1e-5)
    sv = np.linalg.svd(np.asarray(ours), compute_uv=False)
    assert sv.min() > 0.5 and sv.max() < 1.25  # approximately orthogonal


def test_update_keeps_initial_column_norms_and_ascends_the_dot_product():
    w, k, v, rates = _problem(dtype=np.float32)
    ref = ttt.FastWeights(*(ttt.col_norms(t) for t in w))
    fitted = ttt.fit(w, lambda w: ttt.inner_grad(w, k, v, rates), steps=2)
    for f, r in zip(fitted, ref):  # exactly c·n/(n + 1e-5) for a pre-renorm column norm n ~ 1
        np.testing.assert_allclose(np.asarray(ttt.col_norms(f)), np.asarray(r), rtol=2e-5)

    def score(ws):
        return float(jnp.mean(jnp.sum(ttt.fast_apply(ws, k) * v, -1)))

    assert score(fitted) > score(w) + 0.1  # W += NS(G) climbs ⟨T(k), v⟩


def test_outer_gradient_flows_through_the_inner_update(x64):
    """BPTT: differentiating through fit (jax.grad inside) equals differentiating the closed form."""
    w, k, v, rates = _problem()
    ref = ttt.FastWeights(*(ttt.col_norms(t) for t in w))

    def outer(k, v, lr0, grad_fn):
        rs = ttt.Rates(lr0, rates.lr1, rates.lr2)
        w1 = ttt.muon_update(w, grad_fn(w, k, v, rs), ref)
        return jnp.sum(ttt.fast_apply(w1, k) * v)

    args = (k, v, rates.lr0)
    a = jax.grad(outer, argnums=(0, 1, 2))(*args, ttt.inner_grad)
    b = jax.grad(outer, argnums=(0, 1, 2))(*args, ttt.closed_form_grad)
    for x, y in zip(a, b):
        assert np.abs(np.asarray(y)).max() > 0
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-9, atol=1e-11)


def test_resolve_steps():
    assert resolve_steps(1, 5) == 1 and resolve_steps("auto", 999) == 2
    assert resolve_steps("auto", 2500) == 4
    with pytest.raises(ValueError, match="ttt_steps"):
        resolve_steps("3", 10)
