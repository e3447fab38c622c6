"""2-D convolution whose input gradient XLA:CPU runs as a library convolution.

`lax.conv_general_dilated`'s transpose rule convolves the output gradient with the flipped kernel read
through swapped feature dimensions (dim labels `01oi`). XLA:CPU hands only `01io` kernels to its Eigen
convolution and emits a plain loop nest for the rest, so the DPT heads' backward dominated a training
step on CPU. Here the stride-1 case (every DPT convolution but one) states its input
gradient directly, with the kernel flipped and transposed into `01io`; same values, other cases use lax's
rule. Measured (tiny model, 8 views of 28×28, forward + backward, 2-core CPU): 0.147 s -> 0.080 s at
XLA's default level, 1.18 s -> 0.26 s at the tests' LLVM level 0. The weight gradient (`f01b_i01o`,
needed only when the heads train: `--trainable all`) is still lax's. Depthwise convolutions (the
ShortConv) run as multiply-adds instead of XLA:CPU's slow grouped convolution (`_depthwise`), with
autodiff's gradients, when the program is traced for CPU only (`ops.target`); accelerators get the
grouped convolution their libraries run.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from vggt3_jax.ops import target

_NHWC = ("NHWC", "HWIO", "NHWC")


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                         dimension_numbers=None, feature_group_count=1, precision=None, **kwargs):
    """`lax.conv_general_dilated`'s signature (what `nnx.Conv(conv_general_dilated=...)` calls)."""
    pads = _explicit_pads(padding, rhs.shape[:2])
    unit = lambda v: v is None or all(int(x) == 1 for x in v)  # noqa: E731
    depthwise = feature_group_count > 1 and rhs.shape[2:] == (1, feature_group_count) and target.cpu_only()
    nhwc = lhs.ndim == 4 and dimension_numbers == lax.conv_dimension_numbers(lhs.shape, rhs.shape, _NHWC)
    if (nhwc and pads is not None and (feature_group_count == 1 or depthwise) and unit(window_strides)
            and unit(lhs_dilation) and unit(rhs_dilation) and not any(v is not None for v in kwargs.values())):
        # depthwise: plain multiply-adds, whose autodiff gradients need no custom rule
        return _depthwise(lhs, rhs, pads) if depthwise else _conv(lhs, rhs, pads, precision)
    return lax.conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers,
                                    feature_group_count, precision=precision, **kwargs)


def _explicit_pads(padding, kernel) -> tuple | None:
    """((top, bottom), (left, right)) when every pad is at most kernel − 1 (the transpose's pads ≥ 0)."""
    if isinstance(padding, str):
        return None
    pads = tuple((int(a), int(b)) for a, b in padding)
    ok = len(pads) == 2 and all(0 <= p <= k - 1 for (a, b), k in zip(pads, kernel) for p in (a, b))
    return pads if ok else None


def _plain(x, w, pads, precision):
    return lax.conv_general_dilated(x, w, (1, 1), pads, dimension_numbers=_NHWC, precision=precision)


def _depthwise(x_bhwc, w_ij1c, pads):
    """Depthwise stride-1 convolution as kh·kw shifted multiply-adds (accumulated in at least float32).

    XLA:CPU runs a grouped convolution slowly: the ShortConv's 3×3 over [128, 16, 16, 256] (the `small`
    preset at N = 128) takes 0.35 s as one, 0.045 s as multiply-adds (2-core CPU, median of 10). In the
    whole forward the gain is small: 56.1 s -> 55.1 s (same process, median of 2, the runs overlap).
    """
    kh, kw = w_ij1c.shape[:2]
    acc = jnp.promote_types(x_bhwc.dtype, jnp.float32)
    xp = jnp.pad(x_bhwc.astype(acc), ((0, 0), *pads, (0, 0)))
    h, w = xp.shape[1] - kh + 1, xp.shape[2] - kw + 1
    out = sum(xp[:, i:i + h, j:j + w] * w_ij1c[i, j, 0].astype(acc) for i in range(kh) for j in range(kw))
    return out.astype(jnp.result_type(x_bhwc, w_ij1c))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv(x, w, pads, precision):
    return _plain(x, w, pads, precision)


def _conv_fwd(x, w, pads, precision):
    return _plain(x, w, pads, precision), (x, w)


def _conv_bwd(pads, precision, res, g):
    x, w = res
    kh, kw = w.shape[:2]
    wt = w[::-1, ::-1].swapaxes(2, 3)  # (kh, kw, out, in): the transposed convolution's kernel, as HWIO
    pads_t = ((kh - 1 - pads[0][0], kh - 1 - pads[0][1]), (kw - 1 - pads[1][0], kw - 1 - pads[1][1]))
    dx = _plain(g, wt.astype(g.dtype), pads_t, precision)
    _, vjp_w = jax.vjp(lambda w_: _plain(x, w_, pads, precision), w)  # unused (frozen w): dead code
    return dx.astype(x.dtype), vjp_w(g)[0]


_conv.defvjp(_conv_fwd, _conv_bwd)
