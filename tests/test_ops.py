"""Pure functions against closed forms: RoPE, resampling, the DPT uv embedding, head activations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vggt3_jax.ops import attention
from vggt3_jax.ops.activations import activate_head, activate_pose
from vggt3_jax.ops.attention import (
    attention_chunked,
    attention_per_head,
    attention_reference,
    entropy_scale,
    sdpa,
)
from vggt3_jax.ops.posembed import uv_sincos_embed
from vggt3_jax.ops.resize import resize_bicubic_antialias, resize_bilinear_align_corners
from vggt3_jax.ops.rope import patch_positions, rope_2d

RNG = np.random.default_rng(0)


def test_patch_positions_layout():
    pos = patch_positions(2, 3, num_special=5)
    assert pos.shape == (11, 2)
    assert (pos[:5] == 0).all()  # camera + registers are not rotated
    np.testing.assert_array_equal(pos[5:], [[1, 1], [1, 2], [1, 3], [2, 1], [2, 2], [2, 3]])  # (y, x) row-major, +1


def test_rope_2d_matches_closed_form_rotation():
    k = 16  # head dim: 8 dims per axis, 4 frequencies each, rotate-half pairs (i, i+4)
    x = RNG.normal(size=(1, 1, 1, k))
    y_pos, x_pos = 3, 5
    out = np.asarray(rope_2d(jnp.asarray(x), jnp.asarray([[[y_pos, x_pos]]])))
    expect = x.copy()
    for half, p in ((0, y_pos), (1, x_pos)):
        for i in range(4):
            theta = p / 100.0 ** (2 * i / 8)
            a, b = half * 8 + i, half * 8 + i + 4
            c, s = np.cos(theta), np.sin(theta)
            expect[..., a] = x[..., a] * c - x[..., b] * s
            expect[..., b] = x[..., b] * c + x[..., a] * s
    np.testing.assert_allclose(out, expect, rtol=1e-5, atol=1e-6)


def test_rope_is_relative_and_identity_at_zero():
    q, k = RNG.normal(size=(1, 1, 2, 16)), RNG.normal(size=(1, 1, 2, 16))
    np.testing.assert_allclose(np.asarray(rope_2d(jnp.asarray(q), jnp.zeros((1, 1, 2), int))), q, atol=1e-7)

    def dot(pq, pk):
        rq = rope_2d(jnp.asarray(q), jnp.asarray([[pq]]))
        rk = rope_2d(jnp.asarray(k), jnp.asarray([[pk]]))
        return np.asarray(jnp.sum(rq * rk, -1))

    np.testing.assert_allclose(dot((2, 7), (1, 3)), dot((5, 9), (4, 5)), rtol=1e-4, atol=1e-5)


def test_sdpa_matches_reference_and_entropy_scale():
    q, k, v = (jnp.asarray(RNG.normal(size=(2, 7, 3, 8)), jnp.float32) for _ in range(3))
    want = np.asarray(attention_reference(q, k, v, scale=8**-0.5))
    for impl in ("auto", "library", "per_head"):
        np.testing.assert_allclose(np.asarray(sdpa(q, k, v, impl=impl)), want, atol=2e-6, err_msg=impl)
    assert entropy_scale(100, 1000) == 1.0  # never sharpens below the reference length
    assert entropy_scale(1000**2, 1000) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="per_head"):
        sdpa(q, k, v, impl="flash")
    # on CPU "auto" loops over heads from PER_HEAD_MIN_KEYS keys on (where it is faster), else the library
    from vggt3_jax.ops.attention import PER_HEAD_MIN_KEYS

    for n, impl in ((7, "library"), (PER_HEAD_MIN_KEYS, "per_head")):
        q, k, v = (jnp.asarray(RNG.normal(size=(1, n, 2, 8)), jnp.float32) for _ in range(3))
        np.testing.assert_array_equal(np.asarray(sdpa(q, k, v)), np.asarray(sdpa(q, k, v, impl=impl)))


def test_many_keys_are_tiled(monkeypatch):
    """From CHUNKED_MIN_KEYS keys on (the camera head across 10,000 views) "auto" tiles the logits; the
    compiled program then holds no [n, m] buffer."""
    monkeypatch.setattr(attention, "CHUNKED_MIN_KEYS", 256)
    monkeypatch.setattr(attention, "CHUNK", 64)
    q, k, v = (jnp.asarray(RNG.normal(size=(1, 1000, 2, 8)), jnp.float32) for _ in range(3))
    want = np.asarray(attention_reference(q, k, v, scale=8**-0.5))
    np.testing.assert_allclose(np.asarray(sdpa(q, k, v)), want, rtol=1e-5, atol=2e-6)
    full = jax.jit(lambda *a: sdpa(*a, impl="per_head")).lower(q, k, v).compile().memory_analysis()
    tiled = jax.jit(lambda *a: sdpa(*a)).lower(q, k, v).compile().memory_analysis()
    assert tiled.temp_size_in_bytes < full.temp_size_in_bytes / 4, (tiled, full)


def test_attention_implementations_agree_with_padded_keys(x64):
    """The per-head loop is the same function as the einsum reference (float64: to round-off) and as the
    library call (float32), with padded keys excluded exactly; bf16 operands stay near float32."""
    q, k, v = (RNG.normal(size=(3, 9, 4, 8)) for _ in range(3))
    mask = np.ones((3, 9), bool)
    mask[1, 5:] = False
    mask[2, 1:] = False
    want = np.asarray(attention_reference(*map(jnp.asarray, (q, k, v)), scale=0.3, key_mask=jnp.asarray(mask)))
    got = np.asarray(attention_per_head(*map(jnp.asarray, (q, k, v)), scale=0.3, key_mask=jnp.asarray(mask)))
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13)
    # padded keys change nothing: the same rows with those keys removed
    np.testing.assert_allclose(got[1:2], np.asarray(
        attention_per_head(jnp.asarray(q[1:2]), *(jnp.asarray(t[1:2, :5]) for t in (k, v)), scale=0.3)), rtol=1e-12)
    for block in (2, 4, 16):  # tiles smaller than, not dividing, and larger than the 9 tokens
        tiled = attention_chunked(*map(jnp.asarray, (q, k, v)), scale=0.3, key_mask=jnp.asarray(mask), block=block)
        np.testing.assert_allclose(np.asarray(tiled), want, rtol=1e-12, atol=1e-13, err_msg=str(block))
    f32 = [jnp.asarray(t, jnp.float32) for t in (q, k, v)]
    for impl in ("library", "per_head", "chunked"):
        out = np.asarray(sdpa(*f32, scale=0.3, key_mask=jnp.asarray(mask), impl=impl))
        np.testing.assert_allclose(out, want, rtol=1e-5, atol=2e-6, err_msg=impl)
        low = sdpa(*f32, scale=0.3, key_mask=jnp.asarray(mask), dtype=jnp.bfloat16, impl=impl)
        assert low.dtype == jnp.bfloat16
        np.testing.assert_allclose(np.asarray(low, np.float32), want, atol=0.05, err_msg=impl)


def test_bilinear_align_corners_reproduces_affine_maps_and_corners():
    h, w, ho, wo = 4, 5, 9, 7
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    img = np.stack([2.0 * yy + 0.5 * xx + 1.0, -xx + 3.0 * yy], -1)[None]
    out = np.asarray(resize_bilinear_align_corners(jnp.asarray(img), (ho, wo)))
    ys, xs = np.meshgrid(np.arange(ho) * (h - 1) / (ho - 1), np.arange(wo) * (w - 1) / (wo - 1), indexing="ij")
    expect = np.stack([2.0 * ys + 0.5 * xs + 1.0, -xs + 3.0 * ys], -1)[None]
    np.testing.assert_allclose(out, expect, atol=1e-5)
    np.testing.assert_allclose(out[0, [0, 0, -1, -1], [0, -1, 0, -1]], img[0, [0, 0, -1, -1], [0, -1, 0, -1]],
                               atol=1e-6)


def _keys_cubic(t, a=-0.5):
    t = np.abs(t)
    return np.where(t < 1, ((a + 2) * t - (a + 3)) * t * t + 1,
                    np.where(t < 2, (((t - 5) * t + 8) * t - 4) * a, 0.0))


def _aa_weights(n_in, n_out):
    """Antialiased bicubic (torch semantics) as an explicit [n_out, n_in] matrix, written from the definition."""
    scale = n_in / n_out
    support, inv = (2.0 * scale, 1 / scale) if scale >= 1 else (2.0, 1.0)
    mat = np.zeros((n_out, n_in))
    for i in range(n_out):
        c = scale * (i + 0.5)
        lo, hi = max(int(c - support + 0.5), 0), min(int(c + support + 0.5), n_in)
        wts = _keys_cubic((np.arange(lo, hi) - c + 0.5) * inv)
        mat[i, lo:hi] = wts / wts.sum()
    return mat


@pytest.mark.parametrize("size_in,size_out", [((5, 5), (3, 5)), ((37, 37), (28, 37)), ((5, 5), (7, 4))])
def test_bicubic_antialias_matches_definition(x64, size_in, size_out):
    grid = RNG.normal(size=(*size_in, 4))
    out = np.asarray(resize_bicubic_antialias(jnp.asarray(grid), size_out))
    expect = np.einsum("ai,ijc,bj->abc", _aa_weights(size_in[0], size_out[0]), grid,
                       _aa_weights(size_in[1], size_out[1]))
    np.testing.assert_allclose(out, expect, atol=1e-12)


def test_uv_embed_closed_form():
    h, w, c, aspect = 3, 5, 8, 70 / 42
    emb = uv_sincos_embed(h, w, c, aspect)
    assert emb.shape == (h, w, c)
    sx, sy = aspect / np.hypot(aspect, 1), 1 / np.hypot(aspect, 1)
    u0, v2 = -sx * (w - 1) / w, sy * (h - 1) / h
    omega = 1 / 100.0 ** (np.arange(2) / 2)
    np.testing.assert_allclose(emb[0, 0, :4], np.concatenate([np.sin(u0 * omega), np.cos(u0 * omega)]))
    np.testing.assert_allclose(emb[2, 0, 4:], np.concatenate([np.sin(v2 * omega), np.cos(v2 * omega)]))
    np.testing.assert_allclose(emb[:, 3, :4], np.broadcast_to(emb[:1, 3, :4], (h, 4)))  # u constant down a column
    np.testing.assert_allclose(emb[1, :, 4:], np.broadcast_to(emb[1, :1, 4:], (w, 4)))  # v constant along a row


def test_head_activations():
    x = jnp.asarray([[-2.0, 0.0, 0.5, 1.0]])
    pts, conf = activate_head(x, "inv_log", "expp1")
    np.testing.assert_allclose(np.asarray(pts), [[-(np.e**2 - 1), 0.0, np.expm1(0.5)]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(conf), [1 + np.e], rtol=1e-6)
    depth, _ = activate_head(x[:, 2:], "exp", "expp1")
    np.testing.assert_allclose(np.asarray(depth), [[np.exp(0.5)]], rtol=1e-6)
    pose = activate_pose(jnp.asarray([1.0, -2, 3, 0.1, -0.2, 0.3, -0.9, -0.5, 1.2]))
    np.testing.assert_allclose(np.asarray(pose), [1.0, -2, 3, 0.1, -0.2, 0.3, -0.9, 0.0, 1.2], rtol=1e-6)
