"""VGGT / VGG-T³ reconstruction from a folder of photos: `python infer.py photos/ --checkpoint CKPT`.

Subcommands: reconstruct (default), localize, convert, view; `python infer.py -h` lists the options.
"""

import sys

from vggt3_jax.cli import main

if __name__ == "__main__":
    sys.exit(main())
