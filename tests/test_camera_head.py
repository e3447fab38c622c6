"""The camera head for many views (`CameraHead._tiled`): the same function as the whole, unrolled one, with
memory that grows by a few [s, 2C] buffers with the views instead of ~50 (and no [s, s] logits)."""

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

import vggt3_jax
from vggt3_jax.nn import camera_head
from vggt3_jax.ops import attention


def _head():
    return nnx.split(vggt3_jax.load_model("demo").module.camera_head)


def test_tiled_head_equals_the_whole_one(monkeypatch):
    gd, st = _head()
    rng = np.random.default_rng(0)
    tok = jnp.asarray(rng.normal(size=(2, 21, 128)), jnp.float32)
    mask = jnp.ones((2, 21)).at[1, -4:].set(0)  # padded views stay out of every view's attention
    run = lambda: jax.jit(lambda st, t, m: nnx.merge(gd, st)(t, None, m))(st, tok, mask)  # noqa: E731
    whole = run()
    monkeypatch.setattr(camera_head, "VIEWS_PER_STEP", 8)  # 3 steps of views, the last one padded
    monkeypatch.setattr(attention, "CHUNK", 8)  # tiles of 8 views' tokens
    tiled = run()
    assert len(tiled) == len(whole) == 4
    for a, b in zip(tiled, whole):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_tiled_head_memory_grows_slowly_with_the_views():
    gd, st = _head()

    def temp(n):
        f = jax.jit(lambda st, t, m: nnx.merge(gd, st)(t, None, m)[-1])
        return f.lower(st, jnp.zeros((1, n, 128)), jnp.ones((1, n))).compile().memory_analysis().temp_size_in_bytes

    n = camera_head.VIEWS_PER_STEP
    assert temp(4 * n) - temp(2 * n) < 2 * n * 8 * 1024, "over 8 KB of temporaries per extra view"
