"""The track head's pure functions alone: sampling, pooling, the windowed correlation, embeddings."""

import jax.numpy as jnp
import numpy as np

from vggt3_jax.ops import tracking


def test_bilinear_sample_at_pixels_between_them_and_outside(x64):
    fmap = jnp.asarray(np.random.default_rng(0).normal(size=(5, 7, 3)))
    pts = jnp.asarray([[2.0, 3.0], [2.5, 3.0], [2.0, 3.25], [-1.0, 0.0], [9.0, 2.0]])
    zeros = np.asarray(tracking.bilinear_sample(fmap, pts, "zeros"))
    np.testing.assert_allclose(zeros[0], fmap[3, 2])  # (x, y) = (column, row)
    np.testing.assert_allclose(zeros[1], (fmap[3, 2] + fmap[3, 3]) / 2)
    np.testing.assert_allclose(zeros[2], 0.75 * fmap[3, 2] + 0.25 * fmap[4, 2])
    np.testing.assert_allclose(zeros[3:], 0)  # a whole pixel outside reads nothing
    border = np.asarray(tracking.bilinear_sample(fmap, pts, "border"))
    np.testing.assert_allclose(border[3], fmap[0, 0])
    np.testing.assert_allclose(border[4], fmap[2, 6])


def test_windowed_correlation_equals_sampling_the_full_volume(x64):
    """corr_sample correlates only the window's pixels; the official code samples the whole volume."""
    rng = np.random.default_rng(1)
    fmap = jnp.asarray(rng.normal(size=(9, 11, 4)))
    feat = jnp.asarray(rng.normal(size=(3, 4)))
    xy = jnp.asarray([[4.3, 5.7], [0.2, 0.9], [10.6, 8.1]])  # inside, at a corner, beyond the edge
    r = 2
    got = np.asarray(tracking.corr_sample(feat, fmap, xy, r))
    volume = jnp.einsum("nc,hwc->nhw", feat, fmap) / 2.0  # / sqrt(C)
    want = np.zeros_like(got)
    for n in range(3):
        for a in range(2 * r + 1):
            for b in range(2 * r + 1):
                p = xy[n] + jnp.asarray([a - r, b - r], jnp.float64)  # index a·(2r+1)+b; a moves x
                want[n, a * (2 * r + 1) + b] = tracking.bilinear_sample(volume[n][..., None], p[None], "zeros")[0, 0]
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_pooling_and_embeddings(x64):
    x = jnp.arange(5 * 7 * 1, dtype=jnp.float64).reshape(5, 7, 1)
    pooled = np.asarray(tracking.avg_pool2(x))
    assert pooled.shape == (2, 3, 1)  # odd edges dropped, as avg_pool2d(2)
    np.testing.assert_allclose(pooled[0, 0, 0], (0 + 1 + 7 + 8) / 4)
    emb = np.asarray(tracking.flow_embedding(jnp.asarray([[1.0, 2.0]]), 4, round_float32=False))
    f = np.array([0.0, 2.0]) * 1000.0 / 4
    np.testing.assert_allclose(emb[0], [np.sin(f[0]), np.cos(f[0]), np.sin(f[1]), np.cos(f[1]),
                                        np.sin(2 * f[0]), np.cos(2 * f[0]), np.sin(2 * f[1]), np.cos(2 * f[1])])
    table = tracking.sincos_table(8, 3, 4)
    np.testing.assert_allclose(table[1, 2, :2], [np.sin(2.0), np.sin(2.0 / 100)])  # the first half encodes x
    np.testing.assert_allclose(table[1, 2, 4:6], [np.sin(1.0), np.sin(1.0 / 100)])  # the second half y
