"""Peak host memory of the out-of-core preprocessing of a video against its length.

    python benchmarks/video_memory.py                                  # 640×480 MJPG, 100 and 1,000 frames
    python benchmarks/video_memory.py --frames 100 1000 3000 --codec mp4v --size 518 --mode pad

For each length a process writes a synthetic video with OpenCV (a textured image panned a few pixels a
frame, so the codec has real work), then a fresh process runs the loading `reconstruct(output_dir=)`
and `infer.py --out-of-core` do — `vggt3_jax.data.preprocess.load_images_to([video], ...)` with an fps
above the video's, so every frame is sampled, decoded, preprocessed and written to an on-disk array —
and reports its peak resident memory (getrusage ru_maxrss, and the kernel's VmHWM to check it) and its
resident memory before loading (after the imports). Frames that accumulated would add their bytes: "in
memory" is what the model inputs alone take as one float32 array, the least an in-memory load holds.
The videos are written in processes of their own because Linux carries the parent's peak into a child's
ru_maxrss across fork and exec: writing them here would be counted as the loading's. Linux only.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time


def write_video(path: str, frames: int, width: int = 640, height: int = 480, codec: str = "MJPG",
                fps: float = 30.0) -> str:
    import cv2
    import numpy as np  # here, not in the parent: its peak would carry into the children's ru_maxrss

    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur((rng.random((height, width + 4 * frames, 3)) * 255).astype(np.uint8), (0, 0), 2)
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*codec), fps, (width, height))
    if not writer.isOpened():
        raise SystemExit(f"OpenCV cannot write {codec} videos here; try --codec MJPG")
    for i in range(frames):
        writer.write(np.ascontiguousarray(base[:, 4 * i:4 * i + width]))
    writer.release()
    return path


def _status(key: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(key))  # kB


def child(args) -> dict:
    """One measurement, in its own process (its peak is this loading's alone)."""
    from vggt3_jax.data.preprocess import load_images_to

    before = _status("VmRSS:")
    t = time.time()
    with tempfile.TemporaryDirectory(dir=os.path.dirname(args.video)) as tmp:
        disk, frames = load_images_to([args.video], os.path.join(tmp, "images.npy"), mode=args.mode,
                                      size=args.size, fps=1000.0)
        shape, nbytes = disk.shape, disk.nbytes
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux
    return {"frames": len(frames), "shape": list(shape), "array_bytes": nbytes, "rss_before": before,
            "peak_rss": peak, "vm_hwm": _status("VmHWM:"), "seconds": time.time() - t}


def _run(*args) -> str:
    cmd = [sys.executable, os.path.abspath(__file__), *map(str, args)]
    return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout


def measure(video: str, size: int, mode: str) -> dict:
    return json.loads(_run("--child", "--video", video, "--size", size, "--mode", mode).splitlines()[-1])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, nargs="+", default=[100, 1000], help="video lengths to measure")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--codec", default="MJPG", help="OpenCV fourcc: MJPG (.avi) or mp4v (.mp4)")
    p.add_argument("--size", type=int, default=518, help="model-input width / long side")
    p.add_argument("--mode", default="crop", choices=["crop", "pad", "square"])
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--video", help=argparse.SUPPRESS)
    p.add_argument("--write", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(child(args)))
        return None
    if args.write:
        write_video(args.video, args.write, args.width, args.height, args.codec)
        return None
    ext = ".mp4" if args.codec.lower() in ("mp4v", "avc1", "h264") else ".avi"
    print(f"{'frames':>7} {'model inputs':>14} {'in memory MiB':>14} {'RSS before MiB':>15} {'peak RSS MiB':>13} "
          f"{'VmHWM MiB':>10} {'s':>6}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.frames:
            video = os.path.join(tmp, f"video_{n}{ext}")
            _run("--write", n, "--video", video, "--width", args.width, "--height", args.height, "--codec", args.codec)
            r = measure(video, args.size, args.mode)
            os.remove(video)
            rows.append(r)
            print(f"{r['frames']:>7} {'×'.join(map(str, r['shape'][1:])):>14} {r['array_bytes'] / 2**20:>14.0f} "
                  f"{r['rss_before'] / 2**20:>15.1f} {r['peak_rss'] / 2**20:>13.1f} {r['vm_hwm'] / 2**20:>10.1f} "
                  f"{r['seconds']:>6.1f}", flush=True)
    return rows


if __name__ == "__main__":
    main()
