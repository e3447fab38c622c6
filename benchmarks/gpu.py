"""One accelerator, many views: VGG-T³ against softmax VGGT (and the official PyTorch VGGT when present).

    python benchmarks/gpu.py                 # one GPU, ≤ ~8 min: VGG-T³-1B bf16, N = 32, 128, 512, 1000
    python benchmarks/gpu.py --smoke         # any machine (CPU too): the tiny presets, N = 2, 4, 8, in seconds

Nothing is downloaded: random 1B weights are built in place (speed does not depend on their values).
For each N: time of one forward after a warm-up (median of --repeat), views/s, peak device memory
(`memory_stats()` peak where the backend reports one, else XLA's buffer assignment of the compiled program),
achieved FLOP/s (XLA's cost analysis of the in-memory program ÷ time) and its share of a bf16 matmul timed
in the same run. VGG-T³ streams in minibatches of --chunk views when the in-memory program would not fit the
device's free memory; softmax VGGT runs until it would not fit. The official PyTorch VGGT (its source in
third_party/official_vggt/, see vs_pytorch.py) runs at the same N under bf16 autocast when PyTorch sees a GPU.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

import vggt3_jax
from vggt3_jax import runtime
from vggt3_jax.runtime.streaming import compiled_bytes

HERE = os.path.dirname(os.path.abspath(__file__))


def _median(fn, repeat: int) -> float:
    fn()  # warm-up (compiles)
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def _device_stats():
    return jax.devices()[0].memory_stats() or {}


def _free_bytes() -> float:
    st = _device_stats()
    return st["bytes_limit"] - st.get("bytes_in_use", 0) if "bytes_limit" in st else float("inf")


def measure_jax(model, n: int, hw, args, stream: bool = False) -> dict:
    images = np.random.default_rng(n).uniform(size=(1, n, 3, *hw)).astype(np.float32)
    compiled = runtime.lower(model, "predict", jax.ShapeDtypeStruct(images.shape, images.dtype)).compile()
    need, flops = compiled_bytes(compiled), float((compiled.cost_analysis() or {}).get("flops", np.nan))
    streamed = stream or need > 0.9 * _free_bytes()
    row = dict(model=model.config.name + (" stream" if stream else ""), views=n, streamed=streamed, flops=flops)
    if streamed and model.config.mixer.kind != "ttt":
        return dict(row, status=f"needs {need / 2**30:.1f} GiB > free {_free_bytes() / 2**30:.1f} GiB")
    stats = {}
    if streamed:
        run = lambda: runtime.run(model, "predict", images, stream_chunk=args.chunk, stats=stats)  # noqa: E731
    else:
        x = jax.device_put(images)
        run = lambda: jax.block_until_ready(model(x)["depth"])  # noqa: E731
    try:
        t = _median(run, args.repeat)
    except Exception as e:  # an out-of-memory at run time ends this model's sweep
        if "RESOURCE_EXHAUSTED" not in str(e):
            raise
        return dict(row, status="out of memory")
    peak = _device_stats().get("peak_bytes_in_use") or stats.get("peak_device_bytes") or need
    return dict(row, seconds=t, peak_bytes=peak, status="ok")


def measure_torch(n: int, hw, args):
    """The official PyTorch VGGT under bf16 autocast, or None when PyTorch / a GPU / the source is absent."""
    sys.path.insert(0, HERE)
    from vs_pytorch import OFFICIAL, _official

    VGGT, _ = _official(OFFICIAL)
    if VGGT is None:
        return None
    import torch

    if not torch.cuda.is_available():
        return None
    if not hasattr(measure_torch, "model"):
        measure_torch.model = VGGT(enable_track=False).cuda().eval()
    x = torch.rand(1, n, 3, *hw, device="cuda")
    torch.cuda.reset_peak_memory_stats()

    def run():
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
            measure_torch.model(x)
        torch.cuda.synchronize()

    try:
        t = _median(run, args.repeat)
    except torch.OutOfMemoryError:
        torch.cuda.empty_cache()
        return dict(model="official torch", views=n, status="out of memory")
    return dict(model="official torch", views=n, seconds=t, peak_bytes=torch.cuda.max_memory_allocated(),
                status="ok", flops=np.nan, streamed=False)


def matmul_rate(dtype, n: int = 4096) -> float:
    a = jax.device_put(np.ones((n, n), np.float32)).astype(dtype)
    f = jax.jit(lambda x: x @ x)
    return 2 * n**3 / _median(lambda: jax.block_until_ready(f(a)), 5)


def _line(r, roof) -> str:
    if r["status"] != "ok":
        return f"{r['model']:<18}{r['views']:>6}  {r['status']}"
    rate = r["flops"] / r["seconds"]
    flops = f"{'–':>10}{'–':>9}" if np.isnan(rate) else f"{rate / 1e12:>10.2f}{rate / roof:>9.1%}"
    return (f"{r['model']:<18}{r['views']:>6}{'yes' if r['streamed'] else 'no':>9}{r['seconds']:>10.2f}"
            f"{r['views'] / r['seconds']:>10.1f}{r['peak_bytes'] / 2**30:>10.2f}{flops}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--smoke", action="store_true", help="tiny presets and N = 2, 4, 8: checks the script anywhere")
    p.add_argument("--views", type=int, nargs="+", default=None)
    p.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"), help="default 392 518")
    p.add_argument("--chunk", type=int, default=64, help="views per streamed minibatch")
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--no-torch", action="store_true", help="skip the official PyTorch model")
    p.add_argument("--also-stream", action="store_true",
                   help="VGG-T³ streamed at every N too (the default with --smoke), beside the in-memory rows")
    args = p.parse_args(argv)
    # the in-memory program is compiled once for its analysis and reused from this cache by the timed call
    jax.config.update("jax_compilation_cache_dir", os.environ.get("JAX_COMPILATION_CACHE_DIR", "/tmp/vggt3_jax_cc"))
    views = args.views or ([2, 4, 8] if args.smoke else [32, 128, 512, 1000])
    hw = tuple(args.size or ((70, 70) if args.smoke else (392, 518)))
    if args.smoke:
        args.chunk = min(args.chunk, 2)
    names = ("tiny_ttt", "tiny") if args.smoke else ("vggt3_1b", "vggt_1b")
    mm = 1024 if args.smoke else 4096
    roof = matmul_rate(jax.numpy.bfloat16, mm)
    print(f"device {jax.devices()[0].device_kind} ({jax.default_backend()}), bf16, {hw[0]}×{hw[1]} px; "
          f"bf16 matmul {roof / 1e12:.2f} TFLOP/s ({mm}², same run)")
    print(f"{'model':<18}{'N':>6}{'streamed':>9}{'s':>10}{'views/s':>10}{'peak GiB':>10}{'TFLOP/s':>10}{'of mm':>9}")
    for name in names:
        t = time.perf_counter()
        model = vggt3_jax.build_model(name, dtype="bfloat16")
        print(f"{name}: {model.num_params() / 1e6:,.1f} M parameters built in {time.perf_counter() - t:.1f} s")
        for stream in (False, True) if model.config.mixer.kind == "ttt" and (args.also_stream or args.smoke) \
                else (False,):
            for n in views:
                r = measure_jax(model, n, hw, args, stream)
                print(_line(r, roof), flush=True)
                if r["status"] != "ok":
                    break
        del model
    if not args.no_torch:
        for n in views:
            r = measure_torch(n, hw, args)
            if r is None:
                print("official torch: skipped (needs PyTorch with a GPU and third_party/official_vggt)")
                break
            print(_line(r, roof), flush=True)
            if r["status"] != "ok":
                break


if __name__ == "__main__":
    main()
