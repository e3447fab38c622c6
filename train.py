"""Fine-tune VGG-T³ from VGGT (or train from scratch): `python train.py --config tiny --data DIR --workdir DIR
--steps N`. `python train.py -h` lists the options."""

import sys

from vggt3_jax.train.cli import main

if __name__ == "__main__":
    sys.exit(main())
