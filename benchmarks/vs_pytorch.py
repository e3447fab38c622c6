"""The port against the official PyTorch VGGT on one machine: same weights, same inputs, interleaved runs.

    python benchmarks/vs_pytorch.py                          # VGGT-1B, 2 views 350×518, fp32
    python benchmarks/vs_pytorch.py --views 4 --repeat 5

Needs PyTorch (`pip install torch`) and the official source at facebookresearch/vggt @ 44b3afb (the fork
xianglic/vggt holds that commit unchanged); put its `vggt/` folder under third_party/official_vggt/, which
git ignores:

    git clone https://github.com/facebookresearch/vggt /tmp/vggt && git -C /tmp/vggt checkout 44b3afb
    mkdir -p third_party/official_vggt && cp -r /tmp/vggt/vggt third_party/official_vggt/

Without either it says so and exits 0. Random weights seeded in PyTorch are converted by the port's own
checkpoint loader (speed does not depend on their values; the outputs are compared to prove it is the same
network). Printed last: official/port, the median-time ratio (> 1: the port is faster), and the share of
the CPU's dense-matmul FLOP/s the port achieves over the whole forward (XLA cost analysis ÷ time ÷ a
matmul timed in the same run).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
OFFICIAL = os.path.join(HERE, "..", "third_party", "official_vggt")


def _official(path: str):
    """The official VGGT class, or None with the reason."""
    try:
        import torch  # noqa: F401
    except ImportError:
        return None, "PyTorch is not installed (pip install torch)"
    if not os.path.isdir(os.path.join(path, "vggt")):
        return None, f"the official source is not at {os.path.abspath(path)}/vggt (see this script's docstring)"
    sys.path.insert(0, os.path.abspath(path))
    from vggt.models.vggt import VGGT

    return VGGT, None


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def build_pair(VGGT, seed: int, tmp: str):
    """(official torch module, port Model) holding the same random weights."""
    import safetensors.torch
    import torch

    import vggt3_jax

    torch.manual_seed(seed)
    official = VGGT(enable_track=False).eval()
    path = os.path.join(tmp, "weights.safetensors")
    safetensors.torch.save_file({k: v.contiguous() for k, v in official.state_dict().items()}, path)
    # the official model is built without its track head (enable_track=False); the preset has one
    port = vggt3_jax.load_model(path, config=vggt3_jax.preset("vggt_1b").replace(track_head=None), progress=False)
    os.remove(path)
    return official, port


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", type=int, default=2)
    p.add_argument("--size", type=int, nargs=2, default=[350, 518], metavar=("H", "W"))
    p.add_argument("--repeat", type=int, default=3, help="timed runs of each, interleaved, after one warm-up")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--official", default=OFFICIAL, help="folder holding the official vggt/ package")
    args = p.parse_args(argv)
    VGGT, why = _official(args.official)
    if VGGT is None:
        print(f"skipped: {why}")
        return
    import jax
    import torch
    from forward import matmul_roofline

    from vggt3_jax import runtime

    torch.set_grad_enabled(False)
    with tempfile.TemporaryDirectory() as tmp:
        official, port = build_pair(VGGT, args.seed, tmp)
    h, w = args.size
    images = np.random.default_rng(args.seed).uniform(size=(1, args.views, 3, h, w)).astype(np.float32)
    x_t, x_j = torch.from_numpy(images), jax.device_put(images)
    compiled = runtime.lower(port, "predict", x_j).compile()
    flops = float((compiled.cost_analysis() or {}).get("flops", float("nan")))

    run_t = lambda: official(x_t)  # noqa: E731
    run_j = lambda: jax.block_until_ready(port(x_j))  # noqa: E731
    t_first = _timed(run_j)  # includes the port's compile
    out_t, out_j = official(x_t), port(x_j)
    for key in ("depth", "world_points", "pose_enc"):
        ref = out_t[key].numpy()
        err = float(np.max(np.abs(np.asarray(out_j[key]) - ref)) / max(float(np.max(np.abs(ref))), 1e-30))
        print(f"same network: {key:<13} max |port − official| / max|official| = {err:.1e}")
    times = {"official": [], "port": []}
    for _ in range(args.repeat):
        times["official"].append(_timed(run_t))
        times["port"].append(_timed(run_j))
    roof = matmul_roofline(np.float32)
    t_o, t_p = (float(np.median(times[k])) for k in ("official", "port"))
    print(f"machine  {os.cpu_count()} CPU cores, jax {jax.__version__} ({jax.default_backend()}), "
          f"torch {torch.__version__}, {torch.get_num_threads()} torch threads")
    print(f"input    VGGT-1B fp32, {args.views} views × {h}×{w}; first port call (with compile) {t_first:.1f} s")
    print(f"official {t_o:8.2f} s   runs {', '.join(f'{t:.2f}' for t in times['official'])}")
    print(f"port     {t_p:8.2f} s   runs {', '.join(f'{t:.2f}' for t in times['port'])}")
    print(f"port     {flops / 1e9:,.0f} GFLOP (XLA cost analysis) → {flops / t_p / 1e9:.1f} GFLOP/s; "
          f"dense fp32 matmul {roof / 1e9:.1f} GFLOP/s → {flops / t_p / roof:.0%} of it")
    print(f"official/port = {t_o / t_p:.2f}")


if __name__ == "__main__":
    sys.path.insert(0, HERE)
    main()
