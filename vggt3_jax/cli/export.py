"""`python infer.py export`: the network as a serialized `jax.export` program for other machines.

    python infer.py export --checkpoint C --views N [--size H W] --platforms cpu,cuda,tpu [--mesh M]
                           [--mode predict|map|query] [--map-views M] --output DIR

DIR gets program.jax_exported (Exported.serialize()), weights/ (a saved model: the weights the program
takes as arguments) and program.json (inputs, outputs, platforms, mesh, mode, model); read it back with
`vggt3_jax.load_exported(DIR)`. Exporting lowers only: nothing runs on an accelerator here.
"""

from __future__ import annotations

import os
import time

from vggt3_jax.checkpoints.names import DEMO_DIR
from vggt3_jax.cli.common import UsageError
from vggt3_jax.config.options import INFER_TTT_STEPS, TTT_STEP_CHOICES

PLATFORM_NAMES = ("cpu", "cuda", "rocm", "tpu")  # runtime/export.py PLATFORMS (not imported: a fast start)


def add_parser(sub):
    """The export subcommand's flags on `sub` (infer.py's subparsers)."""
    e = sub.add_parser("export", help="the network as a jax.export program for cpu/cuda/tpu (lowered here, run "
                                      "elsewhere)")
    e.add_argument("--checkpoint", help="weights file, Hugging Face folder or id, saved model, or demo (default: "
                                        "the bundled demo model)")
    e.add_argument("--config", help="preset name or JSON file (as load_model takes it)")
    from vggt3_jax.config import MIXERS

    e.add_argument("--mixer", choices=MIXERS, help="global mixer variant the checkpoint fits (as for reconstruct)")
    e.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32", help="compute dtype")
    e.add_argument("--views", type=int, required=True, help="views per scene the program takes (at most)")
    e.add_argument("--batch", type=int, default=1, help="scenes per call (default 1)")
    e.add_argument("--size", type=int, nargs=2, metavar=("H", "W"),
                   help="image height and width, multiples of 14 (default: the model's square image size)")
    e.add_argument("--platforms", default="cpu", help="comma-separated: cpu, cuda, rocm, tpu (default cpu)")
    e.add_argument("--mesh", help="shard over a V or DxV (data×views) mesh of this machine's devices")
    e.add_argument("--mode", choices=["predict", "map", "query"], default="predict")
    e.add_argument("--map-views", type=int, help="query: views of the mapped scene the program queries")
    e.add_argument("--ttt-steps", default=str(INFER_TTT_STEPS), choices=TTT_STEP_CHOICES,
                   help=f"TTT inner steps (default {INFER_TTT_STEPS})")
    e.add_argument("--output", required=True, help="output folder (new or empty, unless --overwrite)")
    e.add_argument("--overwrite", action="store_true", help="replace a non-empty --output (atomically)")
    return e


def _platforms(text: str) -> tuple[str, ...]:
    names = tuple(p.strip() for p in text.split(",") if p.strip())
    if not names or len(set(names)) != len(names) or any(p not in PLATFORM_NAMES for p in names):
        raise UsageError(f"--platforms {text}: expected distinct names among {', '.join(PLATFORM_NAMES)}, "
                         "comma-separated, e.g. cuda,tpu")
    return names


def _check_counts(args) -> None:
    for flag, value in (("--views", args.views), ("--batch", args.batch), ("--map-views", args.map_views)):
        if value is not None and value < 1:
            raise UsageError(f"{flag} {value}: expected a positive number")
    if (args.mode == "query") != (args.map_views is not None):
        raise UsageError("--map-views is the query program's scene size: give it with --mode query (only)")
    if args.size and any(d < 14 or d % 14 for d in args.size):
        raise UsageError(f"--size {args.size[0]} {args.size[1]}: expected positive multiples of 14 (the patch size)")


def cmd_export(args) -> int:
    import vggt3_jax
    from vggt3_jax.cli.common import parse_mesh, parse_steps, with_mixer
    from vggt3_jax.io.export import check_writable
    from vggt3_jax.runtime.exported import read_meta

    platforms = _platforms(args.platforms)
    _check_counts(args)
    check_writable(args.output, args.overwrite)
    mesh = parse_mesh(args.mesh)
    ckpt = args.checkpoint or os.path.join(DEMO_DIR, "model")
    model = with_mixer(vggt3_jax.load_model(ckpt, config=args.config, dtype=args.dtype, progress=True), args.mixer,
                       ckpt)
    h, w = args.size or (model.config.dino.img_size,) * 2
    t0 = time.time()
    path = vggt3_jax.save_exported(model, args.output, (args.batch, args.views, h, w), platforms=platforms, mesh=mesh,
                                   mode=args.mode, map_views=args.map_views, ttt_steps=parse_steps(args.ttt_steps),
                                   overwrite=True)  # a non-empty --output was refused above without --overwrite
    meta = read_meta(path)
    print(f"exported {model.config.name} ({args.mode}, {args.batch}×{args.views} views of {h}×{w}) for "
          f"{', '.join(platforms)}" + (f" on a {args.mesh} mesh" if mesh is not None else "") +
          f" -> {path}: program {meta['program_bytes'] / 2**20:.2f} MiB, {meta['weights']['count']} weight "
          f"arguments ({meta['weights']['bytes'] / 2**20:.1f} MiB in weights/), {time.time() - t0:.1f} s")
    return 0
