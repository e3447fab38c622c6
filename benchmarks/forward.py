"""Forward-pass throughput: time, tokens/s and achieved FLOP/s next to the machine's dense-matmul FLOP/s.

    python benchmarks/forward.py --config tiny --views 8 --size 70
    python benchmarks/forward.py --config tiny --views 8 --mixers softmax softmax_entropy ttt
    python benchmarks/forward.py --config vggt_1b --views 16 --size 294 518 --dtype bfloat16   # on a GPU

FLOPs come from XLA's cost analysis of the compiled forward; the roofline is a square matmul of the
same dtype timed on the same device. Random weights: speed does not depend on their values. With
several --mixers, each runs the same architecture with that global mixer, side by side in one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

import vggt3_jax
from vggt3_jax import runtime
from vggt3_jax.config import MixerConfig, ttt_config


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


def with_mixer(cfg, kind: str):
    if kind == cfg.mixer.kind:
        return cfg
    if kind == "ttt":
        return ttt_config(cfg)
    base = cfg if cfg.mixer.kind != "ttt" else cfg.replace(dino=dataclasses.replace(cfg.dino, has_mask_token=True))
    return base.replace(mixer=MixerConfig(kind=kind))


def measure(cfg, views: int, h: int, w: int, dtype: str, ttt_steps: int, repeat: int) -> dict:
    model = vggt3_jax.build_model(cfg, dtype=dtype)
    images = jax.device_put(np.random.default_rng(0).uniform(size=(1, views, 3, h, w)).astype(np.float32))
    compiled = runtime.lower(model, "predict", images, ttt_steps=ttt_steps).compile()
    flops = float((compiled.cost_analysis() or {}).get("flops", float("nan")))
    t = _time(lambda x: model(x, ttt_steps=ttt_steps)["depth"], images, repeat=repeat)
    tokens = views * (1 + cfg.aggregator.num_register_tokens + (h // 14) * (w // 14))
    return dict(mixer=cfg.mixer.kind, params=model.num_params(), time=t, tokens=tokens, flops=flops)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="tiny", help="preset name or JSON file")
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--size", type=int, nargs="+", default=[70], help="H [W] in pixels (multiples of 14)")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--mixers", nargs="+", default=None, choices=["softmax", "softmax_entropy", "ttt"],
                   help="global mixers to compare (default: the config's own)")
    p.add_argument("--ttt-steps", type=int, default=2)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    h, w = (args.size * 2)[:2]
    cfg = vggt3_jax.resolve_config(args.config)
    rows = [measure(with_mixer(cfg, m), args.views, h, w, args.dtype, args.ttt_steps, args.repeat)
            for m in (args.mixers or [cfg.mixer.kind])]
    roof = matmul_roofline(jnp.bfloat16 if args.dtype == "bfloat16" else jnp.float32)
    print(f"device   {jax.devices()[0].device_kind} ({jax.default_backend()})   config {cfg.name}   "
          f"dtype {args.dtype}   {args.views} views × {h}×{w} ({rows[0]['tokens']} tokens)")
    print(f"roofline {roof / 1e9:,.2f} GFLOP/s (2048² {args.dtype} matmul)")
    print(f"{'mixer':<16}{'params':>10}{'ms':>10}{'tokens/s':>12}{'GFLOP':>10}{'GFLOP/s':>10}{'roofline':>10}")
    for r in rows:
        rate = r["flops"] / r["time"]
        print(f"{r['mixer']:<16}{r['params'] / 1e6:>9.2f}M{r['time'] * 1e3:>10.1f}{r['tokens'] / r['time']:>12,.0f}"
              f"{r['flops'] / 1e9:>10.2f}{rate / 1e9:>10.2f}{rate / roof:>10.3f}")


if __name__ == "__main__":
    main()
