"""Forward-pass throughput: time, tokens/s and achieved FLOP/s next to the machine's dense-matmul FLOP/s.

    python benchmarks/forward.py --config tiny --views 8 --size 70
    python benchmarks/forward.py --config vggt_1b --views 16 --size 518 --dtype bfloat16   # on a GPU

FLOPs come from XLA's cost analysis of the compiled forward; the roofline is a square matmul of the
same dtype timed on the same device. Random weights: speed does not depend on their values.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import vggt3_jax
from vggt3_jax.model import _forward


def _time(fn, *args, repeat: int):
    jax.block_until_ready(fn(*args))  # compile + warm up
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def matmul_roofline(dtype, n: int = 2048, repeat: int = 5) -> float:
    a = jnp.ones((n, n), dtype)
    f = jax.jit(lambda x: x @ x)
    with jax.default_matmul_precision("highest" if dtype != jnp.bfloat16 else "default"):
        t = _time(f, a, repeat=repeat)
    return 2 * n**3 / t


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="tiny", help="preset name or JSON file")
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--size", type=int, nargs="+", default=[70], help="H [W] in pixels (multiples of 14)")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    h, w = (args.size * 2)[:2]
    model = vggt3_jax.build_model(args.config, dtype=args.dtype)
    images = jnp.asarray(np.random.default_rng(0).uniform(size=(1, args.views, 3, h, w)), jnp.float32)
    with jax.default_matmul_precision(model.precision):
        compiled = _forward.lower(model.graphdef, model.state, images, 8).compile()
        flops = float((compiled.cost_analysis() or {}).get("flops", float("nan")))
        t = _time(lambda s, x: _forward(model.graphdef, s, x, 8), model.state, images, repeat=args.repeat)
    tokens = args.views * (1 + model.config.aggregator.num_register_tokens + (h // 14) * (w // 14))
    roof = matmul_roofline(jnp.bfloat16 if args.dtype == "bfloat16" else jnp.float32)
    print(f"device            {jax.devices()[0].device_kind} ({jax.default_backend()})")
    print(f"config            {model.config.name}  mixer={model.config.mixer.kind}  dtype={args.dtype}  "
          f"params={model.num_params() / 1e6:.1f}M")
    print(f"input             {args.views} views × {h}×{w}  ({tokens} tokens)")
    print(f"forward           {t * 1e3:.1f} ms   {tokens / t:,.0f} tokens/s")
    print(f"achieved          {flops / t / 1e9:,.2f} GFLOP/s  ({flops / 1e9:,.2f} GFLOP per forward, XLA count)")
    print(f"matmul roofline   {roof / 1e9:,.2f} GFLOP/s  (2048² {args.dtype} matmul)")
    print(f"ratio             {flops / t / roof:.3f} of the roofline")


if __name__ == "__main__":
    main()
