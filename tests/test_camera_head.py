"""The camera head for many views (`CameraHead.by_steps`): the same function as the whole, unrolled one, with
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


def test_host_streamed_head_holds_one_step_and_the_keys(monkeypatch):
    """Streamed through host memory (`HostViews`), the head's largest step holds one step of views and
    every view's keys and values (1 KB a view here, and XLA's one copy of the keys, 0.5 KB): its
    compiled footprint grows by under 2 KB a view (one more [s, 2C] buffer would be 0.5 KB), and its
    result equals the in-memory head's."""
    from vggt3_jax.runtime.camera_steps import HostViews
    from vggt3_jax.runtime.streaming import _Device

    monkeypatch.setattr(camera_head, "VIEWS_PER_STEP", 128)
    head = vggt3_jax.load_model("demo").module.camera_head
    peak = {}
    for n in (512, 1536):
        tok = np.random.default_rng(n).normal(size=(1, n, 128)).astype(np.float32)
        dev = _Device(None, "highest", measure=True)
        streamed = head(tok, None, np.ones((1, n), np.float32), views=HostViews(dev, head))
        peak[n] = dev.peak_bytes
    whole = jax.jit(lambda t: head(t, None, jnp.ones((1, n))))(jnp.asarray(tok))
    for a, b in zip(streamed, whole):
        np.testing.assert_allclose(a, np.asarray(b), rtol=1e-5, atol=1e-6)
    assert peak[1536] - peak[512] < 2048 * 1024, f"{peak}: over 2 KB of device memory per extra view"
