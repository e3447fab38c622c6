"""The training step, measured: step time, images/s, peak device memory and achieved FLOP/s.

    python benchmarks/train_step.py                      # tiny and small presets on this machine (CPU)
    python benchmarks/train_step.py --smoke              # tiny only, seconds
    python benchmarks/train_step.py --configs vggt_1b --views 24 --batch 2 --size 518 \\
        --dtype bfloat16 --remat nothing_saveable        # the paper's recipe on one GPU (≤ 5 minutes)

Each preset is linearised into VGG-T³ with random weights built in place (nothing is downloaded); only
the global-attention layers train (`--trainable ttt`, the paper) unless `--trainable all`. The batch is
random images with random depth and cameras (speed does not depend on the values). The step is the
jitted `train.step.make_step` the Trainer runs (1 inner TTT step, AdamW, gradient clipping). FLOPs
and memory come from XLA's cost and memory analysis of that compiled step; the time is the median
of --repeat steps after a warm-up; the roofline is a square matmul timed on the same device.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from forward import matmul_roofline  # noqa: E402

from vggt3_jax.runtime.streaming import compiled_bytes  # noqa: E402
from vggt3_jax.train.loop import init_model  # noqa: E402
from vggt3_jax.train.step import TrainConfig, make_step, optimizer, schedule, split  # noqa: E402


def random_batch(b: int, s: int, h: int, w: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    f = 0.8 * max(h, w)
    K = np.broadcast_to(np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], np.float32), (b, s, 3, 3))
    ext = np.zeros((b, s, 3, 4), np.float32)
    ext[..., :3, :3] = np.eye(3)
    ext[..., :, 3] = rng.normal(scale=0.2, size=(b, s, 3))
    return {"images": rng.uniform(size=(b, s, 3, h, w)).astype(np.float32),
            "depth": rng.uniform(1, 3, (b, s, h, w)).astype(np.float32), "valid": np.ones((b, s, h, w), bool),
            "intrinsic": np.ascontiguousarray(K), "extrinsic": ext, "view_mask": np.ones((b, s), np.float32)}


def measure(config: str, b: int, s: int, hw, dtype: str, trainable: str, remat, repeat: int) -> dict:
    model = init_model("scratch", config).astype(dtype)
    cfg = TrainConfig(trainable=trainable, remat=remat, warmup=1)
    graphdef, train, frozen, rest = split(model.module, trainable)
    tx = optimizer(cfg)
    opt_state = tx.init(train)
    step = make_step(graphdef, tx, cfg)
    batch, lr = jax.device_put(random_batch(b, s, *hw)), np.float32(schedule(cfg, b * s)(1))
    compiled = step.lower(train, opt_state, frozen, rest, batch, lr).compile()
    flops = float((compiled.cost_analysis() or {}).get("flops", float("nan")))
    ts = []
    for i in range(repeat + 1):  # the first runs the compiled program once more: warm-up
        t = time.perf_counter()
        train, opt_state, metrics = compiled(train, opt_state, frozen, rest, batch, lr)
        jax.block_until_ready(metrics["total"])
        if i:
            ts.append(time.perf_counter() - t)
    t = float(np.median(ts))
    count = lambda tree: sum(int(np.prod(a.shape)) for a in jax.tree.leaves(tree))  # noqa: E731
    return dict(config=model.config.name, trainable=count(train), params=count((train, frozen, rest)), b=b, s=s,
                hw=hw, seconds=t, images_per_s=b * s / t, peak_bytes=compiled_bytes(compiled), flops=flops,
                loss=float(metrics["total"]))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["tiny", "small"])
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--batch", type=int, default=2, help="collections per step")
    p.add_argument("--size", type=int, nargs="+", default=None, help="H [W] (default: each preset's image size)")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    p.add_argument("--trainable", choices=["ttt", "all"], default="ttt")
    p.add_argument("--remat", default="none", help="a jax.checkpoint_policies name, or none")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--smoke", action="store_true", help="tiny preset, 2 views, one timed step")
    args = p.parse_args(argv)
    if args.smoke:
        args.configs, args.views, args.batch, args.repeat = ["tiny"], 2, 1, 1
    from vggt3_jax.config import resolve_config

    peak = matmul_roofline(np.float32 if args.dtype == "float32" else jax.numpy.bfloat16)
    print(f"device {jax.devices()[0].device_kind}; dense {args.dtype} matmul {peak / 1e12:.3f} TFLOP/s")
    print(f"{'config':<12} {'trainable/params':>18} {'b×s×H×W':>16} {'step s':>8} {'img/s':>8} {'peak MiB':>9} "
          f"{'GFLOP':>9} {'TFLOP/s':>8} {'of matmul':>9}")
    rows = []
    for name in args.configs:
        size = args.size or [resolve_config(name).dino.img_size]
        hw = tuple((size * 2)[:2])
        r = measure(name, args.batch, args.views, hw, args.dtype, args.trainable,
                    None if args.remat in ("none", "") else args.remat, args.repeat)
        rows.append(r)
        achieved = r["flops"] / r["seconds"]
        counts, shape = f"{r['trainable'] / 1e6:.2f}/{r['params'] / 1e6:.2f} M", f"{r['b']}×{r['s']}×{hw[0]}×{hw[1]}"
        print(f"{r['config']:<12} {counts:>18} {shape:>16} {r['seconds']:>8.3f} {r['images_per_s']:>8.2f} "
              f"{r['peak_bytes'] / 2**20:>9.1f} {r['flops'] / 1e9:>9.1f} {achieved / 1e12:>8.3f} "
              f"{achieved / peak:>9.1%}", flush=True)
    return rows


if __name__ == "__main__":
    main()
