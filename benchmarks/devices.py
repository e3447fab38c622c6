"""Per-device memory of the sharded VGG-T³ forward versus the number of devices, read from the compiled program.

    python benchmarks/devices.py                     # small preset, 224 px, N = 64 … 512, 1/2/4/8 devices
    python benchmarks/devices.py --config vggt3_1b --size 392 518 --views 128 512   # on a real pod slice

On CPU, 8 fake devices (XLA's host-platform device count) stand in for accelerators: the figure is XLA's
buffer assignment of the SPMD program each device runs (arguments + outputs + temporaries), lowered from
shapes alone, so nothing is executed and N can be large. Fits bytes = a + b / devices per N (least
squares) and writes benchmarks/results/devices.{csv,png}.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys

if "jax" not in sys.modules:  # before JAX starts: the CPU platform then has 8 devices
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import vggt3_jax  # noqa: E402
from vggt3_jax import runtime  # noqa: E402
from vggt3_jax.config import ttt_config  # noqa: E402
from vggt3_jax.runtime.streaming import compiled_bytes  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def per_device_bytes(model, n: int, hw, devices: int) -> int:
    # a mesh even for one device: the same sharded program, so only the device count changes
    mesh = vggt3_jax.make_mesh(views=devices, devices=jax.devices()[:devices])
    shape = jax.ShapeDtypeStruct((1, n, 3, *hw), np.float32)
    return compiled_bytes(runtime.lower(model, "predict", shape, mesh=mesh).compile())


def fit(devices, values):
    """(a, b) of values ≈ a + b / devices, and the largest relative residual."""
    x = np.stack([np.ones(len(devices)), 1.0 / np.asarray(devices, float)], axis=1)
    (a, b), *_ = np.linalg.lstsq(x, np.asarray(values, float), rcond=None)
    resid = np.max(np.abs(x @ [a, b] - values) / np.asarray(values, float))
    return float(a), float(b), float(resid)


def plot(rows, fits, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    for n, (a, b, _) in fits.items():
        pts = [r for r in rows if r["views"] == n]
        d = np.array([r["devices"] for r in pts])
        line = ax.plot(d, [r["bytes"] / 2**20 for r in pts], "o", label=f"N = {n}")[0]
        dd = np.linspace(1, d.max(), 50)
        ax.plot(dd, (a + b / dd) / 2**20, "-", color=line.get_color(), alpha=0.6)
    ax.set(xlabel="devices", ylabel="per-device memory [MiB]", xscale="log", yscale="log",
           title="sharded VGG-T³ forward: a + b / devices")
    ax.set_xticks([1, 2, 4, 8], ["1", "2", "4", "8"])
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="small", help="a VGGT or VGG-T³ preset (VGGT ones get the TTT layer)")
    p.add_argument("--views", type=int, nargs="+", default=[64, 128, 256, 512])
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--size", type=int, nargs="+", default=[224])
    p.add_argument("--out", default=os.path.join(HERE, "results", "devices"))
    args = p.parse_args(argv)
    hw = tuple((args.size * 2)[:2])
    cfg = vggt3_jax.resolve_config(args.config)
    model = vggt3_jax.build_model(cfg if cfg.mixer.kind == "ttt" else ttt_config(cfg))
    rows = []
    print(f"{cfg.name} (TTT), {hw[0]}×{hw[1]} px, {jax.device_count()} {jax.default_backend()} devices; "
          "MiB per device (compiled)")
    print(f"{'N':>6}" + "".join(f"{d:>10}" for d in args.devices) + f"{'a MiB':>10}{'b MiB':>10}{'resid':>8}")
    fits = {}
    for n in args.views:
        got = [per_device_bytes(model, n, hw, d) for d in args.devices]
        rows += [dict(views=n, devices=d, bytes=b) for d, b in zip(args.devices, got)]
        fits[n] = fit(args.devices, got)
        a, b, r = fits[n]
        cells = "".join(f"{v / 2**20:>10.1f}" for v in got)
        print(f"{n:>6}{cells}{a / 2**20:>10.1f}{b / 2**20:>10.1f}{r:>8.1%}", flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["views", "devices", "bytes"])
        w.writeheader()
        w.writerows(rows)
    plot(rows, fits, args.out + ".png")
    print(f"wrote {args.out}.csv and {args.out}.png")


if __name__ == "__main__":
    main()
