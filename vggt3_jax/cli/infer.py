"""`python infer.py`: reconstruct (default), localize, convert, view, export, app (the web page: cli/app.py).

Bad input (paths, images, checkpoints, output folders) ends with one line on stderr naming the
culprit and what was expected, exit code 2, no traceback and no partial outputs.
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import shlex
import shutil
import sys
import time

from vggt3_jax.checkpoints.names import DEMO_DIR, DEMO_NAME  # the bundled model/ and example/ (vggt3_jax/demo)
from vggt3_jax.cli import console
from vggt3_jax.cli import frame as frame_cli
from vggt3_jax.cli.app import add_parser as add_app_parser
from vggt3_jax.cli.app import cmd_app
from vggt3_jax.cli.common import (
    UsageError,
    add_run_args,
    check_exec_options,
    exec_options,
    run_command,
    with_mixer,
)
from vggt3_jax.cli.export import add_parser as add_export_parser
from vggt3_jax.cli.export import cmd_export

COMMANDS = ("reconstruct", "localize", "convert", "view", "export", "app")


def _add_model_args(p, fits: bool = True):
    add_run_args(p, checkpoint_help="weights file (.safetensors/.pt), Hugging Face folder, Hugging Face id "
                                    "(org/name, e.g. facebook/VGGT-1B: through the hub cache), saved model, "
                                    "or demo (default: the bundled demo model; a local folder named demo is "
                                    "./demo)", fits=fits)
    p.add_argument("--model", choices=["vggt", "vggt3", "auto"], default="auto",
                   help="the kind of model the checkpoint must be (default: whatever it is)")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    p.add_argument("--mode", choices=["crop", "pad", "square"], default="crop",
                   help="official preprocessing: crop (width --size, rows beyond it cut), pad (long side --size, "
                        "white to a square) or square (black to a square, then resized)")
    p.add_argument("--fps", type=float, default=1.0, help="frames per second sampled from videos")
    p.add_argument("--size", type=int, default=None, help="model-input width (crop) or long side (pad, square), "
                                                         "a multiple of 14 (default: the model's own image "
                                                         "size, 518 for the official models)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="infer.py", description="VGGT / VGG-T³ reconstruction from photos")
    sub = parser.add_subparsers(dest="command")
    r = sub.add_parser("reconstruct", help="images/folders/videos -> cameras, depth, points, COLMAP (default)")
    r.add_argument("inputs", nargs="*", help="images, folders of images, or videos")
    _add_model_args(r)
    r.add_argument("--conf-percentile", type=float, default=50.0, help="drop points below this confidence "
                                                                        "percentile (0-100)")
    r.add_argument("--points", choices=["depth", "pointmap"], default="depth",
                   help="points from unprojected depth (default) or the point head")
    r.add_argument("--output", default="output", help="output folder (new or empty, unless --overwrite)")
    r.add_argument("--overwrite", action="store_true", help="replace a previous run's outputs in --output "
                                                            "(atomically; a folder of other files is refused)")
    r.add_argument("--out-of-core", action="store_true",
                   help="write images and per-view outputs to --output/predictions/ as they are produced and "
                        "stream the views (--stream-chunk auto unless given): host memory stays flat in the "
                        "number of views, which disk bounds instead. Resumable: the same command after a "
                        "kill continues where it stopped")
    r.add_argument("--restart", action="store_true", help="with --out-of-core: discard an interrupted run's "
                                                          "progress instead of continuing it")
    r.add_argument("--ba", action="store_true", help="refine the cameras by bundle adjustment (pycolmap) on "
                                                     "features matched across overlapping views")
    r.add_argument("--intrinsics", help="known intrinsics at the original image size: JSON (3×3 shared, or per "
                                        "image name) or a COLMAP cameras.txt; fixed in --ba, else they replace "
                                        "the predicted ones")
    r.add_argument("--focal-px", type=float, help="known focal length in original pixels (principal point at "
                                                  "the image centre); like --intrinsics")
    frame_cli.add_args(r)
    q = sub.add_parser("localize", help="poses of new images in a reconstructed scene")
    q.add_argument("images", nargs="+")
    q.add_argument("--scene", required=True, help="a reconstruction folder (with scene.npz) or a scene .npz")
    _add_model_args(q, fits=False)  # the scene's fast weights are fitted already: no --ttt-steps
    q.add_argument("--output", help="write poses.json here (default: the scene folder)")
    c = sub.add_parser("convert", help="convert an official checkpoint once into a fast-loading saved model")
    c.add_argument("checkpoint", help="as --checkpoint: a weights file, Hugging Face folder or id, saved model")
    c.add_argument("output")
    c.add_argument("--config")
    c.add_argument("--overwrite", action="store_true")
    console.add_console_args(c, cache=False)
    v = sub.add_parser("view", help="open a reconstruction in a viser web viewer")
    v.add_argument("folder")
    v.add_argument("--port", type=int, default=8080, help="port (the next free one if taken; the address is printed)")
    v.add_argument("--host", default="127.0.0.1", help="interface to listen on (0.0.0.0: reachable from other "
                                                       "machines, e.g. a remote GPU box; default: this machine only)")
    console.add_console_args(v, cache=False)
    add_export_parser(sub)
    add_app_parser(sub)
    return parser


def _fps(fps: float) -> float:
    if not (math.isfinite(fps) and fps > 0):
        raise UsageError(f"--fps {fps:g}: expected a positive number of frames per second, e.g. 1 or 0.5")
    return fps


def _size(size: int | None) -> int | None:
    if size is None:
        return None
    if size < 14 or size % 14:
        raise UsageError(f"--size {size}: expected a positive multiple of 14 (the patch size), e.g. 518")
    return size


def load(args):
    import vggt3_jax

    ckpt = args.checkpoint
    if ckpt is None:
        ckpt = os.path.join(DEMO_DIR, "model")
        if not os.path.isdir(ckpt):
            raise UsageError("no bundled demo model in this installation; pass --checkpoint (a VGGT or "
                             "VGG-T³ weights file, Hugging Face folder or id, or saved model; see the README)")
    t = time.perf_counter()
    model = vggt3_jax.load_model(ckpt, config=args.config, dtype=args.dtype, progress=console.progress())
    console.loaded("demo model" if _is_demo(args.checkpoint) else ckpt, model, time.perf_counter() - t)
    if args.size is None:  # every model runs at its own image size by default (518 for the official ones)
        args.size = model.config.dino.img_size
    kind = "vggt3" if model.config.is_ttt else "vggt"
    if args.model != "auto" and args.model != kind:
        raise UsageError(f"{ckpt}: this is a {kind} checkpoint; --model {args.model} expected a {args.model} one")
    return with_mixer(model, args.mixer, ckpt)


def _is_demo(checkpoint: str | None) -> bool:
    """Whether --checkpoint means the bundled demo model (omitted, 'demo', or its folder by path)."""
    if checkpoint is None or checkpoint == DEMO_NAME:
        return True
    model = os.path.join(DEMO_DIR, "model")
    return os.path.exists(checkpoint) and os.path.realpath(checkpoint) == os.path.realpath(model)


def _warn_demo(checkpoint: str | None, files: list[str]) -> None:
    """The loud line when the toy demo model is pointed at anything but the bundled example."""
    example = os.path.realpath(os.path.join(DEMO_DIR, "example")) + os.sep
    if _is_demo(checkpoint) and not all((os.path.realpath(f) + os.sep).startswith(example) for f in files):
        console.warn(console.DEMO_WARNING)


def _peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def _views(n: int) -> str:
    return f"{n} view" + ("s" if n != 1 else "")


def cmd_reconstruct(args) -> int:
    # imported before any long work: trimesh's first import catches BaseException, which would swallow
    # a Ctrl-C that arrives while it runs (the run then finished with exit 0)
    import trimesh  # noqa: F401

    import vggt3_jax
    from vggt3_jax.data import list_inputs
    from vggt3_jax.io import export

    if not args.inputs:
        if not os.path.isdir(os.path.join(DEMO_DIR, "example")):
            raise UsageError("no images given and no bundled example scene yet; usage: python infer.py "
                             "IMAGES_OR_FOLDER --checkpoint CKPT [--output DIR]")
        args.inputs = [os.path.join(DEMO_DIR, "example")]
    if not 0 <= args.conf_percentile <= 100:
        raise UsageError(f"--conf-percentile {args.conf_percentile}: expected a percentile in [0, 100]")
    _check_camera_args(args)
    frame_cli.check(args)
    opts, _, _ = exec_options(args), _size(args.size), _fps(args.fps)
    files, _ = list_inputs(args.inputs)  # bad paths are reported before any model is loaded
    export.check_writable(args.output, args.overwrite, inputs=files)
    _warn_demo(args.checkpoint, files)
    t0 = time.perf_counter()
    model = load(args)  # also settles --size
    check_exec_options(opts, model)
    if args.out_of_core and opts.stream_chunk is None and model.config.is_ttt:
        opts = opts.replace(stream_chunk="auto")
    run = dict(mode=args.mode, fps=args.fps, size=args.size)
    save = dict(conf_percentile=args.conf_percentile, source=args.points, flags=args)
    if args.out_of_core:
        summary = _out_of_core(model, files, opts, args, run, save)
    else:
        rec = _cameras(_run(vggt3_jax.reconstruct, model, files, opts, **run), args, model)
        summary = _save(rec, args.output, args.output, overwrite=args.overwrite, **save)
    console.final(f"reconstructed {_views(summary['views'])} -> {summary['out_dir']}: {summary['points']:,} points "
                  f"kept (conf ≥ p{args.conf_percentile:g}), {time.perf_counter() - t0:.1f} s on {console.device()}, "
                  f"peak host memory {_peak_rss_gib():.2f} GiB; next: python infer.py view {shlex.quote(args.output)}")
    return 0


def _out_of_core(model, files, opts, args, run: dict, save: dict) -> dict:
    """The resumable run: its staging folder keeps each phase's outputs as it completes; the folder's
    contents become --output only at the end (exports included)."""
    from vggt3_jax.io.atomic import resumable_dir
    from vggt3_jax.reconstruction import build

    fp = build.fingerprint(model, files, opts, **run)
    with resumable_dir(args.output, args.overwrite, fp, inputs=files, restart=args.restart) as (tmp, journal):
        if journal.resumed:
            console.say(f"continuing the interrupted run in {tmp} ({_progress(journal, model)})")
        rec = _run(build.into_folder, model, files, opts, folder=tmp, journal=journal, pristine=True, **run)
        summary = journal.get("exports") or _save(rec, tmp, args.output, **save)
        journal.record("exports", summary)
        shutil.rmtree(os.path.join(tmp, build.PRISTINE), ignore_errors=True)
    return summary | {"out_dir": os.path.abspath(args.output)}


def _progress(journal, model) -> str:
    passes = 1 + 2 * model.config.aggregator.depth
    if journal.get("predictions"):
        return "predictions done, exports next"
    if journal.get("heads"):
        return f"all {passes} passes done, heads: {journal.get('heads')} minibatches"
    return f"{journal.get('passes', 0)} of {passes} passes over the views done"


def _run(fn, model, files, opts, **kw):
    """fn(model, files, opts, **kw) -> its reconstruction, its compile + run time said."""
    t = time.perf_counter()
    with console.compiling() as c:
        rec = fn(model, files, opts, **kw)
    console.say(console.ran_line(_views(len(rec.frames)), time.perf_counter() - t, c))
    return rec


def _save(rec, folder: str, shown: str, flags=None, **kw) -> dict:
    if flags is not None:  # --poses, --shared-camera, --depth-size: their last steps (cli/frame.py)
        rec = frame_cli.before_save(rec, flags)
        kw.update(frame_cli.save_options(flags))
    t = time.perf_counter()
    summary = rec.save(folder, **kw)
    console.say(f"saved {_views(summary['views'])} -> {shown} in {time.perf_counter() - t:.1f} s")
    return summary


def _check_camera_args(args):
    """--intrinsics / --focal-px problems before any work (the file's content is read once the images are)."""
    from vggt3_jax.data.images import InputError

    if args.intrinsics and args.focal_px is not None:
        raise UsageError("give --intrinsics or --focal-px, not both")
    if args.out_of_core and (args.ba or args.intrinsics or args.focal_px is not None):
        raise UsageError("--out-of-core keeps the views on disk; --ba, --intrinsics and --focal-px read every "
                         "view into memory: run them without --out-of-core")
    if args.focal_px is not None and not args.focal_px > 0:
        raise UsageError(f"--focal-px {args.focal_px:g}: expected a positive focal length in original pixels")
    if args.intrinsics and not os.path.isfile(args.intrinsics):
        raise InputError(f"{args.intrinsics}: no such file; expected intrinsics as JSON or a COLMAP cameras.txt")


def _known_intrinsics(args, frames):
    from vggt3_jax.reconstruction.intrinsics import from_focal, read_intrinsics

    if args.intrinsics:
        return read_intrinsics(args.intrinsics, frames)
    return from_focal(args.focal_px, frames) if args.focal_px is not None else None


def _cameras(rec, args, model):
    """--ba and known intrinsics: bundle adjustment (with the intrinsics fixed), or the intrinsics alone."""
    K = _known_intrinsics(args, rec.frames)
    if args.ba:
        if len(rec.frames) < 2:
            console.say("bundle adjustment needs at least 2 views: skipped")
            return rec if K is None else rec.with_intrinsics(K)
        rec, given = frame_cli.aligned(rec, args)  # --poses first: BA holds them fixed in their frame
        t = time.perf_counter()
        rec = frame_cli.refine(rec, model, args, given, intrinsics=K, progress=console.progress())
        for line in rec.refine_report.lines():
            console.say(line)
        console.say(f"bundle adjustment took {time.perf_counter() - t:.1f} s")
    elif K is not None:
        rec = rec.with_intrinsics(K)
        console.say("known intrinsics replace the predicted ones (poses and depth are the model's; --ba refines the "
              "poses for them)")
    return rec


def cmd_localize(args) -> int:
    import numpy as np

    import vggt3_jax
    from vggt3_jax.data import load_images
    from vggt3_jax.io import export
    from vggt3_jax.reconstruction import check_finite

    path = os.path.join(args.scene, "scene.npz") if os.path.isdir(args.scene) else args.scene
    opts = exec_options(args)
    t0 = time.perf_counter()
    scene = vggt3_jax.Scene.load(path)
    _warn_demo(args.checkpoint, args.images)
    model = load(args)
    check_exec_options(opts, model)
    if model.config.to_dict()["aggregator"] != scene.config["aggregator"] or not model.config.is_ttt:
        raise UsageError(f"{path}: the scene was made by a different model than {args.checkpoint or 'the demo'}")
    _size(args.size), _fps(args.fps)
    images, frames = load_images(args.images, mode=args.mode, size=args.size, fps=args.fps)
    if tuple(images.shape[-2:]) != tuple(scene.image_size):
        raise UsageError(f"query images preprocess to {images.shape[-2]}×{images.shape[-1]} but the scene was "
                         f"mapped at {scene.image_size[0]}×{scene.image_size[1]}; use images of the same aspect "
                         "ratio and --mode")
    t = time.perf_counter()
    with console.compiling() as c:
        preds = vggt3_jax.with_geometry(dict(model.query(scene, images, opts)))
    console.say(console.ran_line(_views(len(frames)), time.perf_counter() - t, c))
    check_finite({k: v for k, v in preds.items() if k != "pose_enc_list"})
    out_dir = args.output or os.path.dirname(os.path.abspath(path))
    export.check_writable(out_dir)
    ext, world = frame_cli.localized(np.asarray(preds["extrinsic"])[0], path)  # in --poses' frame if it had one
    c2w, K = np.asarray(vggt3_jax.closed_form_inverse_se3(ext)), np.asarray(preds["intrinsic"])[0]
    poses = [dict(name=f.name, world_from_cam=c2w[i].tolist(), cam_from_world=ext[i].tolist(),
                  intrinsic_model=K[i].tolist()) for i, f in enumerate(frames)]
    with export.staged_output(out_dir) as tmp:
        export.write_json(os.path.join(tmp, "poses.json"), {"frame": world, "queries": poses})
    for p in poses:
        t = np.asarray(p["world_from_cam"])[:3, 3]
        console.say(f"{p['name']}: camera centre ({t[0]: .4f}, {t[1]: .4f}, {t[2]: .4f})")
    queries = f"{len(poses)} image" + ("s" if len(poses) != 1 else "")
    console.final(f"localized {queries} -> {os.path.join(out_dir, 'poses.json')}, {time.perf_counter() - t0:.1f} s "
                  f"on {console.device()}")
    return 0


def cmd_convert(args) -> int:
    import vggt3_jax

    model = vggt3_jax.load_model(args.checkpoint, config=args.config, progress=console.progress())
    path = model.save(args.output, overwrite=args.overwrite)
    console.final(f"saved {model.config.name} ({model.num_params():,} parameters) -> {path}")
    return 0


def cmd_view(args) -> int:
    try:
        import viser  # noqa: F401
    except ImportError:
        raise UsageError("the viewer needs viser: pip install 'vggt3-jax[view]'") from None
    from vggt3_jax.cli.viewer import serve

    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: expected a port number in 0-65535")
    serve(args.folder, args.port, args.host)
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0] not in COMMANDS and argv[0] not in ("-h", "--help")):
        argv = ["reconstruct", *argv]
    args = build_parser().parse_args(argv)
    left = "nothing was written"
    if args.command == "reconstruct" and args.out_of_core:
        left = "the progress is kept; the same command continues it (--restart discards it)"
    return run_command({"reconstruct": cmd_reconstruct, "localize": cmd_localize, "convert": cmd_convert,
                        "view": cmd_view, "export": cmd_export, "app": cmd_app}[args.command], args,
                       interrupted=left)
