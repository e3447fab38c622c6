"""Evaluate VGGT / VGG-T³ on posed scenes (`python eval.py run SCENE --checkpoint CKPT`); convert public
layouts to the scene format; generate synthetic scenes. `python eval.py -h` lists the subcommands."""

from vggt3_jax.cli.entry import evaluate

if __name__ == "__main__":
    evaluate()
