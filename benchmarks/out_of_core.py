"""Out-of-core VGG-T³ at thousands of views: seconds per view, host peak, device footprint and disk
versus N, plus one kill and resume at the largest N.

    python benchmarks/out_of_core.py                                     # N = 1,000 3,000 10,000
    python benchmarks/out_of_core.py --views 200 400 --kill-at 400 --out /tmp/ooc.json

Each N runs in a fresh process: the bundled demo model (the tiny VGG-T³ preset, trained: random weights
predict infinite focal lengths, which the run refuses; 70 px) reconstructs the first
N of a folder of synthetic photos (a textured pan, PNG) with `reconstruct(output_dir=)`, views streamed
--chunk at a time, after a warm-up run on 2 minibatches that compiles every step (the minibatch shape
is the same at every N). Measured around the timed run: wall seconds; the host's peak resident memory
less the resident memory before it (the kernel's VmHWM, reset through /proc/self/clear_refs); the
device footprint XLA assigns to the largest step (compiled memory analysis, `stats`); the resident
memory's peak in each phase (the layers, the camera head, the dense heads and what follows); the staging
folder's peak disk use (polled every 0.2 s) and the finished outputs' bytes. Then, at --kill-at, the
run is killed with SIGKILL (VGGT3_KILL_AT=passes:K, halfway through the mapping passes), started again
and timed, and its outputs compared byte for byte with the uninterrupted run's. Linux only.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import shutil
import subprocess
import sys
import threading
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def _status(key: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(key))  # kB


def _disk_bytes(folder: str) -> int:
    total = 0
    for root, _, files in os.walk(folder):
        for f in files:
            try:
                total += os.stat(os.path.join(root, f)).st_blocks * 512
            except OSError:
                pass  # a spill file replaced between listing and stat
    return total


def write_views(folder: str, n: int, size: int) -> list[str]:
    """n synthetic photos (one smooth texture panned), written once and reused by every N."""
    import cv2

    os.makedirs(folder, exist_ok=True)
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur((rng.random((size * 4, size * 4, 3)) * 255).astype(np.uint8), (0, 0), 2)
    paths = [os.path.join(folder, f"view_{i:05d}.png") for i in range(n)]
    for i, p in enumerate(paths):
        if not os.path.exists(p):
            y, x = (i // 97) % (3 * size), (7 * i) % (3 * size)
            cv2.imwrite(p, base[y:y + size, x:x + size])
    return paths


class _Phases(threading.Thread):
    """The peak resident memory (less `rss0`) before, during and after the camera head (RSS polled every
    20 ms): which phase sets the host peak."""

    def __init__(self, rss0: int):
        super().__init__(daemon=True)
        self.rss0, self.phase, self.peaks, self.stop = rss0, "layers", {}, threading.Event()

    def run(self):
        while not self.stop.wait(0.02):
            rss = _status("VmRSS:") - self.rss0
            self.peaks[self.phase] = max(self.peaks.get(self.phase, 0), rss)

    def around_camera(self, fn):
        def wrapped(*args, **kw):
            self.phase = "camera head"
            try:
                return fn(*args, **kw)
            finally:
                self.phase = "dense heads and after"
        return wrapped

    def mib(self) -> dict:
        return {k: round(v / 2**20, 1) for k, v in self.peaks.items()}


class _DiskPeak(threading.Thread):
    """The peak disk use of the folders beside `out` whose name starts with '.<out name>.' (staging)."""

    def __init__(self, out: str):
        super().__init__(daemon=True)
        self.out, self.peak, self.stop = out, 0, threading.Event()

    def run(self):
        parent, stem = os.path.dirname(self.out), "." + os.path.basename(self.out) + "."
        while not self.stop.wait(0.2):
            names = [n for n in os.listdir(parent) if n.startswith(stem)]
            self.peak = max(self.peak, sum(_disk_bytes(os.path.join(parent, n)) for n in names))


def child(args) -> dict:
    """One run at N views (in its own process)."""
    import vggt3_jax
    from vggt3_jax.runtime import streaming

    model = vggt3_jax.load_model("demo")
    paths = write_views(args.images, args.n, args.size)[: args.n]
    run = dict(size=args.size, stream_chunk=args.chunk)
    warm, kill = args.out + ".warm", os.environ.pop("VGGT3_KILL_AT", "")  # the kill aims at the timed run
    vggt3_jax.reconstruct(model, paths[: 2 * args.chunk], output_dir=warm, overwrite=True, **run)
    shutil.rmtree(warm)
    if kill:
        os.environ["VGGT3_KILL_AT"] = kill
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset VmHWM to the current resident size
    rss0, stats, disk = _status("VmRSS:"), {}, _DiskPeak(args.out)
    phases = _Phases(rss0)
    streaming._camera_head = phases.around_camera(streaming._camera_head)
    disk.start()
    phases.start()
    t = time.perf_counter()
    vggt3_jax.reconstruct(model, paths, output_dir=args.out, stats=stats, **run)
    seconds = time.perf_counter() - t
    disk.stop.set()
    phases.stop.set()
    disk.join()
    return dict(n=args.n, seconds=round(seconds, 2), s_per_view=round(seconds / args.n, 5),
                host_growth_mib=round((_status("VmHWM:") - rss0) / 2**20, 1),
                device_mib=round(stats.get("peak_device_bytes", 0) / 2**20, 2),
                staging_peak_mib=round(disk.peak / 2**20, 1), outputs_mib=round(_disk_bytes(args.out) / 2**20, 1),
                host_phase_peak_mib=phases.mib())


def _spawn(args, n: int, out: str, kill: str | None = None):
    cmd = [sys.executable, os.path.abspath(__file__), "--child", "--n", str(n), "--size", str(args.size),
           "--chunk", str(args.chunk), "--images", args.images, "--out-dir", out]
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", VGGT3_KILL_AT=kill or "")
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if kill:
        return r
    if r.returncode:
        raise SystemExit(f"N={n}: the run failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _identical(a: str, b: str) -> bool:
    pa, pb = os.path.join(a, "predictions"), os.path.join(b, "predictions")
    names = sorted(os.listdir(pa))
    return names == sorted(os.listdir(pb)) and filecmp.cmpfiles(pa, pb, names, shallow=False)[0] == names


def plot(rows, path: str, exponent: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["n"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    axes[0].loglog(n, [r["seconds"] for r in rows], "o-", label=f"measured (exponent {exponent:.2f})")
    axes[0].loglog(n, [rows[0]["seconds"] * k / n[0] for k in n], "--", color="grey", label="linear in N")
    axes[0].set(xlabel="views N", ylabel="run time [s]", title="out-of-core run time vs N")
    for key, label in (("host_growth_mib", "host peak growth"), ("device_mib", "device footprint"),
                       ("staging_peak_mib", "staging disk peak"), ("outputs_mib", "outputs on disk")):
        axes[1].loglog(n, [max(r[key], 1e-3) for r in rows], "o-", label=label)
    axes[1].set(xlabel="views N", ylabel="MiB", title="memory and disk vs N")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", type=int, nargs="+", default=[1000, 3000, 10000])
    p.add_argument("--size", type=int, default=70, help="model-input width (the tiny preset's 70 px)")
    p.add_argument("--chunk", type=int, default=100, help="views per streamed step")
    p.add_argument("--kill-at", type=int, default=None, help="N of the kill + resume (default: the largest)")
    p.add_argument("--work", default="/tmp/vggt3_out_of_core", help="scratch folder (photos and outputs)")
    p.add_argument("--out", help="write the figures as JSON here, and their plot beside it (.png)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, help=argparse.SUPPRESS)
    p.add_argument("--images", help=argparse.SUPPRESS)
    p.add_argument("--out-dir", dest="out_dir_child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        args.out = args.out_dir_child
        print(json.dumps(child(args)))
        return
    args.images = os.path.join(args.work, "photos")
    write_views(args.images, max(args.views), args.size)
    rows = []
    for n in args.views:
        out = os.path.join(args.work, f"out{n}")
        shutil.rmtree(out, ignore_errors=True)
        rows.append(_spawn(args, n, out))
        print(json.dumps(rows[-1]), flush=True)
    logs = np.log([[r["n"], r["seconds"]] for r in rows])
    slope = float(np.polyfit(logs[:, 0], logs[:, 1], 1)[0]) if len(rows) > 1 else float("nan")
    result = {"rows": rows, "time_exponent": round(slope, 3),
              "host_ratio": round(rows[-1]["host_growth_mib"] / rows[0]["host_growth_mib"], 3),
              "device_ratio": round(rows[-1]["device_mib"] / max(rows[0]["device_mib"], 1e-9), 3)}
    n = args.kill_at or max(args.views)
    killed_out = os.path.join(args.work, f"killed{n}")
    shutil.rmtree(killed_out, ignore_errors=True)
    import vggt3_jax

    passes = 1 + 2 * vggt3_jax.preset("tiny_ttt").aggregator.depth  # embed + layers × (frame, global)
    r = _spawn(args, n, killed_out, kill=f"passes:{passes // 2 + 1}")
    record = os.path.join(args.work, f".killed{n}.vggt3-run", "progress.json")
    with open(record) as f:  # what the killed run had recorded
        done = json.load(f)["done"]
    resumed = _spawn(args, n, killed_out)
    result["kill"] = {"n": n, "killed_exit": r.returncode, "recorded_when_killed": done,
                      "resumed_seconds": resumed["seconds"],
                      "identical_to_uninterrupted": _identical(killed_out, os.path.join(args.work, f"out{n}"))}
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
        plot(rows, os.path.splitext(args.out)[0] + ".png", slope)


if __name__ == "__main__":
    main()
