"""Peak host memory of putting an on-disk reconstruction into known poses' frame and at the original size,
against its number of views.

    python benchmarks/frame_memory.py                      # 32 and 256 views, 70×56 model, 320×240 originals
    python benchmarks/frame_memory.py --views 32 512 --orig 480 640

For each count a process writes a synthetic on-disk reconstruction (predictions/ as `infer.py
--out-of-core` leaves it: images, depth, confidences, point maps, cameras, frames.json with crop offsets),
a view at a time; a fresh process then opens it, runs `Reconstruction.in_frame` (10 given poses) and
`at_original_size`, both a block of views at a time into predictions/.derived/, and reports its peak
resident memory (getrusage ru_maxrss; separate processes because Linux carries a parent's peak into a
child's) beside the bytes the original-size arrays take on disk. Linux only.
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

HERE = os.path.dirname(os.path.abspath(__file__))


def write(folder: str, views: int, orig_hw) -> None:
    import numpy as np

    import vggt3_jax  # noqa: F401  (the package first, as users import it)
    from vggt3_jax.data.images import Frame
    from vggt3_jax.data.preprocess import preprocess_u8
    from vggt3_jax.io.sink import write_frames
    from vggt3_jax.io.store import DiskArray

    _, off, scale = preprocess_u8(np.zeros((*orig_hw, 3), np.uint8), "crop", 70)
    h, w = 56, 70
    pred = os.path.join(folder, "predictions")
    os.makedirs(pred)
    shapes = {"images": (3, h, w), "depth": (h, w, 1), "depth_conf": (h, w), "world_points": (h, w, 3),
              "world_points_conf": (h, w), "world_points_from_depth": (h, w, 3)}
    arrays = {k: DiskArray.create(os.path.join(pred, f"{k}.npy"), (views, *s), np.float32) for k, s in shapes.items()}
    rng = np.random.default_rng(0)
    for i in range(views):
        for k, s in shapes.items():
            arrays[k].write(i, (1.0 + rng.random((1, *s))).astype(np.float32))
    ang = np.linspace(0, 2 * np.pi, views, endpoint=False)
    ext = np.zeros((views, 3, 4), np.float32)
    ext[:, 0, 0] = ext[:, 2, 2] = np.cos(ang)
    ext[:, 0, 2], ext[:, 2, 0], ext[:, 1, 1] = np.sin(ang), -np.sin(ang), 1
    ext[:, 2, 3] = 2.0
    K = np.tile(np.array([[60, 0, w / 2], [0, 60, h / 2], [0, 0, 1]], np.float32), (views, 1, 1))
    np.save(os.path.join(pred, "extrinsic.npy"), ext)
    np.save(os.path.join(pred, "intrinsic.npy"), K)
    np.save(os.path.join(pred, "pose_enc.npy"), np.zeros((views, 9), np.float32))
    write_frames(pred, [Frame(f"v{i:05d}.png", "<array>", tuple(orig_hw), off, scale) for i in range(views)])


def transform(folder: str) -> dict:
    import numpy as np

    from vggt3_jax.reconstruction import Reconstruction

    start = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    rec = Reconstruction.open(folder)
    given = {i: np.asarray(rec.extrinsic[i], np.float64) * [1, 1, 1, 3.0] for i in range(0, 10)}
    out = rec.in_frame(given).at_original_size()
    disk = sum(v.nbytes for v in out.predictions.values() if hasattr(v, "path"))
    return {"seconds": time.perf_counter() - t, "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "after_imports_mib": start / 1024, "disk_mib": disk / 2**20, "views": len(rec.frames)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="+", default=[32, 256])
    ap.add_argument("--orig", type=int, nargs=2, default=[240, 320], metavar=("H", "W"))
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        kind, folder = args.child
        if kind == "write":
            write(folder, *json.loads(os.environ["FRAME_MEMORY_ARGS"]))
        else:
            print(json.dumps(transform(folder)))
        return 0
    env = dict(os.environ, PYTHONPATH=os.path.dirname(HERE), JAX_PLATFORMS="cpu")
    print("| views | originals | peak RSS (MiB) | RSS after imports (MiB) | new arrays on disk (MiB) | seconds |")
    print("|---|---|---|---|---|---|")
    for n in args.views:
        with tempfile.TemporaryDirectory() as tmp:
            folder = os.path.join(tmp, "rec")
            subprocess.run([sys.executable, __file__, "--child", "write", folder], check=True,
                           env=dict(env, FRAME_MEMORY_ARGS=json.dumps([n, args.orig])))
            res = subprocess.run([sys.executable, __file__, "--child", "transform", folder], check=True, env=env,
                                 capture_output=True, text=True)
            r = json.loads(res.stdout.strip().splitlines()[-1])
            print(f"| {r['views']} | {args.orig[1]}×{args.orig[0]} | {r['peak_mib']:.0f} | "
                  f"{r['after_imports_mib']:.0f} | {r['disk_mib']:.0f} | {r['seconds']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
