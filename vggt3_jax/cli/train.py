"""`python train.py`: linearise VGGT into VGG-T³ (or continue / start from scratch) and fine-tune.

    python train.py --config tiny --data scenes/ --workdir runs/tiny --steps 2000 --init scratch
    python train.py --config vggt_1b --data scenes/ --workdir runs/1b --init vggt:VGGT-1B \
        --views 2:24 --images-per-device 48 --dtype bfloat16 --mesh 8x1

A workdir with checkpoints resumes where it stopped (parameters, optimizer state, step and the input
pipeline's iterator). Metrics go to WORKDIR/metrics.jsonl. The resolved configuration (settings, model,
TrainConfig, scenes) goes to WORKDIR/run_config.json (`vggt3_jax.train.run_config`): a resume must match
it (only --steps may grow) unless --override-config, and `--run-config FILE --workdir NEW` starts a run
from it.
"""

from __future__ import annotations

import argparse
import os
import sys

from vggt3_jax.cli import console
from vggt3_jax.cli.common import UsageError, run_command


def scene_folders(root: str) -> list[str]:
    from vggt3_jax.data.images import InputError

    if os.path.isfile(os.path.join(root, "scene.json")):
        return [root]
    if not os.path.isdir(root):
        raise InputError(f"{root}: no such folder; expected a scene folder or a folder of scene folders")
    found = sorted(os.path.join(root, d) for d in os.listdir(root)
                   if os.path.isfile(os.path.join(root, d, "scene.json")))
    if not found:
        raise InputError(f"{root}: no scenes (folders with scene.json) inside; `python eval.py synthetic` makes some")
    return found


def _range(text: str, name: str, cast):
    lo, sep, hi = text.partition(":")
    try:
        lo, hi = cast(lo), cast(hi) if sep else cast(lo)
    except ValueError:
        raise ValueError(f"--{name} {text!r}: expected N or MIN:MAX") from None
    return lo, hi


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return n


def build_mesh(spec: str | None):
    """A (data, views) mesh from 'DATAxVIEWS', None for 'none'; default: all devices on data (or none if one)."""
    import jax

    from vggt3_jax import parallel

    if spec is None:
        return parallel.make_mesh(views=1, data=jax.device_count()) if jax.device_count() > 1 else None
    return None if spec.lower() == "none" else parallel.mesh_from_spec(spec, require_data=True)


def make_batches(args, folders: list[str], config, mesh, depth: list[bool] | None = None):
    from vggt3_jax.parallel import mesh_multiples
    from vggt3_jax.train.data import Batches

    lo, hi = _range(args.views, "views", int)
    devices = 1 if mesh is None else mesh.size
    long_side = config.dino.img_size if args.long_side is None else (args.long_side or None)
    return Batches(folders, lo, args.batch, args.seed, max_views=hi if hi != lo else None,
                   images_per_step=args.images_per_device and args.images_per_device * devices,
                   long_side=long_side, aspect_range=_range(args.aspect, "aspect", float),
                   patch=config.patch_size, multiples=mesh_multiples(mesh), camera_only=args.camera_only,
                   depth=depth)


# The settings that change what is trained, as WORKDIR/run_config.json records them; the rest (workdir,
# checkpoint and log cadence, data worker counts, evaluation, export) change only how it is run or watched.
RECORDED = ("config", "data", "init", "mixer", "views", "batch", "images_per_device", "long_side", "aspect",
            "dtype", "mesh", "lr", "warmup", "trainable", "remat", "seed", "steps", "camera_only")


