"""The convolution with a stated input gradient (ops/conv.py): values and both gradients equal lax's, in
every case it takes over (plain, 1×1, asymmetric pads, depthwise) and where it defers (stride 2, SAME);
and the compiled backward of a stride-1 convolution reads its kernel as HWIO (`01io`), the layout XLA:CPU
gives its library convolution — the reason the op exists."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from vggt3_jax.ops.conv import conv_general_dilated

DN = ("NHWC", "HWIO", "NHWC")


def _both(x, w, strides, pads, groups):
    dn = lax.conv_dimension_numbers(x.shape, w.shape, DN)

    def loss(f):
        return lambda x, w: jnp.sum(jnp.sin(f(x, w, strides, pads, dimension_numbers=dn, feature_group_count=groups)))

    ours = jax.value_and_grad(loss(conv_general_dilated), argnums=(0, 1))(x, w)
    ref = jax.value_and_grad(loss(lax.conv_general_dilated), argnums=(0, 1))(x, w)
    return ours, ref


@pytest.mark.parametrize("k,cin,cout,strides,pads,groups", [
    (3, 5, 7, (1, 1), ((1, 1), (1, 1)), 1),
    (1, 6, 4, (1, 1), ((0, 0), (0, 0)), 1),
    (3, 4, 4, (1, 1), ((0, 2), (2, 1)), 1),
    (3, 6, 6, (1, 1), ((1, 1), (1, 1)), 6),  # depthwise (ShortConv)
    (3, 4, 5, (2, 2), ((1, 1), (1, 1)), 1),  # deferred to lax
    (3, 4, 5, (1, 1), "SAME", 1),  # deferred to lax
])
def test_values_and_gradients_equal_lax(x64, k, cin, cout, strides, pads, groups):
    rng = np.random.default_rng(k + cin + cout)
    x = jnp.asarray(rng.normal(size=(2, 9, 8, cin)))
    w = jnp.asarray(rng.normal(size=(k, k, cin // groups, cout)))
    (v, (dx, dw)), (v_ref, (dx_ref, dw_ref)) = _both(x, w, strides, pads, groups)
    for got, want in ((v, v_ref), (dx, dx_ref), (dw, dw_ref)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12, atol=1e-12)


def test_the_backward_reads_its_kernel_as_hwio():
    """Inside a loop over views, as the DPT heads run: lax's own rule reads the kernel as `01oi` there."""
    x, w = jnp.ones((3, 2, 8, 8, 4)), jnp.ones((3, 3, 4, 6))
    dn = lax.conv_dimension_numbers(x.shape[1:], w.shape, DN)

    def labels(f):
        def loss(x):
            return jnp.sum(jnp.sin(lax.map(lambda xi: f(xi, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=dn), x)))

        return set(re.findall(r"dim_labels=b01f_(\w+)->", jax.jit(jax.grad(loss)).lower(x).compile().as_text()))

    assert labels(conv_general_dilated) == {"01io"}
    assert "01oi" in labels(lax.conv_general_dilated)  # what XLA:CPU runs as a loop nest


def test_depthwise_runs_as_multiply_adds_not_a_grouped_convolution():
    """The ShortConv: XLA:CPU's grouped convolution took 0.35 s where these multiply-adds take 0.045 s."""
    x, w = jnp.ones((4, 6, 6, 8)), jnp.ones((3, 3, 1, 8))
    dn = lax.conv_dimension_numbers(x.shape, w.shape, DN)
    f = jax.jit(jax.grad(lambda x, w: jnp.sum(conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=dn,
                                                                   feature_group_count=8) ** 2), argnums=(0, 1)))
    assert "convolution(" not in f.lower(x, w).compile().as_text()
