"""VGGT / VGG-T³ reconstruction from a folder of photos: `python infer.py photos/ --checkpoint CKPT`.

Subcommands: reconstruct (default), localize, convert, view; `python infer.py -h` lists the options.
"""

from vggt3_jax.cli.entry import infer

if __name__ == "__main__":
    infer()
