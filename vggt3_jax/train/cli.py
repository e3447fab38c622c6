"""`python train.py`: linearise VGGT into VGG-T³ (or continue / start from scratch) and fine-tune.

    python train.py --config tiny --data scenes/ --workdir runs/tiny --steps 2000 --init scratch
    python train.py --config vggt_1b --data scenes/ --workdir runs/1b --init vggt:VGGT-1B --views 24 --batch 2

A workdir with checkpoints resumes where it stopped (parameters, optimizer state, step; the data order
is a function of the step). Metrics go to WORKDIR/metrics.jsonl.
"""

from __future__ import annotations

import argparse
import os
import sys


def scene_folders(root: str) -> list[str]:
    from ..data.images import InputError

    if os.path.isfile(os.path.join(root, "scene.json")):
        return [root]
    if not os.path.isdir(root):
        raise InputError(f"{root}: no such folder; expected a scene folder or a folder of scene folders")
    found = sorted(os.path.join(root, d) for d in os.listdir(root) if os.path.isfile(os.path.join(root, d, "scene.json")))
    if not found:
        raise InputError(f"{root}: no scenes (folders with scene.json) inside; `python eval.py synthetic` makes some")
    return found


def build_parser():
    p = argparse.ArgumentParser(prog="train.py", description="fine-tune VGG-T³ (or train it from scratch)")
    p.add_argument("--config", default="tiny", help="preset name or JSON (the VGGT architecture to linearise)")
    p.add_argument("--data", required=True, help="a scene folder or a folder of scene folders")
    p.add_argument("--workdir", required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--init", default="scratch", help="scratch | vggt:PATH (linearise) | vggt3:PATH (continue)")
    p.add_argument("--mixer", choices=["ttt", "softmax", "softmax_entropy"], default="ttt",
                   help="global mixer when training from scratch (softmax: the VGGT baseline)")
    p.add_argument("--views", type=int, default=8, help="views per collection")
    p.add_argument("--batch", type=int, default=2, help="collections per step")
    p.add_argument("--lr", type=float, default=1e-4, help="peak learning rate at 16 images per step")
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--trainable", choices=["ttt", "all"], default=None,
                   help="ttt: global attention only (default with --init vggt*); all: everything (default scratch)")
    p.add_argument("--remat", default="nothing_saveable", help="jax.checkpoint_policies name, or none")
    p.add_argument("--save-every", type=int, default=100)
    p.add_argument("--keep", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--export", help="write the final model here as a saved model")
    return p


def main(argv=None) -> int:
    from ..data.images import InputError
    from .data import Batches
    from .loop import NonFiniteLoss, Trainer, init_model
    from .step import TrainConfig

    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        folders = scene_folders(args.data)
        trainable = args.trainable or ("all" if args.init == "scratch" else "ttt")
        cfg = TrainConfig(steps=args.steps, lr=args.lr, warmup=args.warmup, trainable=trainable,
                          remat=None if args.remat in ("none", "") else args.remat)
        trainer = Trainer(init_model(args.init, args.config, args.seed, args.mixer), Batches(folders, args.views,
                                                                                           args.batch,
                                                                                 args.seed),
                          args.workdir, cfg, save_every=args.save_every, keep=args.keep)
        if trainer.restore():
            print(f"resuming from step {trainer.step}")
        history = trainer.run(args.steps)
        if args.export:
            print(f"saved model -> {trainer.export(args.export)}")
        trainer.close()
    except (InputError, NonFiniteLoss, ValueError, FileNotFoundError) as e:
        if os.environ.get("VGGT3_DEBUG"):
            raise
        print("error: " + "; ".join(line.strip() for line in str(e).splitlines()), file=sys.stderr)
        return 2
    if history:
        print(f"step {history[-1]['step']}: loss {history[-1]['total']:.4f}")
    return 0
