"""Thin constructors over flax.nnx layers with the official numerics (and a stride-k ConvTranspose).

`dtype` is the matmul operand dtype (bfloat16 mirrors PyTorch autocast; None keeps the input's);
`param_dtype` is the storage dtype (float32, or float64 for parity tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import nnx

from vggt3_jax.ops.conv import conv_general_dilated


class KeyStream:
    """Parameter-init keys fold_in(key(seed), 1), fold_in(key(seed), 2), ... (duck-types nnx.Rngs).

    nnx.Rngs keeps its counter in a Variable; under nnx.eval_shape every increment of a traced
    counter builds an error message that walks the whole trace, which made the abstract VGGT-1B take
    ~20 s to build. A Python counter costs nothing and is just as deterministic.
    """

    def __init__(self, seed: int = 0):
        self.root, self.count = jax.random.key(seed), 0

    def params(self):
        self.count += 1
        return jax.random.fold_in(self.root, self.count)

    __call__ = params


@dataclass(frozen=True)
class Precision:
    """Where each dtype applies: bf16 matmul operands in the trunk, fp32 (or f64) elsewhere."""

    dtype: object = None  # matmul operand dtype of the trunk; None = same as the parameters
    param_dtype: object = jnp.float32

    @property
    def heads(self) -> Precision:  # the heads always run in full precision, as the official code
        return Precision(None, self.param_dtype)

    @classmethod
    def from_name(cls, name: str) -> Precision:
        if name == "float64":
            return cls(None, jnp.float64)
        if name == "bfloat16":
            return cls(jnp.bfloat16, jnp.float32)
        return cls(None, jnp.float32)


def linear(din: int, dout: int, prec: Precision, rngs: nnx.Rngs, bias: bool = True) -> nnx.Linear:
    return nnx.Linear(din, dout, use_bias=bias, dtype=prec.dtype, param_dtype=prec.param_dtype,
                      kernel_init=nnx.initializers.truncated_normal(0.02), rngs=rngs)


def layer_norm(dim: int, eps: float, prec: Precision, rngs: nnx.Rngs, affine: bool = True) -> nnx.LayerNorm:
    # Two-pass variance as PyTorch; the output promotes to at least float32 (autocast runs LN in fp32).
    return nnx.LayerNorm(dim, epsilon=eps, use_fast_variance=False, use_scale=affine, use_bias=affine,
                         param_dtype=prec.param_dtype, rngs=rngs)


def conv(din: int, dout: int, k: int, prec: Precision, rngs: nnx.Rngs, *, stride: int = 1, pad: int | str = 0,
         bias: bool = True, groups: int = 1) -> nnx.Conv:
    # PyTorch's symmetric integer padding, spelled out (never 'SAME', which pads (0, 1) for even inputs).
    padding = pad if isinstance(pad, str) else ((pad, pad), (pad, pad))
    return nnx.Conv(din, dout, (k, k), strides=stride, padding=padding, use_bias=bias, feature_group_count=groups,
                    dtype=prec.dtype, param_dtype=prec.param_dtype, rngs=rngs,
                    conv_general_dilated=conv_general_dilated)  # a backward XLA:CPU runs fast (ops/conv.py)


class ConvTranspose(nnx.Module):
    """ConvTranspose2d with stride == kernel and no padding: each input pixel paints one k×k tile.

    Written as an einsum so the PyTorch kernel (in, out, kh, kw) maps by a transpose, with no flip.
    """

    def __init__(self, din: int, dout: int, k: int, prec: Precision, rngs: nnx.Rngs):
        init = nnx.initializers.lecun_normal()
        self.kernel = nnx.Param(init(rngs.params(), (k, k, din, dout), prec.param_dtype))
        self.bias = nnx.Param(jnp.zeros((dout,), prec.param_dtype))
        self.k = k
        self.dtype = prec.dtype

    def __call__(self, x_nhwc):
        kern, bias = self.kernel[...], self.bias[...]
        if self.dtype is not None:
            x_nhwc, kern, bias = x_nhwc.astype(self.dtype), kern.astype(self.dtype), bias.astype(self.dtype)
        n, h, w, _ = x_nhwc.shape
        y = jnp.einsum("nijc,abco->niajbo", x_nhwc, kern)
        return y.reshape(n, h * self.k, w * self.k, -1) + bias


class LayerScale(nnx.Module):
    def __init__(self, dim: int, init_values: float, prec: Precision):
        self.gamma = nnx.Param(jnp.full((dim,), init_values, prec.param_dtype))

    def __call__(self, x):
        return x * self.gamma[...]  # fp32 gamma promotes a bf16 branch: the residual stays fp32


class Mlp(nnx.Module):
    def __init__(self, din: int, dhidden: int, dout: int, prec: Precision, rngs: nnx.Rngs, bias: bool = True):
        self.fc1 = linear(din, dhidden, prec, rngs, bias)
        self.fc2 = linear(dhidden, dout, prec, rngs, bias)

    def __call__(self, x):
        return self.fc2(jax.nn.gelu(self.fc1(x), approximate=False))  # exact erf GELU, as nn.GELU()