def build_parser():
    flags = ", ".join("--" + k.replace("_", "-") for k in RECORDED)
    p = argparse.ArgumentParser(prog="train.py", description="fine-tune VGG-T³ (or train it from scratch)",
                                epilog=f"WORKDIR/run_config.json records the run's resolved settings ({flags}), "
                                       "model config, TrainConfig and scenes. A resume (checkpoints in WORKDIR) must "
                                       "match it: only --steps may grow (recorded); any other change is refused "
                                       "(exit 2) unless --override-config. Checkpoint and log cadence, data worker "
                                       "counts, evaluation and export are not part of it.")
    p.add_argument("--config", default="tiny", help="preset name or JSON (the VGGT architecture to linearise)")
    p.add_argument("--data", help="a scene folder or a folder of scene folders (needed unless --run-config)")
    p.add_argument("--workdir", required=True)
    p.add_argument("--steps", type=int, help="steps in the schedule (needed unless --run-config); a resume may "
                                             "raise it to extend training, the cosine then ending at the new count")
    p.add_argument("--run-config", metavar="FILE",
                   help="start from a saved WORKDIR/run_config.json: its (resolved) settings stand in for the "
                        "defaults, flags given here override them (e.g. --run-config runs/a/run_config.json "
                        "--workdir runs/b --seed 1)")
    p.add_argument("--override-config", action="store_true",
                   help="resume although this command's settings differ from WORKDIR/run_config.json (which "
                        "then records them); without it a resume with other settings than the run's is refused, "
                        "only a larger --steps is accepted (and recorded)")
    p.add_argument("--init", default="scratch", help="scratch | vggt:PATH (linearise) | vggt3:PATH (continue)")
    p.add_argument("--mixer", choices=["ttt", "softmax", "softmax_entropy"], default="ttt",
                   help="global mixer when training from scratch (softmax: the VGGT baseline)")
    p.add_argument("--views", default="8", help="views per collection: N, or MIN:MAX drawn per step (paper 2:24)")
    p.add_argument("--batch", type=int, default=2, help="collections per step (unless --images-per-device)")
    p.add_argument("--images-per-device", type=int, default=None,
                   help="adaptive batch: collections = this × devices // views (the paper uses ~48)")
    p.add_argument("--long-side", type=int, default=None,
                   help="resize views to this long side (default: the config's image size; 0: keep the scenes' size)")
    p.add_argument("--aspect", default="0.5:2.0", help="width/height range MIN:MAX drawn per step (1:1: square)")
    p.add_argument("--camera-only", action="store_true",
                   help="train scenes whose depth maps hold no valid depth (all NaN or 0) on the camera loss "
                        "alone, as scenes without depth maps are; without it such a scene is refused (exit 2) "
                        "before training starts. Scenes with valid depth still train every loss")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32",
                   help="compute dtype (bfloat16: bf16 matmuls, fp32 master weights, norms and heads)")
    p.add_argument("--mesh", default=None,
                   help="DATAxVIEWS device mesh, e.g. 2x4; none: one device (default: every device on data)")
    p.add_argument("--lr", type=float, default=1e-4, help="peak learning rate at 16 images per step")
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--trainable", choices=["ttt", "all"], default=None,
                   help="ttt: global attention only (default with --init vggt*); all: everything (default scratch)")
    p.add_argument("--remat", default="auto",
                   help="jax.checkpoint_policies name applied per block, or none; auto (default): "
                        f"nothing_saveable for models of embed width >= {REMAT_MIN_WIDTH} (the 1B presets), none "
                        "below (their activations fit, and remat makes the step's compile about 1.5x slower)")
    p.add_argument("--data-workers", type=_count, default=min(4, (os.cpu_count() or 1) // 4),
                   help="worker processes decoding and augmenting images (grain); 0: in this process "
                        "(default: a quarter of the CPUs, at most 4)")
    p.add_argument("--data-threads", type=_count, default=2, help="threads reading ahead in each of those processes")
    p.add_argument("--save-every", type=int, default=100)
    p.add_argument("--keep", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--distributed", action="store_true",
                   help="multi-host: call jax.distributed.initialize() first (TPU pods, SLURM, "
                        "or JAX_COORDINATOR_* env)")
    p.add_argument("--export", help="write the final model here as a saved model")
    p.add_argument("--eval", dest="eval_data", help="held-out scene folder(s) (like --data) scored with eval.py's "
                                                    "protocols every --eval-every steps and at the end")
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--eval-views", type=int, default=None, help="first N views of each held-out scene")
    p.add_argument("--tensorboard", action="store_true",
                   help="also write TensorBoard event files to WORKDIR/tensorboard (pip install tensorboardX)")
    console.add_console_args(p)
    return p


def with_run_config(args, argv: list[str]):
    """args with a --run-config file's settings in place of the defaults (flags given in argv win)."""
    from vggt3_jax.train import run_config

    if args.run_config:
        saved = run_config.settings_of(run_config.load(args.run_config), RECORDED)
        args = build_parser().parse_args(argv, argparse.Namespace(**saved))  # only absent names get defaults
    missing = [f"--{k}" for k in ("data", "steps") if getattr(args, k) is None]
    if missing:
        raise UsageError(f"{' and '.join(missing)} needed (or --run-config FILE, a saved run_config.json)")
    return args


REMAT_MIN_WIDTH = 512  # --remat auto: per-block remat from this embed width on


def _local(path: str) -> str:
    """An existing file or folder as an absolute path (the same run from another folder); a name as given."""
    return os.path.abspath(path) if path and os.path.exists(path) else path


def resolve(args, model_config, mesh):
    """args with what they leave to defaults made explicit: the values trained with, and recorded."""
    kind, sep, path = args.init.partition(":")
    return argparse.Namespace(**{
        **vars(args), "config": _local(args.config), "data": os.path.abspath(args.data),
        "init": f"{kind}:{_local(path)}" if sep else args.init,
        "long_side": model_config.dino.img_size if args.long_side is None else args.long_side,
        "mesh": "none" if mesh is None else f"{mesh.shape['data']}x{mesh.shape['views']}",
        "trainable": args.trainable or ("all" if args.init == "scratch" else "ttt"),
        "remat": _remat(args.remat, model_config)})


def _remat(flag: str | None, model_config) -> str | None:
    if flag == "auto":
        return "nothing_saveable" if model_config.aggregator.embed_dim >= REMAT_MIN_WIDTH else None
    return None if flag in (None, "none", "") else flag


def settings(args) -> dict:
    return {k: getattr(args, k) for k in RECORDED}


def train_config(args):
    from vggt3_jax.train.step import TrainConfig

    return TrainConfig(steps=args.steps, lr=args.lr, warmup=args.warmup, trainable=args.trainable, remat=args.remat)


def main(argv=None) -> int:
    from vggt3_jax.train.loop import NonFiniteLoss

    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if args.distributed:
        import jax

        jax.distributed.initialize()
    kept = os.path.join(args.workdir, "checkpoints")
    return run_command(lambda a: _train(with_run_config(a, argv)), args, extra_errors=(NonFiniteLoss,),
                       interrupted=f"the checkpoints saved in {kept} are kept; the same command resumes from the last")


def _held_out(args):
    if args.tensorboard:
        try:
            import tensorboardX  # noqa: F401  (said before any step, not after the first)
        except ImportError:
            raise UsageError("--tensorboard needs tensorboardX: pip install 'vggt3-jax[tensorboard]'") from None
    if not args.eval_data:
        return None
    from vggt3_jax.train.monitor import HeldOut

    return HeldOut(scene_folders(args.eval_data), args.eval_views)


def _record(args, trainer, model_config, folders: list[str]):
    """Check this run's configuration against the workdir's when resuming, and record it."""
    import jax

    from vggt3_jax.train import run_config

    rec = run_config.record(settings(args), model_config.to_dict(), trainer.cfg,
                            [os.path.relpath(f, args.data) for f in folders])
    resuming = trainer.ckpt.latest_step() is not None
    accepted = run_config.keep(args.workdir, rec, resuming, args.override_config, lead=jax.process_index() == 0)
    if accepted:
        print(f"{os.path.join(args.workdir, run_config.FILE)}: recorded {run_config.describe(accepted)}")


def _train(args) -> int:
    from vggt3_jax.train.data import check_scenes
    from vggt3_jax.train.loop import Trainer, init_model

    folders = scene_folders(args.data)
    depth = check_scenes(folders, args.camera_only)  # a scene that would teach nothing: refused at once
    mesh = build_mesh(args.mesh)
    model = init_model(args.init, args.config, args.seed, args.mixer).astype(args.dtype)
    args = resolve(args, model.config, mesh)
    data = make_batches(args, folders, model.config, mesh, depth)
    for folder, scene, with_depth in zip(folders, data.scenes, depth):
        if not with_depth:
            why = "its depth maps hold no valid depth (--camera-only)" if scene.has_depth else "no depth maps"
            print(f"{folder}: {why}: it trains the camera loss only (co-visibility from its cameras)")
    held_out = _held_out(args)
    trainer = Trainer(model, data, args.workdir, train_config(args), save_every=args.save_every, keep=args.keep,
                      mesh=mesh, evaluate=held_out, eval_every=args.eval_every, tensorboard=args.tensorboard,
                      workers=args.data_workers, threads=args.data_threads)
    try:
        _record(args, trainer, model.config, folders)
    except BaseException:
        trainer.close()
        raise
    if trainer.restore():
        print(f"resuming from step {trainer.step}")
    history = trainer.run(args.steps, progress=console.progress())
    if args.export:
        print(f"saved model -> {trainer.export(args.export)}")
    trainer.close()
    if history:
        console.final(f"step {history[-1]['step']}: loss {history[-1]['total']:.4f}, on {console.device()}")
    return 0
