"""Peak host memory of a streamed reconstruction versus N: outputs in memory against the output sink.

    python benchmarks/host_memory.py                                   # demo model, 140 px, N = 16 ... 256
    python benchmarks/host_memory.py --views 64 512 --size 518 --checkpoint CKPT --chunk 4

Each (N, path) runs in a fresh process: it reconstructs N views from image files once (compiling
every step), resets the kernel's peak-RSS mark (/proc/self/clear_refs), reconstructs them again and
reads the peak (VmHWM) less the resident memory before the second run: what N views cost the host.
glibc's mmap threshold is pinned (MALLOC_MMAP_THRESHOLD_) so freed arrays go back to the kernel and
the first run's outputs do not hide the second's. The output bytes are those the run produced. In
memory the growth follows the outputs; out of core (`reconstruct(output_dir=)`, `infer.py
--out-of-core`) it stays flat. Linux only.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
DEMO = os.path.join(HERE, "..", "vggt3_jax", "demo", "model")


def _status(key: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(key))  # kB


def _write_views(folder: str, n: int, size: int) -> list[str]:
    import cv2

    rng = np.random.default_rng(0)
    base = (rng.random((size * 3 // 4, size, 3)) * 255).astype(np.uint8)
    paths = []
    for i in range(n):  # one smooth scene panned: real-looking, cheap to write
        img = np.roll(cv2.GaussianBlur(base, (0, 0), 3), 3 * i, axis=1)
        paths.append(os.path.join(folder, f"view_{i:05d}.png"))
        cv2.imwrite(paths[-1], img)
    return paths


def child(args) -> dict:
    """One measurement (in its own process)."""
    import vggt3_jax

    model = vggt3_jax.load_model(args.checkpoint)
    with tempfile.TemporaryDirectory() as tmp:
        paths = _write_views(tmp, args.n, args.size)
        run = dict(size=args.size, stream_chunk=args.chunk)

        def once(files, out):
            if args.path == "sink":
                rec = vggt3_jax.reconstruct(model, files, output_dir=out, **run)
                return sum(rec.predictions[k].nbytes for k in rec.predictions)
            rec = vggt3_jax.reconstruct(model, files, **run)
            return sum(v.nbytes for v in rec.predictions.values())

        once(paths, os.path.join(tmp, "warm"))
        gc.collect()
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset VmHWM to the current RSS
        before = _status("VmRSS:")
        out_bytes = once(paths, os.path.join(tmp, "out"))
        return {"views": args.n, "path": args.path, "growth": _status("VmHWM:") - before, "outputs": out_bytes}


def measure(n: int, path: str, size: int, chunk: int, checkpoint: str = DEMO) -> dict:
    """One child process's figures (also what tests/test_sink.py runs)."""
    cmd = [sys.executable, os.path.abspath(__file__), "--child", "--n", str(n), "--path", path, "--size", str(size),
           "--chunk", str(chunk), "--checkpoint", checkpoint]
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="131072")
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    return json.loads(out.splitlines()[-1])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", type=int, nargs="+", default=[16, 64, 256])
    p.add_argument("--size", type=int, default=140, help="model-input width, a multiple of 14")
    p.add_argument("--chunk", type=int, default=8, help="views per streamed step")
    p.add_argument("--checkpoint", default=DEMO)
    p.add_argument("--paths", nargs="+", default=["memory", "sink"], choices=["memory", "sink"])
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, help=argparse.SUPPRESS)
    p.add_argument("--path", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(child(args)))
        return
    print(f"{'N':>6} {'path':>7} {'outputs MiB':>12} {'host growth MiB':>16} {'growth/outputs':>15}")
    rows = []
    for n in args.views:
        for path in args.paths:
            r = measure(n, path, args.size, args.chunk, args.checkpoint)
            rows.append(r)
            print(f"{n:>6} {path:>7} {r['outputs'] / 2**20:>12.1f} {r['growth'] / 2**20:>16.1f} "
                  f"{r['growth'] / r['outputs']:>15.3f}", flush=True)
    return rows


if __name__ == "__main__":
    main()
