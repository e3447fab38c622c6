"""Softmax attention at VGGT-1B's shapes: each implementation of `ops.attention.sdpa`, and PyTorch's SDPA if present.

    python benchmarks/attention.py                  # frame (2 × 930 tokens) and global (1 × 1,860) attention
    python benchmarks/attention.py --tokens 930 --batch 8

Medians of --repeat runs after a warm-up, milliseconds per call, fp32; the max difference to the einsum
reference is printed beside each.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from vggt3_jax.ops.attention import attention_reference, sdpa


def _median_ms(fn, repeat: int) -> float:
    fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)) * 1e3


def _torch_ms(q, k, v, repeat: int) -> float | None:
    try:
        import torch
    except ImportError:
        return None
    qt, kt, vt = (torch.from_numpy(np.ascontiguousarray(np.swapaxes(t, 1, 2))) for t in (q, k, v))
    with torch.no_grad():
        return _median_ms(lambda: torch.nn.functional.scaled_dot_product_attention(qt, kt, vt), repeat)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shapes", nargs="+", default=["2x930", "1x1860"], help="BATCHxTOKENS, 16 heads of 64")
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"device {jax.devices()[0].device_kind} ({jax.default_backend()}), fp32, 16 heads × 64, ms per call")
    with jax.default_matmul_precision("highest"):
        for shape in args.shapes:
            b, n = map(int, shape.split("x"))
            q, k, v = (rng.normal(size=(b, n, 16, 64)).astype(np.float32) for _ in range(3))
            qj, kj, vj = map(jax.device_put, (q, k, v))
            want = np.asarray(jax.jit(lambda a, b_, c: attention_reference(a, b_, c, scale=0.125))(qj, kj, vj))
            for impl in ("library", "per_head"):
                f = jax.jit(lambda a, b_, c, impl=impl: sdpa(a, b_, c, impl=impl))
                err = float(np.max(np.abs(np.asarray(f(qj, kj, vj)) - want)))
                ms = _median_ms(lambda f=f: jax.block_until_ready(f(qj, kj, vj)), args.repeat)
                print(f"{b} × {n:>5} tokens  {impl:<10} {ms:8.1f}   max |Δ| {err:.1e}")
            t = _torch_ms(q, k, v, args.repeat)
            print(f"{b} × {n:>5} tokens  {'torch sdpa':<10} " + ("   (no torch)" if t is None else f"{t:8.1f}"))


if __name__ == "__main__":
    main()
