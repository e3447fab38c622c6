"""Evaluate VGGT / VGG-T³ on posed scenes (`python eval.py run SCENE --checkpoint CKPT`); convert public
layouts to the scene format; generate synthetic scenes. `python eval.py -h` lists the subcommands."""

import sys

from vggt3_jax.eval.cli import main

if __name__ == "__main__":
    sys.exit(main())
