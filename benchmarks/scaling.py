"""Time and peak device memory versus the number of views N, per global mixer (the paper's Fig. 1b).

    python benchmarks/scaling.py                     # small preset, N = 8 ... 256, CPU-sized
    python benchmarks/scaling.py --views 8 16 32 64 128 256 512 1024 --config vggt_1b --size 518   # GPU

Modes: ttt (in memory), ttt_stream (minibatches of --chunk views, tokens kept where `host_offload="auto"`
puts them), ttt_stream_pinned / ttt_stream_numpy (kept in pinned host memory / as numpy copies), softmax,
softmax_entropy. Time is
the median of --repeat runs after a warm-up (compilation excluded). Peak device memory is XLA's
buffer assignment of the compiled program (arguments + outputs + temporaries), for streaming the
largest streamed step. Fits time ∝ N^α over N ≥ --fit-from and writes a CSV and a PNG.
"""

from __future__ import annotations

import argparse
import csv
import os
import time

import jax
import numpy as np

import vggt3_jax
from vggt3_jax import runtime
from vggt3_jax.config import MixerConfig
from vggt3_jax.runtime.streaming import compiled_bytes

HERE = os.path.dirname(os.path.abspath(__file__))


def _median_time(fn, repeat: int) -> float:
    jax.block_until_ready(fn())
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def _models(base):
    ttt = vggt3_jax.build_model(_ttt_cfg(base))
    softmax = vggt3_jax.build_model(base)
    entropy = vggt3_jax.build_model(base.replace(mixer=MixerConfig(kind="softmax_entropy")))
    return {"ttt": ttt, "ttt_stream": ttt, "ttt_stream_pinned": ttt, "ttt_stream_numpy": ttt, "softmax": softmax,
            "softmax_entropy": entropy}


def _ttt_cfg(base):
    from vggt3_jax.config import ttt_config

    return ttt_config(base)


def measure(mode: str, model, n: int, hw, args) -> dict:
    images = np.random.default_rng(n).uniform(size=(1, n, 3, *hw)).astype(np.float32)
    if mode.startswith("ttt_stream"):
        kw = dict(ttt_steps=args.ttt_steps, stream_chunk=min(args.chunk, n),
                  host_offload={"ttt_stream_pinned": "pinned_host", "ttt_stream_numpy": "numpy"}.get(mode, "auto"))
        stats = {}
        # the largest compiled memory analysis over every step the streamed run really executed
        runtime.run(model, "predict", images, stats=stats, **kw)
        mem = stats["peak_device_bytes"]
        t = _median_time(lambda: runtime.run(model, "predict", images, **kw)[0]["depth"], args.repeat)
    else:
        mem = compiled_bytes(runtime.lower(model, "predict", images, ttt_steps=args.ttt_steps).compile())
        x = jax.device_put(images)
        t = _median_time(lambda: model(x, ttt_steps=args.ttt_steps)["depth"], args.repeat)
    return dict(mode=mode, views=n, seconds=t, peak_bytes=mem)


def fit_exponent(rows, mode, key, n_min):
    """Slope of log(key) vs log(N) over N ≥ n_min (all measured N when fewer than 2 reach n_min)."""
    pts = [(r["views"], r[key]) for r in rows if r["mode"] == mode and r["views"] >= n_min]
    if len(pts) < 2:
        pts = [(r["views"], r[key]) for r in rows if r["mode"] == mode]
    if len(pts) < 2:
        return float("nan")
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def plot(rows, path, exps):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for mode in dict.fromkeys(r["mode"] for r in rows):
        pts = [r for r in rows if r["mode"] == mode]
        n = [r["views"] for r in pts]
        axes[0].loglog(n, [r["seconds"] for r in pts], "o-", label=f"{mode} (α={exps[mode]:.2f})")
        axes[1].loglog(n, [r["peak_bytes"] / 2**20 for r in pts], "o-", label=mode)
    axes[0].set(xlabel="views N", ylabel="forward time [s]", title="time vs N")
    axes[1].set(xlabel="views N", ylabel="peak device memory [MiB]", title="memory vs N")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="small")
    p.add_argument("--views", type=int, nargs="+", default=[8, 16, 32, 64, 128, 256])
    p.add_argument("--size", type=int, nargs="+", default=[224])
    p.add_argument("--modes", nargs="+", default=["ttt", "ttt_stream", "softmax", "softmax_entropy"])
    p.add_argument("--chunk", type=int, default=8, help="views per streamed minibatch")
    p.add_argument("--ttt-steps", type=int, default=2)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--softmax-max-gib", type=float, default=4.0, help="skip softmax runs whose logits exceed this")
    p.add_argument("--fit-from", type=int, default=32)
    p.add_argument("--out", default=os.path.join(HERE, "results", "scaling"))
    p.add_argument("--replot", action="store_true", help="re-fit and re-plot the existing CSV, measure nothing")
    args = p.parse_args(argv)
    hw = tuple((args.size * 2)[:2])
    base = vggt3_jax.resolve_config(args.config)
    rows = _read_csv(args.out + ".csv") if args.replot else _run(args, base, hw)
    report(rows, args, base, hw)


def _read_csv(path):
    with open(path) as f:
        return [dict(mode=r["mode"], views=int(r["views"]), seconds=float(r["seconds"]),
                     peak_bytes=int(r["peak_bytes"])) for r in csv.DictReader(f)]


def _run(args, base, hw):
    models = _models(base)
    tokens_per_view = 1 + base.aggregator.num_register_tokens + (hw[0] // 14) * (hw[1] // 14)
    rows = []
    for n in args.views:
        for mode in args.modes:
            logits = 4 * base.aggregator.num_heads * (n * tokens_per_view) ** 2
            if mode.startswith("softmax") and logits > args.softmax_max_gib * 2**30:
                print(f"{mode:<16} N={n:<5} skipped: attention logits alone need {logits / 2**30:.1f} GiB")
                continue
            r = measure(mode, models[mode], n, hw, args)
            rows.append(r)
            print(f"{mode:<16} N={n:<5} {r['seconds']:8.3f} s   peak {r['peak_bytes'] / 2**20:9.1f} MiB", flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["mode", "views", "seconds", "peak_bytes"])
        w.writeheader()
        w.writerows(rows)
    return rows


def report(rows, args, base, hw):
    exps = {m: fit_exponent(rows, m, "seconds", args.fit_from) for m in dict.fromkeys(r["mode"] for r in rows)}
    plot(rows, args.out + ".png", exps)
    print(f"\ndevice {jax.devices()[0].device_kind}; config {base.name}; {hw[0]}×{hw[1]}; "
          f"time exponents (fit over N ≥ {args.fit_from}, or all N a mode reached):")
    for m, e in exps.items():
        print(f"  {m:<16} α = {e:.3f}")
    by = {(r["mode"], r["views"]): r for r in rows}
    for n_hi in (256,):
        if ("ttt_stream", n_hi) in by and ("ttt_stream", 32) in by:
            print(f"streaming peak memory N={n_hi} / N=32: "
                  f"{by['ttt_stream', n_hi]['peak_bytes'] / by['ttt_stream', 32]['peak_bytes']:.3f}")
        if ("ttt_stream", n_hi) in by and ("ttt", n_hi) in by:
            print(f"streaming time / in-memory time at N={n_hi}: "
                  f"{by['ttt_stream', n_hi]['seconds'] / by['ttt', n_hi]['seconds']:.3f}")
    print(f"wrote {args.out}.csv and {args.out}.png")


if __name__ == "__main__":
    main()
