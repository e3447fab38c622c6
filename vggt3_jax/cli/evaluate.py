"""`python eval.py`: score models on posed scenes; convert public layouts; generate synthetic scenes.

    python eval.py run SCENE [SCENE ...] --checkpoint CKPT [--views 24] [--output results/]
    python eval.py convert colmap SPARSE_DIR OUT --images DIR [--depth DIR] | tum FOLDER OUT --fx .. |
                           dtu FOLDER OUT | megadepth SCENE OUT | co3d CATEGORY OUT --sequence NAME
    python eval.py synthetic OUT_DIR --scenes 4 --views 24 --size 70
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from vggt3_jax.cli import console
from vggt3_jax.cli.common import (
    UsageError,
    add_run_args,
    check_exec_options,
    exec_options,
    run_command,
    with_mixer,
)
from vggt3_jax.io.atomic import write_json


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def markdown(rows: dict) -> str:
    """One table: a row per scene (and the mean), a column per metric."""
    cols = sorted({k for r in rows.values() for k in _flat(r)})
    lines = ["| scene | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, r in rows.items():
        f = _flat(r)
        lines.append(f"| {name} | " + " | ".join(f"{f[c]:.4g}" if isinstance(f.get(c), (int, float)) else "–"
                                                 for c in cols) + " |")
    return "\n".join(lines) + "\n"


def overall(results: dict) -> dict:
    flat = [_flat(r) for r in results.values()]
    keys = sorted({k for f in flat for k in f})
    return {k: float(np.mean([f[k] for f in flat if k in f])) for k in keys}


def cmd_run(args) -> int:
    import vggt3_jax
    from vggt3_jax.data.scenes import load_scene
    from vggt3_jax.eval import plots
    from vggt3_jax.eval.protocols import evaluate
    from vggt3_jax.io import export

    export.check_writable(args.output)
    opts = exec_options(args)
    t0 = time.perf_counter()
    model = vggt3_jax.load_model(args.checkpoint, config=args.config, progress=console.progress())
    console.loaded(args.checkpoint, model, time.perf_counter() - t0)
    model = with_mixer(model, args.mixer, args.checkpoint)
    check_exec_options(opts, model)
    results, pictures = {}, {}  # pictures: {file name: PNG}, a few hundred KB per scene
    for folder in console.bar(args.scenes, desc="scenes", unit="scene"):
        t = time.time()
        name = os.path.basename(os.path.normpath(folder))
        results[name], shown = evaluate(model, load_scene(folder), opts, num_views=args.views, return_predictions=True)
        pictures.update(plots.scene_pictures(name, shown))
        console.say(f"{name}: " + ", ".join(f"{k}={v:.4g}" for k, v in _flat(results[name]).items()
                                            if k.split(".")[-1] in ("ate", "mAA30", "abs_rel", "chamfer"))
                    + f" ({time.time() - t:.1f} s)")
    summary = {"checkpoint": args.checkpoint, "model": model.config.name, "mixer": model.config.mixer.kind,
               "views": args.views, "scenes": results, "mean": overall(results)}
    with export.staged_output(args.output) as tmp:
        write_json(os.path.join(tmp, "results.json"), summary)
        for name, r in results.items():
            with open(os.path.join(tmp, f"{name}.md"), "w") as f:
                f.write(markdown({name: r}))
        with open(os.path.join(tmp, "results.md"), "w") as f:
            f.write(markdown({**results, "**mean**": {k: v for k, v in summary["mean"].items()}}))
        for file, png in pictures.items():
            plots.write_png(os.path.join(tmp, file), png)
    console.final(f"scored {len(results)} scene{'s' if len(results) != 1 else ''} -> "
                  f"{os.path.join(args.output, 'results.json')} and results.md, {time.perf_counter() - t0:.1f} s "
                  f"on {console.device()}")
    return 0


def cmd_convert(args) -> int:
    from vggt3_jax.data import converters
    from vggt3_jax.data.scenes import write_scene

    if args.layout == "colmap":
        if not args.images:
            raise UsageError("convert colmap needs --images (the folder of the model's images)")
        scene = converters.from_colmap(args.src, args.images, args.depth, args.depth_scale)
    elif args.layout == "megadepth":
        scene = converters.from_megadepth(args.src)
    elif args.layout == "co3d":
        from vggt3_jax.data.co3d import from_co3d

        if not args.sequence:
            raise UsageError("convert co3d needs --sequence (a sequence name of the category)")
        scene = from_co3d(args.src, args.sequence, every=args.every)
    elif args.layout == "tum":
        K = np.array([[args.fx, 0, args.cx], [0, args.fy, args.cy], [0, 0, 1]])
        scene = converters.from_tum(args.src, K, args.depth_factor, every=args.every)
    else:
        scene = converters.from_dtu_idr(args.src)
    write_scene(args.out, scene)
    console.final(f"wrote {len(scene.names)} views -> {args.out}")
    return 0


def cmd_synthetic(args) -> int:
    from vggt3_jax.data.scenes import write_scene
    from vggt3_jax.data.synthetic import make_scene

    for i in range(args.scenes):
        write_scene(os.path.join(args.out, f"scene_{args.seed + i:04d}"),
                    make_scene(args.seed + i, args.views, (args.size, args.size)))
    console.final(f"wrote {args.scenes} scenes -> {args.out}")
    return 0


def build_parser():
    p = argparse.ArgumentParser(prog="eval.py", description="evaluate VGGT / VGG-T³ on posed scenes")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="score a model on scenes in the vggt3 scene format")
    r.add_argument("scenes", nargs="+")
    add_run_args(r, checkpoint_help="the model to score (as infer.py takes it)", checkpoint_required=True)
    r.add_argument("--views", type=int, default=None, help="use the first N views of each scene")
    r.add_argument("--output", default="eval_results")
    c = sub.add_parser("convert", help="public layouts -> the scene format")
    c.add_argument("layout", choices=["colmap", "tum", "dtu", "megadepth", "co3d"])
    c.add_argument("src", help="COLMAP sparse folder / TUM sequence folder / DTU IDR scene folder / MegaDepth "
                               "scene folder (dense0/...) / CO3Dv2 category folder")
    c.add_argument("out")
    c.add_argument("--images", help="COLMAP: the image folder")
    c.add_argument("--depth", help="COLMAP: a folder of depth maps, one per image (COLMAP .bin, .npy, 16-bit .png)")
    c.add_argument("--depth-scale", type=float, default=1.0, help="COLMAP: depth = stored value × this")
    c.add_argument("--sequence", help="CO3D: the sequence to convert")
    for k, v in (("fx", 517.3), ("fy", 516.5), ("cx", 318.6), ("cy", 255.3)):  # TUM fr1 defaults
        c.add_argument(f"--{k}", type=float, default=v)
    c.add_argument("--depth-factor", type=float, default=5000.0)
    c.add_argument("--every", type=int, default=1, help="TUM, CO3D: keep every k-th frame")
    console.add_console_args(c, cache=False)
    s = sub.add_parser("synthetic", help="procedural posed scenes with exact depth")
    s.add_argument("out")
    s.add_argument("--scenes", type=int, default=4)
    s.add_argument("--views", type=int, default=24)
    s.add_argument("--size", type=int, default=70)
    s.add_argument("--seed", type=int, default=0)
    console.add_console_args(s, cache=False)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    return run_command({"run": cmd_run, "convert": cmd_convert, "synthetic": cmd_synthetic}[args.command], args)
